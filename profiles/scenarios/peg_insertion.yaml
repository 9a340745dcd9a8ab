# flightd sim scenario of the main job (`flightd demo`): the thesis-calibrated wall scene (the blob
# detector's realistic outlier rate, see thesis_eval.yaml) with indoor wind gusts, odometry noise and
# drift at their defaults, the wall 3 m north, the vehicle on the ground at the origin (the tip 2 m
# from the wall once airborne). Everything not given keeps its default (default.yaml).
name: peg_insertion
seed: 0
wind:
  gust_std_mps: 0.15             # indoor drafts near a wall: ~0.04 m/s^2 of gust acceleration through drag
  gust_tau_s: 2.0
sensors:
  camera_rate_hz: 15.0           # 15 Hz rendering keeps sim + daemon real-time on a 2-core machine
  tof_rate_hz: 15.0
scene:
  camera:
    render_scale: 0.5            # render at half resolution, upsampled before noise (fast path)
  targets:
    - rim_width_m: 0.001
      rim_albedo: 0.35
      hole_wall_albedo: 0.12
      hole_wall_opening_albedo: 0.8
  distractors:
    dark_dots:
      density_per_m2: 2.5
      diameter_m: [0.0015, 0.01]
    markers:
      density_per_m2: 0.4
    plug_remnants:
      density_per_m2: 1.2
    screw_holes:
      density_per_m2: 1.0
