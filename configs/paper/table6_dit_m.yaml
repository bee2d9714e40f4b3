# Table 6, DiT-M (46M): 107.93 / 114.15 / 106.55 mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
actor: {width: 384, heads: 6}   # 12 blocks, as DiT-B
