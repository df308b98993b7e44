# An operator lines up by eye on 001's path C and engages 3 deg off the rows and
# 3 cm off the inter-row centre at 2.5 m/s (the pose holds at the press:
# drive.pose_at: engage). With the JD 7700's 0.45 m tyres in 0.75 m rows the
# front tyre would pass within 3 cm of the row on the way back: refused
# (engage_approach_touches), the reason in the status line.
description: 001 path C, engaged 3 deg and 3 cm off, vision rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0.03, start_heading_deg: 3,
        pose_at: engage}
guidance: {mode: rows}
faults: []
