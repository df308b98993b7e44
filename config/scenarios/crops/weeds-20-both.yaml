# Crops: the weediest field, 20 weeds per m2 between the rows and 20 per m2
# within them (per m2 of field), 0.25 m high, on 001 path C at 2.5 m/s.
description: "crops: 20 weeds/m2 between and 20 within the rows, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 20, gap_fraction: 0,
        weeds_in_rows_per_m2: 20}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
