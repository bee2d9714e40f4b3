# Table 7 (appendix), Stage-I predicted plan, train parts 1-5 (ours): 84.53 mm; the paper preset.
inherit: paper
