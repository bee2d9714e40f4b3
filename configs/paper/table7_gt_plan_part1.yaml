# Table 7 (appendix), ground-truth plan, 26-task subset: 94.67 mm.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
stage2: {plan_source: annotated}
