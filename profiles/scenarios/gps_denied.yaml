# GPS-denied flight: the simulated autopilot has no GPS; its position and velocity come from the
# companion's vision odometry (ODOMETRY, MAV_FRAME_LOCAL_FRD), fused with its IMU as PX4's EKF2
# fuses external vision. The forward RGBD camera looks at the textured room (vo_camera). Used by
# profiles/sitl_gps_denied.yaml, tools/fly_gps_denied.py and tests/integration/test_sitl_gps_denied.py.
name: gps_denied
seed: 5
odometry:
  source: vision                 # no position without vision odometry (none is streamed before)
  vision_timeout_s: 1.0          # vision older than this: no position (PX4 dead-reckons a while, then gives up)
  vision_gain: 0.5               # fraction of each vision innovation applied at its capture time
vo_camera:
  enabled: true
  port: 14610                    # `flightd sim --vo-port N` overrides (0: any free port)
  rate_hz: 30
  width: 320
  height: 240
  fx: 292.5                      # 7-Scenes optics at half resolution (57 deg horizontal field)
  fy: 292.5
  cx: 159.5
  cy: 119.5
  room_seed: 7
  room_size_m: [6.0, 8.0, 3.0]   # north, east, height
  room_origin_ned_m: [-3.0, -3.0, 0.0]   # take-off point 3 m from the north wall the camera faces (1-3 m on the square)
  camera_offset_frd_m: [0.1, 0.0, -0.12]
contact:
  enabled: false                 # no peg wall here: the room's own walls are 2 m beyond the path
