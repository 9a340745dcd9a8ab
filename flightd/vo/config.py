"""Profile section `vision_odometry`: the daemon's vision-inertial odometry task (flightd.vo.task).

Light module (no OpenCV / filterpy import) so that flightd.config can declare the section.
"""

from __future__ import annotations

from dataclasses import dataclass

from flightd.schema import ConfigError, param


@dataclass(frozen=True)
class VisionOdometryConfig:
    enabled: bool = param(False, doc="run vision odometry and send it to the autopilot (GPS-denied flight)")
    estimator: str = param(
        "classical",
        doc="motion estimate: classical (features + PnP, frame to frame), classical_kf (features + PnP "
        "against a retained keyframe: error grows per keyframe, not per frame) or learned (ONNX)",
        choices=("classical", "classical_kf", "learned"),
    )
    model_path: str = param("", doc="learned: the ONNX model (default: flightd/models/vo_net.onnx)")
    send: str = param(
        "odometry",
        doc="odometry: ODOMETRY (LOCAL_FRD / BODY_FRD, covariance, velocity); "
        "vision_position_estimate: VISION_POSITION_ESTIMATE; none: compute only",
        choices=("odometry", "vision_position_estimate", "none"),
    )
    fusion: str = param(
        "ukf",
        doc="ukf: IMU + vision UKF; none: chain the frame-to-frame poses (no IMU)",
        choices=("ukf", "none"),
    )
    source: str = param(
        "sim",
        doc="RGBD frames: sim (flightd sim --vo-port) or replay (7-Scenes sequence)",
        choices=("sim", "replay"),
    )
    sim_host: str = param("127.0.0.1", doc="sim: RGBD stream host")
    sim_port: int = param(14610, "", 1, 65535, "sim: RGBD stream TCP port (flightd sim --vo-port)")
    replay_dir: str = param("", doc="replay: a 7-Scenes sequence directory (frame-NNNNNN.color.png ...)")
    replay_rate_hz: float = param(30.0, "Hz", 0.5, 240.0, "replay: frame rate played")
    camera_offset_frd_m: tuple[float, float, float] = param(
        (0.1, 0.0, -0.12), "m", -2.0, 2.0, "forward camera's position on the body, FRD (optical z = body x)"
    )
    imu_rate_hz: float = param(200.0, "Hz", 10.0, 1000.0, "HIGHRES_IMU rate requested from the autopilot")
    max_failures: int = param(
        15, "", 1, 1000, "consecutive frames without a usable motion estimate before the filter restarts"
    )
    gyro_noise_radps_sqrthz: float = param(2e-3, "rad/s/sqrt(Hz)", 1e-6, 1.0, "UKF gyro white-noise density")
    accel_noise_mps2_sqrthz: float = param(
        2e-2, "m/s^2/sqrt(Hz)", 1e-6, 10.0, "UKF accelerometer noise density"
    )
    gyro_bias_rw: float = param(2e-5, "rad/s^2/sqrt(Hz)", 0.0, 1.0, "UKF gyro bias random walk")
    accel_bias_rw: float = param(2e-4, "m/s^3/sqrt(Hz)", 0.0, 10.0, "UKF accelerometer bias random walk")
    # replay intrinsics (the sim stream carries its own): 7-Scenes Kinect
    width: int = param(640, "px", 16, 8192, "replay: image width")
    height: int = param(480, "px", 16, 8192, "replay: image height")
    fx: float = param(585.0, "px", 1.0, 1e5, "replay: focal length x")
    fy: float = param(585.0, "px", 1.0, 1e5, "replay: focal length y")
    cx: float = param(320.0, "px", -1e4, 1e5, "replay: principal point x")
    cy: float = param(240.0, "px", -1e4, 1e5, "replay: principal point y")

    def validate(self) -> None:
        if self.enabled and self.source == "replay" and not self.replay_dir:
            raise ConfigError("vision_odometry.replay_dir must be set when source is replay")
