# Drawn scenario, seed 9100, on /tmp/snap2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9100
# factors: wall_yaw_deg=0.5648, wall_distance_m=2.7942, target_lateral_m=0.5274, target_height_m=0.2719, target_bearing_deg=10.7067, wind_mps=1.05, wind_from_deg=172.397, gust_mps=0.3651, drift_x=1.6238, clutter_x=0.9395, light_x=2.495
name: drawn-9100
seed: 9100
wind:
  gust_std_mps: 0.3651
  gust_tau_s: 2.0
  mean_ned_mps: [1.0408, -0.1389, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [0.5274, -0.2719]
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
      density_per_m2: 2.3488
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.3758}
    plug_remnants: {density_per_m2: 1.1274}
    screw_holes: {density_per_m2: 0.9395}
  wall:
    origin_ned_m: [2.7942, 0.0, -1.5]
    facing_yaw_deg: 0.5648
  lighting: {ambient: 1.1227, lamp_level: 1.3722, specular_level: 0.8732}
odometry: {pos_drift_m_per_sqrt_s: 0.008119}
