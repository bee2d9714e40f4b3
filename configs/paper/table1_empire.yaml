# Table 1, EMPIRE: the paper preset itself (all five training parts; 84.53 / 73.25 / 38.97 mm).
inherit: paper
