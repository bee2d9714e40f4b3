# Table 6, DiT-L (637M): 100.08 / 95.37 / 101.13 mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
actor: {depth: 24, width: 1024, heads: 16}
