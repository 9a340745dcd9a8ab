"""Vehicle dynamics core: hover, acceleration lag and limits, ground, wind, attitude, sensors, seeds."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.sim.scenario import OdometryConfig, Scenario, VehicleConfig, WindConfig
from flightd.sim.vehicle import (
    G_MPS2,
    IDENTITY_Q,
    Vehicle,
    limit_tilt,
    q_from_euler,
    q_mul,
    q_rotate,
    q_rotate_inv,
    q_tilt_rad,
    q_to_euler,
    q_yaw,
)

QUIET_ODO = OdometryConfig(
    pos_std_m=0.0,
    vel_std_mps=0.0,
    att_std_deg=0.0,
    rate_std_dps=0.0,
    pos_drift_m_per_sqrt_s=0.0,
    accel_std_mps2=0.0,
    gyro_std_dps=0.0,
)


def make(
    vehicle: VehicleConfig | None = None,
    wind: WindConfig | None = None,
    odo: OdometryConfig | None = None,
    seed: int = 1,
    **vehicle_overrides: object,
) -> Vehicle:
    cfg = dataclasses.replace(vehicle or VehicleConfig(), **vehicle_overrides)  # type: ignore[arg-type]
    return Vehicle(cfg, wind or WindConfig(), odo or QUIET_ODO, seed)


def run(
    v: Vehicle,
    seconds: float,
    a: tuple[float, float, float] = (0.0, 0.0, 0.0),
    q: tuple[float, float, float, float] = IDENTITY_Q,
    armed: bool = True,
) -> None:
    for _ in range(round(seconds / v.dt_s)):
        v.step(a, q, armed=armed)


def test_hover_stays_put_without_wind() -> None:
    # Given a vehicle hovering at 5 m with no wind
    v = make(initial_p_ned_m=(1.0, 2.0, -5.0))
    # When it is commanded zero acceleration for 20 s
    run(v, 20.0)
    # Then it has not moved
    assert v.p_ned_m == pytest.approx((1.0, 2.0, -5.0), abs=1e-9)
    assert v.v_ned_mps == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert v.q == pytest.approx(IDENTITY_Q, abs=1e-12)


def test_acceleration_step_has_first_order_lag() -> None:
    # Given a hovering vehicle without drag (so the net acceleration is the rotors' alone)
    v = make(initial_p_ned_m=(0.0, 0.0, -50.0), drag_per_s=0.0, accel_tau_s=0.08)
    # When a 2 m/s^2 north step is commanded
    samples = {}
    for k in range(1, 201):
        v.step((2.0, 0.0, 0.0), IDENTITY_Q)
        samples[k] = v.a_ned_mps2[0]
    # Then after one time constant it reached 1 - 1/e of the step, after five 99 %
    assert samples[16] == pytest.approx(2.0 * (1.0 - math.exp(-1.0)), rel=0.01)  # 16 steps = 0.08 s
    assert samples[80] == pytest.approx(2.0, rel=0.01)
    assert max(samples.values()) <= 2.0 + 1e-9  # first order: no overshoot


def test_acceleration_limits() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -100.0), drag_per_s=0.0)
    cfg = v.cfg
    run(v, 0.6, a=(100.0, 100.0, 0.0))
    assert math.hypot(v.ax, v.ay) == pytest.approx(cfg.max_accel_xy_mps2, rel=2e-3)
    v = make(initial_p_ned_m=(0.0, 0.0, -100.0), drag_per_s=0.0)
    run(v, 0.6, a=(0.0, 0.0, -100.0))
    assert v.az == pytest.approx(-cfg.max_accel_up_mps2, rel=2e-3)
    v = make(initial_p_ned_m=(0.0, 0.0, -100.0), drag_per_s=0.0)
    run(v, 0.6, a=(0.0, 0.0, 100.0))
    assert v.az == pytest.approx(cfg.max_accel_down_mps2, rel=2e-3)


def test_speed_governor_caps_speed() -> None:
    # Given full acceleration north for long enough to pass the airframe limit many times over
    v = make(initial_p_ned_m=(0.0, 0.0, -100.0), drag_per_s=0.0)
    top = 0.0
    for _ in range(round(10.0 / v.dt_s)):
        v.step((100.0, 0.0, 0.0), IDENTITY_Q)
        top = max(top, math.hypot(v.vx, v.vy))
    # Then the speed stays near the limit: at most the lagged acceleration's overshoot above it
    limit = v.cfg.max_speed_xy_mps
    assert limit - 0.2 <= math.hypot(v.vx, v.vy) <= limit + 0.2
    assert top <= limit + v.cfg.max_accel_xy_mps2 * v.cfg.accel_tau_s


def test_disarmed_falls_to_the_ground_and_stays_on_it() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -3.0))
    lowest = -math.inf
    for _ in range(round(3.0 / v.dt_s)):
        v.step((0.0, 0.0, 0.0), IDENTITY_Q, armed=False)
        lowest = max(lowest, v.pz)
    assert lowest <= 0.0  # never below the ground
    assert v.pz == 0.0 and v.vz == 0.0
    assert v.on_ground
    # Pushing down on the ground does not sink it
    run(v, 1.0, a=(0.0, 0.0, 5.0))
    assert v.pz == 0.0


def test_ground_friction_holds_a_disarmed_vehicle_in_wind() -> None:
    v = make(wind=WindConfig(mean_ned_mps=(3.0, 0.0, 0.0)))
    run(v, 5.0, armed=False)
    assert v.p_ned_m == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_wind_drifts_an_uncontrolled_hover_downwind() -> None:
    # Given a mean wind from the west (blowing east) and zero acceleration command
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0), wind=WindConfig(mean_ned_mps=(0.0, 2.0, 0.0)), drag_per_s=0.5)
    run(v, 20.0)
    # Then drag accelerates it towards the wind speed (v -> 2 m/s east with time constant 2 s)
    assert v.vy == pytest.approx(2.0 * (1.0 - math.exp(-0.5 * 20.0)), abs=0.05)
    assert v.py > 20.0
    assert abs(v.vx) < 1e-9


def test_gusts_are_deterministic_from_the_seed() -> None:
    wind = WindConfig(gust_std_mps=1.0, gust_std_z_mps=0.3, gust_tau_s=1.0)
    odo = OdometryConfig()
    a, b, c = (make(initial_p_ned_m=(0.0, 0.0, -10.0), wind=wind, odo=odo, seed=s) for s in (5, 5, 6))
    for _ in range(2000):
        for v in (a, b, c):
            v.step((0.1, 0.0, 0.0), IDENTITY_Q)
    assert a.truth() == b.truth()
    assert a.estimate() == b.estimate()
    assert a.p_ned_m != c.p_ned_m


def test_measurement_noise_does_not_change_the_truth() -> None:
    # The same seed with and without odometry noise: gusts (process) stay identical.
    wind = WindConfig(gust_std_mps=1.0, gust_tau_s=1.0)
    a = make(initial_p_ned_m=(0.0, 0.0, -10.0), wind=wind, odo=QUIET_ODO, seed=3)
    b = make(initial_p_ned_m=(0.0, 0.0, -10.0), wind=wind, odo=OdometryConfig(), seed=3)
    run(a, 5.0)
    run(b, 5.0)
    assert a.p_ned_m == b.p_ned_m


def test_gust_std_matches_the_scenario() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0), wind=WindConfig(gust_std_mps=0.8, gust_tau_s=0.2), seed=11)
    xs = []
    for _ in range(40_000):  # 200 s = 1000 correlation times
        v.step((0.0, 0.0, 0.0), IDENTITY_Q)
        xs.append(v.gx)
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert std == pytest.approx(0.8, rel=0.15)


def test_attitude_step_converges_rate_limited() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0))
    target = q_from_euler(0.0, 0.0, math.radians(90.0))
    peak_rate = 0.0
    for _ in range(round(3.0 / v.dt_s)):
        v.step((0.0, 0.0, 0.0), target)
        peak_rate = max(peak_rate, math.sqrt(v.wx**2 + v.wy**2 + v.wz**2))
    assert math.degrees(q_yaw(v.q)) == pytest.approx(90.0, abs=0.5)
    assert peak_rate <= math.radians(v.cfg.max_rate_dps) + 1e-9
    assert v.p_ned_m == pytest.approx((0.0, 0.0, -10.0), abs=1e-9)  # attitude does not move it


def test_tilt_limit() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0), max_tilt_deg=30.0)
    target = q_from_euler(math.radians(80.0), 0.0, math.radians(40.0))
    run(v, 4.0, q=target)
    assert math.degrees(q_tilt_rad(v.q)) == pytest.approx(30.0, abs=0.5)
    assert math.degrees(q_yaw(v.q)) == pytest.approx(40.0, abs=1.0)  # heading kept


def test_limit_tilt_keeps_small_tilts_and_heading() -> None:
    q = q_from_euler(0.1, -0.2, 1.0)
    assert limit_tilt(q, math.radians(45.0)) == q
    lim = limit_tilt(q_from_euler(1.2, 0.3, -2.0), math.radians(20.0))
    assert math.degrees(q_tilt_rad(lim)) == pytest.approx(20.0, abs=1e-6)


def test_quaternion_helpers_agree() -> None:
    q = q_from_euler(0.3, -0.4, 2.0)
    assert q_to_euler(q) == pytest.approx((0.3, -0.4, 2.0))
    v = (1.0, -2.0, 0.5)
    assert q_rotate_inv(q, q_rotate(q, v)) == pytest.approx(v)
    # yaw 90 deg maps body forward to east
    assert q_rotate(q_from_euler(0.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0)) == pytest.approx(
        (0.0, 1.0, 0.0), abs=1e-12
    )
    assert q_mul(q, (q[0], -q[1], -q[2], -q[3])) == pytest.approx(IDENTITY_Q)


def test_imu_reads_minus_g_at_rest_and_rotates_with_the_body() -> None:
    v = make()
    v.step((0.0, 0.0, 0.0), IDENTITY_Q, armed=False)
    assert v.imu().accel_frd_mps2 == pytest.approx((0.0, 0.0, -G_MPS2), abs=1e-9)
    h = make(initial_p_ned_m=(0.0, 0.0, -10.0), max_tilt_deg=60.0)
    run(h, 3.0, q=q_from_euler(math.radians(30.0), 0.0, 0.0))
    ax, ay, az = h.imu().accel_frd_mps2
    # Hovering rolled 30 deg: gravity's reaction shows on body y and z
    assert abs(ax) < 0.01
    assert ay == pytest.approx(-G_MPS2 * math.sin(math.radians(30.0)), abs=0.01)
    assert az == pytest.approx(-G_MPS2 * math.cos(math.radians(30.0)), abs=0.01)


def test_odometry_noise_and_drift() -> None:
    odo = OdometryConfig(pos_std_m=0.0, pos_drift_m_per_sqrt_s=0.01, reset_interval_s=0.0)
    errs = []
    for seed in range(20):
        v = make(odo=odo, seed=seed)
        run(v, 25.0, armed=False)
        errs.extend(e - t for e, t in zip(v.estimate().p_ned_m, v.p_ned_m, strict=True))
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert rms == pytest.approx(0.01 * math.sqrt(25.0), rel=0.3)  # random walk: sigma sqrt(t)


def test_estimator_reset_zeroes_drift_and_counts() -> None:
    v = make(odo=OdometryConfig(pos_std_m=0.0, pos_drift_m_per_sqrt_s=0.05, reset_interval_s=2.0))
    run(v, 1.99, armed=False)
    assert v.estimate().reset_counter == 0
    assert v.estimate().p_ned_m != v.p_ned_m
    run(v, 0.01, armed=False)
    assert v.estimate().reset_counter == 1
    assert v.estimate().p_ned_m == pytest.approx(v.p_ned_m, abs=1e-12)


def test_contact_force_hook_accelerates_by_force_over_mass() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0), drag_per_s=0.0, mass_kg=2.0)
    v.contact_force = lambda p, vel, q: (-4.0, 0.0, 0.0)  # a wall pushing back south with 4 N
    v.step((0.0, 0.0, 0.0), IDENTITY_Q)
    assert v.ax == pytest.approx(-2.0)


def test_non_finite_command_is_no_demand() -> None:
    v = make(initial_p_ned_m=(0.0, 0.0, -10.0))
    run(v, 1.0, a=(math.nan, 1.0, 0.0), q=(math.nan, 0.0, 0.0, 0.0))
    assert v.p_ned_m == pytest.approx((0.0, 0.0, -10.0), abs=1e-9)


finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
command = st.tuples(finite, finite, finite)
quat = st.tuples(finite, finite, finite, finite)


@settings(max_examples=60, deadline=None)
@given(
    commands=st.lists(st.tuples(command, quat, st.booleans()), min_size=1, max_size=6),
    gust=st.floats(min_value=0.0, max_value=3.0),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_any_finite_command_keeps_state_finite_and_within_limits(
    commands: list[tuple[tuple[float, float, float], tuple[float, float, float, float], bool]],
    gust: float,
    seed: int,
) -> None:
    s = Scenario()
    v = Vehicle(
        dataclasses.replace(s.vehicle, initial_p_ned_m=(0.0, 0.0, -20.0)),
        WindConfig(gust_std_mps=gust, gust_tau_s=0.5),
        OdometryConfig(),
        seed,
    )
    cfg = v.cfg
    # Bounds: the governor lets the lagged acceleration overshoot the speed limit a little, drag adds wind.
    v_xy_max = cfg.max_speed_xy_mps + cfg.max_accel_xy_mps2 * cfg.accel_tau_s + 4.0 * gust + 0.1
    for a, q, armed in commands:
        for _ in range(100):  # 0.5 s each
            v.step(a, q, armed=armed)
            t = v.truth()
            assert all(
                math.isfinite(x) for x in (*t.p_ned_m, *t.v_ned_mps, *t.a_ned_mps2, *t.q_wxyz, *t.w_frd_radps)
            )
            assert t.p_ned_m[2] <= 0.0
            assert math.hypot(t.v_ned_mps[0], t.v_ned_mps[1]) <= v_xy_max
            assert math.sqrt(sum(x * x for x in t.w_frd_radps)) <= math.radians(cfg.max_rate_dps) + 1e-6
            if armed:
                # The rotors' own horizontal force never exceeds the airframe limit.
                assert math.hypot(v.fx, v.fy) <= cfg.max_accel_xy_mps2 + 1e-9
            assert abs(sum(x * x for x in t.q_wxyz) - 1.0) < 1e-9
            e = v.estimate()
            assert all(math.isfinite(x) for x in (*e.p_ned_m, *e.v_ned_mps, *e.q_wxyz, *e.w_frd_radps))
