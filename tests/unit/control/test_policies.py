"""Motion policies: closed-loop behaviour on simple simulated plants, subspaces, integral action, finiteness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flightd.control import policies as P
from flightd.control.resolve import PolicyOutput, ResolveConfig, resolve
from flightd.perception.extrinsics import RigExtrinsics, apply_T, inv_T, rot_axis_angle, rot_rpy
from flightd.schema import ConfigError, describe, load

RIG = RigExtrinsics()
T_BC = RIG.T_body_cam(0.0)
TIP_CAM = RIG.p_tip_cam()
TIP_BODY = RIG.p_tip_body(0.0)
WALL_X_M = 3.0  # wall plane x = 3 m (world), normal towards the vehicle: -x
N_WALL = np.array([-1.0, 0.0, 0.0])
DT_S = 0.01
NO_CLAMP = ResolveConfig(max_linear_mps2=1e6, max_angular_radps2=1e6)  # to compare the maths unclamped


def image_error(p_target_cam: np.ndarray) -> np.ndarray:
    return p_target_cam[:2] / p_target_cam[2] - TIP_CAM[:2] / TIP_CAM[2]


def fly_point(
    cfg: P.PoliciesConfig, target_w: np.ndarray, seconds: float, disturbance_mps2: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Double-integrator vehicle with body axes = world axes; returns the final state and a speed trace."""
    pols = P.build_policies(cfg)
    weights = P.policy_weights(cfg)
    dist = np.zeros(3) if disturbance_mps2 is None else disturbance_mps2
    p, v = np.zeros(3), np.zeros(3)
    d_dot_trace = []
    for _ in range(int(seconds / DT_S)):
        p_cam = apply_T(inv_T(T_BC), target_w - p)
        d = WALL_X_M - (p[0] + TIP_BODY[0])
        inp = P.PolicyInputs(DT_S, v, np.zeros(3), T_BC, TIP_CAM, p_cam, N_WALL, d)
        a, _ = resolve(P.evaluate(pols, inp), weights)
        v = v + (a[:3] + dist) * DT_S
        p = p + v * DT_S
        d_dot_trace.append(N_WALL @ v)
    p_cam = apply_T(inv_T(T_BC), target_w - p)
    return {
        "p": p,
        "v": v,
        "err": image_error(p_cam),
        "d": np.array(WALL_X_M - (p[0] + TIP_BODY[0])),
        "d_dot": np.array(d_dot_trace),
    }


def config(**over: object) -> P.PoliciesConfig:
    return load(P.PoliciesConfig, over)


@pytest.mark.parametrize("standoff_m", [0.5, 0.0])
def test_servoing_drives_the_target_onto_the_tip_while_distance_keeping_holds_the_standoff(standoff_m):
    # Given a target on a wall 2 m ahead of the tip, off to the side and above
    target = np.array([WALL_X_M, 0.4, -0.3])
    cfg = config(distance_keeping={"standoff_m": standoff_m})
    # When the vehicle flies 40 s under visual servoing + distance keeping (+ damping)
    out = fly_point(cfg, target, 40.0)
    # Then the target sits on the tip pixel, the tip holds the standoff, and the vehicle has stopped
    assert np.linalg.norm(out["err"]) < 1e-4
    assert abs(float(out["d"]) - standoff_m) < 5e-3
    assert np.linalg.norm(out["v"]) < 1e-3
    if standoff_m == 0.0:  # at contact the tip is on the target itself
        assert np.linalg.norm(out["p"] + TIP_BODY - target) < 1e-2


def test_distance_keeping_approaches_no_faster_than_the_speed_limit():
    cfg = config(distance_keeping={"approach_speed_mps": 0.2})
    out = fly_point(cfg, np.array([WALL_X_M, 0.0, 0.0]), 15.0)
    # ḋ = n · v < 0 towards the wall; the approach never exceeds the limit by more than the transient
    assert -out["d_dot"].min() <= 0.2 * 1.02
    assert -out["d_dot"].min() > 0.15  # and it does use it


