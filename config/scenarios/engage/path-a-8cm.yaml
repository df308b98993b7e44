# Engaged 8 cm off the inter-row centre, square to the straight rows of 001's
# path A, at 3 m/s: within the JD 7700's limit (12 cm with 0.45 m tyres and
# 3 cm kept from the rows); the approach brings it back without a plant.
description: 001 path A, engaged 8 cm off, vision rows, 3 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4, path: {kind: straight},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 3.0, distance_m: 100, start_offset_m: 0.08, start_heading_deg: 0,
        pose_at: engage}
guidance: {mode: rows}
faults: []
