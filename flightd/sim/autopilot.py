"""PX4-like autopilot logic of the simulator: modes, arming, offboard rules, failsafe, servo, params.

Pure core: `Autopilot.handle(msg, link)` takes one decoded MAVLink message that arrived on `link`
and returns the messages to send; `Autopilot.step()` advances the vehicle by one physics step and
returns the telemetry due on each link. Neither reads a clock or touches a socket: sim time is
`vehicle.steps * step_us`, and every timestamp sent (time_boot_ms, time_usec, TIMESYNC tc1) is that
sim time since start. The asyncio shell (server.py) only moves bytes and paces steps.

Frames: world local NED (origin on the ground under the home lat/lon/alt of the scenario, ground
= plane z_ned = 0), body FRD, quaternions (w, x, y, z) body -> NED. On the wire: LOCAL_POSITION_NED
and GLOBAL_POSITION_INT velocities are NED; ODOMETRY is frame_id MAV_FRAME_LOCAL_NED (pose in NED)
with child_frame_id MAV_FRAME_BODY_FRD, so its linear velocity is in body FRD as MAVLink defines
(and PX4 sends); its angular rates are body FRD.

Behaviour, as PX4 does it (simplified):
- boots in AUTO.LOITER (or POSCTL); the estimator is ready after `odometry.ekf_init_s` of sim time,
  before that arming and mode changes are TEMPORARILY_REJECTED and position messages are not sent;
- arming (MAV_CMD_COMPONENT_ARM_DISARM; param2 = 21196 forces) is refused before the estimator is
  ready; disarming in the air is refused unless forced; auto-disarm when landed for
  COM_DISARM_PRFLT after arming without taking off, and COM_DISARM_LAND after landing;
- OFFBOARD is only entered while setpoints (SET_POSITION_TARGET_LOCAL_NED or SET_ATTITUDE_TARGET)
  arrive within COM_OF_LOSS_T; when they stop for COM_OF_LOSS_T in OFFBOARD the vehicle switches to
  AUTO.LOITER (hold) with a STATUSTEXT and stays there;
- position control is PX4's cascade: position -> P -> velocity (+ feedforward), velocity -> P ->
  acceleration (+ feedforward), per axis, a NaN or masked-out field meaning "not set"; an axis with
  only an acceleration is tracked open loop; an axis with nothing set is braked;
- the vehicle is fully actuated: SET_ATTITUDE_TARGET sets the attitude independently of the
  translation, and its thrust field is ignored (translation follows the position target);
  without an attitude target the attitude is level with the setpoint's yaw.

Check list: what PX4 refuses, and so does this sim (each rule has a test in
tests/unit/sim/test_sim_autopilot.py):
1. OFFBOARD is refused (TEMPORARILY_REJECTED) unless setpoints arrived within COM_OF_LOSS_T,
   also when a stream went stale; a yaw-only, all-NaN, bad-frame or bad-quaternion message is no
   setpoint.
2. Arming is refused (TEMPORARILY_REJECTED, "Arming denied: ...") before the estimator is ready,
   in OFFBOARD without a fresh setpoint stream, and in AUTO.LAND / AUTO.RTL (PX4's
   mode_req_prevent_arming); param2 = 21196 forces past all three.
3. Disarming in the air is refused unless forced.
4. Mode changes are refused before the estimator has a position.
5. Offboard loss: no setpoint for COM_OF_LOSS_T in OFFBOARD switches to AUTO.LOITER (hold) with
   a STATUSTEXT, and returning setpoints do not switch back.
6. A setpoint PX4's position controller rejects (an axis with no position, velocity or
   acceleration, or x and y not set by the same kinds of field; NaN counts as unset) makes the
   vehicle stop (zero velocity, PX4's failsafe setpoint) while it still feeds the offboard stream.
7. FORCE_SET setpoints are dropped whole with "FORCE is not supported" (once a second).
8. COMMAND_LONG / COMMAND_INT execute only when addressed to our system id exactly (target 0 is
   accepted only for REQUEST_AUTOPILOT_CAPABILITIES and REQUEST_PROTOCOL_VERSION) and to our
   component or 0; others are answered COMMAND_ACK FAILED and not executed, except commands for
   a component heard on a link, which PX4 forwards and does not answer.
9. COM_DISARM_PRFLT / COM_DISARM_LAND auto-disarm on the ground.
The ArduCopter personality (autopilot.flavour: ardupilot) lives in arducopter.py.
"""

from __future__ import annotations

import collections
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np

from flightd.link.codec import MAVLinkMessage, mavlink
from flightd.link.modes import (
    Px4AutoSubMode,
    Px4MainMode,
    px4_custom_mode,
    px4_mode_name,
    px4_split_custom_mode,
)
from flightd.log import get_logger
from flightd.perception.extrinsics import rot_from_quat
from flightd.sim.contact import WallContact
from flightd.sim.scenario import (
    Scenario,
    servo_angle_from_pwm_rad,
    servo_pwm_from_actuator_us,
    servo_pwm_from_angle_us,
)
from flightd.sim.streams import GCS_DEFAULT_RATES_HZ, OFFBOARD_DEFAULT_RATES_HZ, StreamScheduler
from flightd.sim.vehicle import (
    G_MPS2,
    ZERO3,
    ContactForce,
    Estimate,
    Quat,
    ServoActuator,
    Vec3,
    Vehicle,
    q_from_euler,
    q_from_rotvec,
    q_mul,
    q_normalized,
    q_rotate_inv,
    q_to_euler,
    q_yaw,
)
from flightd.sim.vision_fusion import VisionFusion

log = get_logger("flightd.sim.autopilot")

LINK_OFFBOARD = 0  # offboard API link (MAVSDK / flightd on 14540)
LINK_GCS = 1  # ground-station link (QGC / MAVProxy on 14550)
LINK_NAMES = ("offboard", "gcs")

NAN = float("nan")
LANDING_TARGET_FRESH_S = 0.3  # the truth log pairs a LANDING_TARGET this recent with the true target
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4, ArduPilot)
LAND_DETECT_S = 0.3  # touching the ground this long before the land detector says "landed"
TAKEOFF_DONE_M = 0.15  # AUTO.TAKEOFF hands over to AUTO.LOITER this close to its altitude
IDLE_DOWN_MPS2 = 3.0  # landed and not asked to climb: thrust idles, pressing down this hard
IDLE_CLIMB_THRESHOLD_MPS2 = -0.5  # an upward demand stronger than this lifts off the ground
RTL_CLIMB_DONE_M = 0.3  # AUTO.RTL starts returning this close to its return altitude
RTL_ARRIVE_M = 0.5  # AUTO.RTL starts descending this close (horizontally) to home
MIN_TAKEOFF_ALT_M = 0.5  # a NAV_TAKEOFF altitude below home + this uses MIS_TAKEOFF_ALT instead
R_EARTH_M = 6378137.0  # WGS84 equatorial radius, flat-earth projection around home
STATUSTEXT_HISTORY = 100  # recent STATUSTEXTs kept for tests and introspection

PX4_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF  # reports v1.14.0, release
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)

SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
SENSORS_NEED_POSITION = (  # healthy only once the estimator has a position
    mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

# PX4 parameter name -> AutopilotConfig field; the order is the PARAM protocol's index.
PX4_PARAMS: tuple[tuple[str, str], ...] = (
    ("COM_OF_LOSS_T", "offboard_loss_timeout_s"),
    ("MIS_TAKEOFF_ALT", "takeoff_alt_m"),
    ("COM_DISARM_PRFLT", "disarm_preflight_s"),
    ("COM_DISARM_LAND", "disarm_land_s"),
    ("MPC_XY_VEL_MAX", "xy_vel_max_mps"),
    ("MPC_Z_VEL_MAX_UP", "z_vel_max_up_mps"),
    ("MPC_Z_VEL_MAX_DN", "z_vel_max_dn_mps"),
    ("MPC_ACC_HOR", "acc_hor_max_mps2"),
    ("MPC_ACC_UP_MAX", "acc_up_max_mps2"),
    ("MPC_ACC_DOWN_MAX", "acc_down_max_mps2"),
    ("MPC_LAND_SPEED", "land_speed_mps"),
    ("MPC_TKO_SPEED", "takeoff_speed_mps"),
    ("RTL_RETURN_ALT", "rtl_return_alt_m"),
    ("MPC_XY_P", "xy_pos_gain_per_s"),
    ("MPC_XY_VEL_P_ACC", "xy_vel_gain_per_s"),
    ("MPC_XY_VEL_I_ACC", "xy_vel_i_gain_per_s2"),
    ("MPC_Z_P", "z_pos_gain_per_s"),
    ("MPC_Z_VEL_P_ACC", "z_vel_gain_per_s"),
    ("MPC_Z_VEL_I_ACC", "z_vel_i_gain_per_s2"),
)

MODE_HOLD = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
MODE_POSCTL = px4_custom_mode(Px4MainMode.POSCTL)
MODE_ALTCTL = px4_custom_mode(Px4MainMode.ALTCTL)
MODE_TAKEOFF = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
MODE_LAND = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND)
MODE_RTL = px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.RTL)
MODE_OFFBOARD = px4_custom_mode(Px4MainMode.OFFBOARD)
SUPPORTED_MODES = frozenset(
    {MODE_HOLD, MODE_POSCTL, MODE_ALTCTL, MODE_TAKEOFF, MODE_LAND, MODE_RTL, MODE_OFFBOARD}
)
NO_ARMING_MODES = frozenset({MODE_LAND, MODE_RTL})  # PX4's mode_req_prevent_arming
HOLD_LIKE_MODES = frozenset({MODE_HOLD, MODE_POSCTL, MODE_ALTCTL})  # no RC here: all hold position
BOOT_MODES = {"AUTO.LOITER": MODE_HOLD, "POSCTL": MODE_POSCTL}

_PT = mavlink  # POSITION_TARGET_TYPEMASK_* / ATTITUDE_TARGET_TYPEMASK_* live in the dialect
POS_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_X_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_Y_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_Z_IGNORE,
)
VEL_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_VX_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_VY_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_VZ_IGNORE,
)
ACC_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_AX_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_AY_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_AZ_IGNORE,
)
BROADCAST_COMMANDS = frozenset(  # the only commands PX4 executes when sent to target_system 0
    {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION}
)
FORCE_TEXT_PERIOD_S = 1.0  # the "FORCE is not supported" STATUSTEXT at most this often
RELATIVE_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_OFFSET_NED})
BODY_FRAMES = frozenset(
    {mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD}
)


class Out(NamedTuple):
    """A message to send: on `link` (LINK_OFFBOARD / LINK_GCS), or on every link when None."""

    link: int | None
    msg: MAVLinkMessage


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """A decoded SET_POSITION_TARGET_LOCAL_NED, absolute local NED; NaN = not set."""

    p_ned_m: Vec3
    v_ned_mps: Vec3
    a_ned_mps2: Vec3
    yaw_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """A decoded SET_ATTITUDE_TARGET. q None: rates only (integrated into an attitude target)."""

    q_wxyz: Quat | None
    w_frd_radps: Vec3  # feedforward body rates; 0 where masked out


def px4_setpoint_valid(sp: PositionTarget) -> bool:
    """PX4's PositionControl input check: every axis has a position, velocity or acceleration,
    and x and y are set by the same kinds of field (pairs)."""
    p, v, a = sp.p_ned_m, sp.v_ned_mps, sp.a_ned_mps2
    if not all(_fin(p[i]) or _fin(v[i]) or _fin(a[i]) for i in range(3)):
        return False
    return all(_fin(f[0]) == _fin(f[1]) for f in (p, v, a))


