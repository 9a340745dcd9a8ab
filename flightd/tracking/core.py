"""Target estimator core (thesis 3.1.3, pure): 3D detections + odometry in, one consistent estimate
per target out, at the odometry rate.

No asyncio, no clock, no sockets: every time is a message timestamp (`Odometry.t_s`,
`Detections3D.t_s`, the `t_s` handed to `predict`). The async task around it only moves messages.

Inputs: `on_odometry(Odometry)` at ~200 Hz, `on_detections(Detections3D, T_body_cam)` at ~10 Hz.
Outputs: `predict(t_s) -> TrackEstimate` of the selected target, `tracks(t_s)` (all of them),
`status() -> TrackerStatus` (counters, state, selection).

Frames (flightd.msgs): world = local NED, body = FRD, cam = OpenCV optical (x right, y down,
z forward). `T_body_cam` maps camera points into the body, p_body = R_body_cam p_cam + t_body_cam.
The odometry quaternion rotates body vectors into the world: p_world = R(q) p_body + p_world_body.

Alignment. A detection is converted to the world with the pose *at its own capture time*,
interpolated in a short pose history (position and velocity linearly, attitude by slerp), never
with the latest pose: a 100 ms old detection seen while turning at 1 rad/s would otherwise land
10 cm per metre of range off.

Prediction (extrapolation between detections). Each track is a point held fixed in the tracker's
world frame, p_W; at any time t the body-frame estimate is
    p_body(t) = R(q(t))^T (p_W - p_world_body(t))                                     (1)
and its time derivative is exactly the thesis's rigid-body formula (3.1):
    dp_body/dt = -v_body - w x p_body,  v_body = R^T v_world                        (2)
So holding the target fixed in a world frame *is* integrating (3.1), without integration error
and without propagating every history point. The two `prediction` modes differ only in which
world frame that is:
- `world_fixed` (default): the autopilot's NED pose as reported. With an EKF that fuses position
  (GPS, motion capture, VIO) p and q are drift-bounded, while integrating v and w accumulates their
  biases; stored detections stay static in this frame, so the history needs no propagation.
  An odometry `reset_counter` change (EKF position jump) drops every track: the frame moved.
- `rigid_body`: a frame dead-reckoned from body velocity and rates only, R' = R [w]x,
  p' = R v_body, started at the first reported pose; a point fixed in it obeys (2) in the body
  exactly (to the integration step). For when only body velocities / rates are trusted: it rides
  through position resets and jumps; it drifts, which the confirm timeout bounds (thesis: 1-2 s).

Initialisation (thesis A.4). Unassigned detections of the last `init_window_s` are kept in the world
frame; the densest one by Gaussian KDE, density(x_i) = sum_j exp(-|x_i - x_j|^2 / (2 h^2)), is
refined by mean shift to the density mode, x <- sum_j K(x - x_j) x_j / sum_j K(x - x_j); the points
within h of it form the cluster. A cluster of at least `init_min_points` starts a tentative
track; repeated for several targets.

Gating (thesis 3.1.3 and its outlook). Per track and detection, a normalised distance g <= 1 passes:
    fixed:        g = |z - x| / r0
    proportional: g = |z - x| / max(r0, k d)           d: camera-to-estimate range
    mahalanobis:  g = sqrt((z - x)^T S^-1 (z - x)) / n_sigma,  S = P + R(d)
Each track takes the closest passing detection (the thesis's naive choice), greedily by g over all
tracks so that no detection confirms two tracks.

Measurement noise grows with range: sigma(d) = sigma0 + sigma_per_m d, R = sigma^2 I (world), the
thesis's finding (4.2) that the error is proportional to the distance.

Updates (`update`), over the last `history_n` confirming detections h_i (world frame):
- replace:     x = z (thesis default; diverges with outliers: one accepted outlier moves the gate
               to it, the next outlier near it is accepted, and the estimate random-walks away)
- average:     x = mean(h_i),                         P = R / n
- kde_average: x = sum w_i h_i / sum w_i, w_i = sum_j K(h_i - h_j),  P = R sum w^2 / (sum w)^2
- kalman:      static target, filterpy KalmanFilter: F = I, Q = q dt I (random walk: odometry
               drift), H = I, R = sigma(d)^2 I.

Reset. A track is dropped when no detection confirms it for `confirm_timeout_s`, when its
estimate stays outside the camera's field of view for `fov_timeout_s`; all tracks are dropped when
odometry is older than `odometry_timeout_s` (or has a gap that long) or, in `world_fixed`, resets.

Selection. Tracks carry stable ids (1, 2, ...). The followed target is the operator's choice
(`select(track_id)`) while that track lives, else the first confirmed live track. The estimate's
state goes NEVER_SEEN -> FOUND -> RECENTLY_LOST (ArduPilot precland's TargetState).

Bad data never raises: invalid or non-finite points, unusable T_body_cam, implausible odometry
and detections without a pose are ignored and counted in `status()`. Bad configuration raises
ConfigError at construction, with the allowed range and the value.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

from flightd.geometry import q_conj, q_from_rotvec, q_mul, q_normalized, q_rotate, q_to_rotvec
from flightd.msgs import Detections3D, Odometry, Quat, Vec3
from flightd.perception.extrinsics import rot_from_quat
from flightd.schema import ConfigError, check_fields, param

FloatArray = NDArray[np.float64]

NAN3: Vec3 = (math.nan, math.nan, math.nan)

# KDE initialisation is O(M^2) in the candidates; 512 points keep it near 1 ms and cover 1.5 s of a
# blob detector with ~8.5 outliers per true detection at 10 Hz (~140 points). Oldest dropped first.
MAX_CANDIDATES = 512
# Samples of the pose history, whatever pose_history_s says: 10 s at 400 Hz bounds memory.
MAX_POSE_SAMPLES = 4096
# Mean-shift refinement of the densest sample: stop after this many steps or a smaller move.
MEAN_SHIFT_STEPS = 20
MEAN_SHIFT_TOL_M = 1e-5
# The cluster of an initialisation: points within this many bandwidths of the density mode (the
# bandwidth is the expected spread of one target, thesis A.4; wider clusters collect outliers).
CLUSTER_RADIUS_BANDWIDTHS = 1.0
# T_body_cam is accepted when R^T R is this close to I (a rigid transform, not a scaled one).
ROTATION_TOL = 1e-3
# Plausibility bounds: no depth sensor on this vehicle sees farther, no odometry is larger; values
# beyond them are garbage (and would overflow the squared distances of the KDE).
MAX_POINT_RANGE_M = 100.0
MAX_ODOMETRY_ABS = 1e6


# --- configuration ----------------------------------------------------------------------------------

GATES = ("fixed", "proportional", "mahalanobis")
UPDATES = ("replace", "average", "kde_average", "kalman")
PREDICTIONS = ("world_fixed", "rigid_body")


@dataclass(frozen=True)
class TrackerConfig:
    """Target estimator parameters (profile section `tracking`)."""

    init_window_s: float = param(
        1.5, "s", 0.1, 10.0, "detections collected before the KDE initialisation (thesis: 1-2 s)"
    )
    init_min_points: int = param(
        5, "", 2, 500, "a KDE cluster needs this many detections to start a track (outliers rarely repeat)"
    )
    kde_bandwidth_m: float = param(
        0.1,
        "m",
        0.005,
        2.0,
        "Gaussian KDE bandwidth: the expected spread of one target's detections (thesis A.4)",
    )
    gate: str = param(
        "proportional",
        doc="outlier gate: fixed radius (thesis), radius proportional to range (its outlook), or Mahalanobis",
        choices=GATES,
    )
    gate_radius_m: float = param(
        0.10, "m", 0.005, 5.0, "fixed gate radius, and the smallest proportional one (thesis: 10 cm)"
    )
    gate_per_m: float = param(
        0.05, "m/m", 0.0, 1.0, "proportional gate: radius per metre of camera-to-target range"
    )
    mahalanobis_sigma: float = param(
        3.0, "sigma", 0.5, 20.0, "Mahalanobis gate: accepted distance in standard deviations"
    )
    update: str = param(
        "kde_average",
        doc="estimate update: replace (thesis default, diverges with outliers), average / KDE-weighted "
        "average of the last history_n (thesis), or a Kalman filter",
        choices=UPDATES,
    )
    history_n: int = param(
        10, "", 1, 200, "confirming detections kept per track for average / kde_average (thesis: ~10)"
    )
    kf_process_noise_m2ps: float = param(
        1e-3,
        "m^2/s",
        0.0,
        10.0,
        "Kalman random-walk density of the static target: absorbs odometry drift and alignment error "
        "(1e-3 beat 1e-4 in tools/evaluate_tracker.py with 1 cm/sqrt(s) drift)",
    )
    meas_sigma_m: float = param(
        0.01, "m", 1e-4, 2.0, "detection noise at zero range (thesis 4.2: ~1 cm close up)"
    )
    meas_sigma_per_m: float = param(
        0.03, "m/m", 0.0, 1.0, "detection noise growth per metre of range (thesis 4.2: proportional)"
    )
    prediction: str = param(
        "world_fixed",
        doc="world_fixed: target static in the reported NED pose; rigid_body: in a frame dead-reckoned "
        "from body velocity and rates (thesis eq. 3.1)",
        choices=PREDICTIONS,
    )
    confirm_timeout_s: float = param(
        1.5, "s", 0.05, 60.0, "a track without a confirming detection for this long is dropped (drift)"
    )
    odometry_timeout_s: float = param(
        0.1, "s", 0.005, 5.0, "odometry older than this (or a gap this long) drops every track"
    )
    fov_timeout_s: float = param(
        0.5, "s", 0.0, 60.0, "a track whose estimate is outside the camera view this long is dropped"
    )
    fov_h_deg: float = param(100.0, "deg", 1.0, 179.0, "camera horizontal field of view (full angle)")
    fov_v_deg: float = param(80.0, "deg", 1.0, 179.0, "camera vertical field of view (full angle)")
    max_tracks: int = param(4, "", 1, 64, "tracks kept at once (targets and repeating distractors)")
    new_track_min_hits: int = param(
        8, "", 1, 10000, "detections (cluster + confirming) before a track counts as confirmed"
    )
    pose_history_s: float = param(
        1.0, "s", 0.05, 10.0, "odometry kept to align late detections; older detections are dropped"
    )
    selection: str = param(
        "first_confirmed",
        doc="which confirmed track to follow without an operator choice: the first confirmed, or the "
        "one nearest the aim direction (with aim_hysteresis_rad): what the vehicle is pointed at",
        choices=("first_confirmed", "nearest_aim"),
    )
    aim_cam: tuple[float, float, float] = param(
        (0.0, 0.0, 1.0), "", -1.0, 1.0, "nearest_aim: aim direction in the camera frame (e.g. the tip's ray)"
    )
    aim_max_rad: float = param(
        3.2, "rad", 0.0, 3.2, "nearest_aim: tracks farther than this from the aim are not followed"
    )
    reacquire_radius_m: float = param(
        0.05, "m", 0.001, 1.0, "a chosen track that was dropped is taken up again by a new one this close"
    )
    aim_hysteresis_rad: float = param(
        0.05, "rad", 0.0, 3.2, "nearest_aim: another track must be this much nearer the aim to take over"
    )

    def validate(self) -> None:
        """Field ranges and choices (as the profile loader checks them), then the cross checks."""
        check_fields(self, "tracking")
        if self.pose_history_s < self.odometry_timeout_s:
            raise ConfigError(
                f"tracking.pose_history_s ({self.pose_history_s}) must be at least "
                f"odometry_timeout_s ({self.odometry_timeout_s})"
            )


# --- outputs ----------------------------------------------------------------------------------------


class TargetState(enum.StrEnum):
    NEVER_SEEN = "never_seen"  # no target confirmed since start (or operator reset)
    FOUND = "found"  # the selected track is confirmed and alive
    RECENTLY_LOST = "recently_lost"  # there was one; it was dropped and no other is confirmed


class ResetReason(enum.StrEnum):
    CONFIRM_TIMEOUT = "confirm_timeout"
    LEFT_FOV = "left_fov"
    ODOMETRY_STALE = "odometry_stale"
    ODOMETRY_RESET = "odometry_reset"
    OPERATOR = "operator"


@dataclass(frozen=True, slots=True)
class TrackEstimate:
    """One target at time `t_s`. With `valid` False every vector is NaN and track_id is -1."""

    t_s: float
    track_id: int
    valid: bool
    state: TargetState
    confirmed: bool
    selected: bool
    p_world_ned_m: Vec3  # the tracker's world frame (dead-reckoned in `rigid_body` mode)
    p_body_frd_m: Vec3
    p_cam_m: Vec3  # camera optical frame, with the last T_body_cam received
    v_body_frd_mps: Vec3  # apparent target velocity in the body, -v_body - w x p_body (eq. 3.1)
    var_world_m2: Vec3  # diagonal of the estimate's covariance, world axes
    distance_m: float  # camera-to-target range
    in_fov: bool
    hits: int
    last_hit_t_s: float


@dataclass(frozen=True, slots=True)
class TrackerStatus:
    """Counters and selection, for `status()` and the operator (every drop is counted)."""

    t_s: float
    state: TargetState
    selected_id: int  # -1: none
    operator_selected: bool
    tracks: int
    confirmed_tracks: int
    candidates: int
    frames: int
    rejected_frames: int  # unusable T_body_cam or timestamp
    points: int
    invalid_points: int  # valid flag False, or not in front of the camera
    nonfinite_points: int
    no_pose_points: int  # no odometry at the capture time
    confirming_points: int
    extra_points: int  # inside a gate, but another detection was closer
    candidate_points: int
    dropped_candidates: int
    odometry_samples: int
    odometry_rejected: int  # non-finite, zero quaternion or out of order
    resets: tuple[tuple[str, int], ...]  # (ResetReason, count)
    last_reset_reason: str


# --- pure helpers -----------------------------------------------------------------------------------


def rigid_body_velocity_frd(
    p_body_frd_m: ArrayLike, v_body_frd_mps: ArrayLike, w_frd_radps: ArrayLike
) -> FloatArray:
    """Apparent velocity of a world-fixed point in the body frame, thesis (3.1): v_P = -v_D - w x r."""
    p = np.asarray(p_body_frd_m, dtype=np.float64)
    return -np.asarray(v_body_frd_mps, dtype=np.float64) - np.cross(
        np.asarray(w_frd_radps, dtype=np.float64), p
    )


def kde_density(points_m: ArrayLike, bandwidth_m: float) -> FloatArray:
    """Unnormalised Gaussian KDE at each point: sum_j exp(-|x_i - x_j|^2 / (2 h^2))."""
    x = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    d2 = np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    return np.exp(-0.5 * d2 / (bandwidth_m * bandwidth_m)).sum(axis=1)


def kde_mode(points_m: ArrayLike, bandwidth_m: float) -> FloatArray:
    """The densest point (KDE), refined by mean shift to the mode of the density; (3,) or NaN."""
    x = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(x) == 0:
        return np.full(3, np.nan)
    m = x[int(np.argmax(kde_density(x, bandwidth_m)))]
    # The densest sample carries one detection's noise; mean shift moves it to the density peak.
    for _ in range(MEAN_SHIFT_STEPS):
        k = np.exp(-0.5 * np.sum((x - m) ** 2, axis=1) / (bandwidth_m * bandwidth_m))
        m_next = k @ x / k.sum()
        moved = float(np.linalg.norm(m_next - m))
        m = m_next
        if moved < MEAN_SHIFT_TOL_M:
            break
    return m


def _finite(v: tuple[float, ...], n: int, bound: float = math.inf) -> bool:
    """n real numbers, each finite and of magnitude at most `bound`."""
    return len(v) == n and all(isinstance(c, int | float) and math.isfinite(c) and abs(c) <= bound for c in v)


def _slerp(q0: Quat, q1: Quat, s: float) -> Quat:
    # q = q0 exp(s log(q0^-1 q1)), shortest path
    r = q_to_rotvec(q_mul(q_conj(q0), q1))
    return q_normalized(q_mul(q0, q_from_rotvec(s * r[0], s * r[1], s * r[2])))


def _vec3(a: ArrayLike) -> Vec3:
    a = np.asarray(a, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]))


# --- pose history -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Pose:
    """Body pose in the tracker's world frame, with the velocity and rates to extrapolate it."""

    t_s: float
    p_world_m: Vec3
    q_world_body: Quat
    v_world_mps: Vec3
    w_frd_radps: Vec3


