# Table 4, + depth (concatenation): the default model on Part 1 (95.42 / 99.33 / 94.55 mm).
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
