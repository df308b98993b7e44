# RTK alone on an AB line across a 6 deg side slope at 3 m/s. The antenna is
# 2.2 m up: uncorrected, the slope moves it 23 cm downhill of the wheels. A
# dual-antenna receiver across the cab reports the roll (PTNL,AVR) and the
# lever arm is turned by it. Compare with
#   rowpilot sim --scenario config/scenarios/rtk-slope.yaml \
#     --set machine_set='[guidance.rtk.roll_source=none]'
description: RTK-only AB line on a 6 deg side slope, dual-antenna roll, 3.0 m/s
machine: config/machines/jd7700-soybean.yaml
seed: 8
field: {row_spacing_m: 0.75, plant_height_m: 0.4, path: {kind: straight},
        weeds_per_m2: 0, gap_fraction: 0, ground_roll_deg: 6.0}
drive: {speed_mps: 3.0, distance_m: 150, start_offset_m: 0.05, start_heading_deg: 0}
guidance: {mode: rtk, rtk_line: ab, law: pure_pursuit}
faults: []
sim: {gnss_dual_antenna: true}
machine_set: [guidance.rtk.roll_source=dual_antenna]
