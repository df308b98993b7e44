# Crops: soybean 0.25 m high (sd 0.03 m), canopy 0.25 m wide, on 001 path C
# at 2.5 m/s: between the young crop and 001's 0.4 m.
description: "crops: plants 0.25 m, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.25,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        plant_height_sd_m: 0.03, canopy_width_m: 0.25}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
