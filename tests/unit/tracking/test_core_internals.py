"""The tracker's fast paths against their plain definitions: the incremental KDE-weighted average,
the scalar Kalman filter against filterpy's KalmanFilter, the candidates' incrementally kept KDE
densities, and the float rotation against the matrix one."""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.perception.extrinsics import rot_from_quat
from flightd.tracking.core import (
    UPDATE_METHODS,
    TrackerConfig,
    _Candidates,
    _Pose,
    _PoseHistory,
    kde_density,
    rot9,
)

coord = st.floats(-0.3, 0.3, allow_nan=False)
point = st.tuples(coord, coord, coord)
detections = st.lists(st.tuples(point, st.floats(1e-6, 1e-2), st.floats(0.0, 0.5)), min_size=1, max_size=40)


@settings(max_examples=60, deadline=None)
@given(detections, st.integers(1, 15), st.floats(0.02, 0.5))
def test_kde_average_equals_the_direct_weighted_mean_of_the_last_n(seq, n, bandwidth):
    cfg = TrackerConfig(history_n=n, kde_bandwidth_m=bandwidth)
    upd = UPDATE_METHODS["kde_average"](n, cfg)
    x, var = (0.0, 0.0, 0.0), 1.0
    for k, (z, r, dt) in enumerate(seq):
        x, var = upd.update(x, var, z, r, dt)
        last = seq[max(0, k + 1 - n) : k + 1]
        h = np.array([p for p, _, _ in last])
        w = kde_density(h, bandwidth)
        np.testing.assert_allclose(x, w @ h / w.sum(), atol=1e-12)
        r_mean = np.mean([r for _, r, _ in last])
        assert math.isclose(var, r_mean * (w @ w) / w.sum() ** 2, rel_tol=1e-9)


@settings(max_examples=40, deadline=None)
@given(detections, st.integers(1, 15))
def test_average_is_the_mean_of_the_last_n(seq, n):
    upd = UPDATE_METHODS["average"](n, TrackerConfig(history_n=n))
    x, var = (0.0, 0.0, 0.0), 1.0
    for k, (z, r, dt) in enumerate(seq):
        x, var = upd.update(x, var, z, r, dt)
        last = seq[max(0, k + 1 - n) : k + 1]
        np.testing.assert_allclose(x, np.mean([p for p, _, _ in last], axis=0), atol=1e-12)
        assert math.isclose(var, np.mean([r for _, r, _ in last]) / len(last), rel_tol=1e-9)


@settings(max_examples=60, deadline=None)
@given(detections, st.floats(1e-6, 1e-2), st.floats(0.0, 1e-2))
def test_scalar_kalman_equals_filterpy(seq, var0, q):
    cfg = TrackerConfig(kf_process_noise_m2ps=q)
    upd = UPDATE_METHODS["kalman"](cfg.history_n, cfg)
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.x = np.zeros((3, 1))
    kf.P = var0 * np.eye(3)
    kf.F = np.eye(3)
    kf.H = np.eye(3)
    x, var = (0.0, 0.0, 0.0), var0
    for z, r, dt in seq:
        x, var = upd.update(x, var, z, r, dt)
        kf.predict(Q=q * dt * np.eye(3))
        kf.update(np.reshape(z, (3, 1)), R=r * np.eye(3))
        np.testing.assert_allclose(x, kf.x.ravel(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(var * np.eye(3), kf.P, rtol=1e-9, atol=1e-15)


frames = st.lists(
    st.tuples(st.integers(0, 12), st.lists(st.tuples(coord, coord, coord), min_size=0, max_size=9)),
    min_size=1,
    max_size=25,
)


@settings(max_examples=60, deadline=None)
@given(frames, st.integers(8, 64), st.floats(0.5, 3.0))
def test_candidate_densities_stay_equal_to_a_full_kde(seq, capacity, window):
    h = 0.1
    cand = _Candidates(capacity, h)
    for step, (removals, pts) in enumerate(seq):
        t = 0.1 * step
        p = np.array(pts, dtype=np.float64).reshape(-1, 3) + np.array([100.0, -50.0, 3.0])  # far from 0
        cand.fold(p, np.full(len(p), t), t - window)
        if removals and cand.count:
            cand.remove(cand.live()[:removals][::2])
        live = cand.live()
        assert cand.count <= capacity
        assert np.all(cand.t[live] >= t - window)
        if cand.count:
            np.testing.assert_allclose(cand.density[live], kde_density(cand.world(live), h), atol=1e-8)
            best = cand.densest()
            assert cand.density[best] == cand.density[live].max()


def test_candidates_keep_the_newest_when_full():
    cand = _Candidates(10, 0.1)
    dropped = [cand.fold(np.full((4, 3), float(k)), np.full(4, float(k)), -1.0) for k in range(5)]
    assert dropped == [0, 0, 2, 4, 4]
    assert cand.count == 10
    assert sorted(cand.t[cand.live()].tolist()) == [2.0, 2.0, 3.0, 3.0, 3.0, 3.0, 4.0, 4.0, 4.0, 4.0]


unit_q = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(c * c for c in q) > 1e-3)


@given(unit_q)
def test_float_rotation_is_the_matrix_rotation(q):
    n = math.sqrt(sum(c * c for c in q))
    q = tuple(c / n for c in q)
    np.testing.assert_allclose(np.array(rot9(q)).reshape(3, 3), rot_from_quat(q), atol=1e-12)


def test_pose_interpolation_matches_the_rotation_in_between():
    hist = _PoseHistory(1.0, 0.1)
    w = 2.0  # rad/s about z
    for k in range(3):
        t = 0.005 * k
        a = w * t
        hist.push(
            _Pose(t, (t, 0.0, 0.0), (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)), (1.0, 0.0, 0.0), (0, 0, w))
        )
    mid = hist.at(0.0075)
    assert mid is not None
    yaw = 2.0 * math.atan2(mid.q_world_body[3], mid.q_world_body[0])
    assert abs(yaw - w * 0.0075) < 1e-7  # nlerp between 5 ms samples: far below attitude noise
    assert abs(mid.p_world_m[0] - 0.0075) < 1e-12
    ahead = hist.at(0.0125)  # extrapolated past the last sample by w
    assert (
        ahead is not None
        and abs(2.0 * math.atan2(ahead.q_world_body[3], ahead.q_world_body[0]) - 0.025) < 1e-9
    )
    assert hist.at(0.2) is None and hist.at(-1.0) is None and hist.at(math.nan) is None
