"""Metric-weighted resolution of motion policies, the one audited place where they are mixed (pure).

Each policy i returns `PolicyOutput(name, a, M)`: a desired acceleration a_i (6,) = (linear m/s^2,
angular rad/s^2), both expressed in one stated frame (flightd uses body FRD about the body origin),
and a symmetric positive semi-definite metric M_i (6, 6) saying which directions it cares about and
how much. With scalar profile weights w_i >= 0 the command is the weighted least-squares solution

    a* = argmin_a  Σ_i w_i (a - a_i)^T M_i (a - a_i)
       = pinv(Σ_i w_i M_i) @ Σ_i w_i M_i a_i

(the normal equations (Σ w_i M_i) a = Σ w_i M_i a_i; the pseudo-inverse picks the minimum-norm
solution, so directions no policy's metric spans get zero acceleration). In RMPflow's natural form
f_i = M_i a_i this is a = pinv(M) f with M = Σ w_i M_i, f = Σ w_i f_i. Consequences the tests check:
a policy with a zero metric has no influence; a single full-rank policy gets exactly its own a;
policies whose metrics span orthogonal subspaces each own their subspace.

Audit (RMPflow clamps its inputs the same way):
- a wrong shape, a non-finite a / M / weight, a negative weight, a clearly asymmetric M or a
  clearly indefinite M (an eigenvalue below -psd_tol * max(1, max |eig|)) excludes that policy,
  and the reason is counted in `PolicyDebug.rejected`;
- a tiny asymmetry is symmetrised ((M + M^T) / 2), tiny negative eigenvalues are set to zero and
  eigenvalues above `max_metric_eig` are clipped, M = V diag(clip(λ)) V^T;
- the linear and angular parts of every a_i and of the result are clamped by norm (direction kept);
- the result is finite whatever the inputs; if no policy remains it is zero.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flightd.schema import param

FloatArray = NDArray[np.float64]

DIM = 6  # (linear x, y, z, angular x, y, z)
FRAME_BODY = "body_frd"  # every flightd policy: body FRD, about the body origin
# A summed metric whose largest eigenvalue is below this has no authority: treated as zero (a subnormal
# one would overflow 1/lambda in the pseudo-inverse).
MIN_METRIC_EIGENVALUE = 1e-12


@dataclass(frozen=True, slots=True, eq=False)
class PolicyOutput:
    """One policy's wish: acceleration `a` (6,) = (linear m/s^2, angular rad/s^2) in `frame`, metric M (6, 6) PSD."""

    name: str
    a: FloatArray
    M: FloatArray
    frame: str = FRAME_BODY
    note: str = ""  # why the policy is idle (zero metric), e.g. "no target"


@dataclass(frozen=True, slots=True, eq=False)
class PolicyTerm:
    """What one policy contributed to a resolve, for the PolicyDebug message."""

    name: str
    weight: float
    a_norm: float  # |a_i| after clamping (NaN when rejected for a non-finite a)
    eig_M: FloatArray  # (6,) eigenvalues of the cleaned M_i, ascending (NaN when not computable)
    used: bool
    reason: str  # "" when used; the rejection or idle reason otherwise


@dataclass(frozen=True, slots=True, eq=False)
class PolicyDebug:
    """Published with every command: each policy's name, |a|, eigenvalues of M and weight, and the result."""

    terms: tuple[PolicyTerm, ...]
    a: FloatArray  # (6,) the resolved command
    eig_sum: FloatArray  # (6,) eigenvalues of Σ w_i M_i
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> count
    clamped: tuple[str, ...] = ()  # inputs / output whose norm was clamped, e.g. "visual_servo.linear"


@dataclass(frozen=True)
class ResolveConfig:
    max_linear_mps2: float = param(
        8.0, "m/s^2", 0.0, 100.0, "norm clamp of every policy's and the result's linear acceleration"
    )
    max_angular_radps2: float = param(
        20.0, "rad/s^2", 0.0, 1000.0, "norm clamp of every policy's and the result's angular acceleration"
    )
    max_metric_eig: float = param(
        1e4,
        "",
        1e-6,
        1e12,
        "eigenvalues of a metric are clipped to this, so no policy can dominate without bound",
    )
    sym_tol: float = param(
        1e-6, "", 0.0, 1.0, "relative asymmetry |M - M^T| / max(1, |M|) symmetrised; more is rejected"
    )
    psd_tol: float = param(
        1e-8, "", 0.0, 1.0, "relative negative eigenvalue set to zero; more negative is rejected"
    )
    rcond: float = param(
        1e-9, "", 0.0, 1.0, "pseudo-inverse cut-off relative to the largest eigenvalue of Σ w_i M_i"
    )


def clamp_block_norms(a: FloatArray, max_linear: float, max_angular: float) -> tuple[FloatArray, list[str]]:
    """Clamp the linear (a[:3]) and angular (a[3:]) parts by norm, keeping direction; returns the parts changed."""
    out = np.array(a, dtype=np.float64, copy=True)
    changed: list[str] = []
    for sl, lim, label in ((slice(0, 3), max_linear, "linear"), (slice(3, 6), max_angular, "angular")):
        big = float(np.max(np.abs(out[sl])))
        if big == 0.0:
            continue
        n = big * float(np.linalg.norm(out[sl] / big))  # no overflow for huge finite entries
        if n > lim:
            out[sl] = (out[sl] / big) * (lim / (n / big))
            changed.append(label)
    return out, changed


