# Drawn scenario, seed 9301, on /work/wt/scenes2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9301
# factors: wall_yaw_deg=5.529, wall_distance_m=2.6125, target_lateral_m=-0.3021, target_height_m=0.0254, target_bearing_deg=-6.4948, wind_mps=0.7606, wind_from_deg=144.985, gust_mps=0.0931, drift_x=1.6761, clutter_x=2.9993, light_x=0.4758
name: drawn-9301
seed: 9301
wind:
  gust_std_mps: 0.0931
  gust_tau_s: 2.0
  mean_ned_mps: [0.6229, -0.4364, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [-0.3021, -0.0254]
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
      density_per_m2: 7.4983
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 1.1997}
    plug_remnants: {density_per_m2: 3.5992}
    screw_holes: {density_per_m2: 2.9993}
  wall:
    origin_ned_m: [2.6125, 0.0, -1.5]
    facing_yaw_deg: 5.529
  lighting: {ambient: 0.2141, lamp_level: 0.2617, specular_level: 0.1665}
odometry: {pos_drift_m_per_sqrt_s: 0.00838}
