# GPS-denied SITL: the daemon flies a 2 m square on its own vision odometry. Pair with
# `flightd sim --scenario profiles/scenarios/gps_denied.yaml` (tools/fly_gps_denied.py starts both).
name: sitl_gps_denied
autopilot:
  url: udpin:127.0.0.1:14540
  odometry_rate_hz: 200
  heartbeat_timeout_s: 3.0
  connect_timeout_s: 60.0
servo:
  enabled: false
control:
  setpoint_kind: acceleration
  setpoint_rate_hz: 50
  auto_engage: true               # SITL only: arm and enter offboard without an operator
  ref_accel_mps2: 0.5
  odometry_timeout_s: 0.5         # a loaded SITL machine delays the 200 Hz stream now and then
  plan:                           # takeoff, a 2 m square (N, E, S, W), land
    - {action: hold, duration_s: 2}
    - {action: takeoff, altitude_m: 1.5, speed_mps: 0.5, tolerance_m: 0.03}
    - {action: hold, duration_s: 4}                # settle at altitude before the path starts
    - {action: move, offset_ned_m: [2.0, 0.0, 0.0], speed_mps: 0.4, tolerance_m: 0.03}
    - {action: hold, duration_s: 1}
    - {action: move, offset_ned_m: [0.0, 2.0, 0.0], speed_mps: 0.4, tolerance_m: 0.03}
    - {action: hold, duration_s: 1}
    - {action: move, offset_ned_m: [-2.0, 0.0, 0.0], speed_mps: 0.4, tolerance_m: 0.03}
    - {action: hold, duration_s: 1}
    - {action: move, offset_ned_m: [0.0, -2.0, 0.0], speed_mps: 0.4, tolerance_m: 0.03}
    - {action: hold, duration_s: 2}
    - {action: land}
vision_odometry:
  enabled: true
  estimator: classical
  send: odometry
  fusion: ukf
  source: sim
  sim_port: 14610                 # flightd sim --vo-port
  imu_rate_hz: 200
  camera_offset_frd_m: [0.1, 0.0, -0.12]   # as the scenario's vo_camera
  # The simulator's IMU (profiles/scenarios/default.yaml odometry.*_std at 200 Hz) with a 2x margin
  gyro_noise_radps_sqrthz: 2.5e-4
  accel_noise_mps2_sqrthz: 7.0e-3
live:                             # Foxglove: Open connection, ws://127.0.0.1:8765 (flightd/record/live.py)
  enabled: true
