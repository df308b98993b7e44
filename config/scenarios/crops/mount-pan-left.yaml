# Crops: the camera is turned 1 deg further left than the machine file says;
# perception uses the file's mount, so the rows read 1 deg to the right. 001
# path C at 2.5 m/s.
description: "crops: camera mount pan +1 deg (left), path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
sim: {camera_mount_error: {pan_deg: 1.0}}