class _PoseHistory:
    """Poses by time; `at(t)` interpolates inside and extrapolates up to `max_extrapolation_s` past."""

    def __init__(self, span_s: float, max_extrapolation_s: float) -> None:
        self.span_s = span_s
        self.max_extrapolation_s = max_extrapolation_s
        self.t: list[float] = []
        self.poses: list[_Pose] = []

    def clear(self) -> None:
        self.t.clear()
        self.poses.clear()

    @property
    def last(self) -> _Pose | None:
        return self.poses[-1] if self.poses else None

    def push(self, pose: _Pose) -> None:
        self.t.append(pose.t_s)
        self.poses.append(pose)
        cut = bisect.bisect_left(self.t, pose.t_s - self.span_s)
        cut = max(cut, len(self.t) - MAX_POSE_SAMPLES)
        if cut > 0:
            del self.t[:cut]
            del self.poses[:cut]

    def at(self, t_s: float) -> _Pose | None:
        if not self.poses or not math.isfinite(t_s) or t_s < self.t[0]:
            return None
        last = self.poses[-1]
        if t_s >= last.t_s:
            dt = t_s - last.t_s
            if dt > self.max_extrapolation_s:
                return None
            # first order: p + v dt, q exp(w dt) (w in the body)
            p = tuple(pi + vi * dt for pi, vi in zip(last.p_world_m, last.v_world_mps, strict=True))
            w = last.w_frd_radps
            q = q_normalized(q_mul(last.q_world_body, q_from_rotvec(w[0] * dt, w[1] * dt, w[2] * dt)))
            return _Pose(t_s, p, q, last.v_world_mps, w)  # type: ignore[arg-type]
        i = bisect.bisect_right(self.t, t_s)
        a, b = self.poses[i - 1], self.poses[i]
        s = (t_s - a.t_s) / (b.t_s - a.t_s)

        def lerp(u: Vec3, v: Vec3) -> Vec3:
            return (u[0] + s * (v[0] - u[0]), u[1] + s * (v[1] - u[1]), u[2] + s * (v[2] - u[2]))

        return _Pose(
            t_s,
            lerp(a.p_world_m, b.p_world_m),
            _slerp(a.q_world_body, b.q_world_body, s),
            lerp(a.v_world_mps, b.v_world_mps),
            lerp(a.w_frd_radps, b.w_frd_radps),
        )


