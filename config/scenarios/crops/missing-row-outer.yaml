# Crops: a missing row further out. Row j lies at (j + 0.5) * 0.75 m from the
# path, left positive; row 1 (1.125 m left, the outer left row of the map's four)
# was never planted. 001 path C at 2.5 m/s.
description: "crops: row 1 (second left of the path) missing, path C, vision rows, 2.5 m/s"
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0,
        missing_rows: [1]}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
