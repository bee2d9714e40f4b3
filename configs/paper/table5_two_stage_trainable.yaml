# Table 5, two-stage, trainable: Stage II updates the VLM too, LM loss weight 0.5 (118.44 mm).
# The frozen row's 94.67 mm is Table 7's ground-truth-plan number, so both rows train on annotated plans.
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
stage2: {planner: trainable, plan_loss_weight: 0.5, plan_source: annotated}
