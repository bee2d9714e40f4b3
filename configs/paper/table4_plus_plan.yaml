# Table 4, + motion plan: the two-stage model without depth tokens (102.26 / 90.87 / 104.80 mm).
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
planner: {prefix: [rgb, caption, fov]}
