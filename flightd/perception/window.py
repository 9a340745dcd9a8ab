"""Track-guided detection window (pure): where in a camera frame the detector needs to look.

Once the tracker follows a confirmed target and the mission is past acquisition, the target's
next detection lies near where its estimate projects into the image. The detector then searches
only a window round that pixel, not the whole 1440 x 1080 frame: the window is a few percent of
the frame, and so is the detector's cost. Everything else still sees full frames:

- no window (full frame) while the mission acquires (or runs no mission), while the followed
  target is not confirmed, not in view, or has had no hit for `max_hit_age_s` (the detector cannot
  see it: the tip covers the hole, it left the view), or when the window would cover more than
  `max_area_fraction` of the frame; so acquisition, identity selection and re-acquisition search
  the whole frame as before;
- at least every `full_every_s` the rest of the frame is searched too (`WindowPlan.rest`): the
  other tracks (look-alikes) keep their hits and stay alive;
- a window that finds nothing is followed by a full-frame search of the same frame
  (flightd.perception.detector.MeteredDetector), so a miss never costs the target a frame.

Window size: its half-side is the target's image radius plus a margin that grows with what makes
the prediction uncertain:

    half = margin_px + f (object_radius_m + n_sigma sigma) / z + f |v| / z |dt| + growth_px_per_s age

with f the focal length (px), z the target's depth in the camera, sigma the estimate's standard
deviation (largest axis), v the target's apparent velocity in the body (the camera moves by that
much relative to it), dt the time from the frame's capture to the estimate, and `age` the time since
the target's last hit. The detector widens the crop by its own guard band (what it needs round a
hit to find it exactly as in the full frame) and reports only the hits whose centres fall inside
the window; the hits of the rest-of-frame search are those outside it. Window plus rest therefore
give exactly the full frame's detections (tests/unit/perception/test_window.py).

Pure: no clock, bus or thread; every time is a message timestamp. `WindowPolicy` keeps only when
the last full-frame search ran.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flightd.schema import ConfigError, param

Rect = tuple[int, int, int, int]  # x, y, width, height in full-resolution pixels

# After acquisition: the mission aligns with, approaches or touches the followed target.
WINDOW_STATES = ("align", "approach", "contact", "hold")


@dataclass(frozen=True)
class WindowConfig:
    """Track-guided detection window (profile perception.detector.window)."""

    enabled: bool = param(
        True, doc="search only a window round the followed target's predicted pixel after acquisition"
    )
    states: tuple[str, ...] = param(
        WINDOW_STATES,
        doc="mission states in which the window may be used (every other state, or no mission: full frames)",
    )
    full_every_s: float = param(
        0.5,
        "s",
        0.0,
        60.0,
        "search the rest of the frame at least this often while windowed (keeps the other tracks; "
        "below tracking.confirm_timeout_s); 0 = every frame",
    )
    background_rest: bool = param(
        True,
        doc="live loop: the rest-of-frame search runs on a background thread after the window's hits "
        "are out, as a second batch of the same frame (lockstep and replay: one merged batch)",
    )
    margin_px: float = param(40.0, "px", 0.0, 2000.0, "window half-side beyond the target's own extent")
    object_radius_m: float = param(
        0.02, "m", 0.0, 1.0, "the target's extent round its estimate (the hole and its block)"
    )
    n_sigma: float = param(3.0, "sigma", 0.0, 20.0, "estimate uncertainty added to the half-side")
    growth_px_per_s: float = param(
        200.0, "px/s", 0.0, 100000.0, "half-side growth per second since the target's last hit"
    )
    max_hit_age_s: float = param(
        0.5, "s", 0.0, 10.0, "no window when the followed target's last hit is older than this"
    )
    max_estimate_age_s: float = param(
        0.5, "s", 0.0, 10.0, "no window when the estimate and the frame are further apart in time"
    )
    min_half_px: float = param(24.0, "px", 1.0, 5000.0, "smallest window half-side")
    max_area_fraction: float = param(
        0.3, "", 0.0, 1.0, "a window covering more of the frame than this searches the full frame"
    )

    def validate(self) -> None:
        unknown = [s for s in self.states if s not in _MISSION_STATES]
        if unknown:
            raise ConfigError(
                f"{unknown[0]!r} is not a mission state (one of {', '.join(_MISSION_STATES)})", key="states"
            )


# The mission's state names (flightd.mission.core.MissionState), as MissionStatus carries them.
_MISSION_STATES = (
    "idle",
    "acquire",
    "align",
    "approach",
    "contact",
    "hold",
    "retreat",
    "done",
    "abort",
    "recover",
)


class Target(Protocol):
    """What the policy reads of the tracker's estimate (flightd.tracking.core.TrackEstimate)."""

    @property
    def t_s(self) -> float: ...
    @property
    def valid(self) -> bool: ...
    @property
    def confirmed(self) -> bool: ...
    @property
    def in_fov(self) -> bool: ...
    @property
    def p_cam_m(self) -> tuple[float, float, float]: ...
    @property
    def v_body_frd_mps(self) -> tuple[float, float, float]: ...
    @property
    def var_world_m2(self) -> tuple[float, float, float]: ...
    @property
    def last_hit_t_s(self) -> float: ...


