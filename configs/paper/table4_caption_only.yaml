# Table 4, VITRA re-impl. (caption only): 124.52 overall / 92.71 seen / 129.73 unseen mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
planner: {prefix: [rgb, caption]}
stage2: {condition: prefix, planner: trainable}
