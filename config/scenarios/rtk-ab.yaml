# RTK-GPS alone on a straight AB line at 3 m/s (10.8 km/h): the rows were
# planted along the same line, so the line is the truth. 1.2 cm RTK noise.
description: RTK-only AB line, straight soybean field, 3.0 m/s, pure pursuit
machine: config/machines/jd7700-soybean.yaml
seed: 6
field: {row_spacing_m: 0.75, plant_height_m: 0.4, path: {kind: straight},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 3.0, distance_m: 150, start_offset_m: 0.05, start_heading_deg: 0}
guidance: {mode: rtk, rtk_line: ab, law: pure_pursuit}
faults: []
