# Drawn scenario, seed 9113, on /tmp/snap3/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9113
# factors: wall_yaw_deg=21.4146, wall_distance_m=2.0879, target_lateral_m=0.9008, target_height_m=0.2449, target_bearing_deg=25.4904, wind_mps=1.4761, wind_from_deg=-8.1337, gust_mps=0.1662, drift_x=1.5138, clutter_x=2.5123, light_x=1.6615
name: drawn-9113
seed: 9113
wind:
  gust_std_mps: 0.1662
  gust_tau_s: 2.0
  mean_ned_mps: [-1.4612, 0.2088, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [0.9008, -0.2449]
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
      density_per_m2: 6.2807
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 1.0049}
    plug_remnants: {density_per_m2: 3.0147}
    screw_holes: {density_per_m2: 2.5123}
  wall:
    origin_ned_m: [2.0879, 0.0, -1.5]
    facing_yaw_deg: 21.4146
  lighting: {ambient: 0.7477, lamp_level: 0.9138, specular_level: 0.5815}
odometry: {pos_drift_m_per_sqrt_s: 0.007569}
