# Seed 001, path A: sinusoidal soybean rows, amplitude 0.80 m, period 58.3 m
# (001 Table 1), followed by vision rows. Change the speed with
# --set drive.speed_mps=1.0 (the paper drove 1.0 to 3.5 m/s).
description: 001 path A, vision rows
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.80, period_m: 58.3},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.0, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
