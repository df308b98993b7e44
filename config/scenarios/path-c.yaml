# Seed 001, path C: sinusoidal soybean rows, amplitude 0.25 m, period 58.2 m,
# followed by vision at 2.5 m/s (the paper's Fig. 10: RMS 0.03 m in the field).
description: 001 path C, vision rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
