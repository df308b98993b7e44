# Vision and RTK fused on path C with a 15 m gap in every row at 50 m: the
# camera sees no rows for 6 s and RTK carries, moved by the bias the filter
# learned before the gap (the RTK line is 4 cm left of the rows).
description: fused on path C, 15 m gap in the rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 8
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0, gaps_m: [[50.0, 65.0]]}
drive: {speed_mps: 2.5, distance_m: 120, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults: []
