# 001's path D (config/scenarios/path-d.yaml) with the steer-ready tractor: the same
# guidance, the curvature sent to the tractor's own steering controller over ISOBUS
# (simulated: firmware_bridge/tecu.py). docs/isobus.md has the table beside the CANopen VCU's.
description: 001 path D, vision rows, steer-ready tractor over ISOBUS
machine: config/machines/steer-ready-isobus.yaml
seed: 1
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.20, period_m: 80.5},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.0, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: rows}
faults: []
