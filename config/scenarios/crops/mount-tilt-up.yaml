# Crops: the camera looks 1 deg higher than the machine file says; perception
# uses the file's mount. 001 path C at 2.5 m/s.
description: "crops: camera mount tilt -1 deg (up), path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
sim: {camera_mount_error: {tilt_deg: -1.0}}
