"""sim/stats.py: the report's figures against hand-computed values on a constructed attempt list
(first-attempt logic, failure counts with zeros, percentiles as numpy's, budget violations of a
successful pick, clutter buckets, intrusion stops), the bootstrap intervals (contain the rate, zero
width on constant data, seeded), empty input, the attempts.csv round trip and the plots."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from binpick_cli.formats import sim_report as sim_report_fmt
from binpick_cli.sim import stats


def attempt(episode, index, first, obj, parts, failure, timing, stops=()):
    """An attempt record as stages/simulate_pick.py makes them; success iff no failure."""
    return {"episode": episode, "attempt": index, "capture": index, "first_attempt": first, "object_name": obj,
            "parts_in_bin": parts, "family": None if obj is None else "instance", "gripper": "robotiq_2f85",
            "candidate_rank": None if obj is None else 1, "score": None if obj is None else 0.5 + 0.03 * index,
            "success": failure is None, "failure": failure,
            "lift_m": 0.08 if failure is None else None, "hold_s": 2.0 if failure is None else None,
            "timing_s": dict(zip(("perception", "planning", "execution"), timing)),
            "stops": [{"detected_s": 0.5, "latency_s": lat, "min_distance_m": d} for lat, d in stops]}


# episode 0: 4 parts, all picked; episode 1: 12 parts, 2 picked, then the failure limit
ATTEMPTS = [
    attempt(0, 0, True, "usb_pack", 4, None, (0.05, 0.03, 0.80)),
    attempt(0, 1, True, "usb_pack", 3, "missed_grasp", (0.06, 0.07, 0.70)),      # perception+planning 0.13 > 0.1
    attempt(0, 2, False, "bolt", 3, None, (0.04, 0.02, 1.10)),                   # cycle 1.16 > 1 s, yet a success
    attempt(0, 3, True, "bolt", 2, "slip_during_lift", (0.05, 0.02, 0.90), [(0.02, 0.12)]),
    attempt(0, 4, False, "bolt", 2, None, (0.05, 0.02, 0.60)),
    attempt(0, 5, True, "usb_pack", 1, None, (0.03, 0.02, 0.50)),
    attempt(1, 0, True, "usb_pack", 12, None, (0.09, 0.05, 0.95)),               # both budgets exceeded, a success
    attempt(1, 1, True, "bolt", 11, "collision_before_contact", (0.05, 0.03, 0.40), [(0.03, 0.08), (0.05, 0.0)]),
    attempt(1, 2, False, None, 11, "no_candidate", (0.07, 0.01, 0.0)),
    attempt(1, 3, False, "usb_pack", 11, None, (0.05, 0.04, 0.85)),
    attempt(1, 4, True, "bolt", 10, "missed_grasp", (0.04, 0.02, 0.75)),
    attempt(1, 5, False, "bolt", 10, "timeout", (0.05, 0.03, 2.50)),             # cycle 2.58
]
EPISODES = [
    {"episode": 0, "seed": 10, "parts_initial": 4, "parts_picked": 4, "attempts": 6, "cleared": True, "end": "empty",
     "sim_time_s": 20.0, "wall_time_s": 3.5, "min_intruder_distance_m": 0.12},
    {"episode": 1, "seed": 11, "parts_initial": 12, "parts_picked": 2, "attempts": 6, "cleared": False,
     "end": "failure_limit", "sim_time_s": 16.0, "wall_time_s": 4.0, "min_intruder_distance_m": 0.0},
]
BUDGETS = {"perception_to_plan_s": 0.1, "pick_s": 1.0}


@pytest.fixture(scope="module")
def report():
    return stats.summarize(ATTEMPTS, EPISODES, BUDGETS, seed=0)


def test_failures_and_percentiles_constants():
    assert stats.FAILURES == ("no_candidate", "pose_rejected", "unreachable", "collision_before_contact",
                              "missed_grasp", "slip_during_lift", "drop_during_transport", "gripper_saturation",
                              "timeout")
    assert stats.PERCENTILES == (50, 90, 95)


def test_hand_computed_rates_and_counts(report):
    assert report["schema"] == "binpick.sim_report" and report["schema_version"] == 1
    assert report["attempts"] == 12
    assert report["counts"] == {"episodes": 2, "attempts": 12, "parts_initial": 16, "parts_picked": 6,
                                "bins_cleared": 1, "picked_other_part": 0}
    assert report["success_rate"] == 6 / 12
    # first attempts at a part: each episode's first and every one after a success (7, of which 3 succeed)
    assert report["success_rate_first_attempt"] == 3 / 7
    assert report["attempts_per_part"] == 12 / 6
    assert report["picks_per_sim_hour"] == pytest.approx(6 / 36.0 * 3600)  # 600 picks per simulated hour
    # macro average over the named objects: usb_pack 4/5, bolt 2/6
    assert report["success_rate_macro"] == pytest.approx((4 / 5 + 2 / 6) / 2)
    assert report["episodes"] == EPISODES and report["params"] == {} and report["warnings"] == []
    sim_report_fmt.validate(report, "report.json")


def test_failures_counted_with_zeros(report):
    assert list(report["failures"]) == list(stats.FAILURES)
    assert report["failures"] == {"no_candidate": 1, "pose_rejected": 0, "unreachable": 0,
                                  "collision_before_contact": 1, "missed_grasp": 2, "slip_during_lift": 1,
                                  "drop_during_transport": 0, "gripper_saturation": 0, "timeout": 1}
    assert sum(report["failures"].values()) == 12 - 6


def test_timing_percentiles_equal_numpys(report):
    t = np.array([[a["timing_s"][k] for k in ("perception", "planning", "execution")] for a in ATTEMPTS])
    series = {"perception": t[:, 0], "planning": t[:, 1], "execution": t[:, 2], "perception_to_plan": t[:, 0] + t[:, 1],
              "cycle": t.sum(axis=1)}
    assert list(report["timing_s"]) == list(series)
    for key, x in series.items():
        got = report["timing_s"][key]
        assert list(got) == ["p50", "p90", "p95", "mean", "max"]
        np.testing.assert_allclose([got["p50"], got["p90"], got["p95"]], np.percentile(x, [50, 90, 95]), rtol=1e-12)
        assert got["mean"] == pytest.approx(x.mean()) and got["max"] == pytest.approx(x.max())
    assert report["timing_s"]["cycle"]["max"] == pytest.approx(2.58)


def test_budget_violations_count_successful_picks(report):
    v = report["budget_violations"]
    assert v["budgets_s"] == BUDGETS
    assert v["perception_to_plan"] == 2  # attempts 0/1 (0.13 s) and 1/0 (0.14 s, succeeded)
    assert v["pick"] == 3  # 0/2 (1.16 s, succeeded), 1/0 (1.09 s, succeeded), 1/5 (2.58 s)
    # a single successful attempt over both budgets is still two violations
    one = stats.summarize([ATTEMPTS[6]], [], BUDGETS)
    assert one["success_rate"] == 1.0
    assert one["budget_violations"]["perception_to_plan"] == 1 and one["budget_violations"]["pick"] == 1
    # looser budgets: nothing over
    loose = stats.summarize(ATTEMPTS, EPISODES, {"perception_to_plan_s": 0.2, "pick_s": 3.0})
    assert loose["budget_violations"]["perception_to_plan"] == 0 and loose["budget_violations"]["pick"] == 0
    assert stats.summarize(ATTEMPTS, EPISODES)["budget_violations"]["budgets_s"] == stats.DEFAULT_BUDGETS_S


def test_by_object_and_by_clutter(report):
    assert list(report["by_object"]) == ["(none)", "bolt", "usb_pack"]
    by_object = {k: (g["attempts"], g["successes"], g["success_rate"]) for k, g in report["by_object"].items()}
    assert by_object == {"usb_pack": (5, 4, 0.8), "bolt": (6, 2, 2 / 6), "(none)": (1, 0, 0.0)}
    assert list(report["by_clutter"]) == ["1-3", "4-6", "7-10", "11+"]
    by_clutter = {k: (g["attempts"], g["successes"], g["success_rate"]) for k, g in report["by_clutter"].items()}
    assert by_clutter == {"1-3": (5, 3, 0.6), "4-6": (1, 1, 1.0), "7-10": (2, 0, 0.0), "11+": (4, 2, 0.5)}
    # only buckets with attempts
    assert list(stats.summarize(ATTEMPTS[:1], EPISODES[:1])["by_clutter"]) == ["4-6"]
    assert [stats.clutter_bucket(n) for n in (1, 3, 4, 6, 7, 10, 11, 40)] == \
        ["1-3", "1-3", "4-6", "4-6", "7-10", "7-10", "11+", "11+"]


def test_intrusion(report):
    intr = report["intrusion"]
    assert intr["stops"] == 3 and intr["attempts_with_stops"] == 2
    # the closest the intruder came over the episodes (not the stops'): 0 is a contact
    assert intr["min_distance_m"] == 0.0 and intr["contact"] is True
    lat = [0.02, 0.03, 0.05]
    assert intr["latency_s"]["p50"] == pytest.approx(np.percentile(lat, 50)) and intr["latency_s"]["max"] == 0.05
    clear = stats.summarize(ATTEMPTS[:4], EPISODES[:1])["intrusion"]
    assert clear["stops"] == 1 and clear["min_distance_m"] == 0.12 and clear["contact"] is False
    contact_without_stop = stats.summarize(ATTEMPTS[:1], EPISODES[1:])["intrusion"]
    assert contact_without_stop["stops"] == 0 and contact_without_stop["contact"] is True
    no_intruder = [{k: v for k, v in e.items() if k != "min_intruder_distance_m"} for e in EPISODES[:1]]
    none = stats.summarize(ATTEMPTS[:1], no_intruder)["intrusion"]
    assert none == {"stops": 0, "attempts_with_stops": 0, "latency_s": dict.fromkeys(["p50", "p90", "p95", "mean",
                                                                                       "max"]),
                    "min_distance_m": None, "contact": False}


def test_bootstrap_intervals_contain_the_rates(report):
    for rate, ci in ((report["success_rate"], report["ci95"]),
                     (report["success_rate_first_attempt"], report["ci95_first_attempt"])):
        lo, hi = ci
        assert 0.0 <= lo < rate < hi <= 1.0
    for g in list(report["by_object"].values()) + list(report["by_clutter"].values()):
        lo, hi = g["ci95"]
        assert lo <= g["success_rate"] <= hi
    x = np.array([1, 0, 1, 1, 0, 1, 1, 1, 0, 1], dtype=float)
    lo, hi = stats.bootstrap_ci(x)
    assert lo < x.mean() < hi
    lo90, hi90 = stats.bootstrap_ci(x, confidence=0.9)
    assert lo <= lo90 and hi90 <= hi  # a narrower level gives a narrower interval
    # a statistic other than the mean, on floats
    y = np.linspace(0.2, 1.4, 25)
    lo, hi = stats.bootstrap_ci(y, statistic=np.median)
    assert lo < np.median(y) < hi


def test_bootstrap_constant_seeded_and_empty():
    assert stats.bootstrap_ci([1, 1, 1, 1]) == (1.0, 1.0)
    assert stats.bootstrap_ci([0, 0, 0]) == (0.0, 0.0)
    assert stats.bootstrap_ci([1]) == (1.0, 1.0)  # scipy refuses N == 1; constant data anyway
    assert stats.bootstrap_ci(np.full(7, 0.25)) == (0.25, 0.25)
    assert stats.bootstrap_ci([]) == (None, None)
    x = np.array([1, 0, 1, 1, 0, 1, 0, 1], dtype=float)
    assert stats.bootstrap_ci(x, seed=3) == stats.bootstrap_ci(x, seed=3)
    a = stats.summarize(ATTEMPTS, EPISODES, BUDGETS, seed=5)
    assert a == stats.summarize(ATTEMPTS, EPISODES, BUDGETS, seed=5)
    assert a["bootstrap"] == {"method": "percentile", "confidence": 0.95, "n_resamples": 2000, "seed": 5}
    # a constant group: all successes
    assert stats.summarize(ATTEMPTS[:1], EPISODES[:1])["ci95"] == [1.0, 1.0]


def test_empty_input_gives_none_rates():
    r = stats.summarize([], [], BUDGETS)
    for key in ("success_rate", "success_rate_first_attempt", "success_rate_macro", "attempts_per_part",
                "picks_per_sim_hour"):
        assert r[key] is None, key
    assert r["ci95"] == [None, None] and r["ci95_first_attempt"] == [None, None]
    assert r["attempts"] == 0 and r["failures"] == dict.fromkeys(stats.FAILURES, 0)
    assert all(v is None for t in r["timing_s"].values() for v in t.values())
    assert r["by_object"] == {} and r["by_clutter"] == {}
    assert r["budget_violations"]["pick"] == 0
    sim_report_fmt.validate(r, "report.json")
    # an episode with no attempt and no simulated time: nothing picked, no rate per hour
    ep = dict(EPISODES[0], parts_picked=0, attempts=0, cleared=False, end="max_attempts", sim_time_s=0.0)
    r = stats.summarize([], [ep], BUDGETS)
    assert r["picks_per_sim_hour"] is None and r["attempts_per_part"] is None and r["counts"]["parts_initial"] == 4
    assert stats.percentiles([]) == {"p50": None, "p90": None, "p95": None, "mean": None, "max": None}


def test_params_and_warnings_are_stored():
    r = stats.summarize(ATTEMPTS, EPISODES, BUDGETS, params={"episodes": 2}, warnings=["slow"])
    assert r["params"] == {"episodes": 2} and r["warnings"] == ["slow"]


def test_attempts_csv_round_trip(tmp_path):
    path = stats.write_attempts_csv(tmp_path / "attempts.csv", ATTEMPTS)
    assert path == tmp_path / "attempts.csv" and not list(tmp_path.glob(".*"))  # no temporary left
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == stats.CSV_COLUMNS
        rows = list(reader)
    assert len(rows) == len(ATTEMPTS)
    assert tuple(stats.CSV_COLUMNS) == ("episode", "attempt", "capture", "first_attempt", "object_name",
                                        "parts_in_bin", "family", "gripper", "candidate_rank", "score", "success",
                                        "failure", "phase", "picked_target", "lift_m", "hold_s", "perception_s",
                                        "planning_s", "execution_s", "cycle_s", "stops", "recovery", "detail")

    def opt(text, tp):
        return None if text == "" else tp(text)

    for row, a in zip(rows, ATTEMPTS):
        for key in ("episode", "attempt", "capture", "parts_in_bin"):
            assert int(row[key]) == a[key]
        for key in ("first_attempt", "success"):
            assert row[key] in ("true", "false") and (row[key] == "true") == a[key]
        for key in ("object_name", "family", "failure"):
            assert opt(row[key], str) == a[key]
        assert row["gripper"] == a["gripper"] and opt(row["candidate_rank"], int) == a["candidate_rank"]
        for key in ("score", "lift_m", "hold_s"):
            assert opt(row[key], float) == a[key]  # exact: floats are written in full
        t = a["timing_s"]
        assert (float(row["perception_s"]), float(row["planning_s"]), float(row["execution_s"])) == \
            (t["perception"], t["planning"], t["execution"])
        assert float(row["cycle_s"]) == t["perception"] + t["planning"] + t["execution"]
        assert int(row["stops"]) == len(a["stops"])
    # numpy values are written as plain numbers
    a = dict(ATTEMPTS[0], score=np.float64(0.25), success=np.bool_(True), parts_in_bin=np.int64(4))
    stats.write_attempts_csv(tmp_path / "np.csv", [a])
    with open(tmp_path / "np.csv", newline="", encoding="utf-8") as fh:
        (row,) = list(csv.DictReader(fh))
    assert (row["score"], row["success"], row["parts_in_bin"]) == ("0.25", "true", "4")


def test_plots_are_written_pngs(tmp_path, report):
    paths = stats.plots(tmp_path, ATTEMPTS, report)
    assert [p.name for p in paths] == ["cycle_time_hist.png", "success_by_clutter.png", "success_by_object.png"]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
        assert b"Software" not in data  # no matplotlib version / timestamp chunk
    assert not list(tmp_path.glob(".*"))
    # no attempts at all still gives the three (empty) plots
    empty = tmp_path / "empty"
    paths = stats.plots(empty, [], stats.summarize([], [], BUDGETS))
    assert all(p.stat().st_size > 0 for p in paths)