# --- tracks and update methods ----------------------------------------------------------------------


class _Track:
    """One target's state in the tracker's world frame (mutable, private)."""

    def __init__(self, track_id: int, t_s: float, p_world_m: FloatArray, P_m2: FloatArray) -> None:
        self.track_id = track_id
        self.born_t_s = t_s
        self.p_world_m = p_world_m
        self.P_m2 = P_m2
        self.hist_p: deque[FloatArray] = deque()
        self.hist_R_m2: deque[float] = deque()  # per-detection isotropic variance sigma(d)^2
        self.hits = 0
        self.last_hit_t_s = t_s
        self.last_update_t_s = t_s
        self.last_in_fov_t_s = t_s
        self.confirmed_t_s: float | None = None
        self.kf: KalmanFilter | None = None


# (track, z world m, R variance m^2, dt since the last update s, config) -> None; mutates the track
UpdateFn = Callable[[_Track, FloatArray, float, float, TrackerConfig], None]


def _update_replace(tr: _Track, z: FloatArray, r_m2: float, dt_s: float, cfg: TrackerConfig) -> None:
    tr.p_world_m = z.copy()  # x = z
    tr.P_m2 = r_m2 * np.eye(3)


def _update_average(tr: _Track, z: FloatArray, r_m2: float, dt_s: float, cfg: TrackerConfig) -> None:
    h = np.asarray(tr.hist_p)
    tr.p_world_m = h.mean(axis=0)  # x = mean(h_i)
    tr.P_m2 = float(np.mean(tr.hist_R_m2)) / len(h) * np.eye(3)  # P = R / n


