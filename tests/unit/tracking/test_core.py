"""Target tracker core: initialisation, gating, update methods, prediction, reset, selection,
timestamp alignment and bad data (no asyncio, no clock: time comes from the messages)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.geometry import q_from_euler, q_from_rotvec, q_mul, q_rotate
from flightd.msgs import Detections3D, Odometry, TargetPoint
from flightd.schema import ConfigError, load
from flightd.tracking import (
    ResetReason,
    TargetState,
    TargetTracker,
    TrackerConfig,
    kde_mode,
    rigid_body_velocity_frd,
)

from .scene import T_BODY_CAM, DetectorModel, Motion, run, target_ahead

HOVER = Motion()


def frame_of(t: float, motion: Motion, targets: list[np.ndarray], frame_id: int = 0) -> Detections3D:
    """Noise-free detections of `targets` at capture time t."""
    pts = tuple(
        TargetPoint(tuple(float(c) for c in motion.to_cam(t, p)[0]), True, 0.0, 0.0, 1.0)  # type: ignore[arg-type]
        for p in targets
    )
    return Detections3D(t, frame_id, pts)


def initialised(
    cfg: TrackerConfig, motion: Motion, targets: list[np.ndarray], until_s: float = 2.0
) -> TargetTracker:
    """A tracker fed noise-free detections of `targets` at 10 Hz until it has a track per target."""
    tr = TargetTracker(cfg)
    run(tr, motion, until_s, lambda t, i: frame_of(t, motion, targets, i))
    assert tr.status().tracks == len(targets)
    return tr


def err_m(p: tuple[float, float, float], truth: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(p) - truth))


# --- configuration ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"gate_radius_m": 7.0}, r"gate_radius_m must be in \[0.005, 5\] m, is 7.0"),
        ({"gate": "circle"}, r"gate must be one of \['fixed', 'proportional', 'mahalanobis'\], is 'circle'"),
        ({"update": "median"}, r"update must be one of .*'kalman'\], is 'median'"),
        ({"history_n": 0}, r"history_n must be in \[1, 200\], is 0"),
        ({"kde_bandwidth_m": math.nan}, r"kde_bandwidth_m must be a finite number, is nan"),
        ({"pose_history_s": 0.1, "odometry_timeout_s": 0.5}, r"pose_history_s \(0.1\) must be at least"),
    ],
)
def test_bad_config_raises_at_construction_with_expected_and_actual(kw, match):
    # Given a config value outside its declared range / choices
    # When the tracker is built, Then it refuses with the allowed values and the value given
    with pytest.raises(ConfigError, match=match):
        TargetTracker(TrackerConfig(**kw))


def test_profile_section_loads_through_schema_and_is_checked_there_too():
    # Given a profile section, When loaded through the schema loader
    cfg = load(TrackerConfig, {"update": "kalman", "gate": "mahalanobis"}, source="p.yaml", path="tracking")
    # Then the values arrive typed, and a bad one names file and key
    assert (cfg.update, cfg.gate) == ("kalman", "mahalanobis")
    with pytest.raises(ConfigError, match=r"p.yaml: tracking.gate_per_m = 3 is outside \[0, 1\]"):
        load(TrackerConfig, {"gate_per_m": 3}, source="p.yaml", path="tracking")


# --- initialisation ---------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_true=st.integers(10, 30),
    centre=st.tuples(*(st.floats(-5.0, 5.0),) * 3),
)
def test_kde_mode_finds_the_dense_cluster_amid_8_5_outliers_per_detection(seed, n_true, centre):
    # Given n true detections spread ~1 cm around a centre and 8.5 n uniform outliers in a 3 m box
    rng = np.random.default_rng(seed)
    c = np.asarray(centre)
    true = c + rng.normal(0.0, 0.01, (n_true, 3))
    outliers = c + rng.uniform(-1.5, 1.5, (int(8.5 * n_true), 3))
    pts = rng.permutation(np.vstack([true, outliers]))
    # When the KDE mode is taken with the thesis bandwidth
    m = kde_mode(pts, 0.1)
    # Then it lies on the cluster, within a few of its standard errors
    assert np.linalg.norm(m - c) < 0.02


def test_tracker_initialises_on_the_target_not_on_outliers_after_the_window():
    # Given a hovering vehicle, a target 1.5 m ahead, a blob-like detector (8.5 outliers a frame)
    tgt = target_ahead(1.5, HOVER)
    det = DetectorModel(
        tp_rate=0.9, outliers_per_frame=8.5, outlier_half_width_m=1.0, rng=np.random.default_rng(3)
    )
    tr = TargetTracker(TrackerConfig(init_window_s=1.5))
    # When 1.4 s of frames arrive, Then no track yet (the window is not full)
    run(tr, HOVER, 1.4, lambda t, i: det.frame(t, i, HOVER, [tgt]))
    assert tr.status().tracks == 0
    assert tr.predict(1.4).state is TargetState.NEVER_SEEN
    # When the window fills, Then one confirmed track sits on the target, to within 2 cm
    run(tr, HOVER, 0.6, lambda t, i: det.frame(t, i, HOVER, [tgt]), t0_s=1.45)
    est = tr.predict(2.05)
    assert est.valid and est.confirmed and est.state is TargetState.FOUND
    assert err_m(est.p_world_ned_m, tgt) < 0.02
    assert abs(est.distance_m - 1.5) < 0.03


# --- gating -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("gate", "range_m", "offset_m", "accepted"),
    [
        ("fixed", 1.0, 0.08, True),
        ("fixed", 1.0, 0.13, False),
        ("fixed", 3.0, 0.13, False),  # the thesis's fixed 10 cm: too tight far away
        ("proportional", 1.0, 0.13, False),  # max(0.10, 0.05 * 1) = 0.10
        ("proportional", 3.0, 0.13, True),  # max(0.10, 0.05 * 3) = 0.15
        ("proportional", 3.0, 0.17, False),
    ],
)
def test_fixed_and_proportional_gates(gate, range_m, offset_m, accepted):
    # Given a track on a target at range_m, with the fixed or the distance-proportional gate
    tgt = target_ahead(range_m, HOVER)
    tr = initialised(TrackerConfig(gate=gate, gate_radius_m=0.10, gate_per_m=0.05), HOVER, [tgt])
    hits_before = tr.tracks()[0].hits
    # When one detection arrives offset_m sideways (east) of it
    off = tgt + np.array([0.0, offset_m, 0.0])
    n = tr.on_detections(frame_of(2.0, HOVER, [off]), T_BODY_CAM)
    # Then it confirms the track only inside the radius
    assert (n == 1) is accepted
    assert (tr.tracks()[0].hits == hits_before + 1) is accepted


def test_mahalanobis_gate_follows_the_innovation_covariance():
    # Given a Kalman track at 1 m with a precise detector (sigma 1.5 cm at 1 m), converged (P small)
    tgt = target_ahead(1.0, HOVER)
    cfg = TrackerConfig(
        gate="mahalanobis", update="kalman", mahalanobis_sigma=3.0, meas_sigma_m=0.005, meas_sigma_per_m=0.01
    )
    tr = initialised(cfg, HOVER, [tgt], until_s=4.0)
    sigma_m = math.sqrt(tr.tracks()[0].var_world_m2[1] + (cfg.meas_sigma_m + cfg.meas_sigma_per_m * 1.0) ** 2)
    # When detections arrive at 2 and at 4 standard deviations (of S = P + R) off
    near = tr.on_detections(frame_of(4.0, HOVER, [tgt + np.array([0.0, 2.0 * sigma_m, 0.0])]), T_BODY_CAM)
    far = tr.on_detections(frame_of(4.05, HOVER, [tgt + np.array([0.0, 4.0 * sigma_m, 0.0])]), T_BODY_CAM)
    # Then the first passes and the second does not, though it is well inside the fixed 10 cm
    assert (near, far) == (1, 0)
    assert 4.0 * sigma_m < 0.10


def test_kalman_measurement_noise_grows_with_distance():
    # Given Kalman tracks on noise-free streams at 1 m and at 3 m, same number of detections, and no
    # process noise (so P is R / n and nothing else)
    var = {}
    for r in (1.0, 3.0):
        cfg_r = TrackerConfig(update="kalman", kf_process_noise_m2ps=0.0)
        tr = initialised(cfg_r, HOVER, [target_ahead(r, HOVER)], until_s=4.0)
        var[r] = tr.tracks()[0].var_world_m2[0]
    # Then the far estimate is less certain, by about (sigma(3) / sigma(1))^2 = (0.10 / 0.04)^2
    cfg = TrackerConfig()
    ratio = ((cfg.meas_sigma_m + 3 * cfg.meas_sigma_per_m) / (cfg.meas_sigma_m + cfg.meas_sigma_per_m)) ** 2
    assert var[3.0] / var[1.0] == pytest.approx(ratio, rel=0.02)


def test_track_is_tentative_until_new_track_min_hits():
    # Given new_track_min_hits above what the initialisation window holds (~16 detections)
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(new_track_min_hits=25), HOVER, [tgt])
    # Then the track exists but is not followed yet
    assert [t.confirmed for t in tr.tracks()] == [False]
    assert not tr.predict(2.0).valid and tr.predict(2.0).state is TargetState.NEVER_SEEN
    # When enough further detections confirm it, Then it is followed
    run(tr, HOVER, 1.0, lambda t, i: frame_of(t, HOVER, [tgt], i), t0_s=2.005)
    est = tr.predict(3.0)
    assert est.valid and est.confirmed and est.state is TargetState.FOUND


def test_closest_detection_in_the_gate_wins():
    # Given a track, When a frame holds two detections inside its gate
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(update="replace", gate="fixed"), HOVER, [tgt])
    close, farther = tgt + np.array([0.0, 0.02, 0.0]), tgt + np.array([0.0, -0.06, 0.0])
    tr.on_detections(frame_of(2.0, HOVER, [farther, close]), T_BODY_CAM)
    # Then the closer one replaces the estimate and the other is counted as an extra
    assert err_m(tr.tracks()[0].p_world_ned_m, close) < 1e-9
    assert tr.status().extra_points == 1


# --- update methods (thesis 3.1.3: replace diverges with blob outliers) --------------------------------


def mean_error_m(update: str, seed: int) -> float:
    """Mean world error over 20 s of a hard stream: 50 % hit rate, 8.5 outliers a frame within 0.3 m."""
    motion = Motion(amp_ned_m=(0.05, 0.1, 0.05), amp_rpy_rad=(0.03, 0.03, 0.05))
    tgt = target_ahead(1.0, motion)
    det = DetectorModel(
        tp_rate=0.5, outliers_per_frame=8.5, outlier_half_width_m=0.3, rng=np.random.default_rng(seed)
    )
    tr = TargetTracker(TrackerConfig(update=update, gate="fixed", gate_radius_m=0.10))
    errs: list[float] = []

    def tick(t: float) -> None:
        est = tr.predict(t)
        if est.valid:
            errs.append(err_m(est.p_world_ned_m, tgt))

    run(tr, motion, 20.0, lambda t, i: det.frame(t, i, motion, [tgt]), odom_hz=50.0, on_tick=tick)
    assert len(errs) > 800  # tracked for most of the 20 s (1000 ticks)
    return float(np.mean(errs))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_replace_diverges_under_outliers_while_history_and_kalman_updates_hold(seed):
    # Given the same outlier-heavy stream for each update method
    # When each runs 20 s
    errors = {u: mean_error_m(u, seed) for u in ("replace", "average", "kde_average", "kalman")}
    # Then replace walks away on accepted outliers (tens of cm), the other three stay within a few cm
    assert errors["replace"] > 0.08, errors
    for u in ("average", "kde_average", "kalman"):
        assert errors[u] < 0.03, errors


# --- prediction -------------------------------------------------------------------------------------

MOVING = Motion(amp_ned_m=(0.3, 0.4, 0.2), f_hz=0.5, amp_rpy_rad=(0.15, 0.1, 0.4), f_rot_hz=0.4)


@pytest.mark.parametrize("prediction", ["world_fixed", "rigid_body"])
def test_prediction_keeps_the_target_fixed_while_the_vehicle_moves_and_rotates(prediction):
    # Given a track initialised on noise-free detections, then no detections for 1 s
    tgt = target_ahead(1.5, MOVING)
    tr = initialised(TrackerConfig(prediction=prediction, confirm_timeout_s=3.0), MOVING, [tgt])
    worst_m = moved_m = 0.0
    start_cam = MOVING.to_cam(2.0, tgt)[0]
    # When the vehicle translates and rotates and the estimate is predicted at 200 Hz
    for i in range(1, 201):
        t = 2.0 + i / 200.0
        tr.on_odometry(MOVING.odometry(t))
        est = tr.predict(t)
        truth_cam = MOVING.to_cam(t, tgt)[0]
        worst_m = max(worst_m, err_m(est.p_cam_m, truth_cam))
        moved_m = max(moved_m, float(np.linalg.norm(truth_cam - start_cam)))
    # Then the camera-frame estimate follows the truth: exactly for world_fixed, to the
    # integration error of eq. (3.1) for rigid_body
    assert worst_m < (1e-6 if prediction == "world_fixed" else 2e-3)
    assert moved_m > 0.3  # the target moved in the camera frame: the vehicle did move and turn


@settings(max_examples=200, deadline=None)
@given(
    p=st.tuples(*(st.floats(-5, 5),) * 3),
    v=st.tuples(*(st.floats(-3, 3),) * 3),
    w=st.tuples(*(st.floats(-2, 2),) * 3),
    rpy=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3, 3)),
    dt=st.floats(1e-4, 5e-3),
)
def test_rigid_body_formula_agrees_with_world_fixed_to_first_order(p, v, w, rpy, dt):
    # Given a world-fixed point seen from a body with velocity v (world) and rates w (body)
    q0 = q_from_euler(*rpy)
    p_body0 = np.asarray(p)
    p_world_body0 = np.zeros(3)
    p_world = np.asarray(q_rotate(q0, p)) + p_world_body0
    # When the body moves for dt: p += v dt, q = q0 exp(w dt); the point in the new body frame
    q1 = q_mul(q0, q_from_rotvec(*(c * dt for c in w)))
    p_body1 = np.asarray(q_rotate((q1[0], -q1[1], -q1[2], -q1[3]), tuple(p_world - np.asarray(v) * dt)))
    # Then the rigid-body formula predicts the change to first order: the residual is O(dt^2)
    v_body = np.asarray(q_rotate((q0[0], -q0[1], -q0[2], -q0[3]), v))
    p_pred = p_body0 + dt * rigid_body_velocity_frd(p_body0, v_body, w)
    scale = 1.0 + np.linalg.norm(p) + np.linalg.norm(v) + np.linalg.norm(w)
    assert np.linalg.norm(p_body1 - p_pred) <= 4.0 * scale**3 * dt**2


def test_rigid_body_and_world_fixed_trackers_agree_on_the_same_stream():
    # Given two trackers fed the same moving stream, one per prediction mode
    tgt = target_ahead(2.0, MOVING)
    a = initialised(TrackerConfig(prediction="world_fixed"), MOVING, [tgt])
    b = initialised(TrackerConfig(prediction="rigid_body"), MOVING, [tgt])
    # When both are predicted at the same instant after more motion and detections
    run(a, MOVING, 1.0, lambda t, i: frame_of(t, MOVING, [tgt], i), t0_s=2.005)
    run(b, MOVING, 1.0, lambda t, i: frame_of(t, MOVING, [tgt], i), t0_s=2.005)
    ea, eb = a.predict(3.005), b.predict(3.005)
    # Then the body-frame estimates agree (the dead-reckoned frame drifts only by integration error)
    assert err_m(ea.p_body_frd_m, np.asarray(eb.p_body_frd_m)) < 2e-3
    # and the apparent velocity reported is the rigid-body formula's
    odo = MOVING.odometry(3.005)
    v_body = q_rotate((odo.q_wxyz[0], -odo.q_wxyz[1], -odo.q_wxyz[2], -odo.q_wxyz[3]), odo.v_ned_mps)
    expected = rigid_body_velocity_frd(ea.p_body_frd_m, v_body, odo.w_frd_radps)
    assert np.allclose(ea.v_body_frd_mps, expected, atol=1e-9)


# --- timestamp alignment ----------------------------------------------------------------------------


def test_delayed_detection_uses_the_pose_at_its_capture_time_not_the_latest():
    # Given a track on a target 2 m ahead, and the vehicle then yawing at 1 rad/s from t = 2 s
    tgt = target_ahead(2.0, HOVER)
    tr = initialised(TrackerConfig(update="replace", gate="fixed"), HOVER, [tgt])
    spin = Motion(yaw0_rad=-2.0, yaw_rate_radps=1.0)  # yaw(2.0) = 0: continues the hover pose
    # When a detection captured at t = 2.05 arrives only after odometry up to t = 2.15
    seen = tgt + np.array([0.0, 0.03, 0.0])  # 3 cm east of the estimate: replace jumps to it
    f = frame_of(2.05, spin, [seen])
    for i in range(1, 31):
        tr.on_odometry(spin.odometry(2.0 + i * 0.005))
    n = tr.on_detections(f, T_BODY_CAM)
    # Then it lands where it was in the world (pose at capture), to the interpolation error
    assert n == 1
    assert err_m(tr.tracks()[0].p_world_ned_m, seen) < 1e-3
    # whereas the latest pose would have put it ~0.1 rad * 2 m = 20 cm off (so this test can fail)
    latest = spin.odometry(2.15)
    p_cam = np.asarray(f.points[0].p_cam_m)
    p_body = T_BODY_CAM[:3, :3] @ p_cam + T_BODY_CAM[:3, 3]
    wrong = np.asarray(q_rotate(latest.q_wxyz, tuple(p_body))) + np.asarray(latest.p_ned_m)
    assert err_m(tuple(wrong), seen) > 0.15


def test_detection_older_than_the_pose_history_is_dropped_and_counted():
    # Given a tracker with 1 s of pose history
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(pose_history_s=1.0), HOVER, [tgt])
    # When a frame captured 1.5 s ago arrives
    n = tr.on_detections(frame_of(0.5, HOVER, [tgt]), T_BODY_CAM)
    # Then it confirms nothing and is counted
    assert n == 0 and tr.status().no_pose_points == 1


# --- reset ------------------------------------------------------------------------------------------


def test_reset_on_confirm_timeout():
    # Given a confirmed track, When detections stop (odometry goes on)
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(confirm_timeout_s=1.0), HOVER, [tgt])
    last_hit = tr.tracks()[0].last_hit_t_s
    run(tr, HOVER, 0.95, lambda t, i: None, t0_s=2.005)
    # Then it lives until confirm_timeout_s after its last hit, then the state is RECENTLY_LOST
    assert tr.predict(last_hit + 0.99).state is TargetState.FOUND
    run(tr, HOVER, 0.2, lambda t, i: None, t0_s=2.96)
    est = tr.predict(last_hit + 1.01)
    assert not est.valid and est.state is TargetState.RECENTLY_LOST
    assert dict(tr.status().resets)[ResetReason.CONFIRM_TIMEOUT] == 1


def test_reset_on_stale_odometry():
    # Given a confirmed track, When odometry stops for longer than odometry_timeout_s
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(odometry_timeout_s=0.1), HOVER, [tgt])
    assert tr.predict(2.09).valid  # extrapolated 90 ms past the last sample: still fine
    est = tr.predict(2.11)
    # Then the tracks are dropped for stale odometry
    assert not est.valid and est.state is TargetState.RECENTLY_LOST
    assert tr.status().tracks == 0
    assert tr.status().last_reset_reason == ResetReason.ODOMETRY_STALE


def test_odometry_gap_drops_tracks_even_without_a_predict_in_between():
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(odometry_timeout_s=0.1), HOVER, [tgt])
    # When the next odometry sample comes 0.5 s after the previous one
    tr.on_odometry(HOVER.odometry(2.5))
    # Then the tracks are gone
    assert tr.status().tracks == 0 and tr.status().last_reset_reason == ResetReason.ODOMETRY_STALE


def test_reset_when_the_estimate_leaves_the_field_of_view_too_long():
    # Given a track, and a vehicle that then yaws 90 degrees away (the target leaves the view)
    tgt = target_ahead(1.0, HOVER)
    cfg = TrackerConfig(fov_timeout_s=0.3, confirm_timeout_s=5.0, fov_h_deg=90.0)
    tr = initialised(cfg, HOVER, [tgt])
    away = Motion(yaw0_rad=math.pi / 2)
    for i in range(1, 41):  # 0.2 s out of view: kept
        tr.on_odometry(away.odometry(2.0 + i / 200.0))
    est = tr.predict(2.2)
    assert est.valid and not est.in_fov
    for i in range(41, 81):  # 0.4 s out of view: dropped
        tr.on_odometry(away.odometry(2.0 + i / 200.0))
    assert not tr.predict(2.4).valid
    assert tr.status().last_reset_reason == ResetReason.LEFT_FOV


@pytest.mark.parametrize(("prediction", "dropped"), [("world_fixed", True), ("rigid_body", False)])
def test_odometry_frame_reset_drops_world_fixed_tracks_only(prediction, dropped):
    # Given a track, When the odometry's reset_counter changes (the EKF moved its frame)
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(prediction=prediction), HOVER, [tgt])
    tr.on_odometry(HOVER.odometry(2.005, reset_counter=1))
    # Then world-fixed tracks go (their frame moved); dead-reckoned ones ride through it
    assert (tr.status().tracks == 0) is dropped


def test_operator_reset_goes_back_to_never_seen():
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(), HOVER, [tgt])
    tr.reset()
    assert tr.predict(2.0).state is TargetState.NEVER_SEEN
    assert dict(tr.status().resets)[ResetReason.OPERATOR] == 1


# --- several targets --------------------------------------------------------------------------------


def test_two_targets_give_two_tracks_with_stable_ids_and_operator_selection():
    # Given two targets 0.5 m apart on the wall, detected every frame
    a = target_ahead(1.5, HOVER, offset_ey_m=-0.25)
    b = target_ahead(1.5, HOVER, offset_ey_m=0.25)
    tr = initialised(TrackerConfig(max_tracks=4), HOVER, [a, b])
    ids = {t.track_id: t for t in tr.tracks()}
    by_target = {("a" if err_m(t.p_world_ned_m, a) < 0.01 else "b"): tid for tid, t in ids.items()}
    assert set(by_target) == {"a", "b"}
    # When they are tracked for 2 s more
    run(tr, HOVER, 2.0, lambda t, i: frame_of(t, HOVER, [a, b], i), t0_s=2.005)
    # Then the ids stay with their targets
    now = {t.track_id: t for t in tr.tracks()}
    assert set(now) == set(ids)
    assert err_m(now[by_target["a"]].p_world_ned_m, a) < 0.01
    assert err_m(now[by_target["b"]].p_world_ned_m, b) < 0.01
    # and by default the first confirmed (the lower id at equal confirmation time) is followed
    first = min(now)
    assert tr.predict(4.0).track_id == first and tr.status().operator_selected is False
    # When the operator selects the other one, Then it is followed
    other = max(now)
    assert tr.select(other) is True
    est = tr.predict(4.0)
    assert est.track_id == other and est.selected and tr.status().operator_selected
    # An unknown id is refused and changes nothing
    assert tr.select(99) is False
    assert tr.predict(4.0).track_id == other
    # When the operator's target disappears, Then nothing else is followed in its place (the
    # tracker waits for it to reappear on the same spot) until the operator lets go
    gone = a if other == by_target["a"] else b
    stays = b if gone is a else a
    run(tr, HOVER, 2.0, lambda t, i: frame_of(t, HOVER, [stays], i), t0_s=4.005)
    assert not tr.predict(6.0).valid and tr.status().tracks == 1
    assert tr.select(None) is True
    est = tr.predict(6.0)
    assert est.track_id != other and est.valid and err_m(est.p_world_ned_m, stays) < 0.01


def test_later_target_becomes_a_second_track_and_does_not_take_over():
    # Given a confirmed track on one target, When a second target shows up later
    a = target_ahead(1.5, HOVER, offset_ey_m=-0.3)
    b = target_ahead(1.5, HOVER, offset_ey_m=0.3)
    tr = initialised(TrackerConfig(), HOVER, [a])
    run(tr, HOVER, 2.0, lambda t, i: frame_of(t, HOVER, [a, b], i), t0_s=2.005)
    # Then it gets id 2 and the followed target is still the first confirmed, id 1
    assert [t.track_id for t in tr.tracks()] == [1, 2]
    est = tr.predict(4.0)
    assert est.track_id == 1 and err_m(est.p_world_ned_m, a) < 0.01


# --- bad data ---------------------------------------------------------------------------------------


def test_invalid_and_nonfinite_points_are_ignored_and_counted():
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(), HOVER, [tgt])
    good = frame_of(2.0, HOVER, [tgt]).points[0]
    pts = (
        TargetPoint((math.nan, 0.0, 1.0), True, 0, 0, 1),
        TargetPoint((math.nan, math.nan, math.nan), False, 0, 0, 1),
        TargetPoint((0.0, 0.0, -1.0), True, 0, 0, 1),  # behind the camera
        TargetPoint((0.0, math.inf, 1.0), True, 0, 0, 1),
        good,
    )
    before = tr.status()
    n = tr.on_detections(Detections3D(2.0, 1, pts), T_BODY_CAM)
    after = tr.status()
    assert n == 1
    assert after.nonfinite_points - before.nonfinite_points == 2
    assert after.invalid_points - before.invalid_points == 2


@pytest.mark.parametrize(
    "T",
    [
        np.eye(3),
        np.full((4, 4), np.nan),
        2.0 * np.eye(4),
        np.diag([1.0, 1.0, -1.0, 1.0]),
        "not a matrix",
        None,
    ],
)
def test_unusable_T_body_cam_rejects_the_frame(T):
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(), HOVER, [tgt])
    assert tr.on_detections(frame_of(2.0, HOVER, [tgt]), T) == 0
    assert tr.status().rejected_frames == 1


def test_bad_odometry_is_rejected_and_counted():
    tr = TargetTracker()
    assert tr.on_odometry(HOVER.odometry(1.0))
    bad = [
        Odometry(1.1, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        Odometry(1.1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        Odometry(0.9, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # older
        Odometry(1.1, (0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    ]
    assert [tr.on_odometry(o) for o in bad] == [False] * 4
    assert tr.status().odometry_rejected == 4 and tr.status().odometry_samples == 1


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10))


@settings(max_examples=150, deadline=None)
@given(
    pts=st.lists(
        st.tuples(st.tuples(finite_or_not, finite_or_not, finite_or_not), st.booleans()), max_size=12
    ),
    t_det=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(1.0, 2.5)),
    t_pred=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(1.0, 3.0)),
)
def test_never_raises_on_garbage_and_outputs_are_finite_or_flagged(pts, t_det, t_pred):
    # Given a running tracker with one track
    tgt = target_ahead(1.0, HOVER)
    tr = initialised(TrackerConfig(), HOVER, [tgt])
    # When garbage detections and predict times arrive
    f = Detections3D(t_det, 0, tuple(TargetPoint(p, ok, 0, 0, 1) for p, ok in pts))
    tr.on_detections(f, T_BODY_CAM)
    est = tr.predict(t_pred)
    # Then nothing raises, and an estimate is either valid and finite or invalid and NaN
    vecs = (est.p_world_ned_m, est.p_body_frd_m, est.p_cam_m, est.v_body_frd_mps, est.var_world_m2)
    if est.valid:
        assert all(math.isfinite(c) for v in vecs for c in v)
    else:
        assert all(math.isnan(c) for v in vecs for c in v) and est.track_id == -1


# --- selection: nearest the aim ------------------------------------------------------------------------


def _two_targets_tracked(selection: str, **kw) -> tuple[TargetTracker, np.ndarray, np.ndarray]:
    # An off-axis spot (0.5 m aside) first, then the one straight ahead: first_confirmed keeps the
    # first; nearest_aim follows what the camera points at.
    aside = target_ahead(1.5, HOVER, offset_ey_m=0.5)
    ahead = target_ahead(1.5, HOVER)
    det = DetectorModel(tp_rate=1.0, outliers_per_frame=0.0, rng=np.random.default_rng(5))
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, selection=selection, **kw))
    run(tr, HOVER, 1.0, lambda t, i: det.frame(t, i, HOVER, [aside]))
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [aside, ahead]), t0_s=1.005)
    return tr, aside, ahead


def test_first_confirmed_keeps_the_first_target_and_nearest_aim_takes_the_one_ahead():
    tr, aside, _ = _two_targets_tracked("first_confirmed")
    assert err_m(tr.predict(3.0).p_world_ned_m, aside) < 0.03
    tr, _, ahead = _two_targets_tracked("nearest_aim")
    assert tr.status().confirmed_tracks == 2
    assert err_m(tr.predict(3.0).p_world_ned_m, ahead) < 0.03


def test_nearest_aim_ignores_targets_beyond_the_aim_cone():
    aside = target_ahead(1.5, HOVER, offset_ey_m=0.5)  # ~18 deg off the optical axis
    det = DetectorModel(tp_rate=1.0, outliers_per_frame=0.0, rng=np.random.default_rng(5))
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, selection="nearest_aim", aim_max_rad=0.2))
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [aside]))
    assert tr.status().confirmed_tracks == 1
    assert not tr.predict(2.0).valid  # confirmed, but not what the vehicle points at


def test_nearest_aim_hysteresis_keeps_the_choice_against_a_marginally_nearer_one():
    tr, _, ahead = _two_targets_tracked("nearest_aim", aim_hysteresis_rad=3.0)
    # with a hysteresis wider than any angle the first choice (the one aside) is kept
    assert err_m(tr.predict(3.0).p_world_ned_m, ahead) > 0.3


def test_a_chosen_track_that_drops_out_is_taken_up_again_on_the_same_spot_not_switched():
    ahead = target_ahead(1.5, HOVER)
    aside = target_ahead(1.5, HOVER, offset_ey_m=0.2)
    det = DetectorModel(tp_rate=1.0, outliers_per_frame=0.0, rng=np.random.default_rng(7))
    tr = TargetTracker(TrackerConfig(init_window_s=0.5, confirm_timeout_s=0.5))
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [ahead, aside]))
    chosen = next(e for e in tr.tracks() if err_m(e.p_world_ned_m, ahead) < 0.03)
    assert tr.select(chosen.track_id)
    # the chosen target vanishes long enough for its track to be dropped; the other stays
    run(tr, HOVER, 1.5, lambda t, i: det.frame(t, i, HOVER, [aside]), t0_s=2.005)
    assert not tr.predict(3.5).valid  # waiting for the chosen one, not following the other
    # it reappears: a new track on the same spot is followed again
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [ahead, aside]), t0_s=3.505)
    est = tr.predict(5.5)
    assert est.valid and err_m(est.p_world_ned_m, ahead) < 0.03 and est.track_id != chosen.track_id


def test_an_operator_reset_forgets_the_chosen_spot_too():
    ahead = target_ahead(1.5, HOVER)
    det = DetectorModel(tp_rate=1.0, outliers_per_frame=0.0, rng=np.random.default_rng(7))
    tr = TargetTracker(TrackerConfig(init_window_s=0.5))
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [ahead]))
    assert tr.select(tr.predict(2.0).track_id)
    tr.reset()
    aside = target_ahead(1.5, HOVER, offset_ey_m=0.3)
    run(tr, HOVER, 2.0, lambda t, i: det.frame(t, i, HOVER, [aside]), t0_s=2.005)
    est = tr.predict(4.0)
    assert est.valid and err_m(est.p_world_ned_m, aside) < 0.03  # not waiting for the old spot


def test_a_retry_takes_up_the_track_nearest_the_engaged_target_not_the_first_one_near_it():
    """The engaged target's track drops out (a camera blackout); when the view returns, a look-alike
    close beside it is confirmed first. The lock follows the track most consistent with where the
    engaged target was, so once the target's own track is confirmed it is the one followed."""
    cfg = TrackerConfig(
        init_window_s=0.5,
        confirm_timeout_s=0.5,
        gate="fixed",
        gate_radius_m=0.015,
        kde_bandwidth_m=0.01,
        reacquire_radius_m=0.05,
    )
    hole = target_ahead(1.0, HOVER)
    look_alike = target_ahead(1.0, HOVER, offset_ey_m=0.04)  # within the re-acquire radius
    tr = initialised(cfg, HOVER, [hole, look_alike])
    engaged = next(e for e in tr.tracks() if err_m(e.p_world_ned_m, hole) < 0.005)
    assert tr.select(engaged.track_id)
    # blackout: every track is dropped, the engaged spot is remembered
    run(tr, HOVER, 1.0, lambda t, i: None, t0_s=2.005)
    assert tr.status().tracks == 0 and not tr.predict(3.0).valid
    # the look-alike comes back first, then the hole too
    run(tr, HOVER, 1.0, lambda t, i: frame_of(t, HOVER, [look_alike], i), t0_s=3.005)
    run(tr, HOVER, 2.0, lambda t, i: frame_of(t, HOVER, [hole, look_alike], i), t0_s=4.005)
    assert tr.status().confirmed_tracks == 2
    est = tr.predict(6.0)
    assert est.valid and est.chosen_by == "lock"
    assert err_m(est.p_world_ned_m, hole) < 0.005, "followed the look-alike beside the engaged target"
    assert est.track_id != engaged.track_id
    # the mission's lock at ALIGN then holds it; an operator's choice overrides the engaged spot
    assert tr.select(est.track_id) and err_m(tr.predict(6.0).p_world_ned_m, hole) < 0.005
    other = next(e for e in tr.tracks() if err_m(e.p_world_ned_m, look_alike) < 0.005)
    assert tr.select(other.track_id)
    assert err_m(tr.predict(6.0).p_world_ned_m, look_alike) < 0.005
