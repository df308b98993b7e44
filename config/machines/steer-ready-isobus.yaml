# A steer-ready front-steered tractor: the tractor's own steering controller
# (TECU class 3) and valve take a curvature over ISOBUS (ISO 11783-7) instead
# of rowpilot's CANopen VCU and valve. Same tractor, camera, GNSS and tuning
# as jd7700-soybean.yaml; only the steering differs. docs/isobus.md has the
# wiring, how the operator arms the steering, and what each exit reason does.
extends: jd7700-soybean.yaml
name: steer-ready-isobus
description: steer-ready front-steered tractor, curvature to its own steering controller over ISOBUS

vcu:
  driver: isobus
  # the ISOBUS (implement bus or the tractor's guidance connector), 250 kbit/s;
  # its own CAN channel, not the camera's or a CANopen VCU's
  bus: {interface: socketcan, channel: can1, bitrate: 250000}
  address: 0x1C          # this host's claimed address (AgOpenGPS's CAN firmware uses 0x1C)
  tecu_address: 0x13     # the tractor's steering controller (AgOpenGPS: 0x13; check the tractor)
  tractor_address: 0xF0  # the tractor ECU: machine selected and wheel-based speed
  # this host's NAME: a real unit needs its own identity number and the AEF
  # manufacturer code of whoever ships it (these are placeholders)
  name: {identity_number: 0x0F016, manufacturer_code: 0x7FE, function: 0x81, device_class: 0,
         industry_group: 2}
  speed_source: machine  # the tractor's own speed and direction when fresh; GNSS otherwise
  speed_max_age_s: 0.3
  rate_hz: 10            # Guidance Machine Info every 100 ms
  max_age_s: 0.25
  heartbeat_timeout_s: 0.15   # = GUIDANCE_MACHINE_INFO_STALE_S: stale machine info is a lost VCU
  limits: {max_angle_deg: 35.0, max_angle_rate_deg_s: 30.0}

wheel_angle:             # the controller's estimated curvature as the wheel angle
  driver: vcu
  rate_hz: 10
  max_age_s: 0.15        # as the machine info it comes in
