# Vision and RTK fused on path C: the RTK line is the planter's recorded
# track, 4 cm to the left of the rows actually planted (the filter learns the
# bias). RTK drops to a float solution for 20 s: vision carries alone.
description: fused on path C, 20 s RTK outage (float), 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 7
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 120, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults: [{at_s: 12, kind: rtk_float, duration_s: 20}]
