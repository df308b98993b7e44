# Rows with missing sections (001: "a weedy field with missing sections of
# soya beans"): 10 % of the row length missing, in 1.5 m gaps across all rows.
# Vision alone bridges gaps shorter than its 3 m map; longer ones need RTK
# (see fused-gap.yaml).
description: rows with gaps, path B, vision rows, 2.0 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 4
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.50, period_m: 52.0},
        weeds_per_m2: 0, gap_fraction: 0.10, gap_length_m: 1.5}
drive: {speed_mps: 2.0, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
