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
refined by mean shift to the density mode, x <- sum_j K(x - x_j) x_j / sum_j K(x - x_j) (over the
points within 4 h: farther kernels weigh < 4e-4); the points within h of it form the cluster. A
cluster of at least `init_min_points` (counted around the densest point first, then around the
mode) starts a tentative track; repeated for several targets. Each point's density is kept up to
date as points come and go (O(c M) for c of them, never the O(M^2) pass). New points are folded in
with every frame while no track is confirmed (or dense clusters wait: at most MAX_CLUSTERS_PER_FOLD
are examined per call), then every DISCOVERY_PERIOD_S (0.2 s: one fold of several frames costs the
numpy calls of one), and not while max_tracks are live.

Gating (thesis 3.1.3 and its outlook). Per track and detection, a normalised distance g <= 1 passes:
    fixed:        g = |z - x| / r0
    proportional: g = |z - x| / max(r0, k d)           d: camera-to-estimate range
    mahalanobis:  g = sqrt((z - x)^T S^-1 (z - x)) / n_sigma,  S = P + Q dt + R(d)
Every P here is a multiple of I (below), so each gate is a sphere: g = |z - x| / radius.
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
P0 = R / n, Q and R are multiples of I and F = H = I, so P stays one: each track carries a single
variance, and the Kalman filter runs in its exact scalar form (tests check it against filterpy's
KalmanFilter, which costs ~24 us per update here, more than a whole detection batch may).

Reset. A track is dropped when no detection confirms it for `confirm_timeout_s`, when its
estimate stays outside the camera's field of view for `fov_timeout_s`; all tracks are dropped when
odometry is older than `odometry_timeout_s` (or has a gap that long) or, in `world_fixed`, resets.
The timeouts are checked on every call, in O(1) unless one is due; the field of view of the followed
track on every prediction, of the others with every camera frame (with or without detections).

