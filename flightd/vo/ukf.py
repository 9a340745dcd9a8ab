"""Unscented Kalman filter fusing a body IMU with visual odometry (relative or absolute poses).

This is the paper's UKF baseline and the fusion flightd flies on without GPS. Pure core: no asyncio,
no bus; the caller feeds IMU samples in time order and calls an update when a camera frame's pose
arrives.

Frames:
- world: NED (x north, y east, z down), gravity g_world = (0, 0, +9.80665) m/s².
- body: FRD (x forward, y right, z down), as the rest of flightd.
- camera: optical (x right, y down, z forward); ``T_body_cam`` is the camera-to-body extrinsic
  (default: a forward-looking camera at the body origin, z_cam = x_body, x_cam = y_body).

IMU model: gyro_radps = ω_body + b_g + n_g, accel_mps2 = R_wbᵀ (a_world - g_world) + b_a + n_a
(specific force: a level vehicle at rest reads (0, 0, -9.81)).

State (filterpy ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``), 21 entries:
  p_world_m(3), v_world_mps(3), δθ(3), b_g(3), b_a(3), p_clone_m(3), δθ_clone(3).
Orientation is error-state: R_wb = R_nominal exp([δθ]x) with δθ a body-frame rotation vector. The
sigma points therefore live in a vector space (rotation vectors near zero), their weighted mean is
meaningful, and after every predict and update the mean δθ is folded into the nominal quaternion
and reset to zero, so quaternions are never averaged. The clone (p, δθ at the last camera frame,
stochastic cloning) turns a relative camera motion T_prev_curr into a proper measurement of the
pair (clone, current) with the cross-covariance kept, instead of chaining odometry into a drifting
"absolute" pose whose errors would be counted again at every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform
from numpy.typing import NDArray

if TYPE_CHECKING:
    from flightd.vo.estimator import RelativePose

__all__ = [
    "GRAVITY_NED_MPS2",
    "T_BODY_CAM_FORWARD",
    "ImuNoise",
    "KeyframeFusion",
    "UkfState",
    "VisualInertialUkf",
    "exp_so3",
    "log_so3",
]

F64 = NDArray[np.float64]

GRAVITY_NED_MPS2 = np.array([0.0, 0.0, 9.80665])

# Forward-looking camera at the body origin: columns are the camera axes in body FRD.
T_BODY_CAM_FORWARD = np.array(
    [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

_P, _V, _TH, _BG, _BA, _PC, _THC = (slice(3 * i, 3 * i + 3) for i in range(7))
DIM_X = 21
MAX_MAHALANOBIS = 6.0  # innovation gate (sqrt of chi², 6 dof): ~1e-5 false rejection for Gaussian noise


def exp_so3(rv: F64) -> F64:
    """Rotation matrix exp([rv]x) (Rodrigues)."""
    x, y, z = float(rv[0]), float(rv[1]), float(rv[2])
    a2 = x * x + y * y + z * z
    if a2 < 1e-16:
        # second-order series: I + [rv]x + [rv]x² / 2
        A, B = 1.0, 0.5
    else:
        a = math.sqrt(a2)
        A = math.sin(a) / a
        B = (1.0 - math.cos(a)) / a2
    return np.array(
        [
            [1.0 - B * (y * y + z * z), -A * z + B * x * y, A * y + B * x * z],
            [A * z + B * x * y, 1.0 - B * (x * x + z * z), -A * x + B * y * z],
            [-A * y + B * x * z, A * x + B * y * z, 1.0 - B * (x * x + y * y)],
        ]
    )


def log_so3(R: F64) -> F64:
    """Rotation vector of R (angle in [0, pi]), accurate near the identity."""
    wx = 0.5 * (R[2, 1] - R[1, 2])
    wy = 0.5 * (R[0, 2] - R[2, 0])
    wz = 0.5 * (R[1, 0] - R[0, 1])
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    if c > 0.0:
        k = 1.0 if s < 1e-12 else math.atan2(s, c) / s
        return np.array([k * wx, k * wy, k * wz])
    # Large angle: axis from the symmetric part, which is well conditioned near pi.
    ang = math.atan2(s, c)
    B = (R + R.T) * 0.5 - c * np.eye(3)
    i = int(np.argmax(np.diag(B)))
    axis = B[i] / math.sqrt(max(B[i, i], 1e-300))
    if axis @ np.array([wx, wy, wz]) < 0.0:
        axis = -axis
    return axis / np.linalg.norm(axis) * ang


def exp_so3_batch(rv: F64) -> F64:
    """(N,3) rotation vectors -> (N,3,3) matrices (vectorised Rodrigues)."""
    a2 = np.einsum("ni,ni->n", rv, rv)
    small = a2 < 1e-16
    a = np.sqrt(np.where(small, 1.0, a2))
    A = np.where(small, 1.0, np.sin(a) / a)
    B = np.where(small, 0.5, (1.0 - np.cos(a)) / np.where(small, 1.0, a2))
    K = np.zeros((len(rv), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -rv[:, 2], rv[:, 1], -rv[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = rv[:, 2], -rv[:, 1], rv[:, 0]
    return np.eye(3) + A[:, None, None] * K + B[:, None, None] * (K @ K)


def log_so3_batch(R: F64) -> F64:
    """(N,3,3) -> (N,3) rotation vectors; angles beyond pi/2 go through the scalar ``log_so3``."""
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.linalg.norm(w, axis=1)
    c = np.clip(0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    k = np.where(s < 1e-12, 1.0, np.arctan2(s, c) / np.where(s < 1e-12, 1.0, s))
    out = w * k[:, None]
    for i in np.flatnonzero(c <= 0.0):
        out[i] = log_so3(R[i])
    return out


class _BatchUkf(UnscentedKalmanFilter):  # type: ignore[misc]
    """filterpy's UKF with the process model applied to all sigma points at once.

    ``predict`` draws the sigma points, propagates them through ``fx_batch`` (one vectorised call
    instead of 2n+1 Python calls: the filter runs at the IMU rate) and forms the prior with
    filterpy's ``unscented_transform``. It skips filterpy's redraw of the sigma points after the
    prediction: the owner redraws them before every update anyway.
    """

    fx_batch: object = None

    def predict(
        self, dt: float | None = None, UT: object = None, fx: object = None, **fx_args: object
    ) -> None:
        dt = self._dt if dt is None else dt
        sigmas = self.points_fn.sigma_points(self.x, self.P)  # type: ignore[has-type]
        self.sigmas_f = self.fx_batch(sigmas, dt, **fx_args)  # type: ignore[operator]
        self.x, self.P = unscented_transform(self.sigmas_f, self.Wm, self.Wc, self.Q)


def _quat_from_matrix(R: F64) -> F64:
    """(w, x, y, z) with w >= 0 (Shepperd's method)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        s = math.sqrt(t + 1.0) * 2.0
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def _orthonormalize(R: F64) -> F64:
    """Nearest rotation (SVD); keeps the nominal attitude exact over millions of products."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt


def _robust_sqrt(P: F64) -> F64:
    """U with UᵀU = P: Cholesky, or the eigen square root when P is only PSD (right after cloning)."""
    try:
        return np.asarray(np.linalg.cholesky(P).T, dtype=np.float64)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (P + P.T))
        return np.asarray((V * np.sqrt(np.clip(w, 0.0, None))).T, dtype=np.float64)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (per √Hz) and bias random walks.

    Defaults are a consumer MEMS IMU (e.g. ICM-42688 class) with vibration margin.
    """

    gyro_radps_sqrthz: float = 2e-3
    accel_mps2_sqrthz: float = 2e-2
    gyro_bias_rw_radps2_sqrthz: float = 2e-5
    accel_bias_rw_mps3_sqrthz: float = 2e-4


@dataclass(frozen=True)
class UkfState:
    """Filter estimate (world NED, body FRD)."""

    p_world_m: F64
    v_world_mps: F64
    q_world_body: F64  # (w, x, y, z), unit, w >= 0
    gyro_bias_radps: F64
    accel_bias_mps2: F64
    covariance_15x15: F64  # p, v, δθ (body frame), b_g, b_a
    resets: int
    updates: int
    rejected: int
    T_world_body: F64 = field(repr=False, default_factory=lambda: np.eye(4))


class VisualInertialUkf:
    """IMU-driven UKF with relative (stochastic cloning) and absolute pose updates."""

    def __init__(
        self,
        T_body_cam: F64 | None = None,
        noise: ImuNoise | None = None,
        *,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        max_mahalanobis: float = MAX_MAHALANOBIS,
    ) -> None:
        T_bc = T_BODY_CAM_FORWARD if T_body_cam is None else np.asarray(T_body_cam, dtype=np.float64)
        if T_bc.shape != (4, 4):
            raise ValueError(f"T_body_cam: expected 4x4, got {T_bc.shape}")
        self.T_body_cam = T_bc.copy()
        self._R_bc = T_bc[:3, :3].copy()
        self._t_bc = T_bc[:3, 3].copy()
        self.noise = noise or ImuNoise()
        self.max_mahalanobis = max_mahalanobis
        # alpha = 1, kappa = 0: all mean weights >= 0 (W0 = 0), so the predicted P stays PSD; the
        # spread sqrt(21) σ stays well inside the rotation-vector chart for attitude σ of a few degrees.
        points = MerweScaledSigmaPoints(DIM_X, alpha=alpha, beta=beta, kappa=kappa, sqrt_method=_robust_sqrt)
        self._ukf = _BatchUkf(DIM_X, 6, 0.005, self._hx_abs, self._fx, points)
        self._ukf.fx_batch = self._fx_batch
        self._R_nom = np.eye(3)  # nominal R_world_body
        self._R_clone = np.eye(3)
        self._q_cache: tuple[float, F64] | None = None
        self.resets = -1  # the first initialise() makes it 0
        self.updates = 0
        self.rejected = 0
        self.initialized = False
        self.last_T_prev_curr = np.eye(4)  # fused camera motion of the last update_relative()

    # -- set-up ---------------------------------------------------------------------------------

    def initialize(
        self,
        T_world_body: F64,
        v_world_mps: F64 | None = None,
        *,
        sigma_p_m: float = 0.01,
        sigma_v_mps: float = 0.05,
        sigma_att_rad: float = math.radians(1.0),
        sigma_gyro_bias_radps: float = 0.005,
        sigma_accel_bias_mps2: float = 0.05,
        gyro_bias_radps: F64 | None = None,
        accel_bias_mps2: F64 | None = None,
    ) -> None:
        """(Re)start from a pose; counts a reset when the filter was already running."""
        T = np.asarray(T_world_body, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_body: expected a finite 4x4 matrix, got shape {T.shape}")
        x = np.zeros(DIM_X)
        x[_P] = T[:3, 3]
        x[_V] = np.zeros(3) if v_world_mps is None else np.asarray(v_world_mps, dtype=np.float64)
        if gyro_bias_radps is not None:
            x[_BG] = gyro_bias_radps
        if accel_bias_mps2 is not None:
            x[_BA] = accel_bias_mps2
        self._R_nom = _orthonormalize(T[:3, :3])
        sig = np.concatenate(
            [
                np.full(3, sigma_p_m),
                np.full(3, sigma_v_mps),
                np.full(3, sigma_att_rad),
                np.full(3, sigma_gyro_bias_radps),
                np.full(3, sigma_accel_bias_mps2),
                np.full(6, 1.0),  # clone: overwritten by clone() below
            ]
        )
        self._ukf.x = x
        self._ukf.P = np.diag(sig**2)
        self.resets += 1
        self.initialized = True
        self.clone()

    def _require(self) -> None:
        if not self.initialized:
            raise RuntimeError("VisualInertialUkf: call initialize() before predict/update")

    # -- process model --------------------------------------------------------------------------

    def _fx(self, x: F64, dt: float, gyro: F64, accel: F64, R_nom_next: F64) -> F64:
        # R = R_nom exp(δθ);  ω = gyro - b_g;  f = accel - b_a
        R = self._R_nom @ exp_so3(x[_TH])
        a_w = R @ (accel - x[_BA]) + GRAVITY_NED_MPS2  # a = R f + g
        out = x.copy()
        out[_P] = x[_P] + x[_V] * dt + 0.5 * a_w * dt * dt
        out[_V] = x[_V] + a_w * dt
        R_next = R @ exp_so3((gyro - x[_BG]) * dt)
        out[_TH] = log_so3(R_nom_next.T @ R_next)  # δθ' w.r.t. the propagated nominal
        return out

    def _fx_batch(self, X: F64, dt: float, gyro: F64, accel: F64, R_nom_next: F64) -> F64:
        """``_fx`` on all sigma points (rows of X) at once."""
        R = self._R_nom @ exp_so3_batch(X[:, _TH])
        a_w = np.einsum("nij,nj->ni", R, accel - X[:, _BA]) + GRAVITY_NED_MPS2
        out = X.copy()
        out[:, _P] = X[:, _P] + X[:, _V] * dt + 0.5 * a_w * dt * dt
        out[:, _V] = X[:, _V] + a_w * dt
        R_next = R @ exp_so3_batch((gyro - X[:, _BG]) * dt)
        out[:, _TH] = log_so3_batch(R_nom_next.T @ R_next)
        return out

    def _Q(self, dt: float) -> F64:
        if self._q_cache is not None and self._q_cache[0] == dt:
            return self._q_cache[1]
        n = self.noise
        q = np.zeros(DIM_X)
        q[_P] = n.accel_mps2_sqrthz**2 * dt**3 / 3.0
        q[_V] = n.accel_mps2_sqrthz**2 * dt
        q[_TH] = n.gyro_radps_sqrthz**2 * dt
        q[_BG] = n.gyro_bias_rw_radps2_sqrthz**2 * dt
        q[_BA] = n.accel_bias_rw_mps3_sqrthz**2 * dt
        Q = np.diag(q)
        # Position-velocity correlation of integrated white acceleration noise: dt²/2.
        for i in range(3):
            Q[i, 3 + i] = Q[3 + i, i] = n.accel_mps2_sqrthz**2 * dt * dt / 2.0
        self._q_cache = (dt, Q)
        return Q

    def predict_imu(self, gyro_radps: F64, accel_mps2: F64, dt_s: float) -> None:
        """Propagate by one IMU sample (body FRD gyro rate and specific force, held over dt_s)."""
        self._require()
        if not (0.0 < dt_s < 1.0):
            raise ValueError(f"dt_s must be in (0, 1) s, is {dt_s}")
        gyro = np.asarray(gyro_radps, dtype=np.float64).reshape(3)
        accel = np.asarray(accel_mps2, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            return  # a corrupt sample: skip it rather than poison the state
        u = self._ukf
        R_nom_next = _orthonormalize(self._R_nom @ exp_so3((gyro - u.x[_BG]) * dt_s))
        u.Q = self._Q(dt_s)
        try:
            u.predict(dt=dt_s, gyro=gyro, accel=accel, R_nom_next=R_nom_next)
        except (np.linalg.LinAlgError, ValueError):
            self._recover("predict failed")
            return
        self._R_nom = R_nom_next
        self._fold()

    # -- measurement models ---------------------------------------------------------------------

    def _hx_abs(self, x: F64, R_meas: F64, R_bx: F64, t_bx: F64) -> F64:
        # z = (p_world of frame x, log(R_measᵀ R_world_x)),  R_world_x = R_wb R_bx
        R_wb = self._R_nom @ exp_so3(x[_TH])
        p = x[_P] + R_wb @ t_bx
        return np.concatenate([p, log_so3(R_meas.T @ R_wb @ R_bx)])

    def _hx_rel(self, x: F64, R_meas: F64) -> F64:
        # camera motion between the clone (prev) and now (curr):
        # R_rel = R_bcᵀ R_wb,cloneᵀ R_wb R_bc ; t_rel = R_wc,prevᵀ (p_wc,curr - p_wc,prev)
        R_wb = self._R_nom @ exp_so3(x[_TH])
        R_wbc = self._R_clone @ exp_so3(x[_THC])
        R_wc_prev = R_wbc @ self._R_bc
        p_curr = x[_P] + R_wb @ self._t_bc
        p_prev = x[_PC] + R_wbc @ self._t_bc
        R_rel = R_wc_prev.T @ R_wb @ self._R_bc
        t_rel = R_wc_prev.T @ (p_curr - p_prev)
        return np.concatenate([t_rel, log_so3(R_meas.T @ R_rel)])

    def _update(self, z: F64, R: F64, hx, **hx_args) -> bool:  # type: ignore[no-untyped-def]
        u = self._ukf
        x0, P0 = u.x.copy(), u.P.copy()
        try:
            # filterpy's update reuses the sigma points drawn at the end of predict(); fold() and
            # clone() changed x and P since, so redraw them from the current estimate.
            u.sigmas_f = u.points_fn.sigma_points(u.x, u.P)
            u.update(z, R=R, hx=hx, **hx_args)
        except (np.linalg.LinAlgError, ValueError):
            u.x, u.P = x0, P0
            self.rejected += 1
            return False
        if (
            not (np.all(np.isfinite(u.x)) and np.all(np.isfinite(u.P)))
            or u.mahalanobis > self.max_mahalanobis
        ):
            u.x, u.P = x0, P0  # outlier (or numerical failure): keep the prior
            self.rejected += 1
            return False
        self.updates += 1
        self._fold()
        return True

    @staticmethod
    def _meas_cov(cov_6x6: F64, R_meas: F64) -> F64:
        """Left rotation perturbation (δ in R = exp(δ) R̂) to the right one used by hx (ε = R̂ᵀ δ)."""
        C = np.asarray(cov_6x6, dtype=np.float64)
        if C.shape != (6, 6) or not np.all(np.isfinite(C)):
            raise ValueError(f"cov_6x6: expected a finite 6x6 matrix, got shape {C.shape}")
        G = np.eye(6)
        G[3:, 3:] = R_meas.T
        out = G @ C @ G.T
        return 0.5 * (out + out.T) + np.eye(6) * 1e-14

    def update_pose(self, T_world_x: F64, cov_6x6: F64, *, frame: str = "cam") -> bool:
        """Absolute pose update: ``T_world_cam`` (frame="cam") or ``T_world_body`` (frame="body").

        cov_6x6: (position in world [m²], left rotation vector in world [rad²]). Returns False when
        the update was gated out as an outlier.
        """
        self._require()
        if frame not in ("cam", "body"):
            raise ValueError(f"frame must be 'cam' or 'body', is {frame!r}")
        T = np.asarray(T_world_x, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_{frame}: expected 4x4, got {T.shape}")
        R_bx, t_bx = (self._R_bc, self._t_bc) if frame == "cam" else (np.eye(3), np.zeros(3))
        R_meas = T[:3, :3]
        z = np.concatenate([T[:3, 3], np.zeros(3)])
        return self._update(
            z, self._meas_cov(cov_6x6, R_meas), self._hx_abs, R_meas=R_meas, R_bx=R_bx, t_bx=t_bx
        )

    def update_relative(self, T_prev_curr: F64, cov_6x6: F64, *, reclone: bool = True) -> bool:
        """Camera motion since the last ``clone()`` (as ``RelativePose`` gives it), then re-clone.

        cov_6x6: (translation [m²], left rotation vector [rad²]) in the previous camera frame.
        The clone is moved to now whether or not the update passed the gate, so the next relative
        measurement refers to this frame. ``reclone=False`` keeps the clone where it is: keyframe
        odometry measures several frames against the same keyframe (``KeyframeFusion``).
        """
        self._require()
        T = np.asarray(T_prev_curr, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_prev_curr: expected 4x4, got {T.shape}")
        R_meas = T[:3, :3]
        z = np.concatenate([T[:3, 3], np.zeros(3)])
        ok = self._update(z, self._meas_cov(cov_6x6, R_meas), self._hx_rel, R_meas=R_meas)
        self.last_T_prev_curr = self._relative_estimate()
        if reclone:
            self.clone()
        return ok

    def skip_relative(self) -> F64:
        """No odometry for this frame: the IMU-only camera motion since the clone, then re-clone."""
        self._require()
        self.last_T_prev_curr = self._relative_estimate()
        self.clone()
        return self.last_T_prev_curr

    def _relative_estimate(self) -> F64:
        """Fused camera motion between the clone and now (both posteriors after the update)."""
        x = self._ukf.x
        T_prev = np.eye(4)
        T_prev[:3, :3] = self._R_clone @ exp_so3(x[_THC])
        T_prev[:3, 3] = x[_PC]
        T_curr = np.eye(4)
        T_curr[:3, :3] = self._R_nom @ exp_so3(x[_TH])
        T_curr[:3, 3] = x[_P]
        T_prev = T_prev @ self.T_body_cam
        T_curr = T_curr @ self.T_body_cam
        T_rel = np.eye(4)
        T_rel[:3, :3] = T_prev[:3, :3].T @ T_curr[:3, :3]
        T_rel[:3, 3] = T_prev[:3, :3].T @ (T_curr[:3, 3] - T_prev[:3, 3])
        return T_rel

    def clone(self) -> None:
        """Copy the current pose into the clone slots (call at each camera frame)."""
        self._require()
        u = self._ukf
        self._fold()
        J = np.eye(DIM_X)
        J[_PC, :] = 0.0
        J[_THC, :] = 0.0
        J[_PC, _P] = np.eye(3)
        J[_THC, _TH] = np.eye(3)  # δθ is 0 after the fold, so the clone's nominal is R_nom
        u.x = J @ u.x
        P = J @ u.P @ J.T
        # Jitter: the clone is an exact copy, so P is singular; the UT needs a square root.
        P[_PC, _PC] += np.eye(3) * 1e-12
        P[_THC, _THC] += np.eye(3) * 1e-12
        u.P = 0.5 * (P + P.T)
        self._R_clone = self._R_nom.copy()

    def _fold(self) -> None:
        """R_nom ← R_nom exp(δθ), δθ ← 0 (and for the clone): the error state stays near zero."""
        u = self._ukf
        x = u.x
        if np.any(x[_TH] != 0.0):
            self._R_nom = _orthonormalize(self._R_nom @ exp_so3(x[_TH]))
            x[_TH] = 0.0
        if np.any(x[_THC] != 0.0):
            self._R_clone = _orthonormalize(self._R_clone @ exp_so3(x[_THC]))
            x[_THC] = 0.0
        u.x = x
        if not (np.all(np.isfinite(u.x)) and np.all(np.isfinite(u.P))):
            self._recover("non-finite state")

    def _recover(self, why: str) -> None:
        """Numerical failure: restart from the last finite pose with wide covariance (counted)."""
        x = self._ukf.x
        T = np.eye(4)
        T[:3, :3] = self._R_nom
        T[:3, 3] = x[_P] if np.all(np.isfinite(x[_P])) else 0.0
        v = x[_V] if np.all(np.isfinite(x[_V])) else np.zeros(3)
        self.last_reset_reason = why
        self.initialize(T, v, sigma_p_m=0.5, sigma_v_mps=0.5, sigma_att_rad=math.radians(5.0))

    # -- output ---------------------------------------------------------------------------------

    def state(self) -> UkfState:
        self._require()
        x = self._ukf.x
        T = np.eye(4)
        T[:3, :3] = self._R_nom
        T[:3, 3] = x[_P]
        P = self._ukf.P[:15, :15].copy()
        return UkfState(
            p_world_m=x[_P].copy(),
            v_world_mps=x[_V].copy(),
            q_world_body=_quat_from_matrix(self._R_nom),
            gyro_bias_radps=x[_BG].copy(),
            accel_bias_mps2=x[_BA].copy(),
            covariance_15x15=0.5 * (P + P.T),
            resets=self.resets,
            updates=self.updates,
            rejected=self.rejected,
            T_world_body=T,
        )

    def T_world_cam(self) -> F64:
        s = self.state()
        return s.T_world_body @ self.T_body_cam


class KeyframeFusion:
    """Feeds a keyframe odometry's results (``keyframe.KeyframeOdometry``) to a ``VisualInertialUkf``.

    Stochastic cloning with the clone held at the keyframe: the clone is taken when a frame becomes
    the keyframe (``new_keyframe``) and every later frame's T_kf_curr is a relative measurement of
    (clone, now), the same model as frame-to-frame ``update_relative``, without re-cloning. The
    clone keeps its cross-covariance with the current state, so the IMU's gravity reference still
    corrects roll and pitch, while yaw follows the keyframe's estimate plus the measured motion:
    the error grows per keyframe, not per frame.

    Why not hold the keyframe's pose fixed at its estimate and update with an absolute pose? That
    drops the keyframe's uncertainty, so the filter would trust the chained visual roll and pitch
    over gravity (on a 1-minute flight it doubled the roll / pitch error). The cloning form treats
    successive measurements against one keyframe as independent given the state; their shared part
    (the keyframe's depth noise and corner positions) is small at the keyframe ages used: a pose
    measured k frames after its keyframe has about the error of one frame pair while k stays small
    (``keyframe.KeyframeConfig``), so the double counting is small against the IMU noise between
    frames.
    """

    def __init__(self, ukf: VisualInertialUkf) -> None:
        self.ukf = ukf
        self.clone_index: int | None = None  # frame index the clone holds
        self.mismatched = 0  # results against a keyframe the clone does not hold (IMU only)

    def start(self, frame_index: int) -> None:
        """The filter was (re)started at this frame: the clone holds it (the first keyframe)."""
        self.ukf.clone()
        self.clone_index = int(frame_index)

    def update(self, frame_index: int, r: RelativePose) -> bool | None:
        """Fuse this frame's result (after the IMU propagation to its time). None: no usable
        measurement (IMU only); False: gated out; True: fused."""
        usable = r.ok and r.T_kf_curr is not None and r.kf_covariance_6x6 is not None
        ok: bool | None = None
        if usable and r.keyframe_index is not None and int(r.keyframe_index) == self.clone_index:
            assert r.T_kf_curr is not None and r.kf_covariance_6x6 is not None
            ok = self.ukf.update_relative(r.T_kf_curr, r.kf_covariance_6x6, reclone=r.new_keyframe)
        elif usable:
            self.mismatched += 1
            if r.new_keyframe:
                self.ukf.clone()
        # A failed frame keeps the clone: the odometry keeps its keyframe too.
        if r.ok and r.new_keyframe:
            self.clone_index = int(frame_index)
        return ok
