# The main job: the peg-insertion mission in SITL (`flightd demo`, `make demo`).
# `flightd sim` renders RGB + ToF from the true pose and simulates the tip touching the wall; the
# daemon detects the 8 mm hole (blob detector), fuses ToF depth, tracks it at the odometry rate and
# flies take-off -> mission (ACQUIRE, ALIGN, APPROACH, CONTACT, HOLD >= 10 s, RETREAT) -> land.
name: sitl-mission
autopilot:
  url: udpin:127.0.0.1:14540
servo:
  angle_min_deg: -30.0
  angle_max_deg: 90.0
sensors:
  camera: sim
  tof: sim
  sim_port: 14600
perception:
  enabled: true
  detector:
    type: blob
  depth:
    method: fusion
  tracking:
    max_tracks: 16
    # Follow the confirmed track nearest the optical axis (where the vehicle is pointed), not the
    # first one confirmed: the wall has hole-like distractors. (Not the tip's ray: it dips 6 deg below
    # the axis, towards spots well below a hole that is level with the vehicle.)
    selection: nearest_aim
    aim_cam: [0.0, 0.0, 1.0]
    aim_max_rad: 0.06                # ~3.4 deg: pointed at it, not merely near it; the mission locks the
                                     # choice when it starts aligning (the hole then moves off the axis)
    aim_hysteresis_rad: 0.01
operator:
  enabled: true
control:
  auto_engage: true
  limits:
    max_velocity_mps: 1.0
  plan:
    - {action: takeoff, altitude_m: 1.5, speed_mps: 0.6}
    - {action: hold, duration_s: 2}
    - {action: mission, timeout_s: 600}
    - {action: land}
  policies:
    enabled: [visual_servo, normal_keeping, distance_keeping, stabilisation, damping, integral, hover]
    visual_servo: {kp_1ps2: 10.0, kd_1ps: 6.0}
    distance_keeping: {time_constant_s: 0.5, kv_1ps: 4.0}
    integral: {ki_1ps3: 1.5}
mission:
  target_lost_timeout_s: 2.0
  acquire_min_s: 3.0                 # hover still: every hole-like spot in view gets confirmed first
  standoff_m: 1.0
  approach_speed_mps: 0.08
  final_approach_distance_m: 0.06    # the last 6 cm at 1 cm/s, only while aligned within 12 mm
  final_approach_speed_mps: 0.01
  final_align_tolerance_m: 0.012    # on the 3 cm block: the servo slides the tip in under a light touch
  contact_distance_m: 0.002          # the seated tip: radius 1.5 mm from the wall plane
  touch_tolerance_m: 0.004           # seated when within 6 mm of the wall (the block face is at 11.5)
  require_seated: true
  distance_tolerance_m: 0.02
  max_retries: 3                     # a lost target backs off to the standoff and tries again, 3 times
  after_retries: land                # then land (hold: hover at the standoff for the operator)
live:                             # Foxglove: Open connection, ws://127.0.0.1:8765 (flightd/record/live.py)
  enabled: true
