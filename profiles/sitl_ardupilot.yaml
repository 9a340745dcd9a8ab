# ArduCopter SITL profile: the daemon against ArduPilot's own copter firmware built for SITL
# (`arducopter --serial0 udpclient:127.0.0.1:14540`), which sends its MAVLink to this udpin.
# ArduPilot streams only what it is asked for: the link requests LOCAL_POSITION_NED +
# ATTITUDE_QUATERNION at 200 Hz and composes odometry from them (it never sends ODOMETRY).
name: sitl_ardupilot
autopilot:
  url: udpin:127.0.0.1:14540
  odometry_rate_hz: 200
  attitude_rate_hz: 200
  heartbeat_timeout_s: 3.0
operator:                         # flightctl --connect udpout:127.0.0.1:14560
  enabled: true
  url: udpin:127.0.0.1:14560
servo:                            # DO_SET_SERVO on output 9 (SERVO9_FUNCTION 0: free for commands)
  servo_instance: 9
  initial_angle_deg: 0.0
control:
  setpoint_kind: position         # the plan reference + feed-forward; ArduCopter's controller tracks it
  setpoint_rate_hz: 50
  auto_engage: true               # SITL only: arm and enter GUIDED without an operator
  # ArduCopter shapes its own path toward the streamed reference: a gentler reference acceleration
  # halves the overshoot at a stop (1 m move at 0.4 m/s: 7 cm at 0.8 m/s^2, 4 cm at 0.4).
  ref_accel_mps2: 0.4
  plan:                           # GUIDED takes off only by NAV_TAKEOFF: the takeoff step asks for it
    - {action: takeoff, altitude_m: 2.0, speed_mps: 0.6, tolerance_m: 0.05}
    - {action: hold, duration_s: 5}
    - {action: move, offset_ned_m: [1.0, 0.0, 0.0], speed_mps: 0.4}
    - {action: hold, duration_s: 5}
    - {action: land}
live:                             # Foxglove: Open connection, ws://127.0.0.1:8765 (flightd/record/live.py)
  enabled: true
