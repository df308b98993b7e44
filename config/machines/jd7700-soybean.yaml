# John Deere 7700 row-crop tractor in 0.75 m soybean, as in seed paper 001
# (Kise, Zhang & Rovira-Mas, Biosystems Engineering 2005). Camera mount and
# guidance numbers are the paper's; numbers the paper does not give are
# marked "assumed". Vehicle frame: ISO 8855 (x forward, y left, z up), origin
# on the ground under the tractor's centre of gravity.
name: jd7700-soybean
description: JD 7700 tractor, front-wheel steer, OAK-D stereo row guidance in 0.75 m rows

vehicle:
  kind: tractor
  steered_axle: front
  wheelbase_m: 2.8
  rear_axle_x_m: -1.1           # CG 1.1 m ahead of the rear axle (assumed)
  max_wheel_angle_deg: 35.0
  max_wheel_rate_deg_s: 30.0    # hydraulic cylinder at full valve opening (assumed)
  track_width_m: 1.50           # both tyres run between 0.75 m rows
  tyre_width_m: 0.45
  min_engage_speed_mps: 0.5
  max_engage_speed_mps: 4.0

camera:
  driver: oakd
  width_px: 640
  height_px: 400
  rate_hz: 15
  max_age_s: 0.2     # three frames lost: stale (switch within 400 ms)
  min_disparity_px: 0.5
  calibration:
    # The real OAK-D EEPROM dump in the shared test data; the oakd driver
    # reads the device's own calibration instead. The fallback holds the
    # same values at 640x400 (CAM_B, measured baseline) for machines that
    # do not have the file.
    file: ../../../shared/data/oakd/OAK-D_BW1098OBC_14442C10218CCCD200.json
    baseline: measured
    fallback: {fx_px: 430.345, fy_px: 430.205, cx_px: 322.046, cy_px: 199.183,
               baseline_m: 0.07551, width_px: 640, height_px: 400}
  mount: {roll_deg: 1.1, tilt_deg: 31.0, pan_deg: -1.3, x_m: 2.66, y_m: 0.04, z_m: 1.70}
  subpixel: true
  lr_check: true
  confidence_threshold: 200
  median_filter: 7x7

gnss:
  driver: nmea_serial
  port: /dev/ttyACM0
  baud: 115200
  rate_hz: 10
  max_age_s: 0.2    # two fixes lost: stale (disengage within 400 ms)
  antenna: {x_m: 0.0, y_m: 0.0, z_m: 2.2}   # on the cab over the CG, 2.2 m high (001)

vcu:
  driver: canopen
  bus: {interface: socketcan, channel: can0, bitrate: 250000}
  node_id: 0x20
  rate_hz: 50
  max_age_s: 0.1
  heartbeat_timeout_s: 0.1     # 5 VCU heartbeats (20 ms); + one tick: lost within 300 ms
  host_timeout_ms: 300
  status_period_ms: 20
  limits: {max_angle_deg: 35.0, max_angle_rate_deg_s: 30.0}
  gains: {kp_pct_per_deg: 15.0, ki_pct_per_deg_s: 3.0, min_pwm_pct: 12.0, max_pwm_pct: 85.0,
          deadband_deg: 0.2}

wheel_angle:
  driver: vcu
  rate_hz: 50
  max_age_s: 0.1
  calibration: {counts_per_deg: 20.0, zero_counts: 2048, ackermann_gain: 0.0,
                min_counts: 1150, max_counts: 2950}

perception:
  mode: rows
  rows:
    row_spacing_m: 0.75
    cell_m: 0.02
    map_cells_forward: 150
    map_cells_lateral: 150
    lookahead_m: 4.5
    threshold: 0.8
    model: cosine
    model_periods: 3
    height_stat: max
    min_height_m: -0.3
    max_height_m: 1.0
    min_valid_fraction: 0.6
    heading_stride_cells: 10
    min_heading_sections: 4

control:
  law: pure_pursuit          # no worse than 001's a*phi on paths A-D at 1-3 m/s (issue 6)
  proportional_gain: 1.0     # a in 001's delta = a*phi (law: proportional)
  lookahead_min_m: 3.5
  lookahead_time_s: 0.4      # 3.5 m + 0.4 s of travel; vision: at most to the nav point
  lookahead_max_m: 8.0

recording:                   # every tick to MCAP: rowpilot replay / evaluate (docs/install.md)
  enabled: true              # under systemd: /var/lib/rowpilot/recordings
  max_file_mb: 512
  max_total_mb: 16384        # the oldest files go first
  flush_every_s: 2.0         # a crash loses at most this much

service:
  rate_hz: 5.0
  status_period_s: 1.0
  max_consecutive_overruns: 2
