# Table 1, VITRA re-implementation: the caption-only single stage on all five parts (105.37 mm).
# No plan, no depth, no FoV; VLM and DiT trained jointly from the base VLM for Stage II's schedule.
inherit: paper
planner: {prefix: [rgb, caption]}
stage2: {condition: prefix, planner: trainable}
