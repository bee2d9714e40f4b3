# Table 4, + depth (cross-attention): no depth in the planner's prefix; the actor's
# cross-attention reads the depth features beside H_plan (104.71 / 110.10 / 103.51 mm).
inherit: paper
data: {train_splits: [part1]}   # the ablations train on the 26-task Part-1 subset
planner: {prefix: [rgb, caption, fov]}
actor: {depth_cross_attention: true}
