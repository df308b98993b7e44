# The engage and crop conditions of the row-lock work, drawn at random instead of
# on a grid: an operator lines up by eye on one of 001's four paths and presses
# engage at 1-4 m/s, a few degrees and up to 15 cm off the inter-row centre (the
# pose holds at the press), on vision rows or fused with the planter's recorded
# line, on 0.30 or 0.45 m tyres, in crops with weeds between and in the rows,
# gaps, short or tall plants, and a camera a little off its measured mount.
#
#   rowpilot campaign config/campaigns/engage.yaml --out out/campaign-engage
#
# A run passes when it never changes row, never runs over a plant while engaged,
# follows within 3 cm after the approach and never sends a non-finite command.
# A refused engage is a pass (the rules said no, with their reason); the report
# counts how many steered, and the campaign fails when fewer than a fifth do.
description: random engage conditions on 001's paths, vision or fused, crops and mount errors
scenarios:
  - ../scenarios/path-a.yaml
  - ../scenarios/path-b.yaml
  - ../scenarios/path-c.yaml
  - ../scenarios/path-d.yaml
runs: 500
seed: 1
set:
  - drive.pose_at=engage
  - drive.distance_m=60
  - guidance.rtk_line=planted
  - guidance.rtk_line_offset_m=0.04
  - sim.camera_rows=perception   # the rows perception never reads are not rendered
vary:
  - {key: drive.speed_mps, kind: uniform, low: 1.0, high: 4.0}
  - {key: drive.start_heading_deg, kind: normal, mean: 0, std: 2.5, low: -5, high: 5}
  - {key: drive.start_offset_m, kind: uniform, low: -0.15, high: 0.15}
  - {key: guidance.mode, kind: choice, values: [rows, fused]}
  - {key: machine.vehicle.tyre_width_m, kind: choice, values: [0.30, 0.45]}
  - {key: field.plant_height_m, kind: uniform, low: 0.15, high: 0.6}
  - {key: field.weeds_per_m2, kind: choice, values: [0, 0, 2, 10, 20]}
  - {key: field.weeds_in_rows_per_m2, kind: choice, values: [0, 0, 5, 10]}
  - {key: field.gap_fraction, kind: choice, values: [0, 0, 0.1, 0.2]}
  - {key: sim.camera_mount_error.pan_deg, kind: normal, mean: 0, std: 0.4, low: -1, high: 1}
  - {key: sim.camera_mount_error.tilt_deg, kind: normal, mean: 0, std: 0.4, low: -1, high: 1}
  - {key: sim.camera_mount_error.roll_deg, kind: normal, mean: 0, std: 0.4, low: -1, high: 1}
pass:
  - row_changes == 0
  - plants_run_over_engaged == 0
  - rms_after_acquisition_m <= 0.03
  - commands_finite == true
worst: {metric: rms_after_acquisition_m, count: 10}
# a guidance change that refuses every engage must not pass: at least this share of
# the runs engages and steers (about a third does with these tyres and headings)
min_steered_share: 0.2
