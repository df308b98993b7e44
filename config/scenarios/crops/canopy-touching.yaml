# Crops: canopies 0.75 m wide in 0.75 m rows, touching across the inter-row
# (the middle between open rows and a closed canopy), 0.4 m high, 001 path C, 2.5 m/s.
description: "crops: canopy touching (0.75 m wide), path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        canopy_width_m: 0.75}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
