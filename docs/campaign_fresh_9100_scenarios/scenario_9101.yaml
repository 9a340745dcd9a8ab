# Drawn scenario, seed 9101, on /tmp/snap2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9101
# factors: wall_yaw_deg=-16.2637, wall_distance_m=2.1533, target_lateral_m=0.1438, target_height_m=-0.0159, target_bearing_deg=3.602, wind_mps=1.0783, wind_from_deg=100.494, gust_mps=0.195, drift_x=2.2602, clutter_x=1.6106, light_x=1.8914
name: drawn-9101
seed: 9101
wind:
  gust_std_mps: 0.195
  gust_tau_s: 2.0
  mean_ned_mps: [0.1964, -1.0603, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [0.1438, 0.0159]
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
      density_per_m2: 4.0264
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.6442}
    plug_remnants: {density_per_m2: 1.9327}
    screw_holes: {density_per_m2: 1.6106}
  wall:
    origin_ned_m: [2.1533, 0.0, -1.5]
    facing_yaw_deg: -16.2637
  lighting: {ambient: 0.8511, lamp_level: 1.0403, specular_level: 0.662}
odometry: {pos_drift_m_per_sqrt_s: 0.011301}
