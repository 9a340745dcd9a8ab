# SITL profile: the daemon against `flightd sim` (or a PX4 SITL) on this machine.
# Only overrides of the defaults live here; `flightd params` lists every key with unit and range.
name: sitl
autopilot:
  url: udpin:127.0.0.1:14540      # where flightd sim / PX4 SITL stream the offboard-API link
  odometry_rate_hz: 200
  heartbeat_timeout_s: 3.0
operator:                         # flightctl --connect udpout:127.0.0.1:14560; mavproxy.py --master udpout:127.0.0.1:14560
  enabled: true
  url: udpin:127.0.0.1:14560
servo:                            # matches profiles/scenarios/default.yaml: 1000-2000 us = -30..90 deg
  angle_min_deg: -30.0
  angle_max_deg: 90.0
  initial_angle_deg: 0.0
control:
  setpoint_kind: acceleration
  setpoint_rate_hz: 50
  auto_engage: true               # SITL only: arm and enter offboard without an operator
  plan:                           # the hold-and-move sequence until the mission exists
    - {action: takeoff, altitude_m: 1.5, speed_mps: 0.6}
    - {action: hold, duration_s: 3}
    - {action: move, offset_ned_m: [1.0, 0.0, 0.0], speed_mps: 0.4}
    - {action: hold, duration_s: 3}
    - {action: move, offset_ned_m: [0.0, 1.0, 0.0], speed_mps: 0.4}
    - {action: hold, duration_s: 2}
    - {action: move, offset_ned_m: [-1.0, -1.0, 0.0], speed_mps: 0.4}
    - {action: hold, duration_s: 2}
    - {action: land}
live:                             # Foxglove: Open connection, ws://127.0.0.1:8765 (flightd/record/live.py)
  enabled: true
