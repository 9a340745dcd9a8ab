"""Evaluation core, path-following flight and the evaluate / bench tools on tiny settings."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from flightd.vo.dataset import SEVEN_SCENES
from flightd.vo.evaluate import EvalConfig, progress_total, run_evaluation
from flightd.vo.flighteval import FlightEvalConfig
from flightd.vo.flightsim import FlightConfig, PathReference, fly_path, path_deviation_m, square_path
from flightd.vo.longflight import LongFlightConfig

from ..tool_loader import load_tool

SMALL = SEVEN_SCENES.scaled(0.25)  # 160x120: rendering and odometry in a few ms per frame
ROOM = (4.0, 4.0, 2.5)
TINY_FLIGHT = FlightConfig(
    side_m=0.3,
    ref_accel_mps2=1.0,
    hold_s=0.3,
    center_ne_m=(2.0, 2.0),
    room_size_m=ROOM,
    intrinsics=SMALL,
    yaw_rad=0.0,
    scene_seed=3,
)


def _tool(name: str) -> ModuleType:
    return load_tool(name, f"_vo_tool_{name}")


def test_path_reference_stops_at_corners_and_follows_the_square() -> None:
    wps = square_path((2.0, 2.0), 1.0, 1.5)
    ref = PathReference(wps, 0.5, 0.5, hold_s=1.0)
    # 4 segments of 1 m: 1 s ramp up, 1 s cruise, 1 s ramp down -> 3 s each, plus 2 x 1 s hold.
    assert ref.duration_s == pytest.approx(14.0)
    ts = np.linspace(0.0, ref.duration_s, 700)
    p = np.array([ref(t)[0] for t in ts])
    v = np.array([ref(t)[1] for t in ts])
    assert path_deviation_m(p, wps).max() < 1e-9
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(0.5, abs=1e-3)
    for corner_t in (4.0, 7.0, 10.0):  # at rest at every corner
        assert np.linalg.norm(ref(corner_t)[1]) < 1e-9
    np.testing.assert_allclose(ref(ref.duration_s)[0], wps[-1])


def test_path_deviation_is_the_distance_to_the_polyline() -> None:
    wps = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    d = path_deviation_m(np.array([[0.5, 0.1, 0.0], [1.2, 0.5, 0.0], [2.0, 2.0, 0.0], [0.5, 0.0, -0.3]]), wps)
    np.testing.assert_allclose(d, [0.1, 0.2, math.sqrt(2.0), 0.3])


def test_closed_loop_flight_on_the_ukf_keeps_to_the_path() -> None:
    # Given a 30 cm square flown on IMU + odometry only (160x120 frames), Then the true track stays
    # within 5 cm of the path and the estimate within 3 cm of the truth.
    r = fly_path(TINY_FLIGHT)
    assert r.frames > 50
    assert r.vo_failures == 0 and r.ukf_resets == 0
    assert r.max_dev_m < 0.05, r.max_dev_m
    assert r.max_est_err_m < 0.03, r.max_est_err_m
    # The vehicle really flew the square (not hovering at the start).
    assert np.ptp(r.p_true_m[:, 0]) > 0.25 and np.ptp(r.p_true_m[:, 1]) > 0.25


def test_flight_refuses_a_path_through_a_wall() -> None:
    with pytest.raises(ValueError, match="passes"):
        fly_path(FlightConfig(side_m=3.9, center_ne_m=(2.0, 2.0), room_size_m=ROOM, intrinsics=SMALL))


TINY_FLIGHTS = FlightEvalConfig(
    n_flights=1,
    flight=LongFlightConfig(duration_s=8.0, rate_hz=100.0, frame_every=10),
    intrinsics=SMALL,
    room_size_m=(5.0, 5.0, 2.5),
)


def test_run_evaluation_emits_complete_json_and_a_png(tmp_path: Path) -> None:
    cfg = EvalConfig(
        n_sequences=1, n_frames=6, intrinsics=SMALL, room_size_m=ROOM, flight=TINY_FLIGHT, flights=None
    )
    ticks: list[int] = []
    res = run_evaluation(cfg, tmp_path, progress=ticks.append)
    text = json.dumps(res, allow_nan=False)  # strict JSON: no NaN anywhere
    back = json.loads(text)
    rows = back["per_frame_pair"]["rows"]
    for name in ("classical", "ukf"):
        row = rows[name]
        assert row["pairs"] == 5 and row["failures"] == 0
        for key in ("roll_deg", "pitch_deg", "yaw_deg", "ms_per_frame"):
            assert isinstance(row[key], float) and row[key] >= 0.0
        assert max(row["roll_deg"], row["pitch_deg"], row["yaw_deg"]) < 0.2  # generous at 160x120
    # Learned rows are either measured or reported as missing, never silently absent.
    for name in ("learned", "learned_no_aug", "vbpet_mono", "deepvo_mono"):
        assert name in rows
        assert (rows[name] is None) == (name in back["missing"])
    assert 0.0 <= back["path_mean_dev_m"] <= back["path_max_dev_m"] < 0.05
    assert Path(back["png"]).is_file() and Path(back["png"]).stat().st_size > 10_000
    assert sum(ticks) == 6 + res["flight"]["frames"]  # evaluation frames rendered + flight frames
    assert progress_total(cfg) == pytest.approx(sum(ticks), abs=3)


def test_per_frame_pair_figures_are_never_compared_with_the_paper(tmp_path: Path) -> None:
    # The paper's figures are errors of the attitude along a 10-minute flight; per-pair errors are
    # far smaller by construction, so a beats-the-paper flag on them would be meaningless.
    cfg = EvalConfig(
        n_sequences=1,
        n_frames=6,
        intrinsics=SMALL,
        room_size_m=ROOM,
        flight=None,
        flights=TINY_FLIGHTS,
        estimators=("classical", "ukf"),
    )
    res = json.loads(json.dumps(run_evaluation(cfg, None), allow_nan=False))
    assert "beats_paper_vbpet" not in res
    assert res["per_frame_pair"]["comparable_with_paper"] is False
    assert "classical" not in res  # per-pair rows only under per_frame_pair
    fl = res["flight_level"]
    assert set(fl["rows"]) == {"classical", "ukf_classical", "imu_only"}
    # Flags only on rows whose inputs are the paper method's: here only the UKF row.
    assert set(res["beats_paper_like_for_like"]) == {"ukf_classical"}
    assert res["beats_paper_like_for_like"]["ukf_classical"]["paper_row"] == "paper_ukf"
    assert fl["comparison"]["classical"]["like_for_like_paper_row"] is None


def test_evaluate_tool_prints_exactly_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    tool = _tool("evaluate_vo")
    rc = tool.main(
        [
            "--no-flight",
            "--no-flights",
            "--sequences",
            "1",
            "--frames",
            "4",
            "--estimators",
            "classical,ukf",
            "--json",
            "--no-plot",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    res = json.loads(out)  # the whole stdout is one object
    assert set(res) >= {"per_frame_pair", "flight_level", "missing", "path_max_dev_m"}
    assert res["path_max_dev_m"] is None and res["flight_level"] is None
    assert res["per_frame_pair"]["rows"]["classical"]["pairs"] == 3


def test_table_printer_handles_missing_rows(capsys: pytest.CaptureFixture[str]) -> None:
    tool = _tool("evaluate_vo")
    row = {
        "roll_deg": 0.001,
        "pitch_deg": 0.002,
        "yaw_deg": 0.003,
        "max_deg": 0.01,
        "trans_err_mm": 0.3,
        "ms_per_frame": 20.0,
        "pairs": 9,
        "failures": 0,
    }
    tool.print_table(
        {
            "per_frame_pair": {"rows": {"classical": row, "learned": None}},
            "missing": ["learned"],
            "missing_reasons": {"learned": "no model"},
            "path_max_dev_m": None,
        },
        sys.stdout,
    )
    out = capsys.readouterr().out
    assert "classical" in out and "missing" in out and "no model" in out
    assert "paper_vbpet" not in out  # no flight-level rows: nothing to set the paper's figures beside


def test_bench_tool_times_classical_and_ukf() -> None:
    tool = _tool("bench_vo")
    with pytest.raises(ValueError, match="n_frames"):
        tool.bench(2)
    res = tool.bench(4, estimators=("classical", "ukf"))
    json.dumps(res, allow_nan=False)
    assert res["resolution"] == [640, 480]
    for name in ("classical", "ukf"):
        assert res[name]["n"] >= 2 and 0.0 < res[name]["median_ms"] < 1000.0
    assert res["classical+ukf"]["median_ms"] > res["classical"]["median_ms"]
