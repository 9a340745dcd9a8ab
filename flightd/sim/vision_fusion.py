"""GPS-denied position estimate of the simulated autopilot: IMU dead reckoning corrected by the
companion's vision odometry, a simple model of PX4 EKF2's external-vision (EV) fusion (pure core).

Used when the scenario says `odometry.source: vision`. Attitude and body rates stay the sim's own
AHRS (truth + noise), as on PX4 where the attitude comes from the IMU and magnetometer. Position
and velocity:

- Predict, every physics step, with the IMU (specific force f in body FRD, AHRS attitude q):
      a = R(q) f + g,   v <- v + a dt,   p <- p + v dt
  The state of the last HISTORY_S is kept, as EKF2 keeps a delayed horizon.
- Vision message (ODOMETRY, frame MAV_FRAME_LOCAL_FRD or LOCAL_NED, or VISION_POSITION_ESTIMATE),
  stamped with its capture time t_m: the first one (and every one whose `reset_counter` changed)
  aligns the vision frame with local NED (yaw offset = AHRS yaw - vision yaw for the FRD frames,
  none for LOCAL_NED) and resets p (and v when it carries one) to it. Afterwards the innovation
  against the stored state at t_m, dp = p_vis - p(t_m) and dv = v_vis - v(t_m), corrects the
  present state and the stored history after t_m as re-propagating them would:
      p <- p + k (dp + dv (t - t_m)),   v <- v + k dv        (k = `gain`, 1 = take vision as is)
- Position is valid while vision arrived within `timeout_s` (sim time); without it the estimate
  drifts on the IMU and the autopilot reports no position (as PX4 without GPS or EV).

Frames: local NED (x north, y east, z down); body FRD; quaternions (w, x, y, z) body -> world.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

from flightd.geometry import q_from_euler, q_rotate, q_yaw
from flightd.sim.vehicle import G_MPS2, Estimate, ImuSample, Vec3

HISTORY_S = 0.5  # vision older than this (processing + transport delay) is fused against the oldest state
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8


@dataclass(frozen=True, slots=True)
class VisionSample:
    """One decoded vision measurement (vision frame; velocity in the vision frame or None)."""

    t_s: float  # capture time on the autopilot clock
    p_m: Vec3
    v_mps: Vec3 | None
    q_wxyz: tuple[float, float, float, float]
    frame_ned: bool  # True: vision frame is local NED already (no yaw alignment)
    reset_counter: int


def _finite(v: tuple[float, ...]) -> bool:
    return all(math.isfinite(x) for x in v)


def decode_vision(msg: Any) -> VisionSample | None:
    """ODOMETRY / VISION_POSITION_ESTIMATE -> VisionSample; None for frames we do not fuse or NaNs."""
    kind = msg.get_type()
    if kind == "ODOMETRY":
        if int(msg.frame_id) not in (MAV_FRAME_LOCAL_FRD, MAV_FRAME_LOCAL_NED):
            return None
        p = (float(msg.x), float(msg.y), float(msg.z))
        q = tuple(float(c) for c in msg.q)
        if not (_finite(p) and _finite(q)) or abs(math.sqrt(sum(c * c for c in q)) - 1.0) > 0.01:
            return None
        qq = (q[0], q[1], q[2], q[3])
        v_child = (float(msg.vx), float(msg.vy), float(msg.vz))
        v: Vec3 | None = None
        if _finite(v_child):
            child = int(msg.child_frame_id)
            v = q_rotate(qq, v_child) if child in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED) else v_child
        return VisionSample(
            msg.time_usec * 1e-6, p, v, qq, int(msg.frame_id) == MAV_FRAME_LOCAL_NED, int(msg.reset_counter)
        )
    if kind == "VISION_POSITION_ESTIMATE":
        p = (float(msg.x), float(msg.y), float(msg.z))
        e = (float(msg.roll), float(msg.pitch), float(msg.yaw))
        if not (_finite(p) and _finite(e)):
            return None
        return VisionSample(
            msg.usec * 1e-6, p, None, q_from_euler(*e), False, int(getattr(msg, "reset_counter", 0))
        )
    return None


class VisionFusion:
    """See the module docstring. `step()` is the Vehicle's estimator hook; `on_vision()` fuses."""

    def __init__(self, timeout_s: float = 1.0, gain: float = 0.5) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], is {gain}")
        self.timeout_s = timeout_s
        self.gain = gain
        self.p: list[float] = [0.0, 0.0, 0.0]
        self.v: list[float] = [0.0, 0.0, 0.0]
        self.t_s = 0.0
        self.aligned = False
        self.fused = 0  # vision samples used (the first of each alignment included)
        self.rejected = 0  # undecodable, non-finite or unusable frames
        self.resets = 0  # alignments (first sample, companion reset_counter changes)
        self.last_vision_s = -math.inf  # sim time of the last fused sample's arrival
        self._yaw_offset = 0.0
        self._vision_reset: int | None = None
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._hist: collections.deque[tuple[float, list[float], list[float]]] = collections.deque()

    def valid(self, t_s: float) -> bool:
        return self.aligned and t_s - self.last_vision_s <= self.timeout_s

    # -- predict (Vehicle hook) ---------------------------------------------------------------------

    def step(self, t_s: float, ahrs: Estimate, imu: ImuSample, dt_s: float) -> Estimate:
        """Propagate by one physics step; the autopilot's estimate: own p, v, AHRS attitude and rates."""
        self._q = ahrs.q_wxyz
        f = imu.accel_frd_mps2
        if _finite(f):
            a = q_rotate(ahrs.q_wxyz, f)
            a = (a[0], a[1], a[2] + G_MPS2)
            for i in range(3):
                self.v[i] += a[i] * dt_s
                self.p[i] += self.v[i] * dt_s
        self.t_s = t_s
        self._hist.append((t_s, list(self.p), list(self.v)))
        while self._hist and self._hist[0][0] < t_s - HISTORY_S:
            self._hist.popleft()
        return Estimate(
            (self.p[0], self.p[1], self.p[2]),
            (self.v[0], self.v[1], self.v[2]),
            ahrs.q_wxyz,
            ahrs.w_frd_radps,
            self.resets & 0xFF,
        )

    # -- vision update ------------------------------------------------------------------------------

    def _to_local(self, x: Vec3) -> Vec3:
        c, s = math.cos(self._yaw_offset), math.sin(self._yaw_offset)
        return (c * x[0] - s * x[1], s * x[0] + c * x[1], x[2])

    def on_message(self, msg: Any, now_s: float) -> bool:
        sample = decode_vision(msg)
        if sample is None:
            self.rejected += 1
            return False
        return self.on_vision(sample, now_s)

    def on_vision(self, m: VisionSample, now_s: float) -> bool:
        """Fuse one measurement (arrived at sim time now_s); False when it could not be used."""
        if not self.aligned or m.reset_counter != self._vision_reset:
            self._yaw_offset = (
                0.0 if m.frame_ned else math.remainder(q_yaw(self._q) - q_yaw(m.q_wxyz), 2 * math.pi)
            )
            self.p = list(self._to_local(m.p_m))
            if m.v_mps is not None:
                self.v = list(self._to_local(m.v_mps))
            self._hist.clear()
            self._hist.append((self.t_s, list(self.p), list(self.v)))
            self.aligned = True
            self._vision_reset = m.reset_counter
            self.resets += 1
        else:
            ref = self._state_at(m.t_s)
            if ref is None:
                self.rejected += 1
                return False
            _, p_ref, v_ref = ref
            pv = self._to_local(m.p_m)
            dp = [pv[i] - p_ref[i] for i in range(3)]
            dv = [0.0, 0.0, 0.0]
            if m.v_mps is not None:
                vv = self._to_local(m.v_mps)
                dv = [vv[i] - v_ref[i] for i in range(3)]
            k = self.gain
            t_m = min(m.t_s, self.t_s)
            for t_h, p_h, v_h in self._hist:
                if t_h < t_m:
                    continue
                for i in range(3):
                    p_h[i] += k * (dp[i] + dv[i] * (t_h - t_m))
                    v_h[i] += k * dv[i]
            for i in range(3):
                self.p[i] += k * (dp[i] + dv[i] * (self.t_s - t_m))
                self.v[i] += k * dv[i]
        self.fused += 1
        self.last_vision_s = now_s
        return True

    def _state_at(self, t_s: float) -> tuple[float, list[float], list[float]] | None:
        """The stored state nearest t_s (the oldest one for older samples, the newest for future ones)."""
        if not self._hist:
            return None
        best = self._hist[-1]
        for h in reversed(self._hist):
            if abs(h[0] - t_s) <= abs(best[0] - t_s):
                best = h
            elif h[0] < t_s:
                break
        return best

    def status(self, t_s: float) -> dict[str, Any]:
        return {
            "valid": self.valid(t_s),
            "fused": self.fused,
            "rejected": self.rejected,
            "resets": self.resets,
            "age_s": round(t_s - self.last_vision_s, 3) if math.isfinite(self.last_vision_s) else None,
            "yaw_offset_deg": round(math.degrees(self._yaw_offset), 3),
        }
