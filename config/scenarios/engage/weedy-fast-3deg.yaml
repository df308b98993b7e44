# Straight rows with weeds at 3.5 m/s, engaged 3 deg and 15 cm off (the second
# case of the row-lock issue: the old code jumped a row and ran over 164
# plants). 15 cm off puts the 0.45 m tyres on the rows: refused.
description: straight weedy rows, engaged 3 deg and 15 cm off, vision rows, 3.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 3
field: {row_spacing_m: 0.75, plant_height_m: 0.4, weed_height_m: 0.25,
        path: {kind: straight}, weeds_per_m2: 2.0, gap_fraction: 0}
drive: {speed_mps: 3.5, distance_m: 100, start_offset_m: 0.15, start_heading_deg: 3,
        pose_at: engage}
guidance: {mode: rows}
faults: []
