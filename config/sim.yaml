# The embedded default for `make demo` and `rowpilot run` without --config:
# the soybean tractor on mock hardware (replayed samples).
extends: machines/jd7700-soybean.yaml
description: JD 7700 on mock devices
camera:
  driver: mock
gnss:
  driver: mock
vcu:
  driver: mock
wheel_angle:
  driver: mock
