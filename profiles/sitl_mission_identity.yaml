# The peg-insertion mission for scenes it was not tuned on (`flightd campaign --profile`): the
# target chosen by the block round the hole (tracking.selection: identity), ACQUIRE searching the
# heading +-35 deg. Not yet the main job's default: fresh campaigns 0/6 (seeds 9100-9113), 1/3 (9300-9302).
# The rest as profiles/sitl_mission.yaml:
# `flightd sim` renders RGB + ToF from the true pose and simulates the tip touching the wall; the
# daemon detects the 8 mm hole (blob detector), fuses ToF depth, tracks it at the odometry rate and
# flies take-off -> mission (ACQUIRE, ALIGN, APPROACH, CONTACT, HOLD >= 10 s, RETREAT) -> land.
name: sitl-mission-identity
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
    block:
      enabled: true                  # each hit's confidence: the target's block outline round it
  depth:
    method: fusion
  tracking:
    max_tracks: 16
    # Follow the confirmed track whose detections show the target's block round the hole (the
    # look-alikes on the wall are flat), wherever it is in view, not the one the camera happens to
    # point at; the mission locks the choice when it starts aligning.
    selection: identity
    identity_min_hits: 10
    identity_min_evidence: 0.1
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
  acquire_timeout_s: 40.0            # then search: one sweep of the heading +-35 deg takes 23 s
  search_yaw_max_deg: 35.0
  search_yaw_rate_dps: 6.0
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
