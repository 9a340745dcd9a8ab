# Drawn scenario, seed 9102, on /tmp/snap2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9102
# factors: wall_yaw_deg=15.5559, wall_distance_m=3.6735, target_lateral_m=1.2981, target_height_m=-0.4976, target_bearing_deg=20.6091, wind_mps=1.3503, wind_from_deg=79.495, gust_mps=0.3919, drift_x=1.0395, clutter_x=2.4194, light_x=0.9962
name: drawn-9102
seed: 9102
wind:
  gust_std_mps: 0.3919
  gust_tau_s: 2.0
  mean_ned_mps: [-0.2462, -1.3277, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [1.2981, 0.4976]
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
      density_per_m2: 6.0486
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.9678}
    plug_remnants: {density_per_m2: 2.9033}
    screw_holes: {density_per_m2: 2.4194}
  wall:
    origin_ned_m: [3.6735, 0.0, -1.5]
    facing_yaw_deg: 15.5559
  lighting: {ambient: 0.4483, lamp_level: 0.5479, specular_level: 0.3487}
odometry: {pos_drift_m_per_sqrt_s: 0.005198}
