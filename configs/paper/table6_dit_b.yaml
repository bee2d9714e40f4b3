# Table 6, DiT-B (182M, the default): 95.42 / 99.33 / 94.55 mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