def test_without_distance_keeping_servoing_does_not_move_along_the_normal():
    cfg = config(enabled=["visual_servo", "damping"])
    out = fly_point(cfg, np.array([WALL_X_M, 0.4, -0.3]), 20.0)
    # The IBVS metric is I - n nᵀ; the damping alone holds the normal axis, so x barely moves
    assert abs(float(out["p"][0])) < 1e-6
    assert np.linalg.norm(out["err"]) < 1e-3


def test_normal_keeping_aligns_the_end_effector_axis_with_the_wall_normal_and_stabilisation_levels_it():
    # Given a vehicle rolled, pitched and yawed away from a wall whose normal is yawed 0.3 rad
    n_world = rot_rpy(0.0, 0.0, 0.3) @ N_WALL
    R_wb = rot_rpy(0.4, -0.3, 0.8)
    w_b = np.zeros(3)
    cfg = config(enabled=["normal_keeping", "stabilisation", "damping"])
    pols, weights = P.build_policies(cfg), P.policy_weights(cfg)
    # When the rotational double integrator (α in body, R ← R exp(ω dt)) runs for 15 s
    for _ in range(int(15.0 / DT_S)):
        inp = P.PolicyInputs(
            DT_S,
            np.zeros(3),
            w_b,
            T_BC,
            TIP_CAM,
            n_wall_body=R_wb.T @ n_world,
            down_body=R_wb.T @ np.array([0.0, 0.0, 1.0]),
        )
        a, _ = resolve(P.evaluate(pols, inp), weights)
        w_b = w_b + a[3:] * DT_S
        if np.linalg.norm(w_b) > 0:
            R_wb = R_wb @ rot_axis_angle(w_b, float(np.linalg.norm(w_b)) * DT_S)
    # Then the body x axis (the tip axis) points into the wall and the body y axis is horizontal
    x_w, y_w = R_wb[:, 0], R_wb[:, 1]
    assert math.degrees(math.acos(np.clip(x_w @ -n_world, -1, 1))) < 0.1
    assert abs(y_w[2]) < 1e-3
    assert np.linalg.norm(w_b) < 1e-3


def inputs_at(rng: np.random.Generator) -> P.PolicyInputs:
    n = rng.normal(size=3)
    n = -np.abs(n) * np.array([1.0, 0.2, 0.2])
    n /= np.linalg.norm(n)
    return P.PolicyInputs(
        DT_S,
        rng.normal(scale=0.3, size=3),
        rng.normal(scale=0.2, size=3),
        RIG.T_body_cam(float(rng.uniform(-0.5, 0.5))),
        TIP_CAM,
        np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.8, 3.0)]),
        n,
        float(rng.uniform(0.0, 2.0)),
    )


@pytest.mark.parametrize("seed", range(20))
def test_resolved_servoing_plus_distance_keeping_equals_each_policy_on_its_own_subspace(seed):
    # Given any state, the two policies' metrics (I - n nᵀ and n nᵀ on the linear block) are orthogonal
    inp = inputs_at(np.random.default_rng(seed))
    cfg = P.PoliciesConfig()
    vs = P.visual_servo(inp, cfg.visual_servo)
    dk = P.distance_keeping(inp, cfg.distance_keeping)
    assert np.abs(vs.M[:3, :3] @ dk.M[:3, :3]).max() < 1e-12
    # When they are resolved together
    a, _ = resolve([vs, dk], {"visual_servo": 2.0, "distance_keeping": 0.5}, NO_CLAMP)
    # Then each owns its subspace: wall-parallel = servoing's, along n = distance keeping's, no rotation
    n = inp.n_wall_body
    Pn = np.eye(3) - np.outer(n, n)
    np.testing.assert_allclose(Pn @ a[:3], Pn @ vs.a[:3], atol=1e-9)
    assert n @ a[:3] == pytest.approx(n @ dk.a[:3], abs=1e-9)
    np.testing.assert_array_equal(a[3:], np.zeros(3))


def test_integral_action_removes_a_constant_disturbance_offset():
    # Given a constant wall-parallel disturbance (wind, a mis-trimmed hover) of 0.1 m/s^2
    target = np.array([WALL_X_M, 0.2, -0.1])
    disturbance = np.array([0.0, 0.1, -0.05])
    # When servoing runs without and with the integral policy
    plain = fly_point(config(), target, 60.0, disturbance)
    with_i = fly_point(
        config(enabled=["visual_servo", "distance_keeping", "damping", "integral"]), target, 60.0, disturbance
    )
    # Then the PD alone keeps a static image offset, and the integral action removes it
    assert np.linalg.norm(plain["err"]) > 2e-2
    assert np.linalg.norm(with_i["err"]) < 1e-3