Selection. Tracks carry stable ids (1, 2, ...). The followed target is the operator's choice
(`select(track_id)`) while that track lives; once it is dropped, the confirmed track nearest where it
was (within reacquire_radius_m; none: nothing), decided again as tracks are confirmed, so a look-alike
beside the spot that comes back first does not keep it, until the next select(); else the first confirmed live track (or, with
`nearest_aim`, the one nearest the aim; with `identity`, the one whose detections carry the most
evidence of the target's block round the hole, flightd.tracking.identity, averaged over its hits,
above `identity_min_evidence` after `identity_min_hits`: what it is, not where the camera points).
The choice is made when tracks, choices or (with every
frame) the view change, not per prediction. The estimate's state goes NEVER_SEEN -> FOUND ->
RECENTLY_LOST (ArduPilot precland's TargetState).

Cost (tools/bench.py tracking): the odometry path (on_odometry + predict) is plain float arithmetic
on tuples, no numpy: a numpy call on a 3-vector costs as much as fifty float operations. Detection
batches use floats for the handful of points and tracks, numpy only for the candidates' KDE.

Bad data never raises: invalid or non-finite points, unusable T_body_cam, implausible odometry
and detections without a pose are ignored and counted in `status()`. Bad configuration raises
ConfigError at construction, with the allowed range and the value.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightd.geometry import q_conj, q_from_rotvec, q_mul, q_normalized, q_rotate
from flightd.msgs import Detections3D, Odometry, Quat, Vec3
from flightd.schema import ConfigError, check_fields, param

FloatArray = NDArray[np.float64]

NAN3: Vec3 = (math.nan, math.nan, math.nan)

# KDE initialisation is O(M^2) in the candidates; 512 points keep it near 1 ms and cover 1.5 s of a
# blob detector with ~8.5 outliers per true detection at 10 Hz (~140 points). Oldest dropped first.
MAX_CANDIDATES = 512
# While a target is confirmed, the candidates' KDE is brought up to date and further targets are
# looked for this often (or when MAX_PENDING detections wait): the numpy calls of one fold cost as
# much for 8 points as for 40, so folding several frames at once keeps detection batches cheap. While
# nothing is confirmed it runs every frame: the first lock is not delayed.
DISCOVERY_PERIOD_S = 0.2
MAX_PENDING = 64
# Points folded in one call (whole frames): bounds the call when many waited (tracks were full).
MAX_FOLD = 96
# Clusters examined per fold (mean shift, then maybe a new track): each costs ~0.1-0.2 ms, and nine
# look-alikes appearing at once must not block the odometry path for a millisecond; the others are
# taken at the next folds (every frame while searching).
MAX_CLUSTERS_PER_FOLD = 2
# Samples of the pose history, whatever pose_history_s says: 10 s at 400 Hz bounds memory.
MAX_POSE_SAMPLES = 4096
# Mean-shift refinement of the densest sample: stop after this many steps or a smaller move.
MEAN_SHIFT_STEPS = 20
MEAN_SHIFT_TOL_M = 1e-4
# The cluster of an initialisation: points within this many bandwidths of the density mode (the
# bandwidth is the expected spread of one target, thesis A.4; wider clusters collect outliers).
CLUSTER_RADIUS_BANDWIDTHS = 1.0
# T_body_cam is accepted when R^T R is this close to I (a rigid transform, not a scaled one).
ROTATION_TOL = 1e-3
# Plausibility bounds: no depth sensor on this vehicle sees farther, no odometry is larger; values
# beyond them are garbage (and would overflow the squared distances of the KDE).
MAX_POINT_RANGE_M = 100.0
MAX_ODOMETRY_ABS = 1e6
# Re-acquiring a dropped chosen track: another track must be this much nearer the remembered spot to
# take over from the one followed (the estimates of two tracks on one spot jitter by millimetres).
LOCK_HYSTERESIS_M = 0.005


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
        choices=("first_confirmed", "nearest_aim", "identity"),
    )
    identity_min_hits: int = param(
        10, "", 1, 10000, "identity: detections a track needs before its evidence counts"
    )
    identity_min_evidence: float = param(
        0.3, "", 0.0, 1.0, "identity: mean detection evidence (confidence) a track needs to be followed"
    )
    identity_hysteresis: float = param(
        0.15, "", 0.0, 1.0, "identity: another track's evidence must exceed the followed one's by this"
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
    evidence: float = math.nan  # mean detection confidence over the hits that updated it (NaN: none)
    evidence_hits: int = 0
    chosen_by: str = ""  # why it is followed: selected, lock, identity, aim, first (on the followed track)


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


def _sq_dists(a: FloatArray, b: FloatArray) -> FloatArray:
    """|a_i - b_j|^2 for (n, 3) and (m, 3) -> (n, m)."""
    d = a[:, None, :] - b[None, :, :]
    return np.einsum("ijk,ijk->ij", d, d)


def kde_density(points_m: ArrayLike, bandwidth_m: float) -> FloatArray:
    """Unnormalised Gaussian KDE at each point: sum_j exp(-|x_i - x_j|^2 / (2 h^2))."""
    x = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    return np.exp(_sq_dists(x, x) * (-0.5 / (bandwidth_m * bandwidth_m))).sum(axis=1)


def _mean_shift(x: FloatArray, start: FloatArray, bandwidth_m: float) -> FloatArray:
    # x <- sum_j K(x - x_j) x_j / sum_j K(x - x_j), from a sample (whose own kernel keeps sum > 0)
    x = x - start  # about the start: keeps |a|^2 + |b|^2 - 2ab exact far from the origin
    m = np.zeros(3)
    c = -0.5 / (bandwidth_m * bandwidth_m)
    sq = np.einsum("ij,ij->i", x, x)
    for _ in range(MEAN_SHIFT_STEPS):
        k = np.exp(np.minimum((sq - 2.0 * (x @ m) + m @ m) * c, 0.0))
        m_next = k @ x / k.sum()
        step = m_next - m
        m = m_next
        if step @ step < MEAN_SHIFT_TOL_M * MEAN_SHIFT_TOL_M:
            break
    return m + start


def kde_mode(points_m: ArrayLike, bandwidth_m: float) -> FloatArray:
    """The densest point (KDE), refined by mean shift to the mode of the density; (3,) or NaN."""
    x = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(x) == 0:
        return np.full(3, np.nan)
    # The densest sample carries one detection's noise; mean shift moves it to the density peak.
    return _mean_shift(x, x[int(np.argmax(kde_density(x, bandwidth_m)))], bandwidth_m)


def rot9(q: Quat) -> tuple[float, ...]:
    """Row-major rotation matrix of a unit quaternion (w, x, y, z), body -> world, as 9 floats."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return (
        1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
        2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
        2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy),
    )  # fmt: skip


def _rot_t(r: tuple[float, ...], x: float, y: float, z: float) -> Vec3:
    """R^T (x, y, z) for R as rot9 gives it: a world vector in the body frame."""
    return (
        r[0] * x + r[3] * y + r[6] * z,
        r[1] * x + r[4] * y + r[7] * z,
        r[2] * x + r[5] * y + r[8] * z,
    )


def _nlerp(q0: Quat, q1: Quat, s: float) -> Quat:
    # Normalised linear interpolation on the shorter arc: between two odometry samples (<= 0.1 s,
    # a few degrees) it differs from slerp by far less than the attitude's own noise.
    if q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3] < 0.0:
        q1 = (-q1[0], -q1[1], -q1[2], -q1[3])
    return q_normalized(
        (
            q0[0] + s * (q1[0] - q0[0]),
            q0[1] + s * (q1[1] - q0[1]),
            q0[2] + s * (q1[2] - q0[2]),
            q0[3] + s * (q1[3] - q0[3]),
        )
    )


def _floats(v: Any, n: int) -> tuple[float, ...]:
    """n real numbers as floats; TypeError / ValueError for anything else (complex, str, wrong length)."""
    if len(v) != n:
        raise ValueError(f"{n} numbers expected, got {len(v)}")
    return tuple(map(float, v))


# --- pose history -----------------------------------------------------------------------------------


class _Pose(NamedTuple):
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
        # Samples arrive in order, so the check of the oldest is O(1) and the cut usually one sample.
        if self.t[0] < pose.t_s - self.span_s or len(self.t) > MAX_POSE_SAMPLES:
            cut = max(bisect.bisect_left(self.t, pose.t_s - self.span_s), len(self.t) - MAX_POSE_SAMPLES)
            del self.t[:cut]
            del self.poses[:cut]

    def at(self, t_s: float) -> _Pose | None:
        if not self.poses or not t_s >= self.t[0]:  # `not >=`: NaN too
            return None
        last = self.poses[-1]
        if t_s >= last.t_s:
            dt = t_s - last.t_s
            if dt == 0.0:
                return last
            if dt > self.max_extrapolation_s:
                return None
            # first order: p + v dt, q exp(w dt) (w in the body)
            p, v, w = last.p_world_m, last.v_world_mps, last.w_frd_radps
            q = q_normalized(q_mul(last.q_world_body, q_from_rotvec(w[0] * dt, w[1] * dt, w[2] * dt)))
            return _Pose(t_s, (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt), q, v, w)
        i = bisect.bisect_right(self.t, t_s)
        a, b = self.poses[i - 1], self.poses[i]
        s = (t_s - a.t_s) / (b.t_s - a.t_s)

        def lerp(u: Vec3, v: Vec3) -> Vec3:
            return (u[0] + s * (v[0] - u[0]), u[1] + s * (v[1] - u[1]), u[2] + s * (v[2] - u[2]))

        return _Pose(
            t_s,
            lerp(a.p_world_m, b.p_world_m),
            _nlerp(a.q_world_body, b.q_world_body, s),
            lerp(a.v_world_mps, b.v_world_mps),
            lerp(a.w_frd_radps, b.w_frd_radps),
        )


# --- tracks and the update methods ------------------------------------------------------------------
#
# Every update keeps P a multiple of I: P0 = R / n, Q = q dt I and R = sigma(d)^2 I are, and F = H = I
# (a static target in the world frame) keep it so. So each method carries one variance, and the
# Kalman filter is exactly its scalar form (tests/unit/tracking checks it against filterpy's
# KalmanFilter). Plain floats throughout: a frame confirms several tracks, and a numpy call on a 3-vector
# costs as much as fifty float operations.


class _Update:
    """One track's update method: a ring of the last `n` confirming detections and the estimate."""

    def __init__(self, n: int, cfg: TrackerConfig) -> None:
        self.n = n
        self.cfg = cfg
        self.h: list[Vec3] = []  # ring of confirming detections, world m
        self.r: list[float] = []  # their isotropic variances sigma(d)^2
        self.head = 0  # the ring's oldest entry, once full

    def _push(self, z: Vec3, r_m2: float) -> int:
        """Store z in the ring; returns its index."""
        if len(self.h) < self.n:
            self.h.append(z)
            self.r.append(r_m2)
            return len(self.h) - 1
        i = self.head
        self.head = (i + 1) % self.n
        self.h[i] = z
        self.r[i] = r_m2
        return i

    def seed(self, points: list[Vec3], r_m2: float) -> None:
        """A new track's history, oldest first (the estimate itself is set by the caller)."""
        for z in points:
            self._push(z, r_m2)

    def update(self, x: Vec3, var: float, z: Vec3, r_m2: float, dt_s: float) -> tuple[Vec3, float]:
        raise NotImplementedError


class _Replace(_Update):
    def update(self, x: Vec3, var: float, z: Vec3, r_m2: float, dt_s: float) -> tuple[Vec3, float]:
        return z, r_m2  # x = z, P = R


class _Average(_Update):
    def update(self, x: Vec3, var: float, z: Vec3, r_m2: float, dt_s: float) -> tuple[Vec3, float]:
        self._push(z, r_m2)
        h, k = self.h, 1.0 / len(self.h)
        sx = sy = sz = 0.0
        for px, py, pz in h:
            sx += px
            sy += py
            sz += pz
        return (sx * k, sy * k, sz * k), math.fsum(self.r) * k * k  # x = mean(h_i), P = R / n


class _KdeAverage(_Update):
    """x = sum w_i h_i / sum w_i, w_i = sum_j K(h_i - h_j): the kernel matrix of the ring is kept, so a
    new detection costs n kernels instead of n^2, in one pass that also forms the weighted mean."""

    def __init__(self, n: int, cfg: TrackerConfig) -> None:
        super().__init__(n, cfg)
        self.c = -0.5 / (cfg.kde_bandwidth_m * cfg.kde_bandwidth_m)
        self.K = [[0.0] * n for _ in range(n)]  # K[i][j], i != j; a slot's row is zero until first used
        self.w: list[float] = []

    def _add(self, z: Vec3, r_m2: float) -> tuple[float, float, float, float, float]:
        """Store z (replacing the oldest when full); returns sum w h (3), sum w, sum w^2 after it."""
        h, w, K, c = self.h, self.w, self.K, self.c
        if len(h) < self.n:
            i = len(h)
            h.append(z)
            self.r.append(r_m2)
            w.append(1.0)
        else:
            i = self.head
            self.head = (i + 1) % self.n
            h[i] = z
            self.r[i] = r_m2
        Ki = K[i]
        zx, zy, zz = z
        wi = 1.0
        sx = sy = sz = sw = sw2 = 0.0
        for j in range(len(h)):
            if j == i:
                continue
            px, py, pz = h[j]
            dx, dy, dz = px - zx, py - zy, pz - zz
            k = math.exp(c * (dx * dx + dy * dy + dz * dz))
            wj = w[j] + k - Ki[j]  # the replaced entry's kernel out, the new one's in
            w[j] = wj
            Ki[j] = k
            K[j][i] = k
            wi += k
            sx += wj * px
            sy += wj * py
            sz += wj * pz
            sw += wj
            sw2 += wj * wj
        w[i] = wi
        return sx + wi * zx, sy + wi * zy, sz + wi * zz, sw + wi, sw2 + wi * wi

    def seed(self, points: list[Vec3], r_m2: float) -> None:
        for z in points:
            self._add(z, r_m2)

    def update(self, x: Vec3, var: float, z: Vec3, r_m2: float, dt_s: float) -> tuple[Vec3, float]:
        sx, sy, sz, sw, sw2 = self._add(z, r_m2)
        # P = R sum w^2 / (sum w)^2: the variance of a weighted mean of equal-variance points
        r_mean = sum(self.r) / len(self.r)
        return (sx / sw, sy / sw, sz / sw), r_mean * sw2 / (sw * sw)


class _Kalman(_Update):
    """filterpy's KalmanFilter with F = H = I, in scalar form: predict p = p + q dt; update
    k = p / (p + r), x += k (z - x), Joseph form p = (1 - k)^2 p + k^2 r."""

    def update(self, x: Vec3, var: float, z: Vec3, r_m2: float, dt_s: float) -> tuple[Vec3, float]:
        p = var + self.cfg.kf_process_noise_m2ps * max(dt_s, 0.0)
        k = p / (p + r_m2)
        x_new = (x[0] + k * (z[0] - x[0]), x[1] + k * (z[1] - x[1]), x[2] + k * (z[2] - x[2]))
        return x_new, (1.0 - k) * (1.0 - k) * p + k * k * r_m2


UPDATE_METHODS: dict[str, type[_Update]] = {
    "replace": _Replace,
    "average": _Average,
    "kde_average": _KdeAverage,
    "kalman": _Kalman,
}


class _Track:
    """One target (mutable, private): its estimate in the tracker's world frame and bookkeeping."""

    __slots__ = (
        "born_t_s", "confirmed_t_s", "ev_n", "ev_sum", "hits", "last_hit_t_s", "last_in_fov_t_s",
        "last_update_t_s", "p", "track_id", "updater", "var",
    )  # fmt: skip

    def __init__(self, track_id: int, t_s: float, p_world_m: Vec3, var_m2: float, updater: _Update) -> None:
        self.track_id = track_id
        self.born_t_s = t_s
        self.p = p_world_m
        self.var = var_m2  # P = var I
        self.updater = updater
        self.hits = 0
        self.last_hit_t_s = t_s
        self.last_update_t_s = t_s
        self.last_in_fov_t_s = t_s
        self.confirmed_t_s: float | None = None
        self.ev_sum = 0.0  # detection confidences of the hits that updated it
        self.ev_n = 0

    @property
    def evidence(self) -> float:
        return self.ev_sum / self.ev_n if self.ev_n else math.nan


# --- initialisation candidates ------------------------------------------------------------------------


class _Candidates:
    """Unassigned detections (world frame) in slots, in arrival order, with their pairwise kernel
    matrix and each one's KDE density, density_i = sum_j K(x_i - x_j) over the live slots. A point's
    kernels are computed once, when it arrives (against the slice of slots in use); leaving costs a
    row sum. So the densest point is one argmax and the O(M^2)
    pass (milliseconds for 512 points: it would block the odometry path) is never made. 2 MB."""

    def __init__(self, capacity: int, bandwidth_m: float) -> None:
        self.capacity = capacity
        self.slots = np.arange(capacity)
        self.p = np.zeros((capacity, 3))  # relative to `origin`: keeps |a|^2 + |b|^2 - 2ab exact
        self.sq = np.zeros(capacity)  # |p|^2
        self.t = np.zeros(capacity)
        self.K = np.zeros((capacity, capacity))
        self.density = np.zeros(capacity)
        self.alive = np.zeros(capacity, dtype=bool)
        self.count = 0  # live points
        self.head = 0  # the next slot to fill
        self.used = 0  # slots [head - used, head): every live point, and holes
        self.origin: FloatArray | None = None
        self._c = -0.5 / (bandwidth_m * bandwidth_m)

    def clear(self) -> None:
        self.alive[:] = False
        self.count = self.head = self.used = 0
        self.origin = None

    def _segment(self) -> slice:
        return slice(self.head - self.used, self.head)  # never wraps: _compact moves it to the start

    def _compact(self) -> None:
        """Move the live points to slots [0, count), kernel matrix included: runs when the next points
        would not fit behind the last (every ~(capacity - M) / c folds), so every range is one slice."""
        live = self.live()
        n = len(live)
        self.K[:n, :n] = self.K[np.ix_(live, live)]
        self.p[:n], self.sq[:n], self.t[:n] = self.p[live], self.sq[live], self.t[live]
        self.density[:n] = self.density[live]
        self.alive[:] = False
        self.alive[:n] = True
        self.head = self.used = n

    def live(self) -> NDArray[np.int64]:
        seg = self._segment()
        return self.slots[seg][self.alive[seg]]

    def world(self, idx: Any) -> FloatArray:
        assert self.origin is not None
        return self.p[idx] + self.origin

    def fold(self, p_world: FloatArray, t_s: FloatArray, before_t_s: float) -> int:
        """Drop the points seen before `before_t_s` and add the new ones (those not too old); returns
        how many of the oldest were dropped beyond that to make room."""
        cap = self.capacity
        if len(t_s) and not t_s.min() >= before_t_s:
            fresh = t_s >= before_t_s
            p_world, t_s = p_world[fresh], t_s[fresh]
        p_world, t_s = p_world[-cap:], t_s[-cap:]
        seg = self._segment()
        old = self.alive[seg] & (self.t[seg] < before_t_s)  # by capture time: late frames come out of order
        if old.any():
            self.remove(self.slots[seg][old])
        c = len(p_world)
        dropped = 0
        if self.count + c > cap:  # full: the earliest arrivals make room
            gone = self.live()[: self.count + c - cap]
            dropped = len(gone)
            self.remove(gone)
        if c == 0:
            return dropped
        if self.head + c > cap:
            self._compact()
        if self.origin is None:
            self.origin = p_world[0].copy()
        s = slice(self.head, self.head + c)
        self.head += c
        self.used += c
        q = p_world - self.origin
        sq = np.einsum("ij,ij->i", q, q)
        self.p[s], self.sq[s], self.t[s] = q, sq, t_s
        self.alive[s] = True
        seg = self._segment()
        # K(new, the segment), d^2 = |a|^2 + |b|^2 - 2 a.b (clipped at 0), zero for its holes
        d2 = self.p[seg] @ (-2.0 * q.T)
        d2 += self.sq[seg, None]
        d2 += sq
        k = np.exp(np.minimum(d2 * self._c, 0.0)) * self.alive[seg, None]  # (segment, new)
        self.K[seg, s] = k
        self.K[s, seg] = k.T
        self.density[seg] += k.sum(axis=1)
        self.density[s] = k.sum(axis=0)  # the new ones: against every live point, themselves included
        self.count += c
        return dropped

    def remove(self, idx: NDArray[np.int64]) -> None:
        if len(idx) == 0:
            return
        self.alive[idx] = False
        self.count -= len(idx)
        # Every live pair's kernel is in both rows (written when the later one arrived); a dead slot's
        # row and column are stale until the slot is reused, and its density is never read.
        self.density -= self.K[idx].sum(axis=0)
        if self.count == 0:
            self.used = 0
            return
        alive = self.alive[self._segment()]
        self.used -= int(alive.argmax())  # no holes at the ring's tail

    def densest(self) -> int:
        seg = self._segment()
        return int(self.slots[seg][np.where(self.alive[seg], self.density[seg], -1.0).argmax()])

    def within(self, i: int, radius_m: float) -> NDArray[np.int64]:
        """Live slots within radius_m of slot i (i itself included)."""
        seg = self._segment()
        d = self.p[seg] - self.p[i]
        return self.slots[seg][(np.einsum("ij,ij->i", d, d) <= radius_m * radius_m) & self.alive[seg]]


# --- the tracker ------------------------------------------------------------------------------------


class TargetTracker:
    """Targets from 3D detections and odometry; see the module docstring for frames and equations."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        cfg = config or TrackerConfig()
        cfg.validate()
        self.cfg = cfg
        self._poses = _PoseHistory(cfg.pose_history_s, cfg.odometry_timeout_s)
        self._dead_reckoned = cfg.prediction == "rigid_body"
        self._last_odom: Odometry | None = None
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1
        self._next_expiry_t_s = math.inf  # earliest confirm timeout among the tracks
        self._operator_id: int | None = None
        self._lock_p_world: Vec3 | None = None  # where a dropped chosen track was (re-acquire)
        self._lock_id: int | None = None  # the track that re-acquire follows now
        self._auto_id: int | None = None  # nearest_aim's and identity's sticky choice
        self._chosen_by = ""
        self._sel: _Track | None = None  # the followed track, decided when tracks or choices change
        self._sel_dirty = False  # a track was born, confirmed or dropped since the last decision
        self._aimed = cfg.selection == "nearest_aim"  # the view decides: every frame
        self._ever_found = False
        self._cand = _Candidates(MAX_CANDIDATES, cfg.kde_bandwidth_m)
        self._cand_since_t_s: float | None = None
        # unassigned detections not yet folded into the candidates, by frame: (capture time, points)
        self._pending: deque[tuple[float, list[Vec3]]] = deque()
        self._pending_n = 0
        self._newest_cand_t_s = -math.inf
        self._last_fold_t_s = -math.inf
        self._backlog = False  # the last fold stopped at MAX_CLUSTERS_PER_FOLD
        self._T_key: bytes | None = None  # the last T_body_cam accepted, as bytes (checked once)
        self._bc: tuple[float, ...] | None = None  # T_body_cam as 12 floats: R row-major, then t
        self._cam: tuple[float, ...] | None = None  # T_cam_body, the same way
        aim = cfg.aim_cam
        aim_norm = max(math.sqrt(aim[0] ** 2 + aim[1] ** 2 + aim[2] ** 2), 1e-9)
        self._aim = (aim[0] / aim_norm, aim[1] / aim_norm, aim[2] / aim_norm)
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
            t = float(odom.t_s)
            p = _floats(odom.p_ned_m, 3)
            v = _floats(odom.v_ned_mps, 3)
            q = _floats(odom.q_wxyz, 4)
            w = _floats(odom.w_frd_radps, 3)
            # a sum of magnitudes is finite and bounded only if every term is (NaN fails `<=` too)
            mag = sum(map(abs, p)) + sum(map(abs, v)) + sum(map(abs, q)) + sum(map(abs, w))
            ok = math.isfinite(t) and mag <= MAX_ODOMETRY_ABS
            qn2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
            ok = ok and qn2 > 1e-6
        except (TypeError, ValueError):  # a field that is no sequence of numbers: same as non-finite
            ok = False
        last = self._last_odom
        if not ok or (last is not None and t <= last.t_s):
            self._n["odometry_rejected"] += 1
            return False
        self._n["odometry_samples"] += 1
        if t > self._t_s:
            self._t_s = t
        qn = 1.0 / math.sqrt(qn2)
        q = (q[0] * qn, q[1] * qn, q[2] * qn, q[3] * qn)
        if last is not None and t - last.t_s > self.cfg.odometry_timeout_s:
            # A gap: the last pose cannot be trusted to join the next (and dead reckoning restarts).
            self._drop_all(ResetReason.ODOMETRY_STALE)
            self._poses.clear()
        elif last is not None and odom.reset_counter != last.reset_counter and not self._dead_reckoned:
            # The EKF moved its frame; world-fixed points and the pose history moved with it.
            self._drop_all(ResetReason.ODOMETRY_RESET)
            self._poses.clear()
        prev = self._poses.last
        self._last_odom = odom
        if not self._dead_reckoned:
            self._poses.push(_Pose(t, p, q, v, w))  # type: ignore[arg-type]
            return True
        v_body = q_rotate(q_conj(q), v)  # type: ignore[arg-type]
        if prev is None or last is None:
            # The dead-reckoned frame starts at the reported pose, so both modes agree at start.
            self._poses.push(_Pose(t, p, q, q_rotate(q, v_body), w))  # type: ignore[arg-type]
            return True
        dt = t - prev.t_s
        # Trapezoid in the body: w_avg, v_avg; R' = R exp(w_avg dt), p' = p + R(mid) v_avg dt.
        v_body_prev = q_rotate(q_conj(q_normalized(last.q_wxyz)), last.v_ned_mps)
        w_avg = tuple(0.5 * (a + b) for a, b in zip(prev.w_frd_radps, w, strict=True))
        v_avg = tuple(0.5 * (a + b) for a, b in zip(v_body_prev, v_body, strict=True))
        q_mid = q_mul(prev.q_world_body, q_from_rotvec(*(0.5 * dt * c for c in w_avg)))
        q_new = q_normalized(q_mul(prev.q_world_body, q_from_rotvec(*(dt * c for c in w_avg))))
        dp = q_rotate(q_mid, v_avg)  # type: ignore[arg-type]
        p_new = tuple(a + dt * b for a, b in zip(prev.p_world_m, dp, strict=True))
        self._poses.push(_Pose(t, p_new, q_new, q_rotate(q_new, v_body), w))  # type: ignore[arg-type]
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
        if not math.isfinite(t_c) or not self._accept_T(T):
            n["rejected_frames"] += 1
            return 0
        p_cam, conf = self._usable_points(points)
        pose = self._poses.at(t_c)
        confirmed = 0
        if p_cam and pose is None:
            n["no_pose_points"] += len(p_cam)
        elif p_cam:
            assert pose is not None
            if t_c > self._t_s:
                self._t_s = t_c
            r, o = self._cam_in_world(pose)
            p_w = [
                (
                    r[0] * x + r[1] * y + r[2] * z + o[0],
                    r[3] * x + r[4] * y + r[5] * z + o[1],
                    r[6] * x + r[7] * y + r[8] * z + o[2],
                )
                for x, y, z in p_cam
            ]
            range_m = [math.sqrt(x * x + y * y + z * z) for x, y, z in p_cam]
            confirmed_before = n["confirming_points"]
            in_gate = self._associate(t_c, o, p_w, range_m, conf)
            self._add_candidates(t_c, [p for p, g in zip(p_w, in_gate, strict=True) if not g])
            self._initialise(t_c, o)
            confirmed = n["confirming_points"] - confirmed_before
        self._expire(t_c)
        if pose is None:
            pose = self._poses.at(self._t_s)
        if pose is not None:
            self._check_fov(t_c, pose)
        if self._sel_dirty or self._aimed:
            self._reselect()
        return confirmed

    def predict(self, t_s: float) -> TrackEstimate:
        """The selected target at `t_s` (odometry rate); checks the timeouts first."""
        if not math.isfinite(t_s):
            return self._invalid(t_s)
        if t_s > self._t_s:
            self._t_s = t_s
        pose = self._poses.at(t_s)
        self._expire(t_s)
        tr = self._sel
        if tr is None or pose is None:
            return self._invalid(t_s)
        est = self._estimate(tr, t_s, pose)
        # The followed track's view check comes free with its estimate, so it runs at this rate;
        # the others' at the camera rate (on_detections).
        if est.in_fov:
            if t_s > tr.last_in_fov_t_s:
                tr.last_in_fov_t_s = t_s
        elif self._cam is not None and t_s - tr.last_in_fov_t_s > self.cfg.fov_timeout_s:
            self._drop(tr.track_id, ResetReason.LEFT_FOV)
            self._reselect()
            return self.predict(t_s)
        return est

    # --- operator ----------------------------------------------------------------------------------

    def select(self, track_id: int | None) -> bool:
        """Follow `track_id` (None: back to the automatic selection); False if unknown. If the chosen
        track is dropped, a new track within reacquire_radius_m of where it was is taken up again;
        until then nothing else is followed (the mission's target-lost timeout decides)."""
        if track_id is None:
            self._operator_id = None
            self._lock_p_world, self._lock_id = None, None
            self._reselect()
            return True
        if track_id not in self._tracks:
            return False
        # An explicit choice (the mission's lock at ALIGN, the operator) replaces the spot waited for.
        self._operator_id, self._lock_p_world, self._lock_id = track_id, None, None
        self._reselect()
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
        sel = self._sel
        return TrackerStatus(
            t_s=self._t_s,
            state=self._state(sel),
            selected_id=sel.track_id if sel is not None else -1,
            operator_selected=self._operator_id is not None and self._operator_id in self._tracks,
            tracks=len(self._tracks),
            confirmed_tracks=sum(1 for tr in self._tracks.values() if tr.confirmed_t_s is not None),
            candidates=self._cand.count + self._pending_n,
            resets=tuple(sorted(self._resets.items())),
            last_reset_reason=self._last_reset_reason,
            **self._n,
        )

    # --- internals: detections ---------------------------------------------------------------------

    def _accept_T(self, T: FloatArray) -> bool:
        """A rigid T_body_cam, checked once per distinct value (the arm angle changes it rarely)."""
        if T.shape != (4, 4):
            return False
        key = T.tobytes()
        if key == self._T_key:
            return True
        if not _rigid(T):
            return False
        self._T_key = key
        R, tv = T[:3, :3], T[:3, 3]
        self._bc = (*R.reshape(-1).tolist(), *tv.tolist())
        self._cam = (*R.T.reshape(-1).tolist(), *(-R.T @ tv).tolist())  # T_cam_body = [R^T, -R^T t]
        return True

    def _cam_in_world(self, pose: _Pose) -> tuple[tuple[float, ...], Vec3]:
        """R_world_cam (row-major) and the camera centre t_wc at `pose`: p_world = R_wc p_cam + t_wc."""
        a0, a1, a2, a3, a4, a5, a6, a7, a8 = rot9(pose.q_world_body)
        b = self._bc
        assert b is not None
        b0, b1, b2, b3, b4, b5, b6, b7, b8, tx, ty, tz = b
        o = pose.p_world_m
        r = (
            a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
        )  # fmt: skip
        t_wc = (
            a0 * tx + a1 * ty + a2 * tz + o[0],
            a3 * tx + a4 * ty + a5 * tz + o[1],
            a6 * tx + a7 * ty + a8 * tz + o[2],
        )
        return r, t_wc

    def _usable_points(self, points: tuple[Any, ...]) -> tuple[list[Vec3], list[float]]:
        """The usable points and their detection confidences (NaN where unreadable)."""
        n = self._n
        n["points"] += len(points)
        out: list[Vec3] = []
        conf: list[float] = []
        for tp in points:  # a handful per frame
            try:
                x, y, z = map(float, tp.p_cam_m)  # ValueError unless three numbers
                valid = bool(tp.valid)
            except (TypeError, ValueError, AttributeError):
                n["nonfinite_points"] += 1
                continue
            r2 = x * x + y * y + z * z
            if not math.isfinite(r2):  # NaN or inf in some coordinate (or an overflow: garbage too)
                n["nonfinite_points" if valid else "invalid_points"] += 1
            elif (
                not valid or z <= 0.0 or r2 > MAX_POINT_RANGE_M * MAX_POINT_RANGE_M
            ):  # no depth, behind, garbage
                n["invalid_points"] += 1
            else:
                out.append((x, y, z))
                try:
                    c = float(tp.confidence)
                except (TypeError, ValueError, AttributeError):
                    c = math.nan
                conf.append(c if 0.0 <= c <= 1.0 else math.nan)
        return out, conf

    def _sigma_m(self, range_m: float) -> float:
        return self.cfg.meas_sigma_m + self.cfg.meas_sigma_per_m * range_m  # sigma(d) = s0 + k d

    def _gate_radius_m(self, tr: _Track, t_c: float, cam_world: Vec3) -> float:
        """The track's gate as a radius: every gate is one, since P is a multiple of I."""
        cfg = self.cfg
        if cfg.gate == "fixed":
            return cfg.gate_radius_m
        d_track_m = math.dist(tr.p, cam_world)  # camera-to-estimate range
        if cfg.gate == "proportional":
            return max(cfg.gate_radius_m, cfg.gate_per_m * d_track_m)
        # Mahalanobis: e^T S^-1 e <= n^2 with S = (var + q dt + sigma(d)^2) I
        s = (
            tr.var
            + cfg.kf_process_noise_m2ps * max(t_c - tr.last_update_t_s, 0.0)
            + self._sigma_m(d_track_m) ** 2
        )
        return cfg.mahalanobis_sigma * math.sqrt(s)

    def _associate(
        self,
        t_c: float,
        cam_world: Vec3,
        p_w: list[Vec3],
        range_m: list[float],
        conf: list[float] | None = None,
    ) -> list[bool]:
        """Gate every detection against every track, give each track its closest; True = in some gate."""
        in_gate = [False] * len(p_w)
        if not self._tracks:
            return in_gate
        cands: list[tuple[float, int, _Track]] = []  # (normalised distance g <= 1, detection, track)
        for tr in self._tracks.values():
            rad = self._gate_radius_m(tr, t_c, cam_world)
            rad2 = rad * rad
            tx, ty, tz = tr.p
            for j, (x, y, z) in enumerate(p_w):
                dx = x - tx
                if dx > rad or dx < -rad:  # most pairs end here
                    continue
                dy, dz = y - ty, z - tz
                e2 = dx * dx + dy * dy + dz * dz
                if e2 <= rad2:
                    cands.append((math.sqrt(e2) / rad, j, tr))
                    in_gate[j] = True
        # Greedy global nearest: the smallest normalised distance first, one detection per track.
        cands.sort(key=lambda c: (c[0], c[1], c[2].track_id))
        taken_track: set[int] = set()
        taken_det: set[int] = set()
        for _, j, tr in cands:
            if tr.track_id in taken_track or j in taken_det:
                continue
            taken_track.add(tr.track_id)
            taken_det.add(j)
            self._confirm(tr, t_c, p_w[j], self._sigma_m(range_m[j]) ** 2)
            c = conf[j] if conf is not None else math.nan
            if math.isfinite(c):
                tr.ev_sum += c
                tr.ev_n += 1
                if self.cfg.selection == "identity":
                    self._sel_dirty = True
        self._n["confirming_points"] += len(taken_det)
        self._n["extra_points"] += sum(in_gate) - len(taken_det)
        if taken_det:
            self._refresh_expiry()
        return in_gate

    def _confirm(self, tr: _Track, t_c: float, z: Vec3, r_m2: float) -> None:
        cfg = self.cfg
        tr.p, tr.var = tr.updater.update(tr.p, tr.var, z, r_m2, t_c - tr.last_update_t_s)
        if t_c > tr.last_update_t_s:
            tr.last_update_t_s = t_c
        if t_c > tr.last_hit_t_s:
            tr.last_hit_t_s = t_c
        tr.hits += 1
        if tr.confirmed_t_s is None and tr.hits >= cfg.new_track_min_hits:
            tr.confirmed_t_s = t_c
            self._ever_found = True
            self._sel_dirty = True

    def _add_candidates(self, t_c: float, p_w: list[Vec3]) -> None:
        if p_w:
            self._n["candidate_points"] += len(p_w)
            if self._cand_since_t_s is None:
                self._cand_since_t_s = t_c
            self._pending.append((t_c, p_w))
            self._pending_n += len(p_w)
        if t_c > self._newest_cand_t_s:
            self._newest_cand_t_s = t_c

    def _initialise(self, t_c: float, cam_world: Vec3) -> None:
        """KDE over the candidate window: each dense enough cluster starts a tentative track."""
        cfg = self.cfg
        # Late frames can arrive out of order: the window is by capture time against the newest.
        before = self._newest_cand_t_s - cfg.init_window_s
        pending = self._pending
        while pending and pending[0][0] < before:  # too old to matter: never folded in
            self._pending_n -= len(pending.popleft()[1])
        if len(self._tracks) >= cfg.max_tracks:
            return  # no room for another track: the candidates wait, and age out at the next fold
        # Searching (nothing confirmed): every frame, the first lock is what matters. Otherwise the
        # look for further targets runs at DISCOVERY_PERIOD_S (or when enough detections wait).
        searching = not any(tr.confirmed_t_s is not None for tr in self._tracks.values())
        period = 0.0 if searching or self._backlog else DISCOVERY_PERIOD_S
        if t_c - self._last_fold_t_s < period and self._pending_n < MAX_PENDING:
            return
        self._last_fold_t_s = t_c
        pts: list[Vec3] = []
        ts: list[float] = []
        while (pending and len(pts) + len(pending[0][1]) <= MAX_FOLD) or (pending and not pts):
            t_f, p_f = pending.popleft()
            self._pending_n -= len(p_f)
            pts.extend(p_f)
            ts.extend([t_f] * len(p_f))
        cand = self._cand
        p = np.array(pts, dtype=np.float64).reshape(-1, 3)
        self._n["dropped_candidates"] += cand.fold(p, np.array(ts, dtype=np.float64), before)
        since = self._cand_since_t_s
        if since is None or t_c - since < cfg.init_window_s:
            return  # the window is not full yet: a lone early cluster might be an outlier pair
        h = cfg.kde_bandwidth_m
        r_cluster = CLUSTER_RADIUS_BANDWIDTHS * h
        examined = 0
        self._backlog = False
        while len(self._tracks) < cfg.max_tracks and cand.count >= cfg.init_min_points:
            if examined == MAX_CLUSTERS_PER_FOLD:
                self._backlog = True  # more dense clusters may wait: the next frame goes on
                return
            best = cand.densest()
            if len(cand.within(best, r_cluster)) < cfg.init_min_points:
                return  # the densest cluster is too thin; so is every other
            examined += 1
            # Mean shift over the neighbourhood only: beyond 4 bandwidths a kernel weighs < 4e-4.
            mode = _mean_shift(cand.world(cand.within(best, 4.0 * h)), cand.world(best), h)
            live = cand.live()
            d = cand.world(live) - mode
            near = live[(d * d).sum(axis=1) <= r_cluster * r_cluster]
            if len(near) < cfg.init_min_points:
                return
            cluster, cluster_t = cand.world(near), cand.t[near].copy()
            cand.remove(near)
            m = (float(mode[0]), float(mode[1]), float(mode[2]))
            if any(math.dist(tr.p, m) <= r_cluster for tr in self._tracks.values()):
                continue  # an existing track's own overflow, not a new target
            self._spawn(t_c, m, cluster, cluster_t, cam_world)

    def _spawn(
        self, t_c: float, mode: Vec3, cluster: FloatArray, cluster_t: FloatArray, cam_world: Vec3
    ) -> None:
        cfg = self.cfg
        r_m2 = self._sigma_m(math.dist(mode, cam_world)) ** 2
        updater = UPDATE_METHODS[cfg.update](cfg.history_n, cfg)
        order = np.argsort(cluster_t, kind="stable")[-cfg.history_n :]
        updater.seed([tuple(p) for p in cluster[order].tolist()], r_m2)  # type: ignore[misc]
        tr = _Track(self._next_id, t_c, mode, r_m2 / len(cluster), updater)  # the mode of n points: ~R / n
        self._next_id += 1
        tr.hits = len(cluster)
        tr.last_hit_t_s = float(cluster_t.max())
        tr.last_update_t_s = tr.last_hit_t_s
        tr.last_in_fov_t_s = t_c
        if tr.hits >= cfg.new_track_min_hits:
            tr.confirmed_t_s = t_c
            self._ever_found = True
        self._tracks[tr.track_id] = tr
        self._sel_dirty = True
        self._next_expiry_t_s = min(self._next_expiry_t_s, tr.last_hit_t_s + cfg.confirm_timeout_s)

    # --- internals: time, reset, selection, outputs ------------------------------------------------

    def _expire(self, t_s: float) -> None:
        """The odometry-rate checks, O(1) unless something is due: stale odometry, confirm timeouts."""
        cfg = self.cfg
        last = self._last_odom
        if (self._tracks or self._cand.count or self._pending_n) and (
            last is None or t_s - last.t_s > cfg.odometry_timeout_s
        ):
            self._drop_all(ResetReason.ODOMETRY_STALE)
            return
        if t_s <= self._next_expiry_t_s:
            return
        for tid in [tid for tid, tr in self._tracks.items() if t_s - tr.last_hit_t_s > cfg.confirm_timeout_s]:
            self._drop(tid, ResetReason.CONFIRM_TIMEOUT)
        self._refresh_expiry()
        self._reselect()

    def _refresh_expiry(self) -> None:
        self._next_expiry_t_s = min(
            (tr.last_hit_t_s + self.cfg.confirm_timeout_s for tr in self._tracks.values()), default=math.inf
        )

    def _check_fov(self, t_s: float, pose: _Pose) -> None:
        """The field-of-view timeout, at the camera rate (every frame, with or without detections)."""
        if self._cam is None or not self._tracks:
            return
        r = rot9(pose.q_world_body)
        gone = []
        for tid, tr in self._tracks.items():
            if self._in_fov(self._p_cam(self._p_body(tr.p, pose, r))):
                if t_s > tr.last_in_fov_t_s:
                    tr.last_in_fov_t_s = t_s
            elif t_s - tr.last_in_fov_t_s > self.cfg.fov_timeout_s:
                gone.append(tid)
        for tid in gone:
            self._drop(tid, ResetReason.LEFT_FOV)

    def _drop(self, track_id: int, reason: ResetReason) -> None:
        dropped = self._tracks.pop(track_id)
        self._sel_dirty = True
        self._resets[reason.value] += 1
        self._last_reset_reason = reason.value
        if self._operator_id == track_id:
            # The choice lived with its track; where it was is kept, so a track re-initialised on
            # the same spot is taken up again (a close-range dropout must not switch targets).
            self._operator_id = None
            self._lock_p_world = dropped.p
        if self._sel is dropped:
            self._sel = None

    def _drop_all(self, reason: ResetReason) -> None:
        for tid in list(self._tracks):
            self._drop(tid, reason)
        self._cand.clear()
        self._pending.clear()
        self._pending_n = 0
        self._cand_since_t_s = None
        self._newest_cand_t_s = -math.inf
        self._last_fold_t_s = -math.inf
        self._backlog = False  # the last fold stopped at MAX_CLUSTERS_PER_FOLD
        self._next_expiry_t_s = math.inf
        # Everything is forgotten (operator reset, or the odometry's world frame went unusable):
        # a remembered spot to re-acquire means nothing any more.
        self._lock_p_world, self._lock_id = None, None
        self._reselect()

    def _reselect(self) -> None:
        """Decide the followed track; runs when tracks, choices or (at the camera rate) the view change."""
        self._sel = self._choose()
        self._sel_dirty = False

    def _choose(self) -> _Track | None:
        tr = self._choose_track()
        if tr is None:
            self._chosen_by = ""
        return tr

    def _choose_track(self) -> _Track | None:
        if self._operator_id is not None and self._operator_id in self._tracks:
            # selected by the operator or the mission's lock (select()); "lock": taken up again
            self._chosen_by = "lock" if self._chosen_by == "lock" else "selected"
            return self._tracks[self._operator_id]
        if self._lock_p_world is not None:
            return self._choose_lock(self._lock_p_world)
        confirmed = [tr for tr in self._tracks.values() if tr.confirmed_t_s is not None]
        if not confirmed:
            return None
        if self.cfg.selection == "identity":
            return self._choose_identity(confirmed)
        if self.cfg.selection == "nearest_aim":
            auto = self._tracks.get(self._auto_id) if self._auto_id is not None else None
            if auto is not None and auto.confirmed_t_s is None:
                auto = None
            if auto is None and self._backlog:
                # Dense clusters still wait for their tracks: choosing now could take a look-alike
                # only because the target's track is not born yet, and the aim then keeps it.
                return None
            pose = self._poses.at(self._t_s)
            if pose is not None and self._cam is not None:
                ax, ay, az = self._aim
                r = rot9(pose.q_world_body)
                off: dict[int, float] = {}
                for tr in confirmed:
                    c = self._p_cam(self._p_body(tr.p, pose, r))
                    norm = max(math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]), 1e-9)
                    off[tr.track_id] = math.acos(
                        max(-1.0, min(1.0, (c[0] * ax + c[1] * ay + c[2] * az) / norm))
                    )
                near = [tr for tr in confirmed if off[tr.track_id] <= self.cfg.aim_max_rad]
                if not near:
                    self._auto_id = None
                    return None
                best = min(near, key=lambda tr: (off[tr.track_id], tr.track_id))
                if auto is not None and off.get(auto.track_id, math.inf) > self.cfg.aim_max_rad:
                    auto = None
                # Hysteresis: the current choice keeps the target unless another is clearly nearer.
                self._chosen_by = "aim"
                if auto is None or off[best.track_id] < off[auto.track_id] - self.cfg.aim_hysteresis_rad:
                    self._auto_id = best.track_id
                    return best
                return auto
            if auto is not None:
                self._chosen_by = "aim"
                return auto
        self._chosen_by = "first"
        return min(confirmed, key=lambda tr: (tr.confirmed_t_s, tr.track_id))

    def _choose_lock(self, lock: Vec3) -> _Track | None:
        """The confirmed track nearest where the chosen target was, within reacquire_radius_m; none
        there: wait for it rather than take another. Not latched: a look-alike beside the spot may
        be confirmed before the target's own track is, which then takes over (nearer by more than
        LOCK_HYSTERESIS_M) until a select() (the mission's lock at ALIGN, the operator) decides."""
        near = {
            tr.track_id: math.dist(tr.p, lock)
            for tr in self._tracks.values()
            if tr.confirmed_t_s is not None and math.dist(tr.p, lock) <= self.cfg.reacquire_radius_m
        }
        if not near:
            self._lock_id = None
            return None
        best = min(near, key=lambda tid: (near[tid], tid))
        cur = self._lock_id
        if cur in near and near[cur] <= near[best] + LOCK_HYSTERESIS_M:
            best = cur
        self._lock_id = best
        self._chosen_by = "lock"
        return self._tracks[best]

    def _choose_identity(self, confirmed: list[_Track]) -> _Track | None:
        """The confirmed track with the most evidence of being the target, if it has enough; the
        followed one keeps it unless another has clearly more (hysteresis)."""
        cfg = self.cfg
        ok = [
            tr
            for tr in confirmed
            if tr.ev_n >= cfg.identity_min_hits and tr.evidence >= cfg.identity_min_evidence
        ]
        auto = self._tracks.get(self._auto_id) if self._auto_id is not None else None
        if auto not in ok:
            auto = None
        if not ok:
            self._auto_id = None
            return None
        best = max(ok, key=lambda tr: (tr.evidence, -tr.track_id))
        if auto is None or best.evidence > auto.evidence + cfg.identity_hysteresis:
            auto = best
        self._auto_id = auto.track_id
        self._chosen_by = "identity"
        return auto

    def _state(self, sel: _Track | None) -> TargetState:
        if sel is not None and sel.confirmed_t_s is not None:
            return TargetState.FOUND
        return TargetState.RECENTLY_LOST if self._ever_found else TargetState.NEVER_SEEN

    @staticmethod
    def _p_body(p_w: Vec3, pose: _Pose, r: tuple[float, ...]) -> Vec3:
        """Eq. (1): p_body = R^T (p_W - p_world_body), r = rot9 of the pose's attitude."""
        o = pose.p_world_m
        return _rot_t(r, p_w[0] - o[0], p_w[1] - o[1], p_w[2] - o[2])

    def _p_cam(self, b: Vec3) -> Vec3:
        c = self._cam
        assert c is not None
        return (
            c[0] * b[0] + c[1] * b[1] + c[2] * b[2] + c[9],
            c[3] * b[0] + c[4] * b[1] + c[5] * b[2] + c[10],
            c[6] * b[0] + c[7] * b[1] + c[8] * b[2] + c[11],
        )

    def _in_fov(self, p_cam: Vec3) -> bool:
        x, y, z = p_cam
        return z > 0.0 and abs(x) <= self._tan_half_h * z and abs(y) <= self._tan_half_v * z

    def _estimate(self, tr: _Track, t_s: float, pose: _Pose) -> TrackEstimate:
        # Plain floats throughout: this runs on every odometry sample.
        r = rot9(pose.q_world_body)
        v, w = pose.v_world_mps, pose.w_frd_radps
        p = tr.p
        bx, by, bz = self._p_body(p, pose, r)
        vbx, vby, vbz = _rot_t(r, v[0], v[1], v[2])
        # eq. (2): -v_body - w x p_body
        v_app = (
            -vbx - (w[1] * bz - w[2] * by),
            -vby - (w[2] * bx - w[0] * bz),
            -vbz - (w[0] * by - w[1] * bx),
        )
        if self._cam is not None:
            p_cam = self._p_cam((bx, by, bz))
            dist = math.sqrt(p_cam[0] * p_cam[0] + p_cam[1] * p_cam[1] + p_cam[2] * p_cam[2])
            in_fov = self._in_fov(p_cam)
        else:
            p_cam, dist, in_fov = NAN3, math.nan, False
        # Between updates the static-target covariance grows by the random walk: P + q dt I.
        grow = self.cfg.kf_process_noise_m2ps * max(t_s - tr.last_update_t_s, 0.0)
        sel = self._sel
        return TrackEstimate(
            t_s,
            tr.track_id,
            True,
            self._state(sel),
            tr.confirmed_t_s is not None,
            sel is tr,
            p,
            (bx, by, bz),
            p_cam,
            v_app,
            (tr.var + grow,) * 3,
            dist,
            in_fov,
            tr.hits,
            tr.last_hit_t_s,
            tr.evidence,
            tr.ev_n,
            self._chosen_by if sel is tr else "",
        )

    def _invalid(self, t_s: float) -> TrackEstimate:
        return TrackEstimate(
            t_s=t_s,
            track_id=-1,
            valid=False,
            state=self._state(self._sel),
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
