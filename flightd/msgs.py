"""Every message that travels between flightd's tasks.

Frames and conventions (stated once, used everywhere):
- world: the autopilot's local NED frame (x north, y east, z down), metres;
- body: FRD (x forward, y right, z down);
- camera: OpenCV optical frame (x right, y down, z forward);
- quaternions (w, x, y, z), Hamilton, rotating body vectors into the world (as MAVLink sends them);
- `t_s`: seconds on the daemon's clock, which is the autopilot's boot clock as estimated through
  TIMESYNC (see flightd.clock). Names carry their unit and frame: `p_ned_m`, `w_frd_radps`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
IDENTITY_Q: Quat = (1.0, 0.0, 0.0, 0.0)


class Autopilot(enum.StrEnum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    GENERIC = "generic"


@dataclass(frozen=True, slots=True)
class Odometry:
    """Vehicle state, world NED. Published by link/ at the odometry rate, read by control/."""

    t_s: float
    p_ned_m: Vec3
    v_ned_mps: Vec3
    q_wxyz: Quat
    w_frd_radps: Vec3
    source: str = "odometry"  # "odometry" (ODOMETRY) or "composed" (LOCAL_POSITION_NED + attitude)
    reset_counter: int = 0


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """What the autopilot says of itself (HEARTBEAT, EXTENDED_SYS_STATE)."""

    t_s: float
    autopilot: Autopilot
    armed: bool
    mode: str  # human-readable, e.g. "OFFBOARD", "POSCTL", "GUIDED"
    custom_mode: int
    base_mode: int
    system_status: int
    landed_state: int = 0  # MAV_LANDED_STATE, 0 = unknown


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """Health of the autopilot link. Published by link/ whenever it changes and once a second."""

    t_s: float
    connected: bool
    autopilot: Autopilot | None
    target_system: int
    target_component: int
    rx_messages: int
    rx_errors: int
    rx_dropped_seq: int
    tx_messages: int
    clock_rate: float
    reconnects: int
    foreign_frames: int = 0  # frames / datagrams from anyone but the identified autopilot, ignored
    timestamp_jumps: int = 0  # autopilot stamps far from the link clock's prediction, not believed


class SetpointKind(enum.StrEnum):
    ACCELERATION = "acceleration"
    VELOCITY = "velocity"
    POSITION = "position"


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One command for the autopilot, world NED. Published by control/, sent by link/.

    Fields that do not apply to `kind` are ignored by the encoder (and masked out on the wire).
    """

    t_s: float
    kind: SetpointKind
    a_ned_mps2: Vec3 = ZERO3
    v_ned_mps: Vec3 = ZERO3
    p_ned_m: Vec3 = ZERO3
    yaw_rad: float = 0.0
    q_wxyz: Quat | None = None  # attitude target (fully actuated vehicle); None leaves attitude to yaw_rad
    reason: str = ""


@dataclass(frozen=True, slots=True)
class ServoCommand:
    """Camera/end-effector arm tilt command."""

    t_s: float
    angle_rad: float


@dataclass(frozen=True, slots=True)
class ServoState:
    """Arm tilt as reported back by the autopilot (SERVO_OUTPUT_RAW / ACTUATOR_OUTPUT_STATUS)."""

    t_s: float
    angle_rad: float


class ControlMode(enum.StrEnum):
    IDLE = "idle"  # no setpoints streamed
    ENTERING = "entering"  # streaming hold setpoints before asking for offboard / guided
    ACTIVE = "active"  # offboard/guided and following the plan
    HOLD = "hold"  # safe hold: zero acceleration + damping at the last good position
    DONE = "done"


@dataclass(frozen=True, slots=True)
class ControlState:
    """What the control loop is doing and why. Published by control/ on every change and at 10 Hz."""

    t_s: float
    mode: ControlMode
    reason: str
    step_index: int = -1
    step_name: str = ""
    hold_p_ned_m: Vec3 = ZERO3
    loop_rate_hz: float = 0.0


@dataclass(frozen=True, slots=True)
class ContactSensor:
    """The end effector's force sensor (NAMED_VALUE_FLOAT "EE_FORCE" from the autopilot). Published by link/."""

    t_s: float
    force_n: float


@dataclass(frozen=True, slots=True)
class MissionStatus:
    """The mission's state and what it measures, for telemetry, the recorder and the operator.
    Published by control/ on every change and at 10 Hz while a mission step runs."""

    t_s: float
    state: str
    reason: str
    waiting_for: str
    wall_distance_m: float  # tip to wall along the wall normal (NaN: unknown)
    align_error_m: float  # tip ray to target at the target's depth (NaN: unknown)
    distance_ref_m: float
    contact: bool
    manual_distance: bool
    standoff_m: float
    target_id: int = -1


class OperatorCommandKind(enum.StrEnum):
    ENGAGE = "engage"  # start (or resume) the plan
    HOLD = "hold"  # stop and hold here
    MOVE = "move"  # hold at the current hold point + offset
    LAND = "land"
    SELECT_TARGET = "select_target"  # extra: target_index (the tracker's track id)
    SET_STANDOFF = "set_standoff"  # extra: standoff_m
    MANUAL_DISTANCE = "manual_distance"  # extra: manual (1 on / 0 off), distance_rate_mps (+ away)


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """From the operator (console, CLI, signal). Queued: every one is seen."""

    t_s: float
    kind: OperatorCommandKind
    offset_ned_m: Vec3 = ZERO3
    source: str = "operator"
    extra: dict[str, float] = field(default_factory=dict)


