"""Visual-odometry data: poses, 7-Scenes style RGB-D sequences, a synthetic room renderer and
sequence augmentation (issue 6, vision-based pose estimation for GPS-denied flight).

Frames and conventions used throughout `flightd.vo`:
- Camera optical frame: x right, y down, z forward (OpenCV / 7-Scenes).
- Poses are 4x4 homogeneous transforms named `T_a_b`, mapping points in frame b to frame a:
  p_a = T_a_b @ p_b. `T_world_cam` is the camera-to-world pose, exactly as 7-Scenes stores it in
  `frame-XXXXXX.pose.txt`.
- Quaternions are (w, x, y, z), Hamilton, rotating vectors of the child frame into the parent.
- Depth images are uint16 millimetres of z-depth (along the optical axis); 0 and 65535 are invalid.

Modules: `poses` (pure rigid-transform and quaternion maths), `dataset` (7-Scenes reader/writer),
`synth` (procedural textured room and ray-cast renderer), `augment` (MbDA and sliding-window
sub-sequences over frame indices), `estimator` (the relative-pose interface), `classical` (features +
depth + PnP odometry), `learned` (the VbPET-style network through onnxruntime), `ukf` (visual-inertial
UKF), `imusim` / `flightsim` / `evaluate` (offline evaluation), `vio`, `config` and `task` (the
daemon's vision_odometry task).
"""
