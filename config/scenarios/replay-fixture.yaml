# The committed replay regression (hil_tests/data/replay-fused.mcap): 15 m of
# path C fused, RTK float for 2 s, camera at 320x200 without noise so the file
# stays small. Regenerate it (after a change that alters the step's outputs):
#   make replay-fixture
description: replay regression fixture, fused on path C, 15 m
machine: config/machines/jd7700-soybean.yaml
seed: 7
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 15, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults: [{at_s: 3, kind: rtk_float, duration_s: 2}]
sim: {camera_noise_px: 0.0}
machine_set: [camera.width_px=320, camera.height_px=200]
