# The fault table's base run: vision and RTK fused on path C, the RTK line the
# planter's track 4 cm left of the rows. Every case of pipeline/simulation/faulttable.py
# adds its faults and a shorter distance.
description: fused on path C at 2.5 m/s, the base of the fault table (pipeline/simulation/faulttable.py)
machine: config/machines/jd7700-soybean.yaml
seed: 7
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 120, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults: []
