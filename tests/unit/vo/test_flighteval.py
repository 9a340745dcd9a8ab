"""Flight-level metric: long flights, their IMU, the integrated-attitude error and evo's metrics."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from flightd.vo.classical import ClassicalOdometry
from flightd.vo.dataset import SEVEN_SCENES
from flightd.vo.flighteval import (
    FlightEvalConfig,
    attitude_errors_deg,
    evaluate_flights,
    evo_metrics,
    paper_comparison,
    run_flight,
)
from flightd.vo.longflight import LongFlightConfig, euler_to_matrix_batch, imu_for_flight, long_flight
from flightd.vo.synth import RoomScene
from flightd.vo.ukf import ImuNoise, exp_so3


def _poses(p: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3] = euler_to_matrix_batch(roll, pitch, yaw)
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def test_long_flight_keeps_clear_and_its_imu_integrates_back_to_the_attitude() -> None:
    scene = RoomScene(5, size_m=(6.0, 5.0, 3.0))
    cfg = LongFlightConfig(duration_s=60.0, rate_hz=100.0, frame_every=5)
    fl = long_flight(scene, np.random.default_rng(1), cfg)
    assert len(fl.t_s) == 6000 and len(fl.frame_indices) == 1200
    assert min(scene.clearance_m(p) for p in fl.T_world_body[::50, :3, 3]) >= cfg.margin_m - 1e-9
    yaw_total = np.sum(
        np.abs(np.diff(np.unwrap(np.arctan2(fl.T_world_body[:, 1, 0], fl.T_world_body[:, 0, 0]))))
    )
    assert yaw_total > 2 * math.pi  # the case the spline-based IMU simulator cannot handle
    zero = ImuNoise(0.0, 0.0, 0.0, 0.0)
    imu = imu_for_flight(fl, np.random.default_rng(2), zero)
    R = fl.T_world_body[0, :3, :3].copy()
    v = fl.v_world_mps[0].copy()
    for i in range(len(imu.t_s)):
        a_w = R @ imu.accel_mps2[i] + np.array([0.0, 0.0, 9.80665])
        v = v + a_w * imu.dt_s
        R = R @ exp_so3(imu.gyro_radps[i] * imu.dt_s)
    ang = math.degrees(np.linalg.norm(_rotvec(R.T @ fl.T_world_body[-1, :3, :3])))
    assert ang < 1e-6
    assert np.linalg.norm(v - fl.v_world_mps[-1]) < 1e-6


def _rotvec(R: np.ndarray) -> np.ndarray:
    from flightd.vo.ukf import log_so3

    return log_so3(R)


def test_attitude_error_is_per_axis_and_wraps_at_180() -> None:
    n = 4
    p = np.zeros((n, 3))
    true = _poses(p, np.zeros(n), np.zeros(n), np.radians([179.0, -179.0, 10.0, 0.0]))
    est = _poses(p, np.radians([0.5] * n), np.zeros(n), np.radians([-179.0, 179.0, 10.0, 0.0]))
    e = attitude_errors_deg(est, true)
    np.testing.assert_allclose(e[:, 0], 0.5, atol=1e-9)
    np.testing.assert_allclose(e[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(e[:, 2], [2.0, 2.0, 0.0, 0.0], atol=1e-9)


def test_evo_metrics_on_a_hand_computed_pair() -> None:
    # Reference: an L of 21 level poses facing north, 0.1 m apart: 1 m north, then 1 m east
    # (a straight line would leave the SE(3) alignment undetermined).
    n = 21
    i = np.arange(n, dtype=float)
    t = i * 0.1
    zeros = np.zeros(n)
    p_ref = np.stack([0.1 * np.minimum(i, 10), 0.1 * np.maximum(i - 10, 0), zeros], axis=1)
    ref = _poses(p_ref, zeros, zeros, zeros)
    # Estimate 1: the whole reference moved rigidly (yaw 5 deg about the origin, then 0.3 m east).
    # SE(3) alignment undoes it exactly: ATE 0, relative motions unchanged: RPE 0; unaligned, the
    # attitude is 5 deg off in yaw only.
    M = np.eye(4)
    M[:3, :3] = euler_to_matrix_batch(np.zeros(1), np.zeros(1), np.radians([5.0]))[0]
    M[:3, 3] = [0.0, 0.3, 0.0]
    m = evo_metrics(t, ref, M @ ref)
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["ate_rot_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["rpe_10f_trans_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["rpe_1m_trans_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["yaw_deg_mean"] == pytest.approx(5.0, abs=1e-9)
    assert m["roll_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert m["aligned_yaw_deg_mean"] == pytest.approx(0.0, abs=1e-6)
    # Estimate 2: 10 % scale error, same attitude. Per 10 frames (pairs 0-10 and 10-20, both 1 m
    # legs) the estimate moves 1.1 m: RPE 0.1 m, no rotation error.
    m = evo_metrics(t, ref, _poses(1.1 * p_ref, zeros, zeros, zeros))
    assert m["rpe_10f_trans_rmse_m"] == pytest.approx(0.1, abs=1e-9)
    assert m["rpe_10f_rot_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["ate_rmse_m"] > 0.0
    # Estimate 3: right positions, yaw 1 deg off throughout. The alignment uses positions only, so
    # it stays 1 deg off; ATE 0; per 10 frames each 1 m leg is seen 1 deg rotated: 2 sin(0.5 deg) m.
    m = evo_metrics(t, ref, _poses(p_ref, zeros, zeros, np.full(n, math.radians(1.0))))
    assert m["yaw_deg_mean"] == pytest.approx(1.0, abs=1e-9)
    assert m["pitch_deg_mean"] == pytest.approx(0.0, abs=1e-9)
    assert m["aligned_yaw_deg_mean"] == pytest.approx(1.0, abs=1e-6)
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["ate_rot_rmse_deg"] == pytest.approx(1.0, abs=1e-6)
    assert m["rpe_10f_trans_rmse_m"] == pytest.approx(2.0 * math.sin(math.radians(0.5)), abs=1e-9)


def test_paper_flag_only_on_like_for_like_rows() -> None:
    good = {"roll_deg": 0.01, "pitch_deg": 0.01, "yaw_deg": 0.01}
    bad = {"roll_deg": 0.01, "pitch_deg": 0.01, "yaw_deg": 0.5}
    c = paper_comparison({"classical": good, "vbpet_mono": bad, "ukf_classical": good, "deepvo_mono": good})
    assert "beats_like_for_like" not in c["classical"]  # sensor depth: not the paper's inputs
    assert c["classical"]["at_or_below"]["paper_vbpet"] is True
    assert c["vbpet_mono"]["like_for_like_paper_row"] == "paper_vbpet"
    assert c["vbpet_mono"]["beats_like_for_like"] is False
    assert c["deepvo_mono"]["like_for_like_paper_row"] == "paper_deepvo"
    assert c["ukf_classical"]["like_for_like_paper_row"] == "paper_ukf"
    assert c["ukf_classical"]["beats_like_for_like"] is True


def test_evaluate_flights_writes_tum_files_evo_can_read(tmp_path: Path) -> None:
    from evo.tools import file_interface

    cfg = FlightEvalConfig(
        n_flights=1,
        flight=LongFlightConfig(duration_s=8.0, rate_hz=100.0, frame_every=10),
        intrinsics=SEVEN_SCENES.scaled(0.25),
        room_size_m=(5.0, 5.0, 2.5),
        fuse=("classical",),
    )
    res = evaluate_flights(cfg, {"classical": ClassicalOdometry()}, tmp_path)
    back = json.loads(json.dumps(res, allow_nan=False))
    assert set(back["rows"]) == {"classical", "ukf_classical", "imu_only"}
    assert back["config"]["frames_per_flight"] == 80
    for name, row in back["rows"].items():
        for a in ("roll_deg", "pitch_deg", "yaw_deg"):
            assert 0.0 <= row[a] < 5.0
            # The paper metric and evo's per-axis errors agree (two implementations, one definition).
            assert row[a] == pytest.approx(row["evo"][a.replace("_deg", "_deg_mean")], abs=1e-4)
        traj = file_interface.read_tum_trajectory_file(str(tmp_path / "flight_0" / f"{name}.txt"))
        assert traj.num_poses == 80
    gt = file_interface.read_tum_trajectory_file(str(tmp_path / "flight_0" / "gt.txt"))
    assert gt.num_poses == 80
    assert Path(back["png"]).is_file()
    assert back["flights"][0]["room_seed"] == cfg.room_seed(0)


class _MustNotRun:
    name = "classical"

    def reset(self) -> None:
        pass

    def estimate(self, *args: object) -> None:
        raise AssertionError("the cached flight was flown again")


def test_flown_flights_are_read_back_from_the_output_folder(tmp_path: Path) -> None:
    cfg = FlightEvalConfig(
        n_flights=1,
        flight=LongFlightConfig(duration_s=3.0, rate_hz=100.0, frame_every=10),
        intrinsics=SEVEN_SCENES.scaled(0.25),
        room_size_m=(5.0, 5.0, 2.5),
        fuse=("classical",),
        imu_only=False,
    )
    first = evaluate_flights(cfg, {"classical": ClassicalOdometry()}, tmp_path)
    again = evaluate_flights(cfg, {"classical": _MustNotRun()}, tmp_path)  # type: ignore[dict-item]
    assert again["rows"] == first["rows"]
    # Another configuration is flown, not read back.
    other = FlightEvalConfig(**{**cfg.__dict__, "seed": 1})
    with pytest.raises(AssertionError, match="flown again"):
        evaluate_flights(other, {"classical": _MustNotRun()}, tmp_path)  # type: ignore[dict-item]


def test_estimator_groups_flown_apart_are_merged(tmp_path: Path) -> None:
    from flightd.vo.flighteval import run_flight_cached

    cfg = FlightEvalConfig(
        n_flights=1,
        flight=LongFlightConfig(duration_s=3.0, rate_hz=100.0, frame_every=10),
        intrinsics=SEVEN_SCENES.scaled(0.25),
        room_size_m=(5.0, 5.0, 2.5),
        fuse=("classical",),
    )
    run_flight_cached(cfg, 0, {"classical": ClassicalOdometry()}, tmp_path)
    other = ClassicalOdometry()
    other.name = "other"
    res = evaluate_flights(cfg, {"classical": _MustNotRun(), "other": other}, tmp_path)  # type: ignore[dict-item]
    assert set(res["rows"]) == {"classical", "ukf_classical", "imu_only", "other"}
    assert res["rows"]["other"]["roll_deg"] == pytest.approx(res["rows"]["classical"]["roll_deg"])


class _TruthOdometry:
    """Perfect relative poses with a realistic frame-pair covariance (classical odometry's size)."""

    name = "truth"

    def reset(self) -> None:
        pass

    def estimate(self, prev, curr, intrinsics):  # type: ignore[no-untyped-def]
        from flightd.vo.estimator import RelativePose

        T = np.linalg.inv(prev.T_world_cam) @ curr.T_world_cam
        cov = np.diag([7e-4**2] * 3 + [math.radians(0.012) ** 2] * 3)
        return RelativePose(T, cov, 100, True)


@dataclass(frozen=True)
class _DiagnosticRooms(FlightEvalConfig):
    """Rooms away from the held-out evaluation flights."""

    def room_seed(self, i: int) -> int:
        return 31_000 + i


def test_perfect_relative_poses_do_not_rotate_the_fused_yaw() -> None:
    # Global yaw is unobservable from relative poses and an IMU, so the filter must not move it
    # away from the true start it is given: with a 1 deg attitude prior that never shrank, IMU
    # noise was traded into yaw through the translation updates (max 0.19 and 0.31 deg here).
    cfg = _DiagnosticRooms(
        n_flights=1,
        flight=LongFlightConfig(duration_s=40.0),
        intrinsics=SEVEN_SCENES.scaled(0.125),  # 80x60: only the poses matter here
        fuse=("truth",),
        imu_only=False,
    )
    worst = []
    for i in range(2):
        run = run_flight(cfg, i, {"truth": _TruthOdometry()})  # type: ignore[dict-item]
        e = attitude_errors_deg(run.T_est["ukf_truth"], run.T_true)
        worst.append(float(e[:, 2].max()))
    assert max(worst) < 0.1, worst
