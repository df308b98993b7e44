# The NTRIP stream stops for 8 s while fused guidance steers on path C: the
# simulated receiver holds RTK fixed on its last correction for 5 s
# (sim.gnss_correction_timeout_s), goes float, fused hands over to vision; the
# stream comes back, RTK fixed must hold guidance.rtk.fixed_hold_s (3 s) before
# fused takes it again. 0 disengagements.
description: NTRIP outage while fused on path C; vision carries, RTK back after the hysteresis
machine: config/machines/jd7700-soybean.yaml
seed: 7
field: {row_spacing_m: 0.75, plant_height_m: 0.4,
        path: {kind: sine, amplitude_m: 0.25, period_m: 58.2},
        weeds_per_m2: 0, gap_fraction: 0}
drive: {speed_mps: 2.5, distance_m: 50, start_offset_m: 0, start_heading_deg: 0}
guidance: {mode: fused, rtk_line: planted, rtk_line_offset_m: 0.04, law: pure_pursuit}
faults:
  - {at_s: 4.0, kind: ntrip_outage, duration_s: 8.0}
