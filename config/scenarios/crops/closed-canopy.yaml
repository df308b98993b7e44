# Crops: closed canopy. Canopies 2.0 m wide in 0.75 m rows: the simulated domes
# overlap until the troughs between rows are a few centimetres, the ground is
# nowhere seen (the detector's no_inter_row). 0.4 m high, 001 path C, 2.5 m/s.
description: "crops: closed canopy (2.0 m wide), path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        canopy_width_m: 2.0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
