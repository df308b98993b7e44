# The row jump the row lock was built for: on 001's path C the machine starts
# 5 deg off the rows and the operator engages a second later (at 2.5 m/s it has
# drifted 22 cm by then). Before the row lock, vision took the inter-row 4.5 m
# ahead, the neighbour's, and drove there (RMS 73.7 cm, 125 plants). Now the
# inter-row is the one the wheels are in, and with the front tyre already on
# the row the engage is refused (engage_tyre_on_row).
description: 001 path C, started 5 deg off the rows, vision rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 5}
guidance: {mode: rows}
faults: []