class Projector(Protocol):
    """A camera model: flightd.perception.camera.KannalaBrandtCamera."""

    width: int
    height: int
    fx: float
    fy: float

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True, slots=True)
class WindowPlan:
    """One frame's search: `window` None = the full frame; `rest` = also the rest of the frame."""

    window: Rect | None
    rest: bool
    reason: str  # window | periodic | disabled | mission | no_target | stale | behind | too_large


def window_rect(u_px: float, v_px: float, half_px: float, width_px: int, height_px: int) -> Rect | None:
    """The square of half-side `half_px` round (u, v) (pixel-index convention), in whole pixels
    covering it, clipped to the image; None when nothing of it lies inside."""
    x0 = max(0, math.floor(u_px - half_px))
    y0 = max(0, math.floor(v_px - half_px))
    x1 = min(width_px, math.ceil(u_px + half_px) + 1)
    y1 = min(height_px, math.ceil(v_px + half_px) + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def half_side_px(cfg: WindowConfig, target: Target, frame_t_s: float, f_px: float, z_m: float) -> float:
    """The window's half-side for `target` in a frame captured at `frame_t_s` (module docstring)."""
    sigma = math.sqrt(max(0.0, max(target.var_world_m2)))
    speed = math.sqrt(sum(c * c for c in target.v_body_frd_mps))
    dt = abs(target.t_s - frame_t_s)
    age = max(0.0, frame_t_s - target.last_hit_t_s)
    half = (
        cfg.margin_px
        + f_px * (cfg.object_radius_m + cfg.n_sigma * sigma) / z_m
        + f_px * speed / z_m * dt
        + cfg.growth_px_per_s * age
    )
    return max(cfg.min_half_px, half)


class WindowPolicy:
    """Full frame or window, frame by frame (module docstring). Pure: times come from the messages."""

    def __init__(self, config: WindowConfig, camera: Projector) -> None:
        config.validate()
        self.config = config
        self.camera = camera
        self.last_full_t_s = -math.inf
        self.reasons: dict[str, int] = {}  # plans by reason, for status()

    def _full(self, frame_t_s: float, reason: str) -> WindowPlan:
        self.last_full_t_s = frame_t_s
        self.reasons[reason] = self.reasons.get(reason, 0) + 1
        return WindowPlan(None, False, reason)

    def plan(
        self,
        frame_t_s: float,
        target: Target | None,
        mission_state: str | None,
        *,
        rest_possible: bool = True,
    ) -> WindowPlan:
        """The search for the frame captured at `frame_t_s`. `rest_possible` False (a rest-of-frame
        search is still running) postpones a due one to a later frame."""
        cfg, cam = self.config, self.camera
        if not cfg.enabled:
            return self._full(frame_t_s, "disabled")
        if mission_state is None or mission_state not in cfg.states:
            return self._full(frame_t_s, "mission")
        if target is None or not (target.valid and target.confirmed and target.in_fov):
            return self._full(frame_t_s, "no_target")
        if not (
            frame_t_s - target.last_hit_t_s <= cfg.max_hit_age_s
            and abs(target.t_s - frame_t_s) <= cfg.max_estimate_age_s
        ):
            return self._full(frame_t_s, "stale")  # NaN times compare False: full frame too
        p = target.p_cam_m
        z = p[2]
        if not (z > 1e-3 and all(math.isfinite(c) for c in p)):
            return self._full(frame_t_s, "behind")
        uv, front = cam.project(np.asarray([p], dtype=np.float64))
        u, v = float(uv[0, 0]), float(uv[0, 1])
        half = half_side_px(cfg, target, frame_t_s, max(cam.fx, cam.fy), z)
        rect = window_rect(u, v, half, cam.width, cam.height) if math.isfinite(half) else None
        if not front[0] or rect is None or not (math.isfinite(u) and math.isfinite(v)):
            return self._full(frame_t_s, "behind")
        if rect[2] * rect[3] > cfg.max_area_fraction * cam.width * cam.height:
            return self._full(frame_t_s, "too_large")
        if rest_possible and frame_t_s - self.last_full_t_s >= cfg.full_every_s:
            self.last_full_t_s = frame_t_s
            self.reasons["periodic"] = self.reasons.get("periodic", 0) + 1
            return WindowPlan(rect, True, "periodic")
        self.reasons["window"] = self.reasons.get("window", 0) + 1
        return WindowPlan(rect, False, "window")


def inside(rect: Rect, u_px: float, v_px: float) -> bool:
    """A hit's centre lies in the window (half-open in whole pixels: [x, x + w) x [y, y + h))."""
    x, y, w, h = rect
    return x <= u_px < x + w and y <= v_px < y + h


def crop_with_guard(rect: Rect, guard_px: int, width_px: int, height_px: int) -> Rect:
    """`rect` grown by `guard_px` on every side, clipped to the image."""
    x, y, w, h = rect
    x0, y0 = max(0, x - guard_px), max(0, y - guard_px)
    x1, y1 = min(width_px, x + w + guard_px), min(height_px, y + h + guard_px)
    return x0, y0, x1 - x0, y1 - y0
