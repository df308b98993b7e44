# Crops: young soybean 0.10 m high (sd 0.02 m), canopy 0.15 m wide, on
# 001 path C (0.75 m rows, sine 0.25 m x 58.2 m) at 2.5 m/s. The lowest crop the
# guidance must follow: a tenth of a metre above the ground.
description: "crops: plants 0.10 m, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.10,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        plant_height_sd_m: 0.02, canopy_width_m: 0.15}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
