# Drawn scenario, seed 9112, on /tmp/snap3/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9112
# factors: wall_yaw_deg=-8.0931, wall_distance_m=2.9566, target_lateral_m=-0.7295, target_height_m=-0.4354, target_bearing_deg=-14.2026, wind_mps=0.7806, wind_from_deg=116.565, gust_mps=0.4612, drift_x=2.7374, clutter_x=2.3051, light_x=1.9221
name: drawn-9112
seed: 9112
wind:
  gust_std_mps: 0.4612
  gust_tau_s: 2.0
  mean_ned_mps: [0.3491, -0.6982, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [-0.7295, 0.4354]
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
      density_per_m2: 5.7627
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.922}
    plug_remnants: {density_per_m2: 2.7661}
    screw_holes: {density_per_m2: 2.3051}
  wall:
    origin_ned_m: [2.9566, 0.0, -1.5]
    facing_yaw_deg: -8.0931
  lighting: {ambient: 0.865, lamp_level: 1.0572, specular_level: 0.6728}
odometry: {pos_drift_m_per_sqrt_s: 0.013687}
