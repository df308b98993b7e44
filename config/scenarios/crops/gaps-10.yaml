# Crops: 10 % of the row length missing in 1.5 m gaps across all rows, on
# 001 path C at 2.5 m/s (gaps.yaml is the same on path B at 2 m/s).
description: "crops: 10 % gaps, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0.10, gap_length_m: 1.5}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
