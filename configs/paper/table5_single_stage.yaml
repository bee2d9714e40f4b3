# Table 5, single stage: VLM gradients, no LM loss; the caption-only baseline (124.52 mm).
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
planner: {prefix: [rgb, caption]}
stage2: {condition: prefix, planner: trainable}
