# Table 7 (appendix), ground-truth plan, train parts 1-5: 90.22 mm.
inherit: paper
stage2: {plan_source: annotated}
