# The embedded default: `rowpilot run` without --config runs this scenario at
# wall-clock speed, as the daemon would on a vehicle, and `make demo` runs it
# (100 m of it) faster than real time. The soybean tractor of seed 001 on path
# C (sinusoidal rows, 0.25 m amplitude, 58.2 m period) at 2.5 m/s, steered by
# vision. The drive is long: stop the daemon with Ctrl-C (SIGINT) or SIGTERM.
description: embedded default, 001 path C, vision rows, 2.5 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 1000, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
