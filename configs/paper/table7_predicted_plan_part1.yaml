# Table 7 (appendix), Stage-I predicted plan, 26-task subset: 93.40 mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
