"""Visual-inertial UKF: convergence on a synthetic flight, covariance health, gating, quaternion
handling (hypothesis) and the reset counter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vo.imusim import ImuTrack, imu_from_poses
from flightd.vo.poses import angle_errors_deg, euler_from_quat, matrix_to_quat, relative_pose
from flightd.vo.ukf import T_BODY_CAM_FORWARD, VisualInertialUkf, exp_so3, log_so3

FPS = 30.0
RATE_HZ = 200.0
T_BC = T_BODY_CAM_FORWARD


def flight(n: int) -> np.ndarray:
    """(n,4,4) T_world_body (NED): a smooth 3D wander with ±6° roll/pitch and ±30° yaw."""
    T = np.zeros((n, 4, 4))
    T[:, 3, 3] = 1.0
    for k in range(n):
        t = k / FPS
        T[k, :3, :3] = exp_so3(
            np.array([0.1 * math.sin(1.1 * t), 0.1 * math.sin(0.7 * t + 1), 0.5 * math.sin(0.4 * t)])
        )
        T[k, :3, 3] = [math.sin(0.5 * t), 0.5 * math.cos(0.6 * t), -1.5 + 0.2 * math.sin(t)]
    return T


def run(
    ukf: VisualInertialUkf,
    imu: ImuTrack,
    T_wb: np.ndarray,
    rng: np.random.Generator,
    sig_t_m: float,
    sig_r_rad: float,
    start: int = 0,
) -> dict[str, list[float]]:
    """Feed IMU and noisy relative camera motions frame by frame; collect errors and health."""
    T_wc = T_wb @ T_BC
    cov = np.diag([sig_t_m**2] * 3 + [sig_r_rad**2] * 3)
    out: dict[str, list[float]] = {
        "pos_err_m": [],
        "rel_rot_err_deg": [],
        "vo_rot_err_deg": [],
        "min_eig": [],
        "qnorm": [],
    }
    t_now = start / FPS
    for k in range(start + 1, len(T_wb)):
        t_k = k / FPS
        while t_now < t_k - 1e-12:
            i = imu.sample_index(t_now)
            dt = min((i + 1) * imu.dt_s, t_k) - t_now
            ukf.predict_imu(imu.gyro_radps[i], imu.accel_mps2[i], dt)
            t_now += dt
        T_true = relative_pose(T_wc[k - 1], T_wc[k])
        T_meas = T_true.copy()
        T_meas[:3, :3] = exp_so3(rng.normal(0.0, sig_r_rad, 3)) @ T_meas[:3, :3]
        T_meas[:3, 3] += rng.normal(0.0, sig_t_m, 3)
        ukf.update_relative(T_meas, cov)
        s = ukf.state()
        out["pos_err_m"].append(float(np.linalg.norm(s.p_world_m - T_wb[k, :3, 3])))
        out["rel_rot_err_deg"].append(max(angle_errors_deg(ukf.last_T_prev_curr, T_true)))
        out["vo_rot_err_deg"].append(max(angle_errors_deg(T_meas, T_true)))
        out["min_eig"].append(float(np.linalg.eigvalsh(s.covariance_15x15).min()))
        out["qnorm"].append(float(np.linalg.norm(s.q_world_body)))
    return out


def test_fuses_imu_and_relative_odometry_to_a_consistent_estimate() -> None:
    # Given 5 s of flight, a biased noisy IMU and 1 mm / 0.02° relative odometry,
    rng = np.random.default_rng(1)
    T_wb = flight(150)
    imu = imu_from_poses(
        T_wb,
        FPS,
        RATE_HZ,
        rng,
        gyro_bias_radps=np.array([0.003, -0.002, 0.001]),
        accel_bias_mps2=np.array([0.05, -0.03, 0.02]),
    )
    ukf = VisualInertialUkf(T_BC)
    ukf.initialize(T_wb[0], imu.v_world_mps[0])
    # When the filter runs,
    r = run(ukf, imu, T_wb, rng, 1e-3, math.radians(0.02))
    # Then position drifts no more than the odometry's random walk (~1.2 cm), the fused motion
    # beats the odometry alone, and the covariance stays positive definite with a unit quaternion.
    assert max(r["pos_err_m"]) < 0.04, max(r["pos_err_m"])
    assert np.mean(r["rel_rot_err_deg"]) < np.mean(r["vo_rot_err_deg"])
    assert min(r["min_eig"]) > 0.0
    assert max(abs(q - 1.0) for q in r["qnorm"]) < 1e-9
    assert ukf.updates == 149 and ukf.rejected == 0 and ukf.resets == 0


def test_roll_and_pitch_converge_from_a_wrong_start_through_gravity() -> None:
    # Given the filter starts 4° off in roll and pitch (and says so in its covariance),
    rng = np.random.default_rng(2)
    T_wb = flight(150)
    imu = imu_from_poses(T_wb, FPS, RATE_HZ, rng)
    T0 = T_wb[0].copy()
    T0[:3, :3] = T0[:3, :3] @ exp_so3(np.radians([4.0, -4.0, 0.0]))
    ukf = VisualInertialUkf(T_BC)
    ukf.initialize(T0, imu.v_world_mps[0], sigma_att_rad=math.radians(5.0))
    run(ukf, imu, T_wb, rng, 1e-3, math.radians(0.02))
    # Then the accelerometer's view of gravity pulls roll and pitch back within 0.5°.
    roll, pitch, _ = euler_from_quat(ukf.state().q_world_body)
    roll_t, pitch_t, _ = euler_from_quat(matrix_to_quat(T_wb[-1, :3, :3]))
    assert abs(math.degrees(roll - roll_t)) < 0.5
    assert abs(math.degrees(pitch - pitch_t)) < 0.5


def test_absolute_pose_updates_pull_the_position_in() -> None:
    rng = np.random.default_rng(3)
    T_wb = flight(60)
    imu = imu_from_poses(T_wb, FPS, RATE_HZ, rng)
    T0 = T_wb[0].copy()
    T0[:3, 3] += [0.2, -0.1, 0.05]  # 23 cm off
    ukf = VisualInertialUkf(T_BC)
    ukf.initialize(T0, imu.v_world_mps[0], sigma_p_m=0.3)
    t_now = 0.0
    for k in range(1, 60):
        while t_now < k / FPS - 1e-12:
            i = imu.sample_index(t_now)
            dt = min((i + 1) * imu.dt_s, k / FPS) - t_now
            ukf.predict_imu(imu.gyro_radps[i], imu.accel_mps2[i], dt)
            t_now += dt
        ukf.update_pose(T_wb[k] @ T_BC, np.diag([1e-4] * 3 + [1e-6] * 3), frame="cam")
    assert np.linalg.norm(ukf.state().p_world_m - T_wb[-1, :3, 3]) < 0.01


def test_an_outlier_motion_is_gated_out_and_counted() -> None:
    rng = np.random.default_rng(4)
    T_wb = flight(40)
    imu = imu_from_poses(T_wb, FPS, RATE_HZ, rng)
    ukf = VisualInertialUkf(T_BC)
    ukf.initialize(T_wb[0], imu.v_world_mps[0])
    run(ukf, imu, T_wb, rng, 1e-3, math.radians(0.02))
    p_before = ukf.state().p_world_m
    T_bad = np.eye(4)
    T_bad[:3, 3] = [0.5, 0.0, 0.0]  # a 0.5 m jump in 0 s
    assert not ukf.update_relative(T_bad, np.diag([1e-6] * 3 + [1e-8] * 3))
    assert ukf.rejected == 1
    np.testing.assert_allclose(ukf.state().p_world_m, p_before, atol=1e-9)


def test_reset_counter_and_programmer_errors() -> None:
    ukf = VisualInertialUkf()
    with pytest.raises(RuntimeError, match="initialize"):
        ukf.predict_imu(np.zeros(3), np.array([0.0, 0.0, -9.81]), 0.005)
    ukf.initialize(np.eye(4))
    assert ukf.state().resets == 0
    ukf.initialize(np.eye(4))
    assert ukf.state().resets == 1
    with pytest.raises(ValueError, match="dt_s"):
        ukf.predict_imu(np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="cov_6x6"):
        ukf.update_relative(np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="frame"):
        ukf.update_pose(np.eye(4), np.eye(6), frame="imu")
    with pytest.raises(ValueError, match="T_body_cam"):
        VisualInertialUkf(np.eye(3))


def test_hovering_level_stays_put() -> None:
    # Given a level hover (accel reads -g) and a well-known attitude, Then nothing moves after 2 s.
    # (With attitude σ the mean vertical acceleration is really g(1 - E[cos θ]) ≈ g σ²: the UT keeps
    # that second-order term, so a 1° σ alone gives ~6 mm in 2 s; 0.01° gives < 1 µm.)
    ukf = VisualInertialUkf()
    ukf.initialize(np.eye(4), sigma_att_rad=math.radians(0.01), sigma_gyro_bias_radps=1e-5)
    for _ in range(400):
        ukf.predict_imu(np.zeros(3), np.array([0.0, 0.0, -9.80665]), 0.005)
    s = ukf.state()
    np.testing.assert_allclose(s.p_world_m, 0.0, atol=2e-4)
    np.testing.assert_allclose(s.q_world_body, [1.0, 0.0, 0.0, 0.0], atol=1e-12)


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(
    gyro=st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=20),
    accel_scale=st.floats(0.0, 20.0),
    dt_s=st.floats(1e-4, 0.05),
    rotvec=st.tuples(finite, finite, finite),
)
def test_orientation_stays_a_unit_quaternion_and_covariance_psd(
    gyro: list[tuple[float, float, float]],
    accel_scale: float,
    dt_s: float,
    rotvec: tuple[float, float, float],
) -> None:
    # Given any attitude and any sequence of (up to 3 rad/s) rates and accelerations,
    T0 = np.eye(4)
    T0[:3, :3] = exp_so3(np.array(rotvec) * 3.0)
    ukf = VisualInertialUkf()
    ukf.initialize(T0)
    R_expected = T0[:3, :3]
    for g in gyro:
        w = np.array(g) * 3.0
        ukf.predict_imu(w, np.array(g) * accel_scale, dt_s)
        R_expected = R_expected @ exp_so3(w * dt_s)
    ukf.update_relative(np.eye(4), np.eye(6) * 1e-2)
    s = ukf.state()
    # Then the quaternion is unit, matches the integrated gyro (no bias yet), and P is PSD.
    assert abs(np.linalg.norm(s.q_world_body) - 1.0) < 1e-12
    assert s.q_world_body[0] >= 0.0
    R = s.T_world_body[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.norm(log_so3(R_expected.T @ R)) < 0.05
    assert np.all(np.isfinite(s.covariance_15x15))
    assert np.linalg.eigvalsh(s.covariance_15x15).min() > -1e-12
