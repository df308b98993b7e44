# Crops: all three mount angles 1 deg off the machine file at once (roll -1,
# tilt +1, pan +1 deg); perception uses the file's mount. 001 path C at 2.5 m/s.
description: "crops: camera mount off by roll -1, tilt +1, pan +1 deg, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
sim: {camera_mount_error: {roll_deg: -1.0, tilt_deg: 1.0, pan_deg: 1.0}}
