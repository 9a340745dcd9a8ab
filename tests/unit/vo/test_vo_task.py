"""The daemon's vision odometry: the ODOMETRY / VISION_POSITION_ESTIMATE it sends (frames,
covariance layout, no NaN) and the vision-inertial core on a rendered flight with its IMU."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.link.codec import MavCodec
from flightd.msgs import Imu, RgbdCapture
from flightd.vo.classical import ClassicalOdometry
from flightd.vo.imusim import imu_from_poses
from flightd.vo.keyframe import KeyframeOdometry
from flightd.vo.poses import quat_from_euler
from flightd.vo.synth import RoomScene, T_body_cam_forward, T_world_cam_from_body
from flightd.vo.task import (
    MAV_ESTIMATOR_TYPE_VISION,
    message_finite,
    odometry_message,
    upper_triangle_21,
    vision_position_estimate_message,
)
from flightd.vo.vio import VioCore, VioOutput

INTR = (320, 240, 292.5, 292.5, 159.5, 119.5)


def output(**kw) -> VioOutput:
    cov = np.diag([1e-4, 2e-4, 3e-4, 4e-6, 5e-6, 6e-6])
    cov[0, 1] = cov[1, 0] = 7e-5
    q = quat_from_euler(0.0, 0.0, math.pi / 2)  # heading east
    base = dict(
        t_s=12.345678,
        p_m=(1.0, 2.0, -1.5),
        v_mps=(0.5, 0.0, 0.0),
        q_wxyz=tuple(q),
        w_frd_radps=(0.0, 0.0, 0.1),
        pose_cov_6x6=cov,
        vel_cov_3x3=np.diag([1e-3, 2e-3, 3e-3]),
        vo_ok=True,
        reset_counter=3,
    )
    base.update(kw)
    return VioOutput(**base)  # type: ignore[arg-type]


def decode(msg):
    tx, rx = MavCodec(1, 191), MavCodec(1, 1)
    (m,) = rx.decode(tx.encode(msg), datagram=True)
    return m


def test_odometry_message_frames_velocity_and_covariance_layout():
    m = decode(odometry_message(output(), var_rate_radps2=1e-4, quality=100))
    assert m.get_type() == "ODOMETRY"
    assert (m.frame_id, m.child_frame_id) == (20, 12)  # MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD
    assert m.estimator_type == MAV_ESTIMATOR_TYPE_VISION and m.reset_counter == 3 and m.quality == 100
    assert m.time_usec == 12345678
    assert (m.x, m.y, m.z) == pytest.approx((1.0, 2.0, -1.5))
    # heading east, flying north: north is the body's left, -y in FRD
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.0, -0.5, 0.0), abs=1e-6)
    # upper-right triangle, row-major: xx, xy, ... ; yy at 6, zz at 11, roll 15, pitch 18, yaw 20
    pc = m.pose_covariance
    assert len(pc) == 21
    assert pc[0] == pytest.approx(1e-4) and pc[1] == pytest.approx(7e-5) and pc[6] == pytest.approx(2e-4)
    assert pc[11] == pytest.approx(3e-4) and pc[15] == pytest.approx(4e-6) and pc[20] == pytest.approx(6e-6)
    vc = m.velocity_covariance  # body frame: the world's north variance is now the body's y
    assert vc[0] == pytest.approx(2e-3) and vc[6] == pytest.approx(1e-3) and vc[15] == pytest.approx(1e-4)
    assert message_finite(m)


def test_upper_triangle_indexing():
    C = np.arange(36, dtype=float).reshape(6, 6)
    tri = upper_triangle_21(C)
    assert tri[:6] == [0, 1, 2, 3, 4, 5] and tri[6] == 7 and tri[11] == 14 and tri[20] == 35


def test_vision_position_estimate_message():
    m = decode(vision_position_estimate_message(output()))
    assert m.get_type() == "VISION_POSITION_ESTIMATE" and m.usec == 12345678 and m.reset_counter == 3
    assert m.yaw == pytest.approx(math.pi / 2) and (m.x, m.y) == pytest.approx((1.0, 2.0))


def test_non_finite_messages_are_recognised():
    bad = output(p_m=(float("nan"), 0.0, 0.0))
    assert not message_finite(odometry_message(bad, var_rate_radps2=1e-4, quality=0))


# --- the core on a rendered flight -----------------------------------------------------------------


@pytest.fixture(scope="module")
def scene() -> RoomScene:
    return RoomScene(7, size_m=(6.0, 8.0, 3.0), n_pillars=0, n_crates=0)


def flight(n: int = 31, fps: float = 30.0):
    """Body poses: 0.3 m/s north with a slight climb, level, facing north, 1.7-2 m from the wall."""
    t = np.arange(n) / fps
    T = np.stack([T_world_cam_from_body((4.0 + 0.3 * ti, 3.0, -1.5 - 0.05 * ti), 0.0, 0.0, 0.0) for ti in t])
    return T @ np.linalg.inv(T_body_cam_forward())  # T_world_body


@pytest.mark.parametrize("keyframes", [False, True], ids=["frame_to_frame", "keyframe"])
def test_core_tracks_a_rendered_flight_with_its_imu(scene, keyframes):
    T_wb = flight()
    imu = imu_from_poses(T_wb, 30.0, 200.0, np.random.default_rng(1))
    core = VioCore(KeyframeOdometry() if keyframes else ClassicalOdometry())
    core.set_pose_hint(0.0, tuple(T_wb[0, :3, 3]), tuple(imu.v_world_mps[0]), (1.0, 0.0, 0.0, 0.0))
    i_imu = 0
    outs = []
    for k, T in enumerate(T_wb):
        t_k = k / 30.0
        while i_imu < len(imu.t_s) and imu.t_s[i_imu] + imu.dt_s <= t_k + 0.02:  # IMU runs ahead of frames
            core.add_imu(
                Imu(imu.t_s[i_imu] + imu.dt_s, tuple(imu.accel_mps2[i_imu]), tuple(imu.gyro_radps[i_imu]))
            )
            i_imu += 1
        color, depth = scene.render(T @ T_body_cam_forward(), core._intrinsics(INTR))
        out = core.process(RgbdCapture(t_k, k, color, depth, INTR))
        assert out is not None
        outs.append(out)
    last = outs[-1]
    assert math.dist(last.p_m, T_wb[-1, :3, 3]) < 0.01, (last.p_m, T_wb[-1, :3, 3])
    assert last.v_mps[0] == pytest.approx(0.3, abs=0.05)
    assert core.vo_ok >= 28 and core.restarts == 0 and last.reset_counter == 0
    assert all(np.all(np.isfinite(o.pose_cov_6x6)) for o in outs)
    if keyframes:
        # Measured against keyframes, fused with the clone held at the keyframe.
        assert core._kf_fusion is not None and core._kf_fusion.mismatched == 0
        assert core.estimator.switches < 10  # type: ignore[attr-defined]


def test_core_waits_for_the_attitude_then_restarts_after_failures(scene):
    core = VioCore(ClassicalOdometry(), max_failures=3)
    blank = (np.zeros((240, 320, 3), np.uint8), np.full((240, 320), 65535, np.uint16))
    assert core.process(RgbdCapture(0.0, 0, *blank, INTR)) is None
    assert core.waiting_attitude == 1 and not core.started
    core.set_attitude_hint(0.1, (1.0, 0.0, 0.0, 0.0))
    for k in range(1, 9):
        core.add_imu(Imu(0.1 + k / 30.0, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0)))
        out = core.process(RgbdCapture(0.1 + k / 30.0, k, *blank, INTR))
        assert out is not None and all(math.isfinite(x) for x in (*out.p_m, *out.v_mps, *out.q_wxyz))
    # 7 blank pairs after the start: two restarts after 3 failures each, each counted on the wire
    assert core.vo_failures == 7 and core.restarts == 2 and out.reset_counter == 2 and not out.vo_ok


async def test_seven_scenes_replay_publishes_rgbd_and_chained_vo_follows_it(tmp_path, scene):
    # Given a short 7-Scenes sequence (0.1 m north over 4 frames) and vision odometry without IMU
    from flightd.bus import Bus
    from flightd.sensors.sources import SevenScenesReplay
    from flightd.vo.dataset import Intrinsics, RgbdFrame, write_sequence

    intr = Intrinsics(*INTR)
    T_wb = flight(4, 30.0)
    frames = []
    for k, T in enumerate(T_wb):
        T_wc = T @ T_body_cam_forward()
        color, depth = scene.render(T_wc, intr)
        frames.append(RgbdFrame(k, color, depth, T_wc))
    write_sequence(tmp_path / "seq-01", frames, intr)
    bus = Bus()
    src = SevenScenesReplay(bus, tmp_path / "seq-01", lambda: 0.0, 200.0, INTR)
    core = VioCore(ClassicalOdometry(), fusion="none")
    sub = bus.topic("rgbd", RgbdCapture).subscribe()
    import asyncio

    task = asyncio.create_task(src.run())
    outs = []
    for _ in range(4):
        cap = await asyncio.wait_for(sub.next(), 5.0)
        outs.append(core.process(cap))
    await task
    # Then every frame arrived and the chained motion is the sequence's (camera forward = body x)
    assert src.rgbd.received == 4 and src.rgbd.rejected == 0
    assert all(o is not None for o in outs)
    moved = np.subtract(outs[-1].p_m, outs[0].p_m)
    true = T_wb[-1, :3, 3] - T_wb[0, :3, 3]
    assert np.linalg.norm(moved - true) < 0.005, (moved, true)
