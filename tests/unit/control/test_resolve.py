"""Policy resolution: a* = pinv(Σ w M) Σ w M a, audited (PSD check, clamps, rejection reasons, never NaN)."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flightd.control.resolve import PolicyOutput, ResolveConfig, clean_metric, resolve

WIDE = ResolveConfig(max_linear_mps2=1e6, max_angular_radps2=1e6)  # clamps out of the way of the maths

small = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
accel6 = hnp.arrays(np.float64, (6,), elements=st.floats(-1.0, 1.0, allow_nan=False))


@st.composite
def psd_metric(draw: st.DrawFn) -> np.ndarray:
    """M = B Bᵀ with B (6, k), k in 0..6: PSD of any rank."""
    k = draw(st.integers(0, 6))
    B = draw(hnp.arrays(np.float64, (6, k), elements=small))
    return B @ B.T


@st.composite
def policy_set(draw: st.DrawFn) -> tuple[list[PolicyOutput], dict[str, float]]:
    n = draw(st.integers(1, 4))
    outs, weights = [], {}
    for i in range(n):
        outs.append(PolicyOutput(f"p{i}", draw(accel6), draw(psd_metric())))
        weights[f"p{i}"] = draw(st.floats(0.1, 3.0))
    return outs, weights


def weighted_least_squares(outs: list[PolicyOutput], weights: dict[str, float]) -> np.ndarray:
    """Independent reference: min-norm argmin Σ w_i |Bᵢᵀ (a - a_i)|² by lstsq on the stacked system

    (singular values of the stack are the square roots of the eigenvalues of Σ w M, hence sqrt(rcond)).
    """
    rows, rhs = [], []
    for o in outs:
        lam, V = np.linalg.eigh(o.M)
        B = V * np.sqrt(np.clip(lam, 0.0, None))  # M = B Bᵀ
        rows.append(np.sqrt(weights[o.name]) * B.T)
        rhs.append(np.sqrt(weights[o.name]) * (B.T @ o.a))
    return np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=np.sqrt(WIDE.rcond))[0]


def well_separated_spectrum(outs: list[PolicyOutput], weights: dict[str, float]) -> bool:
    S = sum(weights[o.name] * o.M for o in outs)
    lam = np.abs(np.linalg.eigvalsh(S))
    top = lam.max()
    return bool(top > 1e-6 and np.all((lam < 1e-12 * top) | (lam > 1e-5 * top)))


@settings(max_examples=300, deadline=None)
@given(policy_set())
def test_result_is_the_weighted_least_squares_solution(ps):
    # Given random PSD metrics of any rank, accelerations and weights (a well-posed spectrum)
    outs, weights = ps
    assume(well_separated_spectrum(outs, weights))
    # When they are resolved
    a, dbg = resolve(outs, weights, WIDE)
    # Then the command is the (minimum-norm) weighted least-squares solution, and every policy was used
    np.testing.assert_allclose(a, weighted_least_squares(outs, weights), atol=1e-6)
    assert all(t.used for t in dbg.terms) and dbg.rejected == {}


@settings(max_examples=200, deadline=None)
@given(policy_set(), accel6)
def test_a_policy_with_zero_metric_has_no_influence(ps, a_other):
    outs, weights = ps
    # Given a resolved set, when a policy with a zero metric (and any wish) joins with a large weight
    base, _ = resolve(outs, weights, WIDE)
    mixed, _ = resolve(
        [*outs, PolicyOutput("idle", 100.0 * a_other, np.zeros((6, 6)))], {**weights, "idle": 50.0}, WIDE
    )
    # Then the command does not change
    np.testing.assert_allclose(mixed, base, atol=1e-9)


@given(accel6, hnp.arrays(np.float64, (6, 6), elements=small), st.floats(0.1, 10.0))
def test_a_single_full_rank_policy_gets_its_own_acceleration(a, B, w):
    M = B @ B.T + 0.1 * np.eye(6)  # full rank
    out, _ = resolve([PolicyOutput("only", a, M)], {"only": w}, WIDE)
    np.testing.assert_allclose(out, a, atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(
    policy_set(), st.sampled_from(["a", "M"]), st.sampled_from([np.nan, np.inf, -np.inf]), st.integers(0, 35)
)
def test_non_finite_inputs_are_excluded_and_counted(ps, where, bad, idx):
    outs, weights = ps
    base, _ = resolve(outs, weights, WIDE)
    # Given a policy whose acceleration or metric holds a NaN / inf
    a, M = np.ones(6), np.eye(6)
    if where == "a":
        a[idx % 6] = bad
    else:
        M[idx // 6, idx % 6] = bad
    # When it is resolved with the others
    out, dbg = resolve([*outs, PolicyOutput("broken", a, M)], {**weights, "broken": 1.0}, WIDE)
    # Then it has no influence, its rejection is counted, and the result is finite
    np.testing.assert_allclose(out, base, atol=1e-9)
    assert dbg.rejected == {"non_finite": 1}
    assert [t.name for t in dbg.terms if not t.used] == ["broken"]
    assert np.all(np.isfinite(out))


def test_indefinite_metric_is_rejected():
    good = PolicyOutput("good", np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]), np.eye(6))
    bad = PolicyOutput("bad", np.full(6, 5.0), -np.eye(6))
    out, dbg = resolve([good, bad])
    np.testing.assert_allclose(out, good.a)
    assert dbg.rejected == {"not_psd": 1}


def test_tiny_asymmetry_is_symmetrised_but_a_large_one_is_rejected():
    M = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    a = np.array([0.1, -0.2, 0.3, 0.0, 0.1, 0.0])
    tiny = M.copy()
    tiny[0, 1] += 1e-9
    out, dbg = resolve([PolicyOutput("tiny", a, tiny)])
    np.testing.assert_allclose(out, a, atol=1e-8)
    assert dbg.terms[0].used
    large = M.copy()
    large[0, 1] += 0.5
    out, dbg = resolve([PolicyOutput("large", a, large)])
    np.testing.assert_array_equal(out, np.zeros(6))
    assert dbg.rejected == {"asymmetric": 1}


def test_tiny_negative_eigenvalue_is_zeroed_and_huge_ones_clipped():
    cfg = ResolveConfig(max_metric_eig=100.0)
    M = np.diag([-1e-12, 1.0, 1e6, 1.0, 1.0, 1.0])
    M_c, lam, reason = clean_metric(M, cfg)
    assert reason == "" and M_c is not None
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(M_c)), [0.0, 1.0, 1.0, 1.0, 1.0, 100.0], atol=1e-9)
    assert lam.max() == 100.0


def test_inputs_and_result_are_clamped_by_norm_keeping_direction():
    cfg = ResolveConfig(max_linear_mps2=2.0, max_angular_radps2=1.0)
    a = np.array([30.0, 40.0, 0.0, 0.0, 0.0, -7.0])
    out, dbg = resolve([PolicyOutput("fast", a, np.eye(6))], cfg=cfg)
    np.testing.assert_allclose(out, [1.2, 1.6, 0.0, 0.0, 0.0, -1.0])
    assert set(dbg.clamped) == {"fast.linear", "fast.angular"}


def test_other_frames_negative_weights_and_wrong_shapes_are_rejected():
    ok = PolicyOutput("ok", np.full(6, 0.5), np.eye(6))
    outs = [
        ok,
        PolicyOutput("cam", np.ones(6), np.eye(6), frame="camera"),
        PolicyOutput("neg", np.ones(6), np.eye(6)),
        PolicyOutput("short", np.ones(3), np.eye(3)),
    ]
    out, dbg = resolve(outs, {"neg": -1.0})
    np.testing.assert_allclose(out, ok.a)
    assert dbg.rejected == {"frame": 1, "bad_weight": 1, "shape": 1}


def test_debug_reports_each_policy_and_no_policy_gives_zero():
    M = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    a = np.array([3.0, 4.0, 0.0, 0.0, 0.0, 0.0])
    out, dbg = resolve([PolicyOutput("lin", a, M)], {"lin": 2.0})
    (term,) = dbg.terms
    assert term.name == "lin" and term.weight == 2.0 and term.a_norm == 5.0 and term.used
    np.testing.assert_allclose(term.eig_M, [0, 0, 0, 1, 1, 1])
    np.testing.assert_allclose(dbg.eig_sum, [0, 0, 0, 2, 2, 2])
    np.testing.assert_allclose(out, a)
    empty, dbg0 = resolve([])
    np.testing.assert_array_equal(empty, np.zeros(6))
    assert dbg0.terms == ()


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            hnp.arrays(np.float64, (6,), elements=any_float),
            hnp.arrays(np.float64, (6, 6), elements=any_float),
            any_float,
        ),
        max_size=4,
    )
)
def test_result_is_finite_and_within_clamps_whatever_the_inputs(items):
    cfg = ResolveConfig()
    outs = [PolicyOutput(f"p{i}", a, M) for i, (a, M, _) in enumerate(items)]
    weights = {f"p{i}": w for i, (_, _, w) in enumerate(items)}
    out, dbg = resolve(outs, weights, cfg)
    assert out.shape == (6,) and np.all(np.isfinite(out))
    assert np.linalg.norm(out[:3]) <= cfg.max_linear_mps2 + 1e-9
    assert np.linalg.norm(out[3:]) <= cfg.max_angular_radps2 + 1e-9
    assert len(dbg.terms) == len(outs)


def test_a_metric_too_small_to_invert_gives_no_command_rather_than_nan():
    # Found by hypothesis: a subnormal metric passed the relative cut-off and 1/lambda overflowed.
    tiny = PolicyOutput("tiny", np.ones(6), np.full((6, 6), 3.56e-322))
    out, dbg = resolve([tiny], {"tiny": 1.0}, WIDE)
    np.testing.assert_array_equal(out, np.zeros(6))
    assert "non_finite_result" not in dbg.rejected
