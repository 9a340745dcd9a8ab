# SITL with perception: the simulator renders RGB + ToF from the true pose (flightd sim --sensor-port),
# the daemon's `sim` backends read them, the blob detector and full depth fusion run on them.
# Same flight plan as sitl.yaml; the target hole is in view during the holds.
name: sitl-perception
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
    # The blob detector also fires on static hole-like distractors (marker dots, plug remnants):
    # each becomes a track of its own, so keep room for the real target among them.
    max_tracks: 16
control:
  auto_engage: true
  plan:
    - {action: takeoff, altitude_m: 1.5, speed_mps: 0.6}
    - {action: hold, duration_s: 20}
    - {action: land}
live:                             # Foxglove: Open connection, ws://127.0.0.1:8765 (flightd/record/live.py)
  enabled: true