def clean_metric(M: FloatArray, cfg: ResolveConfig) -> tuple[FloatArray | None, FloatArray, str]:
    """(cleaned M or None, eigenvalues, reason): symmetrise, check PSD, clip eigenvalues into [0, max_metric_eig]."""
    nan6 = np.full(DIM, np.nan)
    if M.shape != (DIM, DIM):
        return None, nan6, "shape"
    if not np.all(np.isfinite(M)):
        return None, nan6, "non_finite"
    scale = max(1.0, float(np.max(np.abs(M))))
    Ms = M / scale  # work on the scaled matrix so absurd entries cannot overflow
    if float(np.max(np.abs(Ms - Ms.T))) > cfg.sym_tol:
        return None, nan6, "asymmetric"
    lam_s, V = np.linalg.eigh(0.5 * (Ms + Ms.T))
    with np.errstate(over="ignore"):
        lam = lam_s * scale
    if float(lam_s[0]) < -cfg.psd_tol * max(1.0 / scale, float(np.max(np.abs(lam_s)))):
        return None, np.clip(lam, -np.finfo(float).max, np.finfo(float).max), "not_psd"
    lam_c = np.clip(lam, 0.0, cfg.max_metric_eig)
    if np.array_equal(lam_c, lam):
        return 0.5 * (M + M.T), lam, ""
    return (V * lam_c) @ V.T, lam_c, ""


def resolve(
    outputs: Sequence[PolicyOutput],
    weights: Mapping[str, float] | None = None,
    cfg: ResolveConfig | None = None,
) -> tuple[FloatArray, PolicyDebug]:
    """a* = pinv(Σ w_i M_i) Σ w_i M_i a_i over the policies that pass the audit (see the module docstring).

    `weights` maps policy name -> w_i >= 0; a name missing from it has weight 1. All outputs must be
    in the same frame as the first valid one; others are rejected ("frame"). Never raises for bad
    data and never returns a non-finite value.
    """
    cfg = cfg or ResolveConfig()
    weights = weights or {}
    S = np.zeros((DIM, DIM))
    f = np.zeros(DIM)
    terms: list[PolicyTerm] = []
    rejected: dict[str, int] = {}
    clamped: list[str] = []
    frame: str | None = None

    def reject(out: PolicyOutput, w: float, a_norm: float, lam: FloatArray, reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1
        terms.append(PolicyTerm(out.name, w, a_norm, lam, False, reason))

    for out in outputs:
        w = float(weights.get(out.name, 1.0))
        a = np.asarray(out.a, dtype=np.float64)
        M = np.asarray(out.M, dtype=np.float64)
        nan6 = np.full(DIM, np.nan)
        if a.shape != (DIM,):
            reject(out, w, math.nan, nan6, "shape")
            continue
        if not (math.isfinite(w) and w >= 0.0):
            reject(out, w, math.nan, nan6, "bad_weight")
            continue
        if not np.all(np.isfinite(a)):
            reject(out, w, math.nan, nan6, "non_finite")
            continue
        M_c, lam, reason = clean_metric(M, cfg)
        a_c, parts = clamp_block_norms(a, cfg.max_linear_mps2, cfg.max_angular_radps2)
        a_norm = float(np.linalg.norm(a_c))
        if M_c is None:
            reject(out, w, a_norm, lam, reason)
            continue
        if frame is None:
            frame = out.frame
        elif out.frame != frame:
            reject(out, w, a_norm, lam, "frame")
            continue
        clamped.extend(f"{out.name}.{p}" for p in parts)
        with np.errstate(over="ignore", invalid="ignore"):  # absurd weights: caught by the check below
            S += w * M_c
            f += w * (M_c @ a_c)
        terms.append(PolicyTerm(out.name, w, a_norm, lam, True, out.note))

    S = 0.5 * (S + S.T)
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(f))):  # absurd weights overflowed
        rejected["non_finite_result"] = rejected.get("non_finite_result", 0) + 1
        S, f = np.zeros((DIM, DIM)), np.zeros(DIM)
    lam_S, V = np.linalg.eigh(S)
    top = float(np.max(np.abs(lam_S)))
    if top > MIN_METRIC_EIGENVALUE:
        # pinv through the eigen-decomposition of the symmetric sum: V diag(1/λ for λ > rcond λ_max) V^T.
        keep = lam_S > cfg.rcond * top
        inv = np.where(keep, 1.0 / np.where(keep, lam_S, 1.0), 0.0)
        a_star = V @ (inv * (V.T @ f))
    else:
        a_star = np.zeros(DIM)
    if not np.all(np.isfinite(a_star)):
        a_star = np.zeros(DIM)
        rejected["non_finite_result"] = rejected.get("non_finite_result", 0) + 1
    a_star, parts = clamp_block_norms(a_star, cfg.max_linear_mps2, cfg.max_angular_radps2)
    clamped.extend(f"result.{p}" for p in parts)
    debug = PolicyDebug(tuple(terms), a_star.copy(), lam_S, rejected, tuple(clamped))
    return a_star, debug
