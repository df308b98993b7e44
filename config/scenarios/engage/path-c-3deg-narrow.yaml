# The same engage as path-c-3deg.yaml (3 deg, 3 cm off, 2.5 m/s) on the tractor
# with 0.30 m row-crop tyres (22 cm a side between 0.75 m rows): accepted; the
# approach is planned within the machine's curvature and rate limits, and the
# row it started in is kept (row_acquired when the approach is over).
description: 001 path C, engaged 3 deg and 3 cm off, 0.30 m tyres, vision rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
machine_set: [vehicle.tyre_width_m=0.30]
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0.03, start_heading_deg: 3,
        pose_at: engage}
guidance: {mode: rows}
faults: []