def _update_kde_average(tr: _Track, z: FloatArray, r_m2: float, dt_s: float, cfg: TrackerConfig) -> None:
    h = np.asarray(tr.hist_p)
    w = kde_density(h, cfg.kde_bandwidth_m)
    tr.p_world_m = w @ h / w.sum()  # x = sum w_i h_i / sum w_i
    # P = R sum w^2 / (sum w)^2: the variance of a weighted mean of equal-variance points
    tr.P_m2 = float(np.mean(tr.hist_R_m2)) * float(w @ w) / float(w.sum()) ** 2 * np.eye(3)


def _update_kalman(tr: _Track, z: FloatArray, r_m2: float, dt_s: float, cfg: TrackerConfig) -> None:
    kf = tr.kf
    if kf is None:  # every track is born with one in this mode; a bare track gets one here
        kf = tr.kf = _new_kf(tr.p_world_m, tr.P_m2)
    kf.predict(Q=cfg.kf_process_noise_m2ps * max(dt_s, 0.0) * np.eye(3))  # x = F x, P = F P F^T + Q
    kf.update(z.reshape(3, 1), R=r_m2 * np.eye(3))  # y = z - H x, K = P H^T S^-1, x += K y
    tr.p_world_m = np.asarray(kf.x, dtype=np.float64).reshape(3).copy()
    tr.P_m2 = np.asarray(kf.P, dtype=np.float64).copy()


def _new_kf(p_world_m: FloatArray, P_m2: FloatArray) -> KalmanFilter:
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.x = p_world_m.reshape(3, 1).copy()
    kf.P = P_m2.copy()
    kf.F = np.eye(3)  # the target is static in the world frame
    kf.H = np.eye(3)
    return kf


UPDATE_METHODS: dict[str, UpdateFn] = {
    "replace": _update_replace,
    "average": _update_average,
    "kde_average": _update_kde_average,
    "kalman": _update_kalman,
}


# --- the tracker ------------------------------------------------------------------------------------


