# John Deere 9660 STS combine with an 8-row corn header following the
# cut/uncut edge, as in seed paper 000 (Rovira-Mas et al., ASABE 2007).
# Vehicle frame: ISO 8855, origin on the ground under the centre of the
# front (drive) axle. Camera on an arm 1.42 m out from the header's left
# end, 1.66 m high, panned 30 deg toward the standing crop (to the right).
name: jd9660sts-corn
description: JD 9660 STS combine, rear-wheel steer, OAK-D stereo cut-edge guidance

vehicle:
  kind: combine
  steered_axle: rear
  wheelbase_m: 3.6              # assumed
  rear_axle_x_m: -3.6
  max_wheel_angle_deg: 45.0     # assumed
  max_wheel_rate_deg_s: 25.0    # assumed
  track_width_m: 3.0            # assumed
  tyre_width_m: 0.8             # assumed
  header_width_m: 5.842         # L_W in 000
  min_engage_speed_mps: 0.4
  max_engage_speed_mps: 2.5

camera:
  driver: oakd
  width_px: 640
  height_px: 400
  rate_hz: 15
  max_age_s: 0.2     # three frames lost: stale (switch within 400 ms)
  min_disparity_px: 0.5
  calibration:
    file: ../../../shared/data/oakd/OAK-D_BW1098OBC_14442C10218CCCD200.json
    baseline: measured
    fallback: {fx_px: 430.345, fy_px: 430.205, cx_px: 322.046, cy_px: 199.183,
               baseline_m: 0.07551, width_px: 640, height_px: 400}
  # 1.42 m (L_c) outside the header's left end (5.842 / 2 = 2.921 m), 1.66 m
  # high (h_c), panned theta = 30 deg toward the crop, tilted down 5 deg.
  mount: {roll_deg: 0.0, tilt_deg: 5.0, pan_deg: -30.0, x_m: 2.5, y_m: 4.341, z_m: 1.66}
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
  antenna: {x_m: -1.0, y_m: 0.0, z_m: 3.9}  # on the cab roof (assumed)

vcu:
  driver: canopen
  bus: {interface: socketcan, channel: can0, bitrate: 250000}
  node_id: 0x20
  rate_hz: 50
  max_age_s: 0.1
  heartbeat_timeout_s: 0.1     # 5 VCU heartbeats (20 ms); + one tick: lost within 300 ms
  host_timeout_ms: 300
  status_period_ms: 20
  limits: {max_angle_deg: 40.0, max_angle_rate_deg_s: 25.0}
  gains: {kp_pct_per_deg: 12.0, ki_pct_per_deg_s: 2.5, min_pwm_pct: 14.0, max_pwm_pct: 85.0,
          deadband_deg: 0.3}

wheel_angle:
  driver: vcu
  rate_hz: 50
  max_age_s: 0.1
  calibration: {counts_per_deg: -18.0, zero_counts: 2010, ackermann_gain: 0.0,
                min_counts: 1100, max_counts: 2950}

perception:
  mode: edge
  edge:
    # Spec section 3: a 5 m lateral window ([-2.5, 2.5] m about its centre;
    # here centred on the expected edge, 1.5 m inside the lens on the arm),
    # [0, 15] m ahead, height band [0.5, 2.0] m, 50 cells forward, 5 %
    # threshold. 000 used 37 lateral cells (13.5 cm); 100 cells of 5 cm and
    # range compensation give the centimetres and the far rows guidance needs
    # (hil_tests/test_edge.py measures both).
    lateral_min_m: -4.0
    lateral_max_m: 1.0
    forward_min_m: 0.0
    forward_max_m: 15.0
    band_min_m: 0.5
    band_max_m: 2.0
    cells_lateral: 100
    cells_forward: 50
    gradient_fraction: 0.05
    reduction_coefficient: 0.5
    border_fraction: 0.2
    range_compensation: true
    uncut_side: right
    # where the standing crop's face lies, in the vehicle frame, with the header's
    # left end (2.921 m) on the edge: calibrate on the machine by driving it
    target_y_m: 2.94
    min_cells: 5
    min_ci: 0.3
    lookahead_m: 6.0

control:
  law: pure_pursuit          # combine-edge: 0.8 cm RMS against 1.7 cm with a*phi
  proportional_gain: 1.0
  lookahead_min_m: 3.5
  lookahead_time_s: 0.4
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
