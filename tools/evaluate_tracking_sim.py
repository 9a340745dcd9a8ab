"""Thesis Figure 4.3 in the simulator: target-estimator error binned by camera-to-target distance, for
every detector x update method x depth method.

    .venv/bin/python tools/evaluate_tracking_sim.py                      # table on stdout (defaults)
    .venv/bin/python tools/evaluate_tracking_sim.py --plot out/fig43.png --json out/fig43.json
    .venv/bin/python tools/evaluate_tracking_sim.py --seeds 1 --detectors blob --depths plane  # quick look
    .venv/bin/python tools/evaluate_tracking_sim.py --json -                                 # JSON on stdout

Setup (thesis 4.2: one recorded flight replayed through every tracker configuration). Per seed, a
deterministic scripted flight in the simulator's scene (default profiles/scenarios/thesis_eval.yaml,
the scene calibrated against the thesis's detector Table 4.1; --scene takes another scene or sim
scenario YAML): the vehicle hovers START_M (camera to hole) in front of the wall's target hole for
HOLD_S (the tracker's initialisation window), then approaches it at constant speed to END_M. On top
of that, a hand-held-like sway (tools/evaluate_tracker.py's `Sway`: translation 5-15 cm and rotation
2-6 deg per axis, 0.1-0.4 Hz, random phases), with the camera aimed at the hole before the sway's
rotation is applied, as an operator (or the visual servo) would keep it. The layout of the wall
(distractors, texture) is drawn from the seed too.

- Frames: RGB (1440 x 1080, Kannala-Brandt lens, motion blur from the true velocity) and ToF are
  rendered in-process from the TRUE pose (flightd.sim.scene) at DET_HZ of scene time, once per seed.
  Each detector runs once per frame (made by flightd.perception.detector.make_detector, `yolo` being
  its `onnx` type with the packaged model), each depth method once per ToF frame (plane fit =
  NormalEstimation, full fusion = DepthFusion, default DepthConfig), and every detector x depth pair
  is lifted into Detections3D as the perception task does (lift_detections with the ToF result of
  the same instant). These cached streams are then fed, identically, to each update method.
- Tracker: TargetTracker(TrackerConfig(update=...)) through its public API only; the tracking
  settings of the mission profile for a wall with distractors (max_tracks 16, selection
  nearest_aim), with aim_max_rad AIM_MAX_RAD so that the sway keeps the hole selectable; gate, noise
  model and timeouts at their defaults. Odometry at ODOM_HZ, detections delivered DETECTION_LATENCY_S
  after capture (the tracker aligns them with the pose at their capture time).
- Odometry: the tracker sees the true trajectory through tools/evaluate_tracker.py's
  `DriftingOdometry` (a VIO-fused EKF: position random walk 1 cm/sqrt(s), yaw random walk
  0.2 deg/sqrt(s), white noise on position 2 mm, velocity 2 cm/s, rates 0.01 rad/s); the truth is
  the undisturbed pose. Odometry noise is the same for every configuration of a seed.

Metric (thesis 4.2, as tools/evaluate_tracker.py): at every odometry tick after the tracker's
initialisation window, the distance between the estimate and the true target in the camera frame
(TrackEstimate.p_cam_m against the scene's hole seen from the true camera pose), binned by the TRUE
camera-to-target distance (BIN_EDGES_M: 0.5 m bins from 0.5 to 3.5 m; ticks outside are not
scored); per bin the mean over ticks with a valid estimate and the share of ticks that had one.
Ticks of all seeds are pooled. Empty bins (no valid tick) print as "-" and are null in the JSON.
No tick is removed: where `replace` runs away (thesis: "Error measurements where the target had
clearly unrecoverably deviated ... were removed"), the mean shows it; the JSON also holds medians.

Results (defaults: seeds 0-2, 32 s = 320 frames each, 3.6 -> 0.6 m; 231 s wall on the shared 2-core
machine, ~165 s of it rendering + detectors + depth, ~80 s the 48 tracker runs; docs/fig43_tracker_sim.png
and .json). Mean error in cm; every cell had a valid estimate on 100 % of its ticks:

    detector depth   update       0.5-1  1-1.5  1.5-2  2-2.5  2.5-3  3-3.5 m
    blob     plane   replace        1.2    1.2    1.3    1.2    1.2    2.6
    blob     plane   average        1.7    1.6    1.5    1.4    1.7    2.8
    blob     plane   kde_average    1.7    1.6    1.5    1.4    1.7    2.8
    blob     plane   kalman         1.5    1.5    1.5    1.5    1.8    2.8
    blob     fusion  replace        0.8    0.9    1.0    1.0    1.1    2.5
    blob     fusion  average        1.4    1.4    1.3    1.3    1.6    2.7
    blob     fusion  kde_average    1.4    1.4    1.3    1.3    1.6    2.7
    blob     fusion  kalman         1.1    1.2    1.2    1.4    1.7    2.7
    yolo     plane   replace        1.2    1.2    1.3    1.2    1.2    1.3
    yolo     plane   average        1.7    1.6    1.5    1.4    1.7    1.5
    yolo     plane   kde_average    1.7    1.6    1.5    1.4    1.7    1.5
    yolo     plane   kalman         1.5    1.5    1.5    1.5    1.8    1.5
    yolo     fusion  replace        0.8    0.9    1.0    1.0    1.1    1.2
    yolo     fusion  average        1.4    1.4    1.3    1.3    1.6    1.4
    yolo     fusion  kde_average    1.4    1.4    1.3    1.3    1.6    1.4
    yolo     fusion  kalman         1.1    1.2    1.2    1.4    1.7    1.4

    streams: blob ~10 off-target points per frame, a point on the hole in 98-100 % of the frames
    of every bin; yolo 0.07 off-target per frame, on the hole in 100 % (92 % at 0.5-1 m).

What this does and does not reproduce of the thesis's Figure 4.3:
- Close up the level matches (thesis: 1.1-1.2 cm), but the error does not grow in proportion to the
  distance (thesis: ~20 cm at 3 m). The simulated chain lacks most of the causes the thesis lists:
  the rendered hole is found to well under a millimetre across the line of sight and lifted with
  exact intrinsics, extrinsics and timing, and the plane fit / fusion average the ToF's 1 % range
  noise away. What is left is (a) a depth bias: the hole's opening is on the block face, 1 cm proud
  of the wall, and the plane fit lifts it onto the wall plane (1.0 cm too far at every range); full
  fusion sees part of the block and lands 0.3-0.9 cm too far (more at range, where the block covers
  fewer depth pixels), which is why fusion beats the plane fit here by up to ~0.4 cm (thesis: the
  depth method "had absolutely no influence"); (b) odometry
  drift over the detections an estimate still holds: replace (the last detection only) is best,
  average / kde_average (10 detections, ~1 s at 10 Hz) and kalman carry ~1 s of drift (+0.3-0.5 cm).
- replace does not diverge with the blob detector here: with the tracker's default gate (at least
  10 cm) no blob outlier falls inside the gate around the hole (the scene keeps distractors 5 cm
  clear of the block and the hole is detected in ~98 % of frames, so the nearest detection in the
  gate is the hole). The thesis's runaway needs look-alikes next to the target (its Fig. 4.2).
- average and kde_average agree to 0.01 cm: a track's last 10 hole detections lie within a few mm of
  each other, so the KDE weights are uniform.
- The only detector effect is blob at 3-3.5 m (means 2.5-2.8 cm, medians 1.2-1.5 cm): with seed 0 the
  blob detector misses the hole during the hover at ~3.7 m, so the only confirmed tracks are
  distractors, and nearest_aim follows one ~0.7 m from the hole (11 deg off the axis, inside
  AIM_MAX_RAD) until the hole's own track is confirmed at ~3.45 m (t ~ 3.5 s) and taken over. Most of
  that episode lies beyond 3.5 m and is not scored; its tail is. YOLO, with almost no outliers, has no
  such episode (thesis: with YOLO "any benefits of the more robust update methods are mostly negated").
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.geometry import q_conj, q_from_euler, q_mul, q_to_rotvec
from flightd.msgs import Detections, Detections3D, Odometry, Quat, ToFFrame
from flightd.perception.depth import DepthConfig, DepthFusion, DepthSource, NormalEstimation, lift_detections
from flightd.perception.detector import DetectorConfig, MeteredDetector, make_detector
from flightd.perception.extrinsics import RigExtrinsics, inv_T, make_T, rot_from_quat
from flightd.sim.scene import Scene, SceneConfig
from flightd.sim.sensors import Snapshot, camera_pose
from flightd.tracking import TargetTracker, TrackerConfig
from tools.evaluate_detectors import load_scene_config
from tools.evaluate_tracker import GATES, UPDATES, DriftingOdometry, Sway

F64 = NDArray[np.float64]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENE = REPO / "profiles" / "scenarios" / "thesis_eval.yaml"

DETECTORS = ("blob", "yolo")
DETECTOR_TYPE = {"blob": "blob", "yolo": "onnx"}  # our names -> DetectorConfig.type
DEPTHS = ("plane", "fusion")
BIN_EDGES_M = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)
ODOM_HZ, DET_HZ = 100.0, 10.0
DETECTION_LATENCY_S = 0.05  # capture -> tracker (detector + depth lift)
START_M, END_M = 3.6, 0.6  # nominal camera-to-hole distance at the start and the end of the approach
HOLD_S = 2.0  # hover at START_M first: the tracker's initialisation window (1.5 s) and confirmation
DURATION_S = 32.0  # hold + approach, per seed
ARM_TILT_RAD = 0.0  # the camera looks along body +x
AIM_MAX_RAD = 0.2  # nearest_aim: the sway (up to ~6 deg per axis) keeps the hole within this
HIT_RADIUS_M, HIT_RADIUS_PER_M = 0.03, 0.02  # a lifted point this close to the true hole is "on target"


# --- metric (pure) --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BinScore:
    """One distance bin [lo_m, hi_m): ticks, ticks with a valid estimate, and their error."""

    lo_m: float
    hi_m: float
    ticks: int
    valid: int
    valid_share: float  # valid / ticks; NaN without ticks
    mean_error_m: float  # over valid ticks; NaN without any
    median_error_m: float  # over valid ticks; NaN without any


def bin_edges(lo_m: float, hi_m: float, width_m: float) -> tuple[float, ...]:
    """Edges lo, lo + width, ..., hi (hi - lo must be a whole number of widths)."""
    n = round((hi_m - lo_m) / width_m)
    if n < 1 or not math.isclose(lo_m + n * width_m, hi_m, abs_tol=1e-9):
        raise ValueError(f"[{lo_m}, {hi_m}] is not a whole number of {width_m} m bins")
    return tuple(round(lo_m + i * width_m, 9) for i in range(n + 1))


def bin_index(distance_m: ArrayLike, edges: Sequence[float]) -> NDArray[np.int64]:
    """Bin of each distance: i for edges[i] <= d < edges[i + 1], -1 outside (and for NaN)."""
    d = np.asarray(distance_m, dtype=np.float64).ravel()
    e = np.asarray(edges, dtype=np.float64)
    idx = np.searchsorted(e, d, side="right") - 1
    idx[(idx >= len(e) - 1) | ~np.isfinite(d)] = -1
    return idx.astype(np.int64)


def score_bins(distance_m: ArrayLike, error_m: ArrayLike, edges: Sequence[float]) -> tuple[BinScore, ...]:
    """Per distance bin: ticks, valid ticks (finite error; NaN = no valid estimate) and error stats."""
    d = np.asarray(distance_m, dtype=np.float64).ravel()
    err = np.asarray(error_m, dtype=np.float64).ravel()
    if d.shape != err.shape:
        raise ValueError(f"distance {d.shape} and error {err.shape} differ in length")
    idx = bin_index(d, edges)
    out = []
    for i in range(len(edges) - 1):
        e = err[idx == i]
        ok = e[np.isfinite(e)]
        out.append(
            BinScore(
                lo_m=float(edges[i]),
                hi_m=float(edges[i + 1]),
                ticks=len(e),
                valid=len(ok),
                valid_share=len(ok) / len(e) if len(e) else math.nan,
                mean_error_m=float(ok.mean()) if len(ok) else math.nan,
                median_error_m=float(np.median(ok)) if len(ok) else math.nan,
            )
        )
    return tuple(out)


def camera_frame_error(p_est_cam: ArrayLike, p_true_cam: ArrayLike, valid: ArrayLike) -> F64:
    """|estimate - truth| per tick (camera frame), NaN where the estimate is not valid."""
    est = np.asarray(p_est_cam, dtype=np.float64).reshape(-1, 3)
    true = np.asarray(p_true_cam, dtype=np.float64).reshape(-1, 3)
    ok = np.asarray(valid, dtype=bool).ravel()
    err = np.linalg.norm(est - true, axis=1)
    err[~ok] = np.nan
    return err


# --- the scripted flight ----------------------------------------------------------------------------


def q_aim(r_ned_m: F64, cam_down_m: float) -> Quat:
    """Attitude (no roll) that puts a point r_ned_m away from the body origin on the optical axis of a
    camera looking along body +x from (any, 0, cam_down_m) in the body (FRD).

    The yaw faces r; in that vertical plane, with pitch theta, the body z axis is (sin, cos) theta in
    (horizontal, down), and the point is on the axis when r . z_body = cam_down_m:
    h sin(theta) + r_z cos(theta) = cam_down_m, so theta = asin(cam_down_m / |r|) - atan2(r_z, h).
    """
    h = math.hypot(float(r_ned_m[0]), float(r_ned_m[1]))
    theta = math.asin(cam_down_m / float(np.linalg.norm(r_ned_m))) - math.atan2(float(r_ned_m[2]), h)
    return q_from_euler(0.0, theta, math.atan2(float(r_ned_m[1]), float(r_ned_m[0])))


@dataclass(frozen=True)
class Approach:
    """Hover at start_m, approach the hole to end_m at constant speed, sway on top, camera aimed at
    the hole (before the sway's rotation). Distances are camera to hole along the wall normal."""

    hole_ned_m: F64
    out_ned: F64  # unit wall normal, out of the wall into the room
    T_body_cam: F64
    sway: Sway
    start_m: float = START_M
    end_m: float = END_M
    hold_s: float = HOLD_S
    duration_s: float = DURATION_S

    def range_m(self, t: float) -> float:
        s = min(max((t - self.hold_s) / max(self.duration_s - self.hold_s, 1e-9), 0.0), 1.0)
        return self.start_m + (self.end_m - self.start_m) * s

    def p(self, t: float) -> F64:
        cam = self.T_body_cam[:3, 3]
        nominal = self.hole_ned_m + (self.range_m(t) + cam[0]) * self.out_ned - np.array([0.0, 0.0, cam[2]])
        return nominal + self.sway.offset(t)

    def q(self, t: float) -> Quat:
        # aim the camera (ahead of and above the body origin), then sway about the body origin
        aim = q_aim(self.hole_ned_m - self.p(t), float(self.T_body_cam[2, 3]))
        return q_mul(aim, self.sway.q(t))

    def v(self, t: float) -> F64:
        h = 1e-4
        return (self.p(t + h) - self.p(t - h)) / (2 * h)

    def w(self, t: float) -> F64:
        h = 1e-4  # body rates: rotvec(q(t-h)^-1 q(t+h)) / 2h
        return np.asarray(q_to_rotvec(q_mul(q_conj(self.q(t - h)), self.q(t + h)))) / (2 * h)

    def snapshot(self, t: float) -> Snapshot:
        p, v, w = self.p(t), self.v(t), self.w(t)
        return Snapshot(
            t,
            (float(p[0]), float(p[1]), float(p[2])),
            (float(v[0]), float(v[1]), float(v[2])),
            self.q(t),
            (float(w[0]), float(w[1]), float(w[2])),
            ARM_TILT_RAD,
        )


def make_approach(scene: Scene, rig: RigExtrinsics, rng: np.random.Generator, **kw: float) -> Approach:
    _, out = scene.wall_plane_world()
    return Approach(scene.hole_positions_world()[0], out, rig.T_body_cam(ARM_TILT_RAD), Sway.draw(rng), **kw)


def true_target_cam(snap: Snapshot, rig: RigExtrinsics, hole_ned_m: F64) -> F64:
    """The hole in the camera frame of the true pose."""
    T_cam_world = inv_T(make_T(rot_from_quat(snap.q_wxyz), snap.p_ned_m) @ rig.T_body_cam(snap.tilt_rad))
    return T_cam_world[:3, :3] @ hole_ned_m + T_cam_world[:3, 3]


# --- perception, once per frame ---------------------------------------------------------------------


def mean_by_bin(distance_m: ArrayLike, values: ArrayLike, edges: Sequence[float]) -> F64:
    """Mean of `values` over the samples of each distance bin; NaN for a bin without samples."""
    v = np.asarray(values, dtype=np.float64).ravel()
    idx = bin_index(distance_m, edges)
    if idx.shape != v.shape:
        raise ValueError(f"distance {idx.shape} and values {v.shape} differ in length")
    return np.array([v[idx == i].mean() if (idx == i).any() else math.nan for i in range(len(edges) - 1)])


@dataclass
class StreamStats:
    """What one detector x depth stream delivered, one entry per frame (all frames of all seeds)."""

    distance_m: list[float] = field(default_factory=list)  # true camera-to-hole distance
    points: list[int] = field(default_factory=list)
    valid_points: list[int] = field(default_factory=list)  # with depth
    on_target: list[bool] = field(default_factory=list)  # a valid point within the hit radius of the hole
    off_target: list[int] = field(default_factory=list)  # valid points not within it

    def add(self, distance_m: float, points: int, valid: int, on_target: bool, off_target: int) -> None:
        self.distance_m.append(distance_m)
        self.points.append(points)
        self.valid_points.append(valid)
        self.on_target.append(on_target)
        self.off_target.append(off_target)

    def extend(self, other: StreamStats) -> None:
        for f in ("distance_m", "points", "valid_points", "on_target", "off_target"):
            getattr(self, f).extend(getattr(other, f))

    @property
    def frames(self) -> int:
        return len(self.distance_m)

    def as_dict(self, edges: Sequence[float]) -> dict[str, Any]:
        f = max(self.frames, 1)
        return {
            "frames": self.frames,
            "points_per_frame": round(sum(self.points) / f, 3),
            "valid_depth_share": round(sum(self.valid_points) / max(sum(self.points), 1), 4),
            "on_target_share": round(sum(self.on_target) / f, 4),
            "off_target_per_frame": round(sum(self.off_target) / f, 3),
            "on_target_share_by_bin": [
                _clean(x) for x in mean_by_bin(self.distance_m, self.on_target, edges)
            ],
            "off_target_per_frame_by_bin": [
                _clean(x) for x in mean_by_bin(self.distance_m, self.off_target, edges)
            ],
        }


@dataclass
class SeedStreams:
    """One seed's cached inputs: detection streams per (detector, depth), odometry and truth per tick."""

    detections: dict[tuple[str, str], list[Detections3D]]
    odometry: list[Odometry]
    truth_cam: F64  # (ticks, 3)
    truth_distance_m: F64  # (ticks,)
    stats: dict[tuple[str, str], StreamStats] = field(default_factory=dict)


def make_detectors(names: Sequence[str]) -> dict[str, MeteredDetector]:
    return {n: make_detector(DetectorConfig(type=DETECTOR_TYPE[n])) for n in names}


def render_seed(
    scene: Scene,
    rig: RigExtrinsics,
    approach: Approach,
    detectors: dict[str, MeteredDetector],
    depths: Sequence[str],
    odometry_rng: np.random.Generator,
    progress: bool = True,
    label: str = "",
) -> SeedStreams:
    """Render every frame once, run each detector and depth method once on it, lift every pair."""
    dc = DepthConfig()
    plane = NormalEstimation(dc.plane, scene.camera, rig)
    fusion = DepthFusion(dc.fusion, scene.camera, rig)
    n_frames = round(approach.duration_s * DET_HZ)
    streams: dict[tuple[str, str], list[Detections3D]] = {(d, m): [] for d in detectors for m in depths}
    stats = {k: StreamStats() for k in streams}
    T_world_tof_body = rig.T_body_tof()
    for k in tqdm(range(n_frames), desc=f"frames {label}", unit="frame", disable=not progress, leave=False):
        t = k / DET_HZ
        snap = approach.snapshot(t)
        T_world_cam, v_world, w_cam = camera_pose(rig, snap)
        image, _truth = scene.render_rgb(T_world_cam, v_world, w_cam, t_s=t)
        T_world_tof = make_T(rot_from_quat(snap.q_wxyz), snap.p_ned_m) @ T_world_tof_body
        tof = ToFFrame(t, k, scene.render_tof(T_world_tof, t))
        sources: dict[str, DepthSource] = {}
        if "plane" in depths:
            sources["plane"] = plane.estimate(tof, ARM_TILT_RAD)
        if "fusion" in depths:
            sources["fusion"] = fusion.fuse(tof, ARM_TILT_RAD)
        p_true = true_target_cam(snap, rig, approach.hole_ned_m)
        hit_r = HIT_RADIUS_M + HIT_RADIUS_PER_M * float(np.linalg.norm(p_true))
        for det_name, det in detectors.items():
            dets: Detections = det.detect(image, t, k)
            for depth_name, src in sources.items():
                d3 = lift_detections(src, dets)
                streams[det_name, depth_name].append(d3)
                st = stats[det_name, depth_name]
                pts = np.array([p.p_cam_m for p in d3.points if p.valid], dtype=np.float64).reshape(-1, 3)
                near = np.linalg.norm(pts - p_true, axis=1) <= hit_r
                st.add(
                    float(np.linalg.norm(p_true)),
                    len(d3.points),
                    len(pts),
                    bool(near.any()),
                    int((~near).sum()),
                )
    # Odometry and truth at every tick (the truth from the undisturbed pose).
    n_ticks = round(approach.duration_s * ODOM_HZ)
    odo = DriftingOdometry(odometry_rng, 1.0 / ODOM_HZ)
    odometry, truth = [], np.empty((n_ticks, 3))
    for i in range(n_ticks):
        t = i / ODOM_HZ
        odometry.append(odo.report(t, approach.p(t), approach.v(t), approach.q(t), approach.w(t)))
        truth[i] = true_target_cam(approach.snapshot(t), rig, approach.hole_ned_m)
    return SeedStreams(streams, odometry, truth, np.linalg.norm(truth, axis=1), stats)


# --- tracker runs (cheap) -----------------------------------------------------------------------------


def tracker_config(update: str, gate: str | None = None) -> TrackerConfig:
    """The tracker of one configuration: the mission profile's multi-target selection (see above)."""
    cfg = TrackerConfig(update=update, max_tracks=16, selection="nearest_aim", aim_max_rad=AIM_MAX_RAD)
    return cfg if gate is None else replace(cfg, gate=gate)


def run_tracker(
    cfg: TrackerConfig, odometry: Sequence[Odometry], detections: Sequence[Detections3D], T_body_cam: F64
) -> tuple[F64, NDArray[np.bool_]]:
    """Feed odometry at every tick and each detection frame DETECTION_LATENCY_S after its capture;
    (estimate in the camera frame per tick (NaN where invalid), valid per tick)."""
    tr = TargetTracker(cfg)
    delay = round(DETECTION_LATENCY_S * ODOM_HZ)
    per_frame = round(ODOM_HZ / DET_HZ)
    due = {k * per_frame + delay: d3 for k, d3 in enumerate(detections)}
    est = np.full((len(odometry), 3), np.nan)
    valid = np.zeros(len(odometry), dtype=bool)
    for i, odom in enumerate(odometry):
        tr.on_odometry(odom)
        d3 = due.get(i)
        if d3 is not None:
            tr.on_detections(d3, T_body_cam)
        e = tr.predict(odom.t_s)
        if e.valid:
            est[i] = e.p_cam_m
            valid[i] = True
    return est, valid


# --- evaluation ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    seeds: int = 3
    seed: int = 0
    duration_s: float = DURATION_S
    hold_s: float = HOLD_S
    start_m: float = START_M
    end_m: float = END_M
    detectors: tuple[str, ...] = DETECTORS
    depths: tuple[str, ...] = DEPTHS
    updates: tuple[str, ...] = UPDATES
    edges: tuple[float, ...] = BIN_EDGES_M
    gate: str | None = None  # None: TrackerConfig's default


@dataclass
class Results:
    spec: RunSpec
    bins: dict[tuple[str, str, str], tuple[BinScore, ...]]  # (detector, depth, update) -> per bin
    stats: dict[tuple[str, str], StreamStats]
    timing_s: dict[str, float]


def evaluate(scene_cfg: SceneConfig, spec: RunSpec, progress: bool = True) -> Results:
    rig = RigExtrinsics()
    T_body_cam = rig.T_body_cam(ARM_TILT_RAD)
    detectors = make_detectors(spec.detectors)
    init_ticks = round(TrackerConfig().init_window_s * ODOM_HZ)
    dist: dict[tuple[str, str, str], list[F64]] = {}
    errs: dict[tuple[str, str, str], list[F64]] = {}
    stats = {(d, m): StreamStats() for d in spec.detectors for m in spec.depths}
    t_perception = t_tracker = 0.0
    for s in range(spec.seeds):
        seed = spec.seed + s
        t0 = time.perf_counter()
        scene = Scene(scene_cfg, seed=seed)
        approach = make_approach(
            scene,
            rig,
            np.random.default_rng([seed, 0]),
            start_m=spec.start_m,
            end_m=spec.end_m,
            hold_s=spec.hold_s,
            duration_s=spec.duration_s,
        )
        streams = render_seed(
            scene,
            rig,
            approach,
            detectors,
            spec.depths,
            np.random.default_rng([seed, 1]),
            progress,
            f"seed {seed}",
        )
        for k, st in streams.stats.items():
            stats[k].extend(st)
        t1 = time.perf_counter()
        combos = [(d, m, u) for d in spec.detectors for m in spec.depths for u in spec.updates]
        for d, m, u in tqdm(combos, desc=f"trackers seed {seed}", disable=not progress, leave=False):
            est, valid = run_tracker(
                tracker_config(u, spec.gate), streams.odometry, streams.detections[d, m], T_body_cam
            )
            e = camera_frame_error(est, streams.truth_cam, valid)
            dist.setdefault((d, m, u), []).append(streams.truth_distance_m[init_ticks:])
            errs.setdefault((d, m, u), []).append(e[init_ticks:])
        t_perception += t1 - t0
        t_tracker += time.perf_counter() - t1
    bins = {k: score_bins(np.concatenate(dist[k]), np.concatenate(errs[k]), spec.edges) for k in dist}
    return Results(spec, bins, stats, {"perception_s": t_perception, "trackers_s": t_tracker})


# --- output -------------------------------------------------------------------------------------------


def _cell(b: BinScore) -> str:
    if b.ticks == 0:
        return f"{'-':>8} (  - )"
    err = f"{100 * b.mean_error_m:8.1f}" if b.valid else f"{'-':>8}"
    return f"{err} ({100 * b.valid_share:3.0f}%)"


def format_table(res: Results) -> str:
    """Mean error (cm) per distance bin and, in brackets, the share of ticks with a valid estimate."""
    e = res.spec.edges
    head = f"{'detector':<8} {'depth':<7} {'update':<12}" + "".join(
        f" | {f'{e[i]:g}-{e[i + 1]:g} m':>14}" for i in range(len(e) - 1)
    )
    lines = ["mean estimate error in the camera frame, cm (share of ticks with a valid estimate)", head]
    lines.append("-" * len(head))
    for (d, m, u), bins in res.bins.items():
        lines.append(f"{d:<8} {m:<7} {u:<12}" + "".join(f" | {_cell(b):>14}" for b in bins))
    lines.append("")
    lines.append(
        "detection streams: frames, points / frame, share of frames with a point on the hole (per bin), "
        "off-target points / frame"
    )
    for (d, m), st in res.stats.items():
        j = st.as_dict(e)
        by_bin = " ".join("  - " if x is None else f"{100 * x:3.0f}" for x in j["on_target_share_by_bin"])
        lines.append(
            f"  {d:<5} {m:<7} {st.frames:6d}  {j['points_per_frame']:6.2f}  "
            f"{100 * j['on_target_share']:5.1f} % ({by_bin})  {j['off_target_per_frame']:6.2f}"
        )
    return "\n".join(lines)


def _clean(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None


def to_json(res: Results, meta: dict[str, Any]) -> dict[str, Any]:
    """One JSON-able object: the run's settings, per combination its bins, the detection streams."""
    return {
        "meta": {**meta, **{k: list(v) if isinstance(v, tuple) else v for k, v in asdict(res.spec).items()}},
        "timing_s": {k: round(v, 2) for k, v in res.timing_s.items()},
        "rows": [
            {
                "detector": d,
                "depth": m,
                "update": u,
                "bins": [
                    {k: _clean(v) if isinstance(v, float) else v for k, v in asdict(b).items()} for b in bins
                ],
            }
            for (d, m, u), bins in res.bins.items()
        ],
        "streams": [
            {"detector": d, "depth": m, **st.as_dict(res.spec.edges)} for (d, m), st in res.stats.items()
        ],
    }


def plot(res: Results, path: Path) -> None:
    """One panel per detector x depth method, mean error vs distance bin, a line per update method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    spec = res.spec
    style = {"replace": "-", "average": "--", "kde_average": ":", "kalman": "-."}  # average ~ kde_average
    centres = [0.5 * (a + b) for a, b in zip(spec.edges[:-1], spec.edges[1:], strict=True)]
    fig, axes = plt.subplots(
        len(spec.detectors),
        len(spec.depths),
        figsize=(5 * len(spec.depths), 3.8 * len(spec.detectors)),
        sharex=True,
        sharey=True,
        squeeze=False,
    )
    for r, d in enumerate(spec.detectors):
        for c, m in enumerate(spec.depths):
            ax = axes[r][c]
            for u in spec.updates:
                y = [100 * b.mean_error_m if b.valid else math.nan for b in res.bins[d, m, u]]
                ax.plot(centres, y, style.get(u, "-"), marker="o", label=u)
            ax.set_title(f"{d} detector, {m} depth")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            cm = FuncFormatter(lambda v, _: f"{v:g}")
            ax.yaxis.set_major_formatter(cm)
            ax.yaxis.set_minor_formatter(cm)
            ax.set_xticks(spec.edges)
            if r == len(spec.detectors) - 1:
                ax.set_xlabel("true camera-to-target distance (m)")
            if c == 0:
                ax.set_ylabel("mean estimate error (cm)")
    axes[0][-1].legend(title="update")
    fig.suptitle(
        f"Tracker error vs distance, simulated approach ({spec.seeds} seed{'s' * (spec.seeds != 1)}, "
        "drifting odometry); cf. thesis Fig. 4.3"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _repo_relative(path: Path) -> str:
    p = path.resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(path)


def _choices(ap: argparse.ArgumentParser, opt: str, value: str, allowed: Sequence[str]) -> tuple[str, ...]:
    got = tuple(x for x in value.split(",") if x)
    bad = [x for x in got if x not in allowed]
    if not got or bad:
        ap.error(f"{opt}: unknown {bad or value!r}, allowed a comma-separated subset of {','.join(allowed)}")
    return got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=RunSpec.seeds, help="flights (scene layouts, sways, noise)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--duration", type=float, default=DURATION_S, help="seconds per flight (hold + approach)")
    ap.add_argument("--frames", type=int, default=None, help="detection frames per flight (sets --duration)")
    ap.add_argument("--hold", type=float, default=HOLD_S, help="hover at --start before approaching (s)")
    ap.add_argument("--start", type=float, default=START_M, help="camera-to-hole distance at the start (m)")
    ap.add_argument("--end", type=float, default=END_M, help="camera-to-hole distance at the end (m)")
    ap.add_argument("--bin-width", type=float, default=0.5, help="distance bin width (m), from 0.5 to 3.5 m")
    ap.add_argument("--detectors", default=",".join(DETECTORS), help="subset of " + ",".join(DETECTORS))
    ap.add_argument("--depths", default=",".join(DEPTHS), help="subset of " + ",".join(DEPTHS))
    ap.add_argument("--updates", default=",".join(UPDATES), help="subset of " + ",".join(UPDATES))
    ap.add_argument("--gate", choices=GATES, default=None, help="tracker gate (default: TrackerConfig's)")
    ap.add_argument(
        "--scene",
        type=Path,
        default=DEFAULT_SCENE,
        help="SceneConfig YAML or sim scenario YAML (its scene: section); default thesis_eval.yaml",
    )
    ap.add_argument(
        "--json", type=str, default=None, metavar="FILE", help="write the results as JSON ('-': stdout)"
    )
    ap.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="write the figure here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)
    duration = a.frames / DET_HZ if a.frames is not None else a.duration
    if a.seeds < 1 or duration <= a.hold or a.hold < 0:
        ap.error("need --seeds >= 1 and a flight longer than --hold")
    try:
        edges = bin_edges(BIN_EDGES_M[0], BIN_EDGES_M[-1], a.bin_width)
    except ValueError as e:
        ap.error(f"--bin-width: {e}")
    spec = RunSpec(
        seeds=a.seeds,
        seed=a.seed,
        duration_s=duration,
        hold_s=a.hold,
        start_m=a.start,
        end_m=a.end,
        detectors=_choices(ap, "--detectors", a.detectors, DETECTORS),
        depths=_choices(ap, "--depths", a.depths, DEPTHS),
        updates=_choices(ap, "--updates", a.updates, UPDATES),
        edges=edges,
        gate=a.gate,
    )
    to_stdout = a.json == "-"
    t0 = time.perf_counter()
    # With JSON on stdout, whatever the modules print on the way (the daemon's log lines) goes to stderr.
    with contextlib.redirect_stdout(sys.stderr) if to_stdout else contextlib.nullcontext():
        res = evaluate(load_scene_config(a.scene), spec, progress=not a.no_progress)
    res = replace(res, timing_s={**res.timing_s, "total_s": time.perf_counter() - t0})
    if not to_stdout:
        print(format_table(res))
        print(
            f"\n{spec.seeds} seed(s) x {round(duration * DET_HZ)} frames in {res.timing_s['total_s']:.0f} s"
        )
    if a.json is not None:
        text = json.dumps(to_json(res, {"scene": _repo_relative(a.scene)}), indent=2)
        if to_stdout:
            print(text)
        else:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(text + "\n")
    if a.plot is not None:
        plot(res, a.plot)
        if not to_stdout:
            print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
