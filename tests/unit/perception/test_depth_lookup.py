"""Depth looked up at the detection frame's own time, not the latest ToF result."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import ArrayLike, NDArray

from flightd.msgs import Detection2D, Detections
from flightd.perception.depth import DepthLookup, DepthLookupConfig


@dataclass(frozen=True)
class ConstDepth:
    """A stand-in depth source: every pixel at depth `z_m`."""

    t_s: float
    z_m: float

    def lift_px(self, uv_px: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        p = np.zeros((len(uv), 3))
        p[:, 2] = self.z_m
        return p, np.ones(len(uv), dtype=bool)


def dets(t_s: float) -> Detections:
    return Detections(t_s, 1, "blob", (Detection2D(10.0, 20.0, 3.0, 1.0),))


def test_picks_the_result_nearest_the_frame_time() -> None:
    # Given ToF results at 10 Hz
    lookup = DepthLookup(DepthLookupConfig(capacity=8, tolerance_s=0.06))
    for k in range(5):
        lookup.push(ConstDepth(1.0 + 0.1 * k, 1.0 + k))
    # Then a camera frame between two of them gets the nearer one, not the latest
    assert lookup.nearest(1.12).z_m == 2.0  # type: ignore[union-attr]
    assert lookup.nearest(1.18).z_m == 3.0  # type: ignore[union-attr]
    assert lookup.lift(dets(1.21)).points[0].p_cam_m[2] == 3.0
    # and one outside the tolerance gets none, before and after the kept span
    assert lookup.nearest(0.93) is None
    assert lookup.nearest(1.47) is None
    lifted = lookup.lift(dets(2.0))
    assert not lifted.points[0].valid and math.isnan(lifted.points[0].p_cam_m[2])


def test_capacity_drops_the_oldest_and_out_of_order_pushes_sort() -> None:
    lookup = DepthLookup(DepthLookupConfig(capacity=3, tolerance_s=0.01))
    for t in (0.3, 0.1, 0.2, 0.4):
        lookup.push(ConstDepth(t, t))
    assert len(lookup) == 3
    assert lookup.nearest(0.1) is None  # dropped: the oldest
    assert lookup.nearest(0.2).z_m == 0.2  # type: ignore[union-attr]
    # the same time again replaces
    lookup.push(ConstDepth(0.3, 9.0))
    assert len(lookup) == 3 and lookup.nearest(0.3).z_m == 9.0  # type: ignore[union-attr]
    # non-finite times are ignored, and an empty lookup answers None
    lookup.push(ConstDepth(math.nan, 1.0))
    assert len(lookup) == 3
    assert lookup.nearest(math.nan) is None
    lookup.clear()
    assert lookup.nearest(0.3) is None


@given(
    times=st.lists(st.floats(0.0, 100.0, allow_nan=False), min_size=1, max_size=20, unique=True),
    query=st.floats(-1.0, 101.0, allow_nan=False),
    tol=st.floats(0.0, 5.0),
)
def test_nearest_agrees_with_brute_force(times: list[float], query: float, tol: float) -> None:
    lookup = DepthLookup(DepthLookupConfig(capacity=256, tolerance_s=tol))
    for t in times:
        lookup.push(ConstDepth(t, t))
    got = lookup.nearest(query)
    best = min(times, key=lambda t: abs(t - query))
    if abs(best - query) > tol:
        assert got is None
    else:
        assert got is not None
        assert abs(got.t_s - query) == pytest.approx(abs(best - query))
