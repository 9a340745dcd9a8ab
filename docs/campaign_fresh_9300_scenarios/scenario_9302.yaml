# Drawn scenario, seed 9302, on /work/wt/scenes2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9302
# factors: wall_yaw_deg=-27.3045, wall_distance_m=2.614, target_lateral_m=-0.2799, target_height_m=-0.492, target_bearing_deg=-5.715, wind_mps=1.2147, wind_from_deg=-111.147, gust_mps=0.3907, drift_x=2.7223, clutter_x=2.9733, light_x=0.5312
name: drawn-9302
seed: 9302
wind:
  gust_std_mps: 0.3907
  gust_tau_s: 2.0
  mean_ned_mps: [0.4382, 1.1329, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [-0.2799, 0.492]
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
      density_per_m2: 7.4333
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 1.1893}
    plug_remnants: {density_per_m2: 3.568}
    screw_holes: {density_per_m2: 2.9733}
  wall:
    origin_ned_m: [2.614, 0.0, -1.5]
    facing_yaw_deg: -27.3045
  lighting: {ambient: 0.2391, lamp_level: 0.2922, specular_level: 0.1859}
odometry: {pos_drift_m_per_sqrt_s: 0.013611}
