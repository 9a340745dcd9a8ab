"""`flightd demo`'s scoring of a run from the simulator's truth log and the mission transitions."""

from __future__ import annotations

from flightd.demo import evaluate


def rows(seated_from: float, seated_to: float, t_end: float = 30.0, err_m: float = 0.002) -> list[dict]:
    out = []
    for i in range(int(t_end * 20) + 1):
        t = i / 20.0
        seated = seated_from <= t <= seated_to
        out.append(
            {
                "t_s": t,
                "p_ned_m": [2.0, 0.0, -1.5],
                "armed": True,
                "in_hole": seated,
                "touching": seated,
                "tip_lateral_error_m": err_m if seated else 0.05,
                "target_true_body_m": [1.0, 0.0, 0.0],
                "target_est_body_m": [1.01, 0.0, 0.0] if t < 25 else [1.0, 0.25, 0.0],  # a distractor last
            }
        )
    return out


MISSION = [
    {"t_s": 1.0, "state": "acquire"},
    {"t_s": 4.0, "state": "align"},
    {"t_s": 8.0, "state": "approach"},
    {"t_s": 12.0, "state": "contact"},
    {"t_s": 13.0, "state": "hold"},
]


def test_a_seated_tip_for_ten_seconds_is_a_success_with_its_error() -> None:
    out = evaluate(rows(12.0, 23.0), MISSION)
    assert out["success"] and out["contact_hold_s"] == 11.0
    assert out["ee_error_mm"] == 2.0
    assert out["time_to_contact_s"] == 11.0 and out["aborts"] == 0
    # the tracker error counts while it follows the hole; the distractor shows in the selection rate
    assert out["tracker_error_cm"] == 1.0
    assert 0.8 < out["target_selected_fraction"] < 0.85


def test_a_short_seat_or_none_fails_with_the_reason() -> None:
    short = evaluate(rows(12.0, 18.0), MISSION)
    assert not short["success"] and "6.0 s only" in short["why_not"]
    never = evaluate(rows(99.0, 99.0), [*MISSION, {"t_s": 14.0, "state": "abort", "reason": "target_lost"}])
    assert not never["success"] and never["aborts"] == 1
    assert never["why_not"] == "touched, but the tip never sat in the hole"
    assert never["contact_hold_s"] == 0.0


def test_retries_are_counted_and_a_give_up_says_whether_it_landed() -> None:
    retried = [
        {"t_s": 1.0, "from_state": "idle", "state": "acquire", "attempt": 1},
        {"t_s": 4.0, "from_state": "acquire", "state": "align", "attempt": 1},
        {"t_s": 6.0, "from_state": "align", "state": "recover", "attempt": 1, "reason": "target_lost: ..."},
        {"t_s": 9.0, "from_state": "recover", "state": "acquire", "attempt": 2, "reason": "retry 1/1"},
        {"t_s": 11.0, "from_state": "acquire", "state": "recover", "attempt": 2, "reason": "acquire_timeout"},
    ]
    why = "retries_exhausted: gave up after 2 attempts, backed off to 1.00 m; acquire_timeout (...); landing"
    gave_up = [
        *retried,
        {"t_s": 12.0, "from_state": "recover", "state": "abort", "attempt": 2, "reason": why},
    ]
    landed = rows(99.0, 99.0)
    landed[-1] = {**landed[-1], "armed": False, "p_ned_m": [2.0, 0.0, 0.0]}
    out = evaluate(landed, gave_up)
    assert out["retries"] == 1 and out["gave_up"] and out["aborts"] == 1
    assert out["outcome"] == "gave_up_landed" and not out["success"]
    assert out["why_not"] == f"{why} (landed)"
    hovering = evaluate(rows(99.0, 99.0), gave_up)
    assert hovering["outcome"] == "gave_up_holding" and hovering["why_not"].endswith("(did not land)")
    # a retry that then seats the tip is a success, with its retry counted
    ok = evaluate(rows(12.0, 23.0), [*retried[:4], *MISSION[1:]])
    assert ok["success"] and ok["outcome"] == "success" and ok["retries"] == 1 and not ok["gave_up"]


def test_the_result_says_which_target_the_mission_chose_and_why() -> None:
    why = "target found at 1.57 m (track 18, chosen by identity: block evidence 0.80 over 91 detections)"
    mission = [
        {"state": "acquire", "t_s": 7.0, "reason": "operator engage (plan)"},
        {"state": "align", "t_s": 10.0, "reason": why},
        {"state": "recover", "t_s": 20.0, "reason": "target_lost"},
        {"state": "acquire", "t_s": 21.0, "reason": "retry 1/3"},
        {"state": "align", "t_s": 25.0, "reason": "target found at 1.50 m (track 19, chosen by lock)"},
    ]
    out = evaluate([], mission)
    assert out["target_choice"] == why
    assert out["target_choices"] == [why, "target found at 1.50 m (track 19, chosen by lock)"]
    assert evaluate([], mission[:1])["target_choice"] is None
