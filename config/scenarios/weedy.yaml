# Weeds between the rows (001, Fig. 12: "the weeds had filled in most of the
# inter-row space"): cross-sections with weeds fail the correlation threshold
# and the search moves to clean ones.
description: weedy soybean rows, path C, vision rows, 2.0 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 3
field: {row_spacing_m: 0.75, plant_height_m: 0.4, weed_height_m: 0.25,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 2.0, gap_fraction: 0}
drive: {speed_mps: 2.0, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