class TargetTracker:
    """Targets from 3D detections and odometry; see the module docstring for frames and equations."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        cfg = config or TrackerConfig()
        cfg.validate()
        self.cfg = cfg
        self._update = UPDATE_METHODS[cfg.update]
        self._poses = _PoseHistory(cfg.pose_history_s, cfg.odometry_timeout_s)
        self._dead_reckoned = cfg.prediction == "rigid_body"
        self._last_odom: Odometry | None = None
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1
        self._operator_id: int | None = None
        self._lock_p_world: FloatArray | None = None  # where a dropped chosen track was (re-acquire)
        self._auto_id: int | None = None  # nearest_aim's sticky choice
        self._ever_found = False
        self._cand_t: deque[float] = deque()
        self._cand_p: deque[FloatArray] = deque()
        self._cand_since_t_s: float | None = None
        self._T_cam_body: FloatArray | None = None
        self._tan_half_h = math.tan(math.radians(cfg.fov_h_deg) / 2.0)
        self._tan_half_v = math.tan(math.radians(cfg.fov_v_deg) / 2.0)
        self._t_s = -math.inf
        self._n: dict[str, int] = dict.fromkeys(
            (
                "frames",
                "rejected_frames",
                "points",
                "invalid_points",
                "nonfinite_points",
                "no_pose_points",
                "confirming_points",
                "extra_points",
                "candidate_points",
                "dropped_candidates",
                "odometry_samples",
                "odometry_rejected",
            ),
            0,
        )
        self._resets: dict[str, int] = {r.value: 0 for r in ResetReason}
        self._last_reset_reason = ""

    # --- inputs ------------------------------------------------------------------------------------

    def on_odometry(self, odom: Odometry) -> bool:
        """Add one odometry sample; False (counted) when it is implausible or out of order."""
        try:
            big = MAX_ODOMETRY_ABS
            ok = (
                _finite((odom.t_s,), 1)
                and _finite(odom.p_ned_m, 3, big)
                and _finite(odom.v_ned_mps, 3, big)
                and _finite(odom.q_wxyz, 4, big)
                and _finite(odom.w_frd_radps, 3, big)
                and math.fsum(c * c for c in odom.q_wxyz) > 1e-6
            )
        except (TypeError, ValueError):  # a field that is no sequence of numbers: same as non-finite
            ok = False
        last = self._last_odom
        if not ok or (last is not None and odom.t_s <= last.t_s):
            self._n["odometry_rejected"] += 1
            return False
        self._n["odometry_samples"] += 1
        self._t_s = max(self._t_s, odom.t_s)
        q = q_normalized(odom.q_wxyz)
        if last is not None and odom.t_s - last.t_s > self.cfg.odometry_timeout_s:
            # A gap: the last pose cannot be trusted to join the next (and dead reckoning restarts).
            self._drop_all(ResetReason.ODOMETRY_STALE)
            self._poses.clear()
        elif last is not None and odom.reset_counter != last.reset_counter and not self._dead_reckoned:
            # The EKF moved its frame; world-fixed points and the pose history moved with it.
            self._drop_all(ResetReason.ODOMETRY_RESET)
            self._poses.clear()
        self._last_odom = odom
        prev = self._poses.last
        if not self._dead_reckoned:
            self._poses.push(_Pose(odom.t_s, odom.p_ned_m, q, odom.v_ned_mps, odom.w_frd_radps))
            return True
        v_body = q_rotate(q_conj(q), odom.v_ned_mps)
        if prev is None:
            # The dead-reckoned frame starts at the reported pose, so both modes agree at start.
            v_w = q_rotate(q, v_body)
            self._poses.push(_Pose(odom.t_s, odom.p_ned_m, q, v_w, odom.w_frd_radps))
            return True
        assert last is not None  # prev exists only after an accepted sample
        dt = odom.t_s - prev.t_s
        # Trapezoid in the body: w_avg, v_avg; R' = R exp(w_avg dt), p' = p + R(mid) v_avg dt.
        v_body_prev = q_rotate(q_conj(q_normalized(last.q_wxyz)), last.v_ned_mps)
        w_avg = tuple(0.5 * (a + b) for a, b in zip(prev.w_frd_radps, odom.w_frd_radps, strict=True))
        v_avg = tuple(0.5 * (a + b) for a, b in zip(v_body_prev, v_body, strict=True))
        q_mid = q_mul(prev.q_world_body, q_from_rotvec(*(0.5 * dt * c for c in w_avg)))
        q_new = q_normalized(q_mul(prev.q_world_body, q_from_rotvec(*(dt * c for c in w_avg))))
        dp = q_rotate(q_mid, v_avg)  # type: ignore[arg-type]
        p_new = tuple(p + dt * d for p, d in zip(prev.p_world_m, dp, strict=True))
        v_w = q_rotate(q_new, v_body)
        self._poses.push(_Pose(odom.t_s, p_new, q_new, v_w, odom.w_frd_radps))  # type: ignore[arg-type]
        return True

    def on_detections(self, dets: Detections3D, T_body_cam: ArrayLike) -> int:
        """Gate, update and initialise with one frame of detections; returns how many confirmed a track."""
        n = self._n
        n["frames"] += 1
        try:
            T = np.asarray(T_body_cam, dtype=np.float64)
            t_c = float(dets.t_s)
            points = tuple(dets.points)
        except (TypeError, ValueError):
            n["rejected_frames"] += 1
            return 0
        if not _rigid(T) or not math.isfinite(t_c):
            n["rejected_frames"] += 1
            return 0
        self._T_cam_body = _inv_rigid(T)
        p_cam = self._usable_points(points)
        if len(p_cam) == 0:
            self._housekeep(t_c)
            return 0
        pose = self._poses.at(t_c)
        if pose is None:
            n["no_pose_points"] += len(p_cam)
            return 0
        self._t_s = max(self._t_s, t_c)
        R_wb = rot_from_quat(pose.q_world_body)
        p_w = (p_cam @ T[:3, :3].T + T[:3, 3]) @ R_wb.T + np.asarray(pose.p_world_m)
        range_m = np.linalg.norm(p_cam, axis=1)
        confirmed_before = n["confirming_points"]
        in_gate = self._associate(t_c, pose, R_wb, T, p_w, range_m)
        self._add_candidates(t_c, p_w[~in_gate])
        self._initialise(t_c, pose, R_wb, T)
        self._housekeep(t_c, pose)
        return n["confirming_points"] - confirmed_before

    def predict(self, t_s: float) -> TrackEstimate:
        """The selected target at `t_s` (odometry rate); checks the timeouts first."""
        if not math.isfinite(t_s):
            return self._invalid(t_s)
        self._t_s = max(self._t_s, t_s)
        pose = self._poses.at(t_s)
        self._housekeep(t_s, pose)
        tr = self._selected()
        if tr is None or pose is None:
            return self._invalid(t_s)
        return self._estimate(tr, t_s, pose)

    # --- operator ----------------------------------------------------------------------------------

    def select(self, track_id: int | None) -> bool:
        """Follow `track_id` (None: back to the automatic selection); False if unknown. If the chosen
        track is dropped, a new track within reacquire_radius_m of where it was is taken up again;
        until then nothing else is followed (the mission's target-lost timeout decides)."""
        if track_id is None:
            self._operator_id = None
            self._lock_p_world = None
            return True
        if track_id not in self._tracks:
            return False
        self._operator_id = track_id
        return True

    def reset(self) -> None:
        """Operator reset: forget every track and candidate; the state goes back to NEVER_SEEN."""
        self._drop_all(ResetReason.OPERATOR)
        self._ever_found = False

    # --- queries -----------------------------------------------------------------------------------

    def tracks(self, t_s: float | None = None) -> tuple[TrackEstimate, ...]:
        """Every live track predicted at `t_s` (default: the latest time seen), by id; no side effects."""
        t = self._t_s if t_s is None else t_s
        pose = self._poses.at(t)
        if pose is None:
            return ()
        return tuple(self._estimate(tr, t, pose) for _, tr in sorted(self._tracks.items()))

    def status(self) -> TrackerStatus:
        sel = self._selected()
        return TrackerStatus(
            t_s=self._t_s,
            state=self._state(sel),
            selected_id=sel.track_id if sel is not None else -1,
            operator_selected=self._operator_id is not None and self._operator_id in self._tracks,
            tracks=len(self._tracks),
            confirmed_tracks=sum(1 for tr in self._tracks.values() if tr.confirmed_t_s is not None),
            candidates=len(self._cand_p),
            resets=tuple(sorted(self._resets.items())),
            last_reset_reason=self._last_reset_reason,
            **self._n,
        )

    # --- internals: detections ---------------------------------------------------------------------

    def _usable_points(self, points: tuple[Any, ...]) -> FloatArray:
        n = self._n
        n["points"] += len(points)
        out: list[Vec3] = []
        for tp in points:  # a handful per frame
            try:
                p = tuple(float(c) for c in tp.p_cam_m)
                valid = bool(tp.valid)
            except (TypeError, ValueError, AttributeError):
                n["nonfinite_points"] += 1
                continue
            if not _finite(p, 3):
                n["nonfinite_points" if valid else "invalid_points"] += 1
                continue
            if not valid or p[2] <= 0.0 or math.hypot(*p) > MAX_POINT_RANGE_M:  # no depth, behind, garbage
                n["invalid_points"] += 1
                continue
            out.append(p)  # type: ignore[arg-type]
        return np.asarray(out, dtype=np.float64).reshape(-1, 3)

    def _track_in_cam(self, tr: _Track, pose: _Pose, R_wb: FloatArray, T_body_cam: FloatArray) -> FloatArray:
        p_body = R_wb.T @ (tr.p_world_m - np.asarray(pose.p_world_m))
        return T_body_cam[:3, :3].T @ (p_body - T_body_cam[:3, 3])

    def _sigma_m(self, range_m: float | FloatArray) -> Any:
        return self.cfg.meas_sigma_m + self.cfg.meas_sigma_per_m * range_m  # sigma(d) = s0 + k d

    def _associate(
        self, t_c: float, pose: _Pose, R_wb: FloatArray, T: FloatArray, p_w: FloatArray, range_m: FloatArray
    ) -> NDArray[np.bool_]:
        """Gate every detection against every track, give each track its closest; True = in some gate."""
        cfg = self.cfg
        in_gate = np.zeros(len(p_w), dtype=bool)
        ids = sorted(self._tracks)
        if not ids:
            return in_gate
        g = np.full((len(ids), len(p_w)), np.inf)
        for k, tid in enumerate(ids):
            tr = self._tracks[tid]
            e = p_w - tr.p_world_m
            d_track_m = float(np.linalg.norm(self._track_in_cam(tr, pose, R_wb, T)))
            if cfg.gate == "fixed":
                g[k] = np.linalg.norm(e, axis=1) / cfg.gate_radius_m
            elif cfg.gate == "proportional":
                g[k] = np.linalg.norm(e, axis=1) / max(cfg.gate_radius_m, cfg.gate_per_m * d_track_m)
            else:
                S = self._P_at(tr, t_c) + self._sigma_m(d_track_m) ** 2 * np.eye(3)  # S = P + R
                m2 = np.einsum("ij,jk,ik->i", e, np.linalg.inv(S), e)  # e^T S^-1 e
                g[k] = np.sqrt(np.maximum(m2, 0.0)) / cfg.mahalanobis_sigma
        passed = g <= 1.0
        in_gate = np.asarray(passed.any(axis=0), dtype=bool)
        # Greedy global nearest: the smallest normalised distance first, one detection per track.
        taken_track: set[int] = set()
        taken_det: set[int] = set()
        order = np.argsort(g, axis=None)
        for flat in order:
            k, j = divmod(int(flat), len(p_w))
            if not passed[k, j]:
                break
            if k in taken_track or j in taken_det:
                continue
            taken_track.add(k)
            taken_det.add(j)
            self._confirm(self._tracks[ids[k]], t_c, p_w[j], float(self._sigma_m(range_m[j])) ** 2)
        self._n["confirming_points"] += len(taken_det)
        self._n["extra_points"] += int(in_gate.sum()) - len(taken_det)
        return in_gate

    def _confirm(self, tr: _Track, t_c: float, z: FloatArray, r_m2: float) -> None:
        cfg = self.cfg
        tr.hist_p.append(z.copy())
        tr.hist_R_m2.append(r_m2)
        while len(tr.hist_p) > cfg.history_n:
            tr.hist_p.popleft()
            tr.hist_R_m2.popleft()
        self._update(tr, z, r_m2, t_c - tr.last_update_t_s, cfg)
        tr.last_update_t_s = max(tr.last_update_t_s, t_c)
        tr.last_hit_t_s = max(tr.last_hit_t_s, t_c)
        tr.hits += 1
        if tr.confirmed_t_s is None and tr.hits >= cfg.new_track_min_hits:
            tr.confirmed_t_s = t_c
            self._ever_found = True

    def _add_candidates(self, t_c: float, p_w: FloatArray) -> None:
        cfg = self.cfg
        for p in p_w:
            self._cand_t.append(t_c)
            self._cand_p.append(p)
        self._n["candidate_points"] += len(p_w)
        if len(p_w) and self._cand_since_t_s is None:
            self._cand_since_t_s = t_c
        newest = max(self._cand_t, default=t_c)
        # Late frames can arrive out of order: prune by capture time against the newest.
        keep = [i for i, t in enumerate(self._cand_t) if t >= newest - cfg.init_window_s]
        if len(keep) != len(self._cand_t):
            self._cand_t = deque(self._cand_t[i] for i in keep)
            self._cand_p = deque(self._cand_p[i] for i in keep)
        while len(self._cand_p) > MAX_CANDIDATES:
            self._cand_t.popleft()
            self._cand_p.popleft()
            self._n["dropped_candidates"] += 1

    def _initialise(self, t_c: float, pose: _Pose, R_wb: FloatArray, T: FloatArray) -> None:
        """KDE over the candidate window: each dense enough cluster starts a tentative track."""
        cfg = self.cfg
        since = self._cand_since_t_s
        if since is None or t_c - since < cfg.init_window_s:
            return  # the window is not full yet: a lone early cluster might be an outlier pair
        h = cfg.kde_bandwidth_m
        while len(self._tracks) < cfg.max_tracks and len(self._cand_p) >= cfg.init_min_points:
            x = np.asarray(self._cand_p)
            mode = kde_mode(x, h)
            near = np.linalg.norm(x - mode, axis=1) <= CLUSTER_RADIUS_BANDWIDTHS * h
            if int(near.sum()) < cfg.init_min_points:
                return  # the densest cluster is too thin; so is every other
            t_arr = np.asarray(self._cand_t)
            self._cand_t = deque(t_arr[~near].tolist())
            self._cand_p = deque(x[~near])
            if any(
                np.linalg.norm(tr.p_world_m - mode) <= CLUSTER_RADIUS_BANDWIDTHS * h
                for tr in self._tracks.values()
            ):
                continue  # an existing track's own overflow, not a new target
            self._spawn(t_c, mode, x[near], t_arr[near], pose, R_wb, T)

    def _spawn(
        self,
        t_c: float,
        mode: FloatArray,
        cluster: FloatArray,
        cluster_t: FloatArray,
        pose: _Pose,
        R_wb: FloatArray,
        T: FloatArray,
    ) -> None:
        cfg = self.cfg
        tr = _Track(self._next_id, t_c, mode.copy(), np.eye(3))
        self._next_id += 1
        d_m = float(np.linalg.norm(self._track_in_cam(tr, pose, R_wb, T)))
        r_m2 = float(self._sigma_m(d_m)) ** 2
        order = np.argsort(cluster_t, kind="stable")[-cfg.history_n :]
        for i in order:
            tr.hist_p.append(cluster[i].copy())
            tr.hist_R_m2.append(r_m2)
        tr.P_m2 = r_m2 / len(cluster) * np.eye(3)  # the mode of n points: about R / n
        tr.hits = len(cluster)
        tr.last_hit_t_s = float(cluster_t.max())
        tr.last_update_t_s = tr.last_hit_t_s
        tr.last_in_fov_t_s = t_c
        if tr.hits >= cfg.new_track_min_hits:
            tr.confirmed_t_s = t_c
            self._ever_found = True
        if cfg.update == "kalman":
            tr.kf = _new_kf(tr.p_world_m, tr.P_m2)
        self._tracks[tr.track_id] = tr

    # --- internals: time, reset, outputs -----------------------------------------------------------

    def _housekeep(self, t_s: float, pose: _Pose | None = None) -> None:
        cfg = self.cfg
        last = self._last_odom
        stale = last is None or t_s - last.t_s > cfg.odometry_timeout_s
        if stale and (self._tracks or self._cand_p):
            self._drop_all(ResetReason.ODOMETRY_STALE)
            return
        for tid in list(self._tracks):
            tr = self._tracks[tid]
            if t_s - tr.last_hit_t_s > cfg.confirm_timeout_s:
                self._drop(tid, ResetReason.CONFIRM_TIMEOUT)
                continue
            if pose is None or self._T_cam_body is None:
                continue
            if self._in_fov(self._p_cam(tr, pose)):
                tr.last_in_fov_t_s = max(tr.last_in_fov_t_s, t_s)
            elif t_s - tr.last_in_fov_t_s > cfg.fov_timeout_s:
                self._drop(tid, ResetReason.LEFT_FOV)

    def _drop(self, track_id: int, reason: ResetReason) -> None:
        dropped = self._tracks.pop(track_id)
        self._resets[reason.value] += 1
        self._last_reset_reason = reason.value
        if self._operator_id == track_id:
            # The choice lived with its track; where it was is kept, so a track re-initialised on
            # the same spot is taken up again (a close-range dropout must not switch targets).
            self._operator_id = None
            self._lock_p_world = dropped.p_world_m.copy()

    def _drop_all(self, reason: ResetReason) -> None:
        for tid in list(self._tracks):
            self._drop(tid, reason)
        self._cand_t.clear()
        self._cand_p.clear()
        self._cand_since_t_s = None
        # Everything is forgotten (operator reset, or the odometry's world frame went unusable):
        # a remembered spot to re-acquire means nothing any more.
        self._lock_p_world = None

    def _selected(self) -> _Track | None:
        if self._operator_id is not None and self._operator_id in self._tracks:
            return self._tracks[self._operator_id]
        if self._lock_p_world is not None:
            lock = self._lock_p_world
            near = [
                tr
                for tr in self._tracks.values()
                if tr.confirmed_t_s is not None
                and float(np.linalg.norm(tr.p_world_m - lock)) <= self.cfg.reacquire_radius_m
            ]
            if near:
                tr = min(near, key=lambda t: float(np.linalg.norm(t.p_world_m - lock)))
                self._operator_id, self._lock_p_world = tr.track_id, None
                return tr
            return None  # keep waiting for the chosen target rather than take another
        confirmed = [tr for tr in self._tracks.values() if tr.confirmed_t_s is not None]
        if not confirmed:
            return None
        if self.cfg.selection == "nearest_aim":
            auto = self._tracks.get(self._auto_id) if self._auto_id is not None else None
            if auto is not None and auto.confirmed_t_s is None:
                auto = None
            pose = self._poses.at(self._t_s)
            if pose is not None and self._T_cam_body is not None:
                aim = np.asarray(self.cfg.aim_cam, dtype=np.float64)
                aim = aim / max(float(np.linalg.norm(aim)), 1e-9)

                def off_aim(tr: _Track) -> float:
                    p = self._p_cam(tr, pose)
                    return float(np.arccos(np.clip(p @ aim / max(float(np.linalg.norm(p)), 1e-9), -1.0, 1.0)))

                near = [tr for tr in confirmed if off_aim(tr) <= self.cfg.aim_max_rad]
                if not near:
                    self._auto_id = None
                    return None
                best = min(near, key=lambda tr: (off_aim(tr), tr.track_id))
                if auto is not None and off_aim(auto) > self.cfg.aim_max_rad:
                    auto = None
                # Hysteresis: the current choice keeps the target unless another is clearly nearer.
                if auto is None or off_aim(best) < off_aim(auto) - self.cfg.aim_hysteresis_rad:
                    self._auto_id = best.track_id
                    return best
                return auto
            if auto is not None:
                return auto
        return min(confirmed, key=lambda tr: (tr.confirmed_t_s, tr.track_id))

    def _state(self, sel: _Track | None) -> TargetState:
        if sel is not None and sel.confirmed_t_s is not None:
            return TargetState.FOUND
        return TargetState.RECENTLY_LOST if self._ever_found else TargetState.NEVER_SEEN

    def _P_at(self, tr: _Track, t_s: float) -> FloatArray:
        # Between updates the static-target covariance grows by the random walk: P + q dt I.
        dt = max(t_s - tr.last_update_t_s, 0.0)
        return tr.P_m2 + self.cfg.kf_process_noise_m2ps * dt * np.eye(3)

    def _p_cam(self, tr: _Track, pose: _Pose) -> FloatArray:
        assert self._T_cam_body is not None
        p_body = rot_from_quat(pose.q_world_body).T @ (tr.p_world_m - np.asarray(pose.p_world_m))  # eq. (1)
        return self._T_cam_body[:3, :3] @ p_body + self._T_cam_body[:3, 3]

    def _in_fov(self, p_cam: FloatArray) -> bool:
        x, y, z = (float(c) for c in p_cam)
        return z > 0.0 and abs(x) <= self._tan_half_h * z and abs(y) <= self._tan_half_v * z

    def _estimate(self, tr: _Track, t_s: float, pose: _Pose) -> TrackEstimate:
        R_wb = rot_from_quat(pose.q_world_body)
        p_body = R_wb.T @ (tr.p_world_m - np.asarray(pose.p_world_m))  # eq. (1)
        v_body = R_wb.T @ np.asarray(pose.v_world_mps)
        v_app = rigid_body_velocity_frd(p_body, v_body, pose.w_frd_radps)  # eq. (2)
        if self._T_cam_body is not None:
            p_cam = self._T_cam_body[:3, :3] @ p_body + self._T_cam_body[:3, 3]
            p_cam_t, dist, in_fov = _vec3(p_cam), float(np.linalg.norm(p_cam)), self._in_fov(p_cam)
        else:
            p_cam_t, dist, in_fov = NAN3, math.nan, False
        sel = self._selected()
        return TrackEstimate(
            t_s=t_s,
            track_id=tr.track_id,
            valid=True,
            state=self._state(sel),
            confirmed=tr.confirmed_t_s is not None,
            selected=sel is tr,
            p_world_ned_m=_vec3(tr.p_world_m),
            p_body_frd_m=_vec3(p_body),
            p_cam_m=p_cam_t,
            v_body_frd_mps=_vec3(v_app),
            var_world_m2=_vec3(np.diag(self._P_at(tr, t_s))),
            distance_m=dist,
            in_fov=in_fov,
            hits=tr.hits,
            last_hit_t_s=tr.last_hit_t_s,
        )

    def _invalid(self, t_s: float) -> TrackEstimate:
        return TrackEstimate(
            t_s=t_s,
            track_id=-1,
            valid=False,
            state=self._state(self._selected()),
            confirmed=False,
            selected=False,
            p_world_ned_m=NAN3,
            p_body_frd_m=NAN3,
            p_cam_m=NAN3,
            v_body_frd_mps=NAN3,
            var_world_m2=NAN3,
            distance_m=math.nan,
            in_fov=False,
            hits=0,
            last_hit_t_s=math.nan,
        )


def _inv_rigid(T: FloatArray) -> FloatArray:
    """[R^T, -R^T t; 0, 1]: exact for a rigid transform, no general matrix inverse."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _rigid(T: FloatArray) -> bool:
    """A finite 4x4 rigid transform: orthonormal rotation, last row (0, 0, 0, 1)."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        bool(np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)))
        and bool(np.allclose(R.T @ R, np.eye(3), atol=ROTATION_TOL))
        and float(np.linalg.det(R)) > 0.0
    )
