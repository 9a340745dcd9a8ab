# Drawn scenario, seed 9300, on /work/wt/scenes2/profiles/scenarios/peg_insertion.yaml (flightd.sim.scenegen).
# Replay: flightd demo --scenario THIS_FILE --seed 9300
# factors: wall_yaw_deg=19.8071, wall_distance_m=2.1591, target_lateral_m=0.7352, target_height_m=0.2918, target_bearing_deg=19.9077, wind_mps=1.3758, wind_from_deg=-7.8255, gust_mps=0.3473, drift_x=1.2901, clutter_x=2.2765, light_x=0.4584
name: drawn-9300
seed: 9300
wind:
  gust_std_mps: 0.3473
  gust_tau_s: 2.0
  mean_ned_mps: [-1.363, 0.1873, 0.0]
sensors: {camera_rate_hz: 15.0, tof_rate_hz: 15.0}
scene:
  camera: {render_scale: 0.5}
  targets:
  - position_m: [0.7352, -0.2918]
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
      density_per_m2: 5.6913
      diameter_m: [0.0015, 0.01]
    markers: {density_per_m2: 0.9106}
    plug_remnants: {density_per_m2: 2.7318}
    screw_holes: {density_per_m2: 2.2765}
  wall:
    origin_ned_m: [2.1591, 0.0, -1.5]
    facing_yaw_deg: 19.8071
  lighting: {ambient: 0.2063, lamp_level: 0.2521, specular_level: 0.1604}
odometry: {pos_drift_m_per_sqrt_s: 0.006451}
