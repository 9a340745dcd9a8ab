"""The daemon's profile: every parameter declared once with unit, range, default and reason.

A profile YAML (profiles/*.yaml) holds only overrides. `load_profile(path)` validates every key,
type and range and raises ConfigError naming the file, the key path and what is allowed.
Constraints between parameters live in `Profile.validate()`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flightd.control.policies import PoliciesConfig
from flightd.control.resolve import ResolveConfig
from flightd.link.url import UrlError, parse_url
from flightd.mission.controller import MissionControlConfig
from flightd.mission.core import MissionConfig
from flightd.perception.depth import DepthConfig
from flightd.perception.detector import DetectorConfig
from flightd.perception.extrinsics import RigGeometry
from flightd.schema import ConfigError, load, param, read_yaml, section
from flightd.tracking.core import TrackerConfig
from flightd.vo.config import VisionOdometryConfig


@dataclass(frozen=True)
class SigningSection:
    key_file: str | None = param(None, doc="32-byte key (raw, hex or passphrase); unset = no signing")
    link_id: int = param(0, "", 0, 255, "MAVLink 2 signing link id of this link")
    sign_outgoing: bool = param(True, doc="sign what we send")
    unsigned: str = param("reject", doc="what to do with unsigned input", choices=("reject", "accept"))


@dataclass(frozen=True)
class AutopilotSection:
    url: str = param("udpin:127.0.0.1:14540", doc="autopilot link URL (udpin/udpout/tcp/tcpin/serial)")
    system_id: int = param(1, "", 1, 255, "our MAVLink system id (a companion shares the vehicle's)")
    component_id: int = param(191, "", 1, 255, "our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int = param(0, "", 0, 255, "autopilot system id; 0 = the first one heard")
    target_component: int = param(
        0, "", 0, 255, "autopilot component id; 0 = the component of the first autopilot heartbeat"
    )
    heartbeat_timeout_s: float = param(3.0, "s", 0.5, 30.0, "link declared lost after this silence")
    connect_timeout_s: float = param(60.0, "s", 1.0, 3600.0, "give up start-up if no autopilot by then")
    odometry_rate_hz: float = param(200.0, "Hz", 10.0, 500.0, "requested ODOMETRY / LOCAL_POSITION_NED rate")
    attitude_rate_hz: float = param(200.0, "Hz", 10.0, 500.0, "ArduPilot: ATTITUDE_QUATERNION rate")
    imu_rate_hz: float = param(50.0, "Hz", 0.0, 500.0, "HIGHRES_IMU rate (body rates for composed odometry)")
    lockstep_port: int = param(
        0,
        "",
        0,
        65535,
        "flightd sim only: step in lockstep with the simulator's --lockstep port on the link's host, "
        "one flight per seed however busy the machine (0: off, real time)",
    )
    signing: SigningSection = section(SigningSection)
    signing_state_file: str | None = param(
        None,
        doc="signing timestamps kept across restarts (replay protection); unset = "
        "$STATE_DIRECTORY/autopilot_signing_state.json, else beside signing.key_file",
    )

    def validate(self) -> None:
        _check_url(self.url)


@dataclass(frozen=True)
class ServoSection:
    enabled: bool = param(True, doc="command the camera-arm tilt servo")
    method: str = param("auto", doc="auto per autopilot", choices=("auto", "set_servo", "set_actuator"))
    servo_instance: int = param(9, "", 1, 16, "MAV_CMD_DO_SET_SERVO output number")
    actuator_index: int = param(1, "", 1, 6, "MAV_CMD_DO_SET_ACTUATOR slot")
    angle_min_deg: float = param(-90.0, "deg", -180.0, 180.0, "arm angle at minimum PWM")
    angle_max_deg: float = param(90.0, "deg", -180.0, 180.0, "arm angle at maximum PWM")
    pwm_min_us: int = param(1000, "us", 500, 2500, "PWM at angle_min_deg")
    pwm_max_us: int = param(2000, "us", 500, 2500, "PWM at angle_max_deg")
    initial_angle_deg: float = param(0.0, "deg", -180.0, 180.0, "tilt commanded at start")

    def validate(self) -> None:
        if self.angle_max_deg <= self.angle_min_deg:
            raise ConfigError(f"servo.angle_max_deg ({self.angle_max_deg}) must exceed angle_min_deg")
        if self.pwm_max_us <= self.pwm_min_us:
            raise ConfigError(f"servo.pwm_max_us ({self.pwm_max_us}) must exceed pwm_min_us")
        if not self.angle_min_deg <= self.initial_angle_deg <= self.angle_max_deg:
            raise ConfigError("servo.initial_angle_deg must lie within [angle_min_deg, angle_max_deg]")


@dataclass(frozen=True)
class LimitsSection:
    max_accel_mps2: float = param(
        3.0, "m/s^2", 0.1, 20.0, "clamp of the commanded acceleration norm", tunable=True
    )
    max_velocity_mps: float = param(
        1.0, "m/s", 0.05, 15.0, "clamp of commanded and reference speed", tunable=True
    )
    max_tilt_deg: float = param(30.0, "deg", 0.0, 90.0, "attitude command tilt limit", tunable=True)
    max_altitude_m: float = param(20.0, "m", 0.5, 500.0, "position references above this are refused")
    max_offset_m: float = param(
        10.0, "m", 0.1, 1000.0, "scripted moves farther than this from home are refused"
    )


@dataclass(frozen=True)
class GainsSection:
    kp_pos: float = param(2.0, "1/s^2", 0.0, 50.0, "position error -> acceleration", tunable=True)
    kd_vel: float = param(2.5, "1/s", 0.0, 50.0, "velocity error -> acceleration (damping)", tunable=True)
    kp_vel_mode: float = param(
        1.0, "1/s", 0.0, 20.0, "position error -> velocity in velocity mode", tunable=True
    )


@dataclass(frozen=True)
class StepSection:
    """One step of a scripted plan."""

    action: str = param(
        "hold",
        doc="what to do; mission: fly the peg-insertion mission until it is DONE",
        choices=("takeoff", "hold", "move", "mission", "land"),
    )
    duration_s: float = param(0.0, "s", 0.0, 3600.0, "hold: how long")
    altitude_m: float = param(1.5, "m", 0.1, 100.0, "takeoff: height above the start point")
    offset_ned_m: tuple[float, float, float] = param((0.0, 0.0, 0.0), "m", -1000.0, 1000.0, "move: offset")
    speed_mps: float = param(0.5, "m/s", 0.01, 15.0, "move/takeoff: reference speed")
    tolerance_m: float = param(0.1, "m", 0.005, 5.0, "move/takeoff: done when this close")
    timeout_s: float = param(60.0, "s", 1.0, 3600.0, "move/takeoff: give up after")


@dataclass(frozen=True)
class ControlSection:
    setpoint_kind: str = param(
        "acceleration",
        doc="what is streamed; position: the plan reference with its feed-forward, the autopilot closes the loop",
        choices=("acceleration", "velocity", "position"),
    )
    setpoint_rate_hz: float = param(50.0, "Hz", 2.0, 500.0, "setpoint stream rate (PX4 needs > 2 Hz)")
    odometry_timeout_s: float = param(0.2, "s", 0.01, 5.0, "odometry older than this commands a hold")
    resume_after_loss_s: float = param(
        1.0,
        "s",
        0.0,
        30.0,
        "a mission held on stale odometry backs off and resumes after this long of fresh odometry (0: never)",
    )
    offboard_entry_s: float = param(0.5, "s", 0.1, 10.0, "setpoints streamed before asking for offboard")
    request_retry_s: float = param(1.0, "s", 0.2, 10.0, "arm / mode requests repeated this often")
    auto_engage: bool = param(False, doc="arm, enter offboard and start the plan without an operator")
    ref_accel_mps2: float = param(
        0.8,
        "m/s^2",
        0.05,
        10.0,
        "plan reference speeds up and brakes at this rate (no overshoot at stops)",
        tunable=True,
    )
    gains: GainsSection = section(GainsSection)
    limits: LimitsSection = section(LimitsSection)
    plan: list[StepSection] = param(
        [], doc="scripted steps (takeoff / hold / move / mission / land) run once engaged"
    )
    policies: PoliciesConfig = section(PoliciesConfig, "motion policies the mission mixes (resolve)")
    resolve: ResolveConfig = section(ResolveConfig, "the metric-weighted resolve: clamps and audit")

    def validate(self) -> None:
        for i, step in enumerate(self.plan):
            if step.action == "move" and math.dist(step.offset_ned_m, (0, 0, 0)) > self.limits.max_offset_m:
                raise ConfigError(f"control.plan[{i}].offset_ned_m exceeds limits.max_offset_m")
            if step.action == "takeoff" and step.altitude_m > self.limits.max_altitude_m:
                raise ConfigError(f"control.plan[{i}].altitude_m exceeds limits.max_altitude_m")


@dataclass(frozen=True)
class CameraSection:
    """RGB camera intrinsics: pinhole + Kannala-Brandt (defaults: the thesis camera)."""

    width_px: int = param(1440, "px", 16, 8192, "image width")
    height_px: int = param(1080, "px", 16, 8192, "image height")
    fx: float = param(1210.19, "px", 1.0, 1e5, "focal length x")
    fy: float = param(1211.66, "px", 1.0, 1e5, "focal length y")
    cx: float = param(717.19, "px", -1e4, 1e5, "principal point x")
    cy: float = param(486.47, "px", -1e4, 1e5, "principal point y")
    k: tuple[float, float, float, float] = param(
        (-0.117170, 0.005431, 0.003128, -0.007101), "", -10.0, 10.0, "Kannala-Brandt k1..k4"
    )


@dataclass(frozen=True)
class SensorsSection:
    camera: str = param("none", doc="RGB backend", choices=("none", "sim", "opencv", "replay"))
    camera_source: str = param("0", doc="opencv: device index, /dev/videoN, GStreamer pipeline or file")
    camera_rate_hz: float = param(30.0, "Hz", 1.0, 240.0, "nominal RGB rate (health accounting)")
    tof: str = param("none", doc="ToF backend", choices=("none", "sim", "replay"))
    sim_host: str = param("127.0.0.1", doc="flightd sim sensor stream host")
    sim_port: int = param(14600, "", 1, 65535, "flightd sim sensor stream TCP port")
    replay_dir: str = param(
        "", doc="replay: directory with frames.jsonl, or a recording (.mcap) made with record.replay_inputs"
    )
    stall_timeout_s: float = param(0.5, "s", 0.05, 30.0, "a source silent this long is reported stalled")


@dataclass(frozen=True)
class PerceptionSection:
    enabled: bool = param(False, doc="run detector + depth on the sensor streams")
    detector: DetectorConfig = section(DetectorConfig, "blob or ONNX YOLO")
    depth: DepthConfig = section(DepthConfig, "depth for detections: full fusion or plane fit")
    rig: RigGeometry = section(RigGeometry, "camera arm, ToF mount and end-effector tip")
    tracking: TrackerConfig = section(TrackerConfig, "target estimator (thesis 3.1.3)")
    landing_target_rate_hz: float = param(
        10.0, "Hz", 0.0, 50.0, "LANDING_TARGET to the autopilot while a target is tracked (0: off)"
    )


@dataclass(frozen=True)
class RecordSection:
    directory: str = param(
        "flights",
        doc="where recordings (.mcap + .tlog) are written; a relative path is under $STATE_DIRECTORY "
        "when systemd sets it (the unit: /var/lib/flightd/flights), else the working directory",
    )
    autostart: bool = param(False, doc="start recording at start-up (else: operator record start)")
    replay_inputs: bool = param(
        False,
        doc="also write every camera and ToF frame losslessly (raw arrays, zstd chunks) so "
        "`flightd replay` reruns perception bit for bit; large files",
    )
    image_rate_hz: float = param(
        10.0, "Hz", 0.1, 240.0, "camera images written (and served live) at most this often, sensor time"
    )
    image_scale: float = param(
        0.5, "", 0.05, 1.0, "rectified pinhole image size as a fraction of the camera's (both axes)"
    )
    jpeg_quality: int = param(75, "", 10, 100, "JPEG quality of the recorded and live images")
    tof_rate_hz: float = param(5.0, "Hz", 0.1, 240.0, "ToF point clouds written at most this often")
    tof_stride: int = param(
        8, "px", 1, 64, "ToF cloud downsampling: every n-th pixel of every n-th row (1: every point)"
    )
    tf_rate_hz: float = param(50.0, "Hz", 1.0, 1000.0, "transform tree (/tf) at most this often")
    scene_rate_hz: float = param(
        10.0, "Hz", 0.5, 200.0, "3D scene (/scene: wall, target, tip) at most this often"
    )


@dataclass(frozen=True)
class LiveSection:
    enabled: bool = param(
        False, doc="serve the recorder's channels live over the Foxglove WebSocket protocol"
    )
    host: str = param("127.0.0.1", doc="address the live server binds to (loopback unless set)")
    port: int = param(8765, "", 0, 65535, "TCP port of the live server (0: any free port, logged)")
    backlog: int = param(
        256,
        "",
        4,
        65536,
        "messages queued per client (~0.2 s of every channel); beyond it the oldest are dropped",
    )

    def validate(self) -> None:
        import ipaddress

        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if not self.host or any(c.isspace() for c in self.host) or len(self.host) > 253:
                raise ConfigError(f"{self.host!r} is not an IP address or host name", key="host") from None


@dataclass(frozen=True)
class OperatorSection:
    enabled: bool = param(
        False, doc="serve the operator link (PARAM, COMMAND_LONG, status) for GCS / flightctl"
    )
    url: str = param("udpin:127.0.0.1:14560", doc="operator link URL (udpin/udpout/tcp/tcpin/serial)")
    telemetry_rate_hz: float = param(4.0, "Hz", 0.5, 50.0, "NAMED_VALUE_FLOAT telemetry rate")
    allowed_system_ids: list[int] = param(
        [255], "", 1, 255, "system ids that may set parameters and send commands when signing is on"
    )
    signing: SigningSection = section(SigningSection)
    signing_state_file: str | None = param(
        None,
        doc="signing timestamps kept across restarts (replay protection); unset = "
        "$STATE_DIRECTORY/operator_signing_state.json, else beside signing.key_file",
    )
    params_in_flight: list[str] = param(
        ["DET_*", "YOLO_*", "FUS_*", "CTL_REF_ACC"],
        doc="parameters (names or globs) that may be set while armed or flying; the rest only disarmed",
    )
    heartbeat_autopilot: str = param(
        "generic",
        doc="HEARTBEAT autopilot field: generic lets MAVProxy/QGC take flightd as the link's vehicle; "
        "invalid where the operator link is routed together with the autopilot's",
        choices=("generic", "invalid"),
    )

    def validate(self) -> None:
        _check_url(self.url)


def _check_url(url: str) -> None:
    """The link URL parses (scheme, host, port or device and baud in range), so a bad one stops
    `flightd check` and start-up with the key named, not the transport later."""
    try:
        parse_url(url)
    except UrlError as e:
        raise ConfigError(str(e), key="url") from None


@dataclass(frozen=True)
class LogSection:
    level: str = param("info", doc="log level", choices=("debug", "info", "warning", "error"))
    json: bool | None = param(None, doc="JSON lines; unset = JSON unless on a terminal")


@dataclass(frozen=True)
class Profile:
    name: str = param("unnamed", doc="what this profile is for")
    autopilot: AutopilotSection = section(AutopilotSection)
    servo: ServoSection = section(ServoSection)
    control: ControlSection = section(ControlSection)
    camera: CameraSection = section(CameraSection, "RGB camera intrinsics")
    sensors: SensorsSection = section(SensorsSection, "camera and ToF backends")
    perception: PerceptionSection = section(PerceptionSection, "detector, depth fusion, rig geometry")
    mission: MissionConfig = section(MissionConfig, "peg-insertion mission state machine")
    mission_control: MissionControlConfig = section(
        MissionControlConfig, "how the mission reads contact and the wall plane, shapes its setpoints"
    )
    record: RecordSection = section(RecordSection, "flight recorder")
    live: LiveSection = section(LiveSection, "live view: the recorder's channels over Foxglove WebSocket")
    operator: OperatorSection = section(OperatorSection, "operator link: parameters, commands, status")
    log: LogSection = section(LogSection)
    vision_odometry: VisionOdometryConfig = section(
        VisionOdometryConfig, "vision-inertial odometry sent to the autopilot (GPS-denied flight)"
    )


def load_profile(path: str | Path, overrides: dict[str, Any] | None = None) -> Profile:
    """Load and validate a profile file; `overrides` (nested dict) wins over the file."""
    data = read_yaml(path)
    if overrides:
        data = _merge(data, overrides)
    return load(Profile, data, source=str(path))


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out
