# Drawn scenario, seed 9110, on /tmp/snap3/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9110
# factors: wall_yaw_deg=4.8929, wall_distance_m=2.8968, target_lateral_m=0.5898, target_height_m=0.0365, target_bearing_deg=11.6648, wind_mps=1.3029, wind_from_deg=-93.8983, gust_mps=0.232, drift_x=1.1739, clutter_x=1.9039, light_x=1.6053
name: drawn-9110
seed: 9110
wind:
  gust_std_mps: 0.232
  gust_tau_s: 2.0
  mean_ned_mps: [0.0886, 1.2999, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [0.5898, -0.0365]
    rotation_deg: 0.0
    block_size_m: [0.03, 0.03]
    thickness_m: 0.01
    hole_diameter_m: 0.008
    hole_depth_m: 0.01
    hole_offset_m: [0.0, 0.0]
    block_albedo: 0.88
    block_gloss: 0.25
    hole_albedo: 0.05
    hole_wall_albedo: 0.12
    hole_wall_opening_albedo: 0.8
    rim_width_m: 0.001
    rim_albedo: 0.35
    masked: false
    mask_radius_m: 0.04
    mask_irregularity: 0.25
    mask_albedo: 0.9
  distractors:
    dark_dots:
      density_per_m2: 4.7596
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.7615}
    plug_remnants: {density_per_m2: 2.2846}
    screw_holes: {density_per_m2: 1.9039}
  wall:
    origin_ned_m: [2.8968, 0.0, -1.5]
    facing_yaw_deg: 4.8929
  lighting: {ambient: 0.7224, lamp_level: 0.8829, specular_level: 0.5619}
odometry: {pos_drift_m_per_sqrt_s: 0.00587}
