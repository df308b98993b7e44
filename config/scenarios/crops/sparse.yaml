# Crops: a thin stand, one plant every 0.30 m with canopies 0.15 m wide (the
# sparsest), 0.4 m high, on 001 path C at 2.5 m/s.
description: "crops: sparse stand (0.30 m plant spacing), path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        plant_spacing_m: 0.30, canopy_width_m: 0.15}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