# --- perception ------------------------------------------------------------------------------------
# numpy arrays travel inside these frozen messages; producers never mutate an array after publishing.

NAN = math.nan


@dataclass(frozen=True, slots=True)
class FrameTrace:
    """Where one camera frame's time went, from its capture to the first setpoint sent after the
    tracker had it. Every stamp is daemon-clock (autopilot) seconds; NaN: not reached (yet).

    Each stage adds its stamp as the frame passes (`dataclasses.replace`, once per frame, never in
    the 200 Hz path unless a frame is due): sensors/ `received_t_s`, perception/ `dequeued_t_s`
    (its loop took the frame), `detect_*` (in the detector thread) and `lifted_t_s`, tracking/ `tracked_t_s` (update done) and `estimated_t_s` (the first estimate
    published after it), control/ `control_t_s` (that setpoint computed) and `sent_t_s` (handed to
    the link). `detect_cpu_s` is the detector thread's CPU time for the frame: its wall time less
    this is time spent waiting (for the GIL, or for a CPU). Published on `frame_trace` by tracking/
    and, complete, on `frame_latency` by control/.
    """

    frame_id: int
    capture_t_s: float
    received_t_s: float = NAN
    dequeued_t_s: float = NAN
    detect_start_t_s: float = NAN
    detect_end_t_s: float = NAN
    detect_cpu_s: float = NAN
    lifted_t_s: float = NAN
    tracked_t_s: float = NAN
    estimated_t_s: float = NAN
    control_t_s: float = NAN
    sent_t_s: float = NAN
    detector: str = ""
    search: str = ""  # full | window | window+full (the window found nothing) (flightd.perception.window)

    @property
    def t_s(self) -> float:
        return self.capture_t_s


@dataclass(frozen=True, slots=True, eq=False)
class CameraFrame:
    """One RGB image. Published by sensors/ (camera backends), read by perception/.

    `image` is HxWx3 uint8 BGR (OpenCV order) or HxW uint8 grey. `t_s` is the capture time on the
    daemon clock. `arm_angle_rad` is the camera-arm tilt at capture when the backend knows it.
    """

    t_s: float
    frame_id: int
    image: Any
    camera: str = "rgb"
    arm_angle_rad: float | None = None
    received_t_s: float = math.nan  # when the backend handed it to the bus (daemon clock)


@dataclass(frozen=True, slots=True, eq=False)
class ToFFrame:
    """One ToF capture as a structured point cloud in the ToF optical frame (x right, y down, z fwd).

    `points_m` is HxWx3 float32, NaN where the sensor has no valid return.
    """

    t_s: float
    frame_id: int
    points_m: Any


@dataclass(frozen=True, slots=True)
class Detection2D:
    """One detector hit in raw (distorted) image pixels."""

    u_px: float
    v_px: float
    size_px: float  # blob diameter or box side
    confidence: float  # 1.0 for the blob detector
    class_id: int = 0


@dataclass(frozen=True, slots=True)
class Detections:
    """All hits of one frame. Published by perception/ (detector), read by the depth lift."""

    t_s: float
    frame_id: int
    detector: str
    items: tuple[Detection2D, ...]
    latency_s: float = 0.0
    trace: FrameTrace | None = None  # the source frame's stamps so far (live pipeline only)


@dataclass(frozen=True, slots=True)
class TargetPoint:
    """A detection lifted to 3D in the RGB camera frame (OpenCV optical)."""

    p_cam_m: Vec3
    valid: bool  # False when no depth was available at that pixel
    u_px: float
    v_px: float
    confidence: float


@dataclass(frozen=True, slots=True)
class Detections3D:
    """Detections with depth. Published by perception/ (depth lift), read by tracking/."""

    t_s: float
    frame_id: int
    points: tuple[TargetPoint, ...]
    trace: FrameTrace | None = None  # the source frame's stamps so far (live pipeline only)


@dataclass(frozen=True, slots=True)
class WallPlane:
    """The wall as seen by the ToF, in the RGB camera frame: points x with n . x + d = 0."""

    t_s: float
    n_cam: Vec3  # unit normal, pointing from the wall towards the camera
    d_m: float
    inlier_ratio: float
    valid: bool


# --- vision odometry ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Imu:
    """One body IMU sample (HIGHRES_IMU): specific force (reads (0, 0, -9.81) level at rest) and
    body rates, FRD. `t_s` is the sample time on the autopilot clock; it holds since the previous one."""

    t_s: float
    accel_frd_mps2: Vec3
    gyro_frd_radps: Vec3


@dataclass(frozen=True, slots=True, eq=False)
class RgbdCapture:
    """One registered RGB + depth frame for vision odometry. Published by sensors/ (`rgbd`).

    `color` HxWx3 uint8 RGB; `depth_mm` HxW uint16 z-depth in millimetres (0 and 65535 invalid);
    `intrinsics` (width, height, fx, fy, cx, cy) in pixels, pinhole, camera optical frame.
    """

    t_s: float
    frame_id: int
    color: Any
    depth_mm: Any
    intrinsics: tuple[int, int, float, float, float, float]


@dataclass(frozen=True, slots=True)
class VisionOdometry:
    """The fused vision-inertial state at a frame's capture time. Published by vo/ (`vision_odometry`).

    World: the vision frame, aligned with the autopilot's local NED when the task started (see
    flightd.vo.task). `vo_ok`: the frame pair gave a motion estimate that the filter accepted.
    """

    t_s: float
    p_ned_m: Vec3
    v_ned_mps: Vec3
    q_wxyz: Quat
    w_frd_radps: Vec3
    var_p_m2: Vec3
    vo_ok: bool
    reset_counter: int
