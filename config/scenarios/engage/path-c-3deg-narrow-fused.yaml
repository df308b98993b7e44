# path-c-3deg-narrow.yaml with vision and RTK fused (the planter's recorded line,
# 4 cm left of the rows): the RTK line and the rows must agree on the inter-row
# before the engage; the approach is the same planned manoeuvre.
description: 001 path C, engaged 3 deg and 3 cm off, 0.30 m tyres, fused, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
machine_set: [vehicle.tyre_width_m=0.30]
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0.03, start_heading_deg: 3,
        pose_at: engage}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults: []