def _f(x: Any) -> float:
    """A message field as float, NaN when it is not a finite number."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return NAN
    return v if math.isfinite(v) else NAN


def _int(x: float, default: int = -1) -> int:
    return round(x) if math.isfinite(x) and abs(x) < 2**31 else default


def _fin(x: float) -> bool:
    return math.isfinite(x)


def _i32(x: float) -> int:
    return max(-(2**31), min(2**31 - 1, round(x))) if math.isfinite(x) else 0


def _i16(x: float) -> int:
    return max(-32767, min(32767, round(x))) if math.isfinite(x) else 0


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


class Autopilot:
    """The simulated flight controller, owning the vehicle it flies. See the module docstring."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int | None = None,
        system_id: int = 1,
        component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        contact_force: ContactForce | None = None,
    ) -> None:
        self.scenario = scenario
        self.system_id = system_id
        self.component_id = component_id
        self.seed = scenario.seed if seed is None else seed
        # SYSTEM_TIME's Unix time: the host's at boot, then sim time (runs with --speed, as PX4
        # SITL's lockstep clock does); only the companion's recorder reads it
        self.unix_boot_us = int(time.time() * 1e6)
        self.vehicle = Vehicle(scenario.vehicle, scenario.wind, scenario.odometry, self.seed, contact_force)
        self.servo = ServoActuator(scenario.servo)
        self.vision: VisionFusion | None = None  # GPS-denied: position from the companion's vision
        if scenario.odometry.source == "vision":
            self.vision = VisionFusion(scenario.odometry.vision_timeout_s, scenario.odometry.vision_gain)
            self.vehicle.estimator = self.vision
        self.contact: WallContact | None = None  # set by attach_contact(): the tip touching the wall
        self._landing_target: tuple[float, Vec3] | None = None  # (sim time, body FRD) of the last one
        self.setpoint_age_max_s = 0.0
        self.setpoint_age_s = math.nan  # of the last setpoint received
        self._setpoint_age_sum_s = 0.0
        self._setpoint_age_n = 0
        self.step_us = self.vehicle.step_us
        self.dt_s = self.vehicle.dt_s
        self.streams = self._make_streams()

        cfg = scenario.autopilot
        # The PX4 controller gains and limits (MPC_*); a personality may serve other names as PARAMs.
        self.ctrl_params: dict[str, float] = {n: _f32(float(getattr(cfg, fld))) for n, fld in PX4_PARAMS}
        table, pcfg = self._param_table()
        meta = {f.name: f.metadata for f in fields(type(pcfg))}
        self.params: dict[str, float] = (
            self.ctrl_params if table is PX4_PARAMS else {n: _f32(float(getattr(pcfg, f))) for n, f in table}
        )
        self._param_names = [n for n, _ in table]
        self._param_range = {n: (meta[fld]["min"], meta[fld]["max"]) for n, fld in table}
        self._param_index = {n: i for i, (n, _) in enumerate(table)}

        self.custom_mode = self._boot_mode()
        self.armed = False
        self.landed = True
        self.took_off = False
        self._arm_t_s = 0.0
        self._ground_s = 0.0
        self._landed_since_s = 0.0

        est = self.vehicle.estimate()
        self.home_ned_m: Vec3 = self.vehicle.p_ned_m
        self._hold_p: Vec3 = est.p_ned_m
        self._hold_yaw_rad = q_yaw(est.q_wxyz)
        self._takeoff_z_m = 0.0
        self._rtl_phase = 0  # 0 climb, 1 return, 2 descend
        self._rtl_z_m = 0.0

        self._pos_sp: PositionTarget | None = None
        self._pos_sp_t_s = -math.inf
        self._att_sp: AttitudeTarget | None = None
        self._att_sp_t_s = -math.inf
        self._att_q: Quat = est.q_wxyz  # current attitude target of SET_ATTITUDE_TARGET (rates integrate it)
        self._force_text_t_s = -math.inf
        self._of_hold_p: Vec3 | None = None  # where OFFBOARD holds when position setpoints go stale
        self._yaw_sp_rad = self._hold_yaw_rad
        self._vel_i = [0.0, 0.0, 0.0]  # velocity-loop integrator, NED m/s^2

        # Last controller setpoint, reported in POSITION_TARGET_LOCAL_NED.
        self._ctrl_p: Vec3 = (NAN, NAN, NAN)
        self._ctrl_v: Vec3 = (NAN, NAN, NAN)
        self._ctrl_a: Vec3 = ZERO3
        self._ctrl_yaw_rad = self._hold_yaw_rad

        self.rx_counts: collections.Counter[str] = collections.Counter()
        self.handler_errors = 0
        self.peers: dict[tuple[int, int, int], int] = {}  # (link, sysid, compid) -> MAV_TYPE of its HEARTBEAT
        self.statustexts: collections.deque[str] = collections.deque(maxlen=STATUSTEXT_HISTORY)
        self._built: dict[int, MAVLinkMessage | None] = {}

        self._commands: dict[int, Callable[[tuple[float, ...], int], tuple[int, list[Out]]]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_DO_SET_SERVO: self._cmd_set_servo,
            mavlink.MAV_CMD_DO_SET_ACTUATOR: self._cmd_set_actuator,
        }
        self._builders: dict[int, Callable[[], MAVLinkMessage | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._msg_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._msg_system_time,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position_int,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw_int,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position_ned,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: self._msg_highres_imu,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._msg_servo_output_raw,
            mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._msg_actuator_output_status,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._msg_vfr_hud,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._msg_position_target_local_ned,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
            mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self._msg_ee_force,
        }
        self._handlers: dict[str, Callable[[MAVLinkMessage, int], list[Out]]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "LANDING_TARGET": self._on_landing_target,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "VISION_POSITION_ESTIMATE": self._on_companion_estimate,
            "ODOMETRY": self._on_companion_estimate,
        }

    # --- personality hooks (the ArduCopter personality overrides them) ---------------------------

    def _make_streams(self) -> list[StreamScheduler]:
        return [
            StreamScheduler(OFFBOARD_DEFAULT_RATES_HZ, self.step_us),
            StreamScheduler(GCS_DEFAULT_RATES_HZ, self.step_us),
        ]

    def _param_table(self) -> tuple[tuple[tuple[str, str], ...], Any]:
        """(PARAM name -> config field, the config object holding the fields)."""
        return PX4_PARAMS, self.scenario.autopilot

    def _boot_mode(self) -> int:
        return BOOT_MODES[self.scenario.autopilot.boot_mode]

    # --- time and state ---------------------------------------------------------------------------

    @property
    def t_us(self) -> int:
        return self.vehicle.steps * self.step_us

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def ekf_ready(self) -> bool:
        """The estimator has a position (GPS-denied: only while vision odometry is fresh)."""
        if self.vision is not None and not self.vision.valid(self.t_s):
            return False
        return self.t_s >= self.scenario.odometry.ekf_init_s

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode)

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.custom_mode == MODE_TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.custom_mode == MODE_LAND or (self.custom_mode == MODE_RTL and self._rtl_phase == 2):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def setpoint_fresh(self) -> bool:
        """Offboard setpoints arrived within COM_OF_LOSS_T (the OFFBOARD entry and stay condition)."""
        timeout_s = self.params["COM_OF_LOSS_T"]
        t = self.t_s
        return t - self._pos_sp_t_s <= timeout_s or t - self._att_sp_t_s <= timeout_s

    def truth_record(self) -> dict[str, Any]:
        """One line of the truth log: the TRUE state (not the noisy estimate)."""
        v = self.vehicle
        return (
            {
                "t_s": round(self.t_s, 6),
                "p_ned_m": list(v.p_ned_m),
                "v_ned_mps": list(v.v_ned_mps),
                "q_wxyz": list(v.q),
                "w_frd_radps": list(v.w_frd_radps),
                "mode": self.mode_name,
                "armed": self.armed,
                "landed": self.landed,
                "servo_angle_rad": self.servo.angle_rad,
                "wind_ned_mps": list(v.wind_ned_mps),
                # the autopilot's own estimate (what a hold holds; it drifts from the truth)
                "p_est_ned_m": [round(c, 5) for c in v.estimate().p_ned_m],
                # how late the last setpoint arrived by its own stamp: the daemon's loop latency
                "setpoint_age_s": round(self.setpoint_age_s, 4)
                if math.isfinite(self.setpoint_age_s)
                else None,
            }
            | self._contact_truth()
            | self._vision_truth()
        )

    def _vision_truth(self) -> dict[str, Any]:
        """GPS-denied: what the autopilot believes next to the truth, and whether vision drives it."""
        if self.vision is None:
            return {}
        est = self.vehicle.estimate()
        return {
            "est_p_ned_m": [round(x, 5) for x in est.p_ned_m],
            "pos_valid": self.ekf_ready,
            "vision_fused": self.vision.fused,
        }

    def attach_contact(self, contact: WallContact) -> None:
        """Let the end effector touch the wall: its force acts on the vehicle and is streamed."""
        self.contact = contact
        self.vehicle.contact_force = contact

    def _contact_truth(self) -> dict[str, Any]:
        if self.contact is None:
            return {}
        c = self.contact.truth()
        extra: dict[str, Any] = {}
        holes = self.contact.hole_centres_world()
        if len(holes):
            v = self.vehicle
            R = rot_from_quat(v.q)
            true_b = R.T @ (holes[0] - np.asarray(v.p_ned_m))
            extra["target_true_body_m"] = [round(float(x), 5) for x in true_b]
        lt = self._landing_target
        if lt is not None and self.t_s - lt[0] <= LANDING_TARGET_FRESH_S:
            extra["target_est_body_m"] = [round(x, 5) for x in lt[1]]
        return extra | {
            "tip_ned_m": [round(x, 5) for x in c.p_tip_ned_m],
            "contact_force_n": round(c.force_n, 4),
            "touching": bool(c.touching),
            "in_hole": bool(c.in_hole),
            "tip_lateral_error_m": round(c.lateral_error_m, 5) if math.isfinite(c.lateral_error_m) else None,
            "hole_index": c.hole_index,
        }

    def status(self) -> dict[str, Any]:
        return {
            "t_s": self.t_s,
            "mode": self.mode_name,
            "armed": self.armed,
            "landed": self.landed,
            "ekf_ready": self.ekf_ready,
            "rx": dict(self.rx_counts),
            "handler_errors": self.handler_errors,
            "peers": [f"{LINK_NAMES[k[0]]}:{k[1]}/{k[2]}" for k in self.peers],
            "setpoint_age_mean_s": round(self._setpoint_age_sum_s / max(1, self._setpoint_age_n), 4),
            "setpoint_age_max_s": round(self.setpoint_age_max_s, 4),
        } | ({"vision": self.vision.status(self.t_s)} if self.vision is not None else {})

    # --- the physics step -------------------------------------------------------------------------

    def step(self) -> list[Out]:
        """Control, integrate one physics step, run the land detector / failsafes, emit due telemetry."""
        est = self.vehicle.estimate()
        a_cmd, q_sp, w_ff = self._control(est)
        self.vehicle.step(a_cmd, q_sp, w_ff, armed=self.armed)
        self.servo.step(self.dt_s)
        out: list[Out] = []
        self._land_detector()
        self._auto_disarm(out)
        self._mode_logic(out)
        self._built.clear()
        now_us = self.t_us
        for link, sched in enumerate(self.streams):
            for mid in sched.due(now_us):
                msg = self._build(mid)
                if msg is not None:
                    out.append(Out(link, msg))
        return out

    def _build(self, msg_id: int) -> MAVLinkMessage | None:
        if msg_id in self._built:
            return self._built[msg_id]
        msg = self._builders[msg_id]()
        self._built[msg_id] = msg
        return msg

    # --- control ------------------------------------------------------------------------------------

    def _control(self, est: Estimate) -> tuple[Vec3, Quat, Vec3]:
        level_hold_q = q_from_euler(0.0, 0.0, self._hold_yaw_rad)
        if not self.armed:
            self._ctrl_p, self._ctrl_v, self._ctrl_a = (NAN, NAN, NAN), (NAN, NAN, NAN), ZERO3
            return ZERO3, q_from_euler(0.0, 0.0, q_yaw(est.q_wxyz)), ZERO3
        mode = self.custom_mode
        P = self.ctrl_params
        nan3: Vec3 = (NAN, NAN, NAN)
        q_sp, w_ff = level_hold_q, ZERO3
        self._ctrl_yaw_rad = self._hold_yaw_rad
        if mode == MODE_OFFBOARD:
            a, q_sp, w_ff = self._offboard_control(est)
        elif mode == MODE_TAKEOFF:
            hx, hy, _ = self._hold_p
            a = self._track((hx, hy, self._takeoff_z_m), ZERO3, nan3, est, vz_up_max=P["MPC_TKO_SPEED"])
        elif mode == MODE_LAND:
            hx, hy, _ = self._hold_p
            a = self._track((hx, hy, NAN), (0.0, 0.0, P["MPC_LAND_SPEED"]), nan3, est)
        elif mode == MODE_RTL:
            a = self._rtl_control(est)
        else:  # hold-like modes
            a = self._track(self._hold_p, ZERO3, nan3, est)
        if self.landed and a[2] > IDLE_CLIMB_THRESHOLD_MPS2:
            # PX4's land detector keeps the motors at idle until something asks to climb.
            a = (0.0, 0.0, IDLE_DOWN_MPS2)
        return a, q_sp, w_ff

    def _track(
        self,
        p_sp: Vec3,
        v_ff: Vec3,
        a_ff: Vec3,
        est: Estimate,
        *,
        vz_up_max: float | None = None,
        vz_limits: tuple[float, float] | None = None,
    ) -> Vec3:
        """PX4-style cascade per axis: position -> velocity -> acceleration; NaN means "not set".

        v_sp = kp (p_sp - p) + v_ff;  a = kv (v_sp - v) + ki * integral(v_sp - v) + a_ff
        """
        P = self.ctrl_params
        kp = (P["MPC_XY_P"], P["MPC_XY_P"], P["MPC_Z_P"])
        kv = (P["MPC_XY_VEL_P_ACC"], P["MPC_XY_VEL_P_ACC"], P["MPC_Z_VEL_P_ACC"])
        ki = (P["MPC_XY_VEL_I_ACC"], P["MPC_XY_VEL_I_ACC"], P["MPC_Z_VEL_I_ACC"])
        i_max = (P["MPC_ACC_HOR"], P["MPC_ACC_HOR"], P["MPC_ACC_UP_MAX"])
        p, v = est.p_ned_m, est.v_ned_mps
        v_sp = [NAN, NAN, NAN]
        for i in range(3):
            if _fin(p_sp[i]):
                v_sp[i] = kp[i] * (p_sp[i] - p[i]) + (v_ff[i] if _fin(v_ff[i]) else 0.0)
            elif _fin(v_ff[i]):
                v_sp[i] = v_ff[i]
        # Velocity limits: horizontal norm, climb / descent.
        vmax = P["MPC_XY_VEL_MAX"]
        hx = v_sp[0] if _fin(v_sp[0]) else 0.0
        hy = v_sp[1] if _fin(v_sp[1]) else 0.0
        h = math.hypot(hx, hy)
        if h > vmax:
            k = vmax / h
            v_sp[0] *= k
            v_sp[1] *= k
        if _fin(v_sp[2]):
            up = P["MPC_Z_VEL_MAX_UP"] if vz_up_max is None else min(vz_up_max, P["MPC_Z_VEL_MAX_UP"])
            dn = P["MPC_Z_VEL_MAX_DN"]
            if vz_limits is not None:  # (up, down) of a personality's own mode, e.g. its pilot speeds
                up, dn = vz_limits
            v_sp[2] = min(dn, max(-up, v_sp[2]))
        a = [0.0, 0.0, 0.0]
        vel_i = self._vel_i
        for i in range(3):
            if _fin(v_sp[i]):
                err = v_sp[i] - v[i]
                if self.landed:
                    vel_i[i] = 0.0  # nothing to integrate against while sitting on the ground
                else:  # anti-windup: the integral alone never exceeds the acceleration limit
                    vel_i[i] = max(-i_max[i], min(i_max[i], vel_i[i] + ki[i] * err * self.dt_s))
                a[i] = kv[i] * err + vel_i[i] + (a_ff[i] if _fin(a_ff[i]) else 0.0)
                continue
            vel_i[i] = 0.0
            if _fin(a_ff[i]):
                a[i] = a_ff[i]  # acceleration only: tracked open loop
            else:
                a[i] = -kv[i] * v[i]  # nothing set on this axis: brake
        amax = P["MPC_ACC_HOR"]
        h = math.hypot(a[0], a[1])
        if h > amax:
            a[0] *= amax / h
            a[1] *= amax / h
        a[2] = min(P["MPC_ACC_DOWN_MAX"], max(-P["MPC_ACC_UP_MAX"], a[2]))
        self._ctrl_p = p_sp
        self._ctrl_v = (v_sp[0], v_sp[1], v_sp[2])
        self._ctrl_a = (a[0], a[1], a[2])
        return self._ctrl_a

    def _offboard_control(self, est: Estimate) -> tuple[Vec3, Quat, Vec3]:
        timeout_s = self.params["COM_OF_LOSS_T"]
        t = self.t_s
        nan3: Vec3 = (NAN, NAN, NAN)
        sp = self._pos_sp
        if sp is not None and t - self._pos_sp_t_s <= timeout_s:
            if px4_setpoint_valid(sp):
                a = self._track(sp.p_ned_m, sp.v_ned_mps, sp.a_ned_mps2, est)
            else:  # PX4's position controller rejects it and runs its failsafe setpoint: stop
                a = self._track(nan3, ZERO3, nan3, est)
            if _fin(sp.yaw_rad):
                self._yaw_sp_rad = sp.yaw_rad
                yaw_rate = sp.yaw_rate_radps if _fin(sp.yaw_rate_radps) else 0.0
            elif _fin(sp.yaw_rate_radps):
                self._yaw_sp_rad += sp.yaw_rate_radps * self.dt_s
                yaw_rate = sp.yaw_rate_radps
            else:
                yaw_rate = 0.0
        else:
            # Only attitude setpoints are fresh: hold where the position setpoints stopped.
            if self._of_hold_p is None:
                self._of_hold_p = self._brake_point(est)
            a = self._track(self._of_hold_p, ZERO3, nan3, est)
            yaw_rate = 0.0
        self._ctrl_yaw_rad = self._yaw_sp_rad
        att = self._att_sp
        if att is not None and t - self._att_sp_t_s <= timeout_s:
            if att.q_wxyz is None:  # rate-only target: integrate it
                w = att.w_frd_radps
                self._att_q = q_normalized(
                    q_mul(self._att_q, q_from_rotvec(w[0] * self.dt_s, w[1] * self.dt_s, w[2] * self.dt_s))
                )
            return a, self._att_q, att.w_frd_radps
        return a, q_from_euler(0.0, 0.0, self._yaw_sp_rad), (0.0, 0.0, yaw_rate)

    def _rtl_control(self, est: Estimate) -> Vec3:
        P = self.ctrl_params
        nan3: Vec3 = (NAN, NAN, NAN)
        hx, hy, _ = self.home_ned_m
        x, y, z = est.p_ned_m
        if self._rtl_phase == 0:
            if z <= self._rtl_z_m + RTL_CLIMB_DONE_M:
                self._rtl_phase = 1
            return self._track((self._hold_p[0], self._hold_p[1], self._rtl_z_m), ZERO3, nan3, est)
        if self._rtl_phase == 1:
            if math.hypot(x - hx, y - hy) <= RTL_ARRIVE_M:
                self._rtl_phase = 2
            return self._track((hx, hy, self._rtl_z_m), ZERO3, nan3, est)
        return self._track((hx, hy, NAN), (0.0, 0.0, P["MPC_LAND_SPEED"]), nan3, est)

    def _brake_point(self, est: Estimate) -> Vec3:
        """Where the vehicle comes to rest braking at the acceleration limits (PX4 holds there)."""
        P = self.ctrl_params
        (x, y, z), (vx, vy, vz) = est.p_ned_m, est.v_ned_mps
        ah = P["MPC_ACC_HOR"]
        az = P["MPC_ACC_UP_MAX"] if vz > 0.0 else P["MPC_ACC_DOWN_MAX"]  # braking a descent pushes up
        z_stop = min(0.0, z + vz * abs(vz) / (2.0 * az))
        return (x + vx * abs(vx) / (2.0 * ah), y + vy * abs(vy) / (2.0 * ah), z_stop)

    # --- land detector, auto-disarm, mode logic ---------------------------------------------------

    def _land_detector(self) -> None:
        if self.vehicle.on_ground:
            self._ground_s += self.dt_s
        else:
            self._ground_s = 0.0
        if self.landed:
            if not self.vehicle.on_ground:
                self.landed = False
                if self.armed:
                    self.took_off = True
        elif self._ground_s >= LAND_DETECT_S or (not self.armed and self.vehicle.on_ground):
            self.landed = True
            self._landed_since_s = self.t_s

    def _auto_disarm(self, out: list[Out]) -> None:
        if not (self.armed and self.landed):
            return
        t = self.t_s
        prflt_s, land_s = self.params["COM_DISARM_PRFLT"], self.params["COM_DISARM_LAND"]
        if not self.took_off and prflt_s > 0.0 and t - self._arm_t_s >= prflt_s:
            self._disarm()
            out.append(self._text(mavlink.MAV_SEVERITY_INFO, f"Disarmed: no takeoff within {prflt_s:g} s"))
        elif self.took_off and land_s > 0.0 and t - self._landed_since_s >= land_s:
            self._disarm()
            out.append(self._text(mavlink.MAV_SEVERITY_INFO, "Landing detected, disarmed"))

    def _mode_logic(self, out: list[Out]) -> None:
        mode = self.custom_mode
        if mode == MODE_OFFBOARD and not self.setpoint_fresh():
            self._enter_mode(MODE_HOLD)
            out.append(
                self._text(
                    mavlink.MAV_SEVERITY_CRITICAL,
                    f"Failsafe: no offboard setpoint for {self.params['COM_OF_LOSS_T']:g} s, holding",
                )
            )
        elif (
            mode == MODE_TAKEOFF
            and self.armed
            and self.vehicle.estimate().p_ned_m[2] <= self._takeoff_z_m + TAKEOFF_DONE_M
        ):
            hx, hy, _ = self._hold_p
            self._enter_mode(MODE_HOLD)
            self._hold_p = (hx, hy, self._takeoff_z_m)
            out.append(self._text(mavlink.MAV_SEVERITY_INFO, "Takeoff complete, holding"))

    def _enter_mode(self, mode: int) -> None:
        est = self.vehicle.estimate()
        self.custom_mode = mode
        self._hold_p = self._brake_point(est)
        self._hold_yaw_rad = q_yaw(est.q_wxyz)
        self._yaw_sp_rad = self._hold_yaw_rad
        self._of_hold_p = None
        self._att_q = est.q_wxyz
        self._vel_i = [0.0, 0.0, 0.0]
        if mode == MODE_RTL:
            self._rtl_phase = 0
            self._rtl_z_m = min(est.p_ned_m[2], self.home_ned_m[2] - self._rtl_return_alt_m())

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_RETURN_ALT"]

    def _disarm(self) -> None:
        self.armed = False
        self.took_off = False

    # --- received messages ------------------------------------------------------------------------

    def handle(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        """One decoded message from `link`. Never raises: a handler bug is counted and logged."""
        try:
            mtype = msg.get_type()
            self.rx_counts[mtype] += 1
            hdr = msg.get_header()
            if hdr.srcSystem == self.system_id and hdr.srcComponent == self.component_id:
                return []  # our own message echoed back by a router
            handler = self._handlers.get(mtype)
            if handler is None:
                return []
            return handler(msg, link)
        except Exception:  # never let one odd message take the autopilot down
            self.handler_errors += 1
            log.exception("sim message handler failed", msg=str(msg)[:200])
            return []

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)

    def _on_heartbeat(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        hdr = msg.get_header()
        key = (link, hdr.srcSystem, hdr.srcComponent)
        if key not in self.peers:
            log.info(
                "sim peer heartbeat",
                link=LINK_NAMES[link],
                sysid=hdr.srcSystem,
                compid=hdr.srcComponent,
                type=msg.type,
            )
        self.peers[key] = msg.type
        return []

    def _on_companion_estimate(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        # Counted always; fused only by a GPS-denied estimator (odometry.source: vision).
        if self.vision is None:
            log.debug("sim companion message", type=msg.get_type(), link=LINK_NAMES[link])
            return []
        hdr = msg.get_header()
        if hdr.srcSystem != self.system_id:
            return []  # another vehicle's companion
        was_valid = self.vision.valid(self.t_s)
        if self.vision.on_message(msg, self.t_s) and not was_valid:
            log.info("vision position fused", fused=self.vision.fused, resets=self.vision.resets)
            return [self._text(mavlink.MAV_SEVERITY_INFO, "EKF: vision position fusion started")]
        return []

    def _on_timesync(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if msg.tc1 != 0:
            return []  # an answer to someone's request, not a request
        return [Out(link, mavlink.MAVLink_timesync_message(self.t_us * 1000, msg.ts1))]

    def _on_ping(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if msg.target_system != 0 or msg.target_component != 0:
            return []  # a response to someone's ping, not a request
        hdr = msg.get_header()
        return [
            Out(link, mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, hdr.srcSystem, hdr.srcComponent))
        ]

    def _on_mission_request_list(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        # No mission support: an empty list ends the GCS's mission download at once.
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        hdr = msg.get_header()
        mtype = getattr(msg, "mission_type", 0)
        return [Out(link, mavlink.MAVLink_mission_count_message(hdr.srcSystem, hdr.srcComponent, 0, mtype))]

    def _command_target_ok(self, command: int, target_system: int, target_component: int) -> bool:
        """PX4's receiver: broadcast only for the capability requests, else our sysid exactly."""
        if command in BROADCAST_COMMANDS:
            return target_system in (0, self.system_id)
        return target_system == self.system_id and target_component in (0, self.component_id)

    def _alien_command(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        """A command for someone else: left to a component heard on a link (PX4 forwards it), else FAILED."""
        if any(k[1:] == (msg.target_system, msg.target_component) for k in self.peers):
            return []
        hdr = msg.get_header()
        result = mavlink.MAV_RESULT_FAILED
        return [
            Out(
                link,
                mavlink.MAVLink_command_ack_message(
                    msg.command, result, 0, 0, hdr.srcSystem, hdr.srcComponent
                ),
            )
        ]

    def _on_command_long(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._command_target_ok(msg.command, msg.target_system, msg.target_component):
            return self._alien_command(msg, link)
        p = (
            _f(msg.param1),
            _f(msg.param2),
            _f(msg.param3),
            _f(msg.param4),
            _f(msg.param5),
            _f(msg.param6),
            _f(msg.param7),
        )
        return self._command(msg, link, msg.command, p)

    def _on_command_int(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._command_target_ok(msg.command, msg.target_system, msg.target_component):
            return self._alien_command(msg, link)
        p = (_f(msg.param1), _f(msg.param2), _f(msg.param3), _f(msg.param4), _f(msg.x), _f(msg.y), _f(msg.z))
        return self._command(msg, link, msg.command, p)

    def _command(self, msg: MAVLinkMessage, link: int, command: int, p: tuple[float, ...]) -> list[Out]:
        hdr = msg.get_header()
        handler = self._commands.get(command)
        extra: list[Out] = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result, extra = handler(p, link)
        ack = mavlink.MAVLink_command_ack_message(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent)
        return [Out(link, ack), *extra]

    def _on_set_mode(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._for_us(msg.target_system):
            return []
        hdr = msg.get_header()
        if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result, extra = self._set_mode(msg.custom_mode)
        else:
            result, extra = mavlink.MAV_RESULT_DENIED, []
        ack = mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_DO_SET_MODE, result, 0, 0, hdr.srcSystem, hdr.srcComponent
        )
        return [Out(link, ack), *extra]

    def _on_set_position_target(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        frame = msg.coordinate_frame
        if frame != mavlink.MAV_FRAME_LOCAL_NED and frame not in RELATIVE_FRAMES and frame not in BODY_FRAMES:
            self.rx_counts["SET_POSITION_TARGET_LOCAL_NED.bad_frame"] += 1
            return []
        # How old the setpoint is on arrival, by its own stamp (the sender's estimate of our time).
        age_s = self.t_s - msg.time_boot_ms * 1e-3
        self.setpoint_age_s = age_s
        if -1.0 < age_s < 10.0:
            self.setpoint_age_max_s = max(self.setpoint_age_max_s, age_s)
            self._setpoint_age_sum_s += age_s
            self._setpoint_age_n += 1
        mask = msg.type_mask
        p = [NAN if mask & POS_IGNORE[i] else _f(x) for i, x in enumerate((msg.x, msg.y, msg.z))]
        v = [NAN if mask & VEL_IGNORE[i] else _f(x) for i, x in enumerate((msg.vx, msg.vy, msg.vz))]
        a = [NAN if mask & ACC_IGNORE[i] else _f(x) for i, x in enumerate((msg.afx, msg.afy, msg.afz))]
        if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET and any(_fin(x) for x in a):
            # PX4 drops force setpoints whole (and they keep no offboard stream alive).
            self.rx_counts["SET_POSITION_TARGET_LOCAL_NED.force"] += 1
            if self.t_s - self._force_text_t_s < FORCE_TEXT_PERIOD_S:
                return []
            self._force_text_t_s = self.t_s
            return [
                self._text(
                    mavlink.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED: FORCE is not supported"
                )
            ]
        yaw = NAN if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else _f(msg.yaw)
        yaw_rate = NAN if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else _f(msg.yaw_rate)
        if not any(_fin(x) for x in (*p, *v, *a)):  # yaw alone does not make an offboard setpoint
            self.rx_counts["SET_POSITION_TARGET_LOCAL_NED.empty"] += 1
            return []
        est = self.vehicle.estimate()
        if frame in BODY_FRAMES:
            # PX4 rotates body-frame setpoints by the heading only; positions are offsets from here.
            cy, sy = math.cos(q_yaw(est.q_wxyz)), math.sin(q_yaw(est.q_wxyz))
            p = [cy * p[0] - sy * p[1], sy * p[0] + cy * p[1], p[2]]
            v = [cy * v[0] - sy * v[1], sy * v[0] + cy * v[1], v[2]]
            a = [cy * a[0] - sy * a[1], sy * a[0] + cy * a[1], a[2]]
            if _fin(yaw):
                yaw += q_yaw(est.q_wxyz)
        if frame in BODY_FRAMES or frame in RELATIVE_FRAMES:
            p = [p[i] + est.p_ned_m[i] for i in range(3)]
        self._pos_sp = PositionTarget(
            (p[0], p[1], p[2]), (v[0], v[1], v[2]), (a[0], a[1], a[2]), yaw, yaw_rate
        )
        self._pos_sp_t_s = self.t_s
        self._of_hold_p = None
        return []

    def _on_landing_target(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        """The companion's target estimate (body FRD): kept for the truth log, to score the tracker."""
        if int(msg.frame) == 12 and int(getattr(msg, "position_valid", 0)):
            self._landing_target = (self.t_s, (float(msg.x), float(msg.y), float(msg.z)))
        return []

    def _on_set_attitude_target(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        """Attitude (or body-rate) target of the fully actuated vehicle; `thrust` is ignored on purpose:
        translation follows the position target, not a thrust along body z."""
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        mask = msg.type_mask
        rates = (
            0.0 if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE else _f(msg.body_roll_rate),
            0.0
            if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            else _f(msg.body_pitch_rate),
            0.0 if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE else _f(msg.body_yaw_rate),
        )
        rates = (
            rates[0] if _fin(rates[0]) else 0.0,
            rates[1] if _fin(rates[1]) else 0.0,
            rates[2] if _fin(rates[2]) else 0.0,
        )
        q: Quat | None = None
        if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            qv = [_f(x) for x in msg.q]
            n = math.sqrt(sum(x * x for x in qv)) if all(_fin(x) for x in qv) else NAN
            if not (_fin(n) and n > 0.5):  # PX4 drops attitude setpoints with an invalid quaternion
                self.rx_counts["SET_ATTITUDE_TARGET.bad_q"] += 1
                return []
            q = q_normalized((qv[0], qv[1], qv[2], qv[3]))
        elif rates == ZERO3 and mask & 0x07 == 0x07:
            self.rx_counts["SET_ATTITUDE_TARGET.empty"] += 1
            return []
        was_rate_only = self._att_sp is not None and self._att_sp.q_wxyz is None
        if q is not None:
            self._att_q = q
        elif not was_rate_only or self.t_s - self._att_sp_t_s > self.params["COM_OF_LOSS_T"]:
            self._att_q = self.vehicle.estimate().q_wxyz  # rate control starts from the current attitude
        self._att_sp = AttitudeTarget(q, rates)
        self._att_sp_t_s = self.t_s
        return []

    # --- commands ---------------------------------------------------------------------------------

    def _cmd_arm(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        force = _int(p[1]) == FORCE_MAGIC
        want = _int(p[0])
        R = mavlink
        if want == 1:
            if self.armed:
                return R.MAV_RESULT_ACCEPTED, []
            if not force and not self.ekf_ready:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                    self._text(R.MAV_SEVERITY_CRITICAL, "Arming denied: estimator not ready")
                ]
            if not force and self.custom_mode in NO_ARMING_MODES:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                    self._text(R.MAV_SEVERITY_CRITICAL, f"Arming denied: not possible in {self.mode_name}")
                ]
            if not force and self.custom_mode == MODE_OFFBOARD and not self.setpoint_fresh():
                return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                    self._text(R.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard setpoints")
                ]
            self.armed = True
            self._arm_t_s = self.t_s
            self.took_off = not self.landed
            if self.custom_mode in HOLD_LIKE_MODES:
                self._enter_mode(self.custom_mode)  # hold where it is now, not where it booted
            return R.MAV_RESULT_ACCEPTED, [self._text(R.MAV_SEVERITY_INFO, "Armed by external command")]
        if want == 0:
            if not self.armed:
                return R.MAV_RESULT_ACCEPTED, []
            if not force and not self.landed:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                    self._text(R.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                ]
            self._disarm()
            return R.MAV_RESULT_ACCEPTED, [self._text(R.MAV_SEVERITY_INFO, "Disarmed by external command")]
        return R.MAV_RESULT_DENIED, []

    def _cmd_set_mode(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        base = _int(p[0], 0)
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, [
                self._text(mavlink.MAV_SEVERITY_WARNING, "Only custom (PX4) modes are supported")
            ]
        main, sub = _int(p[1], 0), _int(p[2], 0)
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return mavlink.MAV_RESULT_DENIED, []
        return self._set_mode(px4_custom_mode(main, sub))

    def _set_mode(self, custom_mode: int) -> tuple[int, list[Out]]:
        main, _ = px4_split_custom_mode(custom_mode)
        if main != Px4MainMode.AUTO:
            custom_mode = px4_custom_mode(main)  # sub-modes of POSCTL (orbit) etc. are not modelled
        R = mavlink
        if custom_mode not in SUPPORTED_MODES:
            return R.MAV_RESULT_DENIED, [
                self._text(R.MAV_SEVERITY_CRITICAL, f"Mode {px4_mode_name(custom_mode)} not available")
            ]
        if custom_mode == self.custom_mode:
            return R.MAV_RESULT_ACCEPTED, []
        if not self.ekf_ready:
            return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                self._text(R.MAV_SEVERITY_CRITICAL, "Mode change denied: no position estimate yet")
            ]
        if custom_mode == MODE_OFFBOARD and not self.setpoint_fresh():
            return R.MAV_RESULT_TEMPORARILY_REJECTED, [
                self._text(R.MAV_SEVERITY_CRITICAL, "Offboard denied: no setpoints streaming")
            ]
        if custom_mode == MODE_TAKEOFF:
            self._begin_takeoff(NAN)
            return R.MAV_RESULT_ACCEPTED, []
        self._enter_mode(custom_mode)
        return R.MAV_RESULT_ACCEPTED, []

    def _begin_takeoff(self, alt_amsl_m: float) -> None:
        """AUTO.TAKEOFF to `alt_amsl_m`, or to MIS_TAKEOFF_ALT above home when that is NaN or too low."""
        home_amsl_m = self.scenario.home.alt_amsl_m - self.home_ned_m[2]  # NED origin is on the ground
        rel_m = alt_amsl_m - home_amsl_m if _fin(alt_amsl_m) else NAN
        if not (_fin(rel_m) and rel_m >= MIN_TAKEOFF_ALT_M):
            rel_m = self.params["MIS_TAKEOFF_ALT"]
        self._enter_mode(MODE_TAKEOFF)
        self._takeoff_z_m = self.home_ned_m[2] - rel_m

    def _cmd_takeoff(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        if not self.ekf_ready:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, [
                self._text(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: no position estimate yet")
            ]
        self._begin_takeoff(p[6])
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_land(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        return self._set_mode(MODE_LAND)

    def _cmd_rtl(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        return self._set_mode(MODE_RTL)

    def _cmd_set_message_interval(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        msg_id, interval = _int(p[0]), p[1]
        if not _fin(interval) or interval < -1.0:
            return mavlink.MAV_RESULT_DENIED, []
        ok = self.streams[link].set_interval(msg_id, round(interval), self.t_us)
        # A valid request for a message this autopilot cannot stream: FAILED, as PX4 answers it.
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED), []

    def _message_interval(self, msg_id: int, link: int) -> MAVLinkMessage:
        sched = self.streams[link]
        iv = sched.interval_us(msg_id) if sched.streamable(msg_id) else 0  # 0: not available
        return mavlink.MAVLink_message_interval_message(max(0, min(65535, msg_id)), iv)

    def _cmd_get_message_interval(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        return mavlink.MAV_RESULT_ACCEPTED, [Out(link, self._message_interval(_int(p[0]), link))]

    def _cmd_request_message(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        msg_id = _int(p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return mavlink.MAV_RESULT_ACCEPTED, [Out(link, self._message_interval(_int(p[1]), link))]
        builder = self._builders.get(msg_id)
        if builder is None:
            return mavlink.MAV_RESULT_DENIED, []
        m = builder()
        if m is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []  # e.g. position before the estimator is ready
        return mavlink.MAV_RESULT_ACCEPTED, [Out(link, m)]

    def _cmd_request_capabilities(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        if _int(p[0]) != 1:
            return mavlink.MAV_RESULT_ACCEPTED, []
        return mavlink.MAV_RESULT_ACCEPTED, [Out(link, self._msg_autopilot_version())]

    def _cmd_set_servo(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        cfg = self.scenario.servo
        if _int(p[0]) != cfg.instance:
            return mavlink.MAV_RESULT_DENIED, [
                self._text(mavlink.MAV_SEVERITY_WARNING, f"DO_SET_SERVO: only servo {cfg.instance} exists")
            ]
        if not _fin(p[1]):
            return mavlink.MAV_RESULT_DENIED, []
        self.servo.command(servo_angle_from_pwm_rad(cfg, p[1]))
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_set_actuator(self, p: tuple[float, ...], link: int) -> tuple[int, list[Out]]:
        cfg = self.scenario.servo
        if _int(p[6], 0) != 0:
            return mavlink.MAV_RESULT_DENIED, [
                self._text(mavlink.MAV_SEVERITY_WARNING, "DO_SET_ACTUATOR: only actuator set 0 exists")
            ]
        value = p[cfg.actuator_index - 1]
        if _fin(value):  # NaN leaves the actuator where it is (MAVLink semantics)
            self.servo.command(servo_angle_from_pwm_rad(cfg, servo_pwm_from_actuator_us(cfg, value)))
        return mavlink.MAV_RESULT_ACCEPTED, []

    # --- parameters -------------------------------------------------------------------------------

    def _param_value(self, name: str) -> MAVLinkMessage:
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"),
            self.params[name],
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(self._param_names),
            self._param_index[name],
        )

    def _on_param_request_list(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        return [Out(link, self._param_value(n)) for n in self._param_names]

    def _on_param_request_read(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        if 0 <= msg.param_index < len(self._param_names):
            return [Out(link, self._param_value(self._param_names[msg.param_index]))]
        name = str(msg.param_id)
        if msg.param_index == -1 and name in self.params:
            return [Out(link, self._param_value(name))]
        return []

    def _on_param_set(self, msg: MAVLinkMessage, link: int) -> list[Out]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        name = str(msg.param_id)
        if name not in self.params:
            return [self._text(mavlink.MAV_SEVERITY_WARNING, f"Unknown parameter {name[:30]}")]
        value = _f(msg.param_value)
        lo, hi = self._param_range[name]
        if not _fin(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
            # Rejected: answer with the unchanged value, as the PARAM protocol expects.
            return [
                Out(link, self._param_value(name)),
                self._text(mavlink.MAV_SEVERITY_WARNING, f"{name} = {value:g} outside [{lo:g}, {hi:g}]"),
            ]
        self.params[name] = _f32(value)
        return [Out(None, self._param_value(name))]  # every link hears a change

    # --- outgoing messages ------------------------------------------------------------------------

    def _text(self, severity: int, text: str) -> Out:
        """A STATUSTEXT with the whole text: the server sends one longer than 50 characters in
        MAVLink 2 chunks (id, chunk_seq), as PX4 does."""
        self.statustexts.append(text)
        return Out(None, mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace"), 0, 0))

    def _time_boot_ms(self) -> int:
        return (self.t_us // 1000) & 0xFFFFFFFF

    def _latlon_e7(self, p_ned_m: Vec3) -> tuple[int, int]:
        home = self.scenario.home
        lat = home.lat_deg + math.degrees(p_ned_m[0] / R_EARTH_M)
        lon = home.lon_deg + math.degrees(p_ned_m[1] / (R_EARTH_M * math.cos(math.radians(home.lat_deg))))
        return _i32(lat * 1e7), _i32(lon * 1e7)

    def _msg_system_time(self) -> MAVLinkMessage:
        return mavlink.MAVLink_system_time_message(self.unix_boot_us + self.t_us, self.t_us // 1000)

    def _msg_heartbeat(self) -> MAVLinkMessage:
        F = mavlink
        main, _ = px4_split_custom_mode(self.custom_mode)
        base = F.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if main in (Px4MainMode.POSCTL, Px4MainMode.ALTCTL):
            base |= F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | F.MAV_MODE_FLAG_STABILIZE_ENABLED
            if main == Px4MainMode.POSCTL:
                base |= F.MAV_MODE_FLAG_GUIDED_ENABLED
        else:  # AUTO.* and OFFBOARD
            base |= (
                F.MAV_MODE_FLAG_AUTO_ENABLED
                | F.MAV_MODE_FLAG_GUIDED_ENABLED
                | F.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
        if self.armed:
            base |= F.MAV_MODE_FLAG_SAFETY_ARMED
        status = F.MAV_STATE_ACTIVE if self.armed else F.MAV_STATE_STANDBY
        return F.MAVLink_heartbeat_message(
            F.MAV_TYPE_HEXAROTOR, F.MAV_AUTOPILOT_PX4, base, self.custom_mode, status, 3
        )

    def _msg_sys_status(self) -> MAVLinkMessage:
        health = SENSORS_PRESENT if self.ekf_ready else SENSORS_PRESENT & ~SENSORS_NEED_POSITION
        return mavlink.MAVLink_sys_status_message(
            SENSORS_PRESENT, SENSORS_PRESENT, health, 150, 16200, -1, 100, 0, 0, 0, 0, 0, 0
        )

    def _msg_extended_sys_state(self) -> MAVLinkMessage:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _msg_home_position(self) -> MAVLinkMessage | None:
        if not self.ekf_ready:
            return None
        h = self.home_ned_m
        lat, lon = self._latlon_e7(h)
        alt_mm = _i32((self.scenario.home.alt_amsl_m - h[2]) * 1000.0)
        return mavlink.MAVLink_home_position_message(
            lat, lon, alt_mm, h[0], h[1], h[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.t_us
        )

    def _msg_global_position_int(self) -> MAVLinkMessage | None:
        if not self.ekf_ready:
            return None
        est = self.vehicle.estimate()
        p, v = est.p_ned_m, est.v_ned_mps
        lat, lon = self._latlon_e7(p)
        hdg_cdeg = round(math.degrees(q_yaw(est.q_wxyz)) * 100.0) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms(),
            lat,
            lon,
            _i32((self.scenario.home.alt_amsl_m - p[2]) * 1000.0),
            _i32((self.home_ned_m[2] - p[2]) * 1000.0),
            _i16(v[0] * 100.0),
            _i16(v[1] * 100.0),
            _i16(v[2] * 100.0),
            hdg_cdeg,
        )

    def _msg_gps_raw_int(self) -> MAVLinkMessage:
        if not self.ekf_ready:
            return mavlink.MAVLink_gps_raw_int_message(
                self.t_us, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0
            )
        est = self.vehicle.estimate()
        p, v = est.p_ned_m, est.v_ned_mps
        lat, lon = self._latlon_e7(p)
        speed = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[1], v[0])) * 100.0) % 36000 if speed > 0.2 else 65535
        return mavlink.MAVLink_gps_raw_int_message(
            self.t_us,
            mavlink.GPS_FIX_TYPE_3D_FIX,
            lat,
            lon,
            _i32((self.scenario.home.alt_amsl_m - p[2]) * 1000.0),
            70,
            110,
            min(65534, int(speed * 100.0)),
            cog,
            14,
        )

    def _msg_attitude_quaternion(self) -> MAVLinkMessage:
        est = self.vehicle.estimate()
        q, w = est.q_wxyz, est.w_frd_radps
        return mavlink.MAVLink_attitude_quaternion_message(
            self._time_boot_ms(), q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
        )

    def _msg_attitude(self) -> MAVLinkMessage:
        est = self.vehicle.estimate()
        r, p, y = q_to_euler(est.q_wxyz)
        w = est.w_frd_radps
        return mavlink.MAVLink_attitude_message(self._time_boot_ms(), r, p, y, w[0], w[1], w[2])

    def _msg_local_position_ned(self) -> MAVLinkMessage | None:
        if not self.ekf_ready:
            return None
        est = self.vehicle.estimate()
        p, v = est.p_ned_m, est.v_ned_mps
        return mavlink.MAVLink_local_position_ned_message(
            self._time_boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _msg_odometry(self) -> MAVLinkMessage | None:
        if not self.ekf_ready:
            return None
        est = self.vehicle.estimate()
        o = self.scenario.odometry
        p, q, w = est.p_ned_m, est.q_wxyz, est.w_frd_radps
        v_frd = q_rotate_inv(q, est.v_ned_mps)  # MAVLink: twist in child_frame_id (body FRD)
        var_p = max(o.pos_std_m, 1e-3) ** 2
        var_a = max(math.radians(o.att_std_deg), 1e-4) ** 2
        var_v = max(o.vel_std_mps, 1e-3) ** 2
        var_w = max(math.radians(o.rate_std_dps), 1e-4) ** 2
        pose_cov = [0.0] * 21
        vel_cov = [0.0] * 21
        for k, idx in enumerate((0, 6, 11, 15, 18, 20)):  # diagonal of the upper triangle, row-major
            pose_cov[idx] = var_p if k < 3 else var_a
            vel_cov[idx] = var_v if k < 3 else var_w
        return mavlink.MAVLink_odometry_message(
            self.t_us,
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_BODY_FRD,
            p[0],
            p[1],
            p[2],
            [q[0], q[1], q[2], q[3]],
            v_frd[0],
            v_frd[1],
            v_frd[2],
            w[0],
            w[1],
            w[2],
            pose_cov,
            vel_cov,
            est.reset_counter & 0xFF,
            mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            100,
        )

    def _msg_highres_imu(self) -> MAVLinkMessage:
        imu = self.vehicle.imu()
        a, g = imu.accel_frd_mps2, imu.gyro_frd_radps
        m = self.vehicle.mag_frd_gauss()
        alt_m = self.scenario.home.alt_amsl_m - self.vehicle.pz
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588  # standard atmosphere
        return mavlink.MAVLink_highres_imu_message(
            self.t_us,
            a[0],
            a[1],
            a[2],
            g[0],
            g[1],
            g[2],
            m[0],
            m[1],
            m[2],
            pressure_hpa,
            0.0,
            alt_m,
            25.0,
            0x1FFF,
        )

    def _motor_pwm(self) -> int:
        if not self.armed:
            return 900  # PX4's disarmed PWM
        v = self.vehicle
        thrust = math.sqrt(v.fx * v.fx + v.fy * v.fy + v.fz * v.fz)
        return int(1000 + 1000 * min(1.0, thrust / (2.0 * G_MPS2)))  # hover ~1500 us

    def _outputs_us(self) -> list[int]:
        out = [0] * 16
        motor = self._motor_pwm()
        for i in range(6):
            out[i] = motor
        # The servo channel wins if the scenario puts it on a motor channel.
        out[self.scenario.servo.instance - 1] = round(
            servo_pwm_from_angle_us(self.scenario.servo, self.servo.angle_rad)
        )
        return out

    def _msg_servo_output_raw(self) -> MAVLinkMessage:
        o = self._outputs_us()
        return mavlink.MAVLink_servo_output_raw_message(self.t_us & 0xFFFFFFFF, 0, *o)

    def _msg_actuator_output_status(self) -> MAVLinkMessage:
        o = self._outputs_us()
        active = sum(1 << i for i, x in enumerate(o) if x)
        return mavlink.MAVLink_actuator_output_status_message(
            self.t_us, active, [float(x) for x in o] + [0.0] * 16
        )

    def _msg_ee_force(self) -> MAVLinkMessage | None:
        if self.contact is None:
            return None
        return mavlink.MAVLink_named_value_float_message(
            self._time_boot_ms(), b"EE_FORCE", float(self.contact.measured_force_n)
        )

    def _msg_vfr_hud(self) -> MAVLinkMessage:
        est = self.vehicle.estimate()
        v = est.v_ned_mps
        hdg = round(math.degrees(q_yaw(est.q_wxyz))) % 360
        throttle = max(0, min(100, (self._motor_pwm() - 1000) // 10)) if self.armed else 0
        speed = math.hypot(v[0], v[1])
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, hdg, throttle, self.scenario.home.alt_amsl_m - est.p_ned_m[2], -v[2]
        )

    def _msg_position_target_local_ned(self) -> MAVLinkMessage | None:
        if not (self.armed and self.ekf_ready):
            return None
        mask = 0
        p, v, a = self._ctrl_p, self._ctrl_v, self._ctrl_a
        for i in range(3):
            if not _fin(p[i]):
                mask |= POS_IGNORE[i]
            if not _fin(v[i]):
                mask |= VEL_IGNORE[i]
        mask |= mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        return mavlink.MAVLink_position_target_local_ned_message(
            self._time_boot_ms(),
            mavlink.MAV_FRAME_LOCAL_NED,
            mask,
            p[0],
            p[1],
            p[2],
            v[0],
            v[1],
            v[2],
            a[0],
            a[1],
            a[2],
            self._ctrl_yaw_rad,
            0.0,
        )

    def _msg_autopilot_version(self) -> MAVLinkMessage:
        uid = 0x5F1D_0000_0000_0000 | (self.system_id << 8) | self.component_id
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, PX4_FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid
        )
