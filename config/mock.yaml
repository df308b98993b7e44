# The soybean tractor on mock devices (fixed or scripted samples): the
# service runs, monitors and never steers. Used by the tests and bench/loop.py.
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
recording:
  enabled: false             # tests and the bench write nothing
