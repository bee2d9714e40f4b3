# Table 5, two-stage, frozen (ours): 94.67 mm, the same number as Table 7's ground-truth-plan row.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
stage2: {plan_source: annotated}