def test_integral_is_clamped_against_windup_and_reset_clears_it():
    cfg = P.IntegralConfig(ki_1ps3=2.0, max_accel_mps2=0.3, engage_radius_m=10.0)
    integ = P.IntegralAction(cfg)
    inp = P.PolicyInputs(
        0.05, np.zeros(3), np.zeros(3), T_BC, TIP_CAM, np.array([0.4, 0.2, 1.5]), N_WALL, 1.0
    )
    for _ in range(2000):  # a persistent offset for 100 s
        out = integ(inp)
    assert np.linalg.norm(out.a[:3]) == pytest.approx(0.3)  # saturated, not wound up beyond the clamp
    assert abs(N_WALL @ out.a[:3]) < 1e-12  # and only parallel to the wall
    integ.reset()
    assert np.array_equal(integ.I_body_ms, np.zeros(3))
    far = P.IntegralAction(P.IntegralConfig(engage_radius_m=0.01))
    for _ in range(10):
        out = far(inp)
    assert np.array_equal(out.a, np.zeros(6))  # offset beyond the engage radius: no integration


def test_interaction_matrix_matches_the_motion_of_a_static_point_seen_by_a_moving_camera():
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 3)])
        v, w = rng.normal(size=3), rng.normal(size=3)
        h = 1e-6
        p_next = p + h * (-v - np.cross(w, p))  # a static point in the frame of a camera with twist (v, ω)
        s_dot = (p_next[:2] / p_next[2] - p[:2] / p[2]) / h
        L = P.interaction_matrix(p[0] / p[2], p[1] / p[2], p[2])
        np.testing.assert_allclose(L @ np.concatenate([v, w]), s_dot, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("jacobian", ["wall_plane", "translational"])
def test_servoing_moves_the_camera_towards_the_target_side(jacobian):
    # A target to the camera's right (+x optical = body +y at tilt 0), on the tip's image row
    inp = P.PolicyInputs(
        DT_S, np.zeros(3), np.zeros(3), T_BC, TIP_CAM, np.array([0.3, 0.06 * 2, 1.1]), N_WALL, 0.5
    )
    out = P.visual_servo(inp, P.VisualServoConfig(jacobian=jacobian))
    a_wall = out.M[:3, :3] @ out.a[:3]  # what the metric lets through: parallel to the wall
    # asks for a body +y acceleration and none along the normal (body x)
    assert a_wall[1] > 0 and abs(a_wall[0]) < 1e-12
    if jacobian == "wall_plane":  # exact: no cross-coupling into the image row, nothing for the metric to cut
        assert abs(a_wall[2]) < 1e-12
        np.testing.assert_allclose(a_wall, out.a[:3], atol=1e-12)


def test_wall_plane_servoing_realises_the_pd_image_acceleration():
    rng = np.random.default_rng(11)
    for _ in range(10):
        inp = inputs_at(rng)
        cfg = P.VisualServoConfig(kd_1ps=0.0)
        out = P.visual_servo(inp, cfg)
        R_bc = inp.T_body_cam[:3, :3]
        p = inp.p_target_cam_m
        L_v = P.interaction_matrix(p[0] / p[2], p[1] / p[2], p[2])[:, :3]
        s_ddot_des = -cfg.kp_1ps2 * image_error(p)
        np.testing.assert_allclose(L_v @ (R_bc.T @ out.a[:3]), s_ddot_des, atol=1e-9)


@pytest.mark.parametrize("jacobian", ["wall_plane", "translational", "full"])
def test_full_and_translational_jacobians_both_servo_parallel_to_the_wall(jacobian):
    inp = inputs_at(np.random.default_rng(7))
    out = P.visual_servo(inp, P.VisualServoConfig(jacobian=jacobian))
    n = inp.n_wall_body
    np.testing.assert_allclose(out.M[:3, :3], np.eye(3) - np.outer(n, n), atol=1e-12)
    assert np.all(out.M[3:, :] == 0) and np.linalg.norm(out.a[:3]) > 0


def test_policies_without_their_inputs_are_idle():
    inp = P.PolicyInputs(DT_S, np.zeros(3), np.zeros(3), T_BC, TIP_CAM)  # no target, no wall
    cfg = P.PoliciesConfig()
    for out in (
        P.visual_servo(inp, cfg.visual_servo),
        P.normal_keeping(inp, cfg.normal_keeping),
        P.distance_keeping(inp, cfg.distance_keeping),
    ):
        assert np.array_equal(out.M, np.zeros((6, 6))) and out.note


def test_profile_selects_policies_from_the_registry_and_rejects_unknown_names():
    cfg = load(P.PoliciesConfig, {"enabled": ["damping", "integral"], "damping": {"kd_1ps": 2.0}})
    pols = P.build_policies(cfg)
    assert list(pols) == ["damping", "integral"]
    assert P.policy_weights(cfg) == {"damping": 1.0, "integral": 1.0}
    assert pols["damping"](P.PolicyInputs(DT_S, np.ones(3), np.zeros(3), T_BC, TIP_CAM)).a[0] == -2.0
    with pytest.raises(ConfigError, match="warp_drive"):
        load(P.PoliciesConfig, {"enabled": ["warp_drive"]}, source="p.yaml", path="control.policies")
    with pytest.raises(ConfigError, match="outside"):
        load(P.PoliciesConfig, {"distance_keeping": {"standoff_m": -1.0}})
    with pytest.raises(ConfigError, match="at most once"):
        load(P.PoliciesConfig, {"enabled": ["damping", "damping"]})
    rows = {r["key"]: r for r in describe(P.PoliciesConfig)}
    assert rows["distance_keeping.approach_speed_mps"]["unit"] == "m/s"
    assert all(r["doc"] for r in rows.values())


def test_reset_all_clears_stateful_policies():
    cfg = config(enabled=["visual_servo", "integral"])
    pols = P.build_policies(cfg)
    inp = P.PolicyInputs(
        0.1, np.zeros(3), np.zeros(3), T_BC, TIP_CAM, np.array([0.05, 0.1, 1.2]), N_WALL, 0.5
    )
    pols["integral"](inp)
    integ = pols["integral"]
    assert isinstance(integ, P.IntegralAction) and np.linalg.norm(integ.I_body_ms) > 0
    P.reset_all(pols)
    assert np.linalg.norm(integ.I_body_ms) == 0


def test_down_in_body_of_a_rolled_vehicle():
    q = (math.cos(0.25), math.sin(0.25), 0.0, 0.0)  # roll +0.5 rad
    np.testing.assert_allclose(P.down_in_body(q), [0.0, math.sin(0.5), math.cos(0.5)], atol=1e-12)


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec3 = hnp.arrays(np.float64, (3,), elements=any_float)
maybe_vec3 = st.one_of(st.none(), vec3, st.just(np.zeros(3)))


@settings(max_examples=300, deadline=None)
@given(
    name=st.sampled_from(list(P.REGISTRY)),
    dt=any_float,
    v=vec3,
    w=vec3,
    tilt=st.floats(-2.0, 2.0),
    tip=vec3,
    target=maybe_vec3,
    n=maybe_vec3,
    dist=any_float,
    down=vec3,
    axis=vec3,
)
def test_every_policy_output_is_finite_and_psd_whatever_the_inputs(
    name, dt, v, w, tilt, tip, target, n, dist, down, axis
):
    inp = P.PolicyInputs(dt, v, w, RIG.T_body_cam(tilt), tip, target, n, dist, down, axis)
    cfg = P.PoliciesConfig()
    policy = P.REGISTRY[name].make(getattr(cfg, name), name)
    for _ in range(2):  # twice: stateful policies see their own state
        out = policy(inp)
        assert isinstance(out, PolicyOutput) and out.name == name
        assert out.a.shape == (6,) and out.M.shape == (6, 6)
        assert np.all(np.isfinite(out.a)) and np.all(np.isfinite(out.M))
        np.testing.assert_allclose(out.M, out.M.T, atol=1e-12)
        assert np.linalg.eigvalsh(out.M).min() > -1e-9
