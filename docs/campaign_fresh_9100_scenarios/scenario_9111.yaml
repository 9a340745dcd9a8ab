# Drawn scenario, seed 9111, on /tmp/snap3/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9111
# factors: wall_yaw_deg=12.0156, wall_distance_m=3.5367, target_lateral_m=-0.976, target_height_m=-0.3031, target_bearing_deg=-14.3193, wind_mps=0.1959, wind_from_deg=-97.9139, gust_mps=0.0486, drift_x=1.7871, clutter_x=2.8565, light_x=2.1195
name: drawn-9111
seed: 9111
wind:
  gust_std_mps: 0.0486
  gust_tau_s: 2.0
  mean_ned_mps: [0.027, 0.194, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [-0.976, 0.3031]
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
      density_per_m2: 7.1413
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 1.1426}
    plug_remnants: {density_per_m2: 3.4278}
    screw_holes: {density_per_m2: 2.8565}
  wall:
    origin_ned_m: [3.5367, 0.0, -1.5]
    facing_yaw_deg: 12.0156
  lighting: {ambient: 0.9538, lamp_level: 1.1657, specular_level: 0.7418}
odometry: {pos_drift_m_per_sqrt_s: 0.008936}
