"""report.json (binpick.sim_report): the golden file validates and equals summarize() of the attempt
list below, a round trip, the DESIGN.md minimum shape, and rejection of a wrong version, a missing
key and a wrong type naming the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import sim_report as sim_report_fmt
from binpick_cli.sim import stats

GOLDEN = Path(__file__).parent / "golden" / "sim_report_v1.json"


def _attempt(episode, index, first, obj, parts, failure, timing, stops=()):
    return {"episode": episode, "attempt": index, "capture": index, "first_attempt": first, "object_name": obj,
            "parts_in_bin": parts, "family": None if obj is None else "valley", "gripper": "suction_30mm",
            "candidate_rank": None if obj is None else 1, "score": None if obj is None else 0.75,
            "success": failure is None, "failure": failure,
            "lift_m": 0.06 if failure is None else None, "hold_s": 2.0 if failure is None else None,
            "timing_s": dict(zip(("perception", "planning", "execution"), timing)),
            "stops": [{"detected_s": 1.25, "latency_s": lat, "min_distance_m": d} for lat, d in stops]}


# the golden file is summarize() of these records (built once, then checked in)
ATTEMPTS = [
    _attempt(0, 0, True, "usb_pack", 5, None, (0.046, 0.021, 0.75)),
    _attempt(0, 1, True, "usb_pack", 4, "slip_during_lift", (0.052, 0.063, 0.625)),
    _attempt(0, 2, False, "usb_pack", 4, None, (0.041, 0.018, 1.125), [(0.035, 0.21)]),
    _attempt(0, 3, True, None, 3, "no_candidate", (0.048, 0.004, 0.0)),
    _attempt(1, 0, True, "hex_nut", 8, None, (0.055, 0.024, 0.875)),
    _attempt(1, 1, True, "hex_nut", 7, "unreachable", (0.047, 0.031, 0.125)),
    _attempt(1, 2, False, "usb_pack", 7, None, (0.044, 0.027, 0.8125)),
]
EPISODES = [
    {"episode": 0, "seed": 100, "parts_initial": 5, "parts_picked": 2, "attempts": 4, "cleared": False,
     "end": "failure_limit", "sim_time_s": 12.5, "wall_time_s": 2.75},
    {"episode": 1, "seed": 101, "parts_initial": 8, "parts_picked": 2, "attempts": 3, "cleared": False,
     "end": "max_attempts", "sim_time_s": 9.5, "wall_time_s": 2.25},
]
PARAMS = {"episodes": 2, "max_attempts": 3, "gripper": "suction_30mm"}
WARNINGS = ["episode 0 stopped after 2 failures in a row"]


def build() -> dict:
    return stats.summarize(ATTEMPTS, EPISODES, {"perception_to_plan_s": 0.1, "pick_s": 1.0}, seed=0, params=PARAMS,
                           warnings=WARNINGS)


def test_golden_validates_and_equals_summarize():
    doc = sim_report_fmt.load(GOLDEN)
    assert doc == build()
    # DESIGN.md's minimum shape
    assert doc["schema"] == "binpick.sim_report" and doc["schema_version"] == 1
    assert doc["attempts"] == 7 and doc["success_rate"] == 4 / 7 and doc["success_rate_first_attempt"] == 2 / 5
    assert set(doc["failures"]) == set(sim_report_fmt.FAILURES)
    assert {"p50", "p90", "p95"} <= set(doc["timing_s"]["perception"])


def test_round_trip(tmp_path):
    doc = build()
    sim_report_fmt.save(tmp_path / "report.json", doc)
    assert sim_report_fmt.load(tmp_path / "report.json") == doc
    assert (tmp_path / "report.json").read_bytes() == GOLDEN.read_bytes()
    assert not list(tmp_path.glob(".*"))  # no temporary left


def test_save_refuses_an_invalid_document(tmp_path):
    doc = build()
    doc["success_rate"] = 1.5
    with pytest.raises(InputError):
        sim_report_fmt.save(tmp_path / "report.json", doc)
    assert not list(tmp_path.iterdir())


def test_load_reports_a_missing_or_broken_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        sim_report_fmt.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        sim_report_fmt.load(tmp_path / "bad.json")


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.update(schema="binpick.grasps"), "schema"),
    (lambda d: d.pop("attempts"), "attempts"),
    (lambda d: d.update(attempts=7.0), "attempts"),
    (lambda d: d.update(attempts=True), "attempts"),
    (lambda d: d.pop("success_rate_first_attempt"), "success_rate_first_attempt"),
    (lambda d: d.update(success_rate="high"), "success_rate"),
    (lambda d: d.update(success_rate=float("nan")), "success_rate"),
    (lambda d: d.update(success_rate_macro=-0.1), "success_rate_macro"),
    (lambda d: d.update(ci95=[0.9, 0.1]), "ci95"),
    (lambda d: d.update(ci95_first_attempt=[0.1]), "ci95_first_attempt"),
    (lambda d: d.update(ci95=[None, 0.5]), "ci95"),
    (lambda d: d.update(attempts_per_part=-1), "attempts_per_part"),
    (lambda d: d.pop("picks_per_sim_hour"), "picks_per_sim_hour"),
    (lambda d: d.pop("counts"), "counts"),
    (lambda d: d["counts"].pop("bins_cleared"), "counts.bins_cleared"),
    (lambda d: d["counts"].update(attempts=8), "counts.attempts"),
    (lambda d: d["counts"].update(parts_picked=-1), "counts.parts_picked"),
    (lambda d: d.update(failures=[0] * 9), "failures"),
    (lambda d: d["failures"].pop("timeout"), "failures.timeout"),
    (lambda d: d["failures"].update(slip=1), "failures.slip"),
    (lambda d: d["failures"].update(unreachable="1"), "failures.unreachable"),
    (lambda d: d.pop("timing_s"), "timing_s"),
    (lambda d: d["timing_s"].pop("cycle"), "timing_s.cycle"),
    (lambda d: d["timing_s"]["perception"].pop("p95"), "timing_s.perception.p95"),
    (lambda d: d["timing_s"]["execution"].update(p50="fast"), "timing_s.execution.p50"),
    (lambda d: d["budget_violations"].pop("pick"), "budget_violations.pick"),
    (lambda d: d["budget_violations"].update(perception_to_plan=8), "budget_violations.perception_to_plan"),
    (lambda d: d["budget_violations"]["budgets_s"].update(pick_s=0), "budget_violations.budgets_s.pick_s"),
    (lambda d: d["by_object"]["usb_pack"].pop("successes"), "by_object.usb_pack.successes"),
    (lambda d: d["by_object"]["hex_nut"].update(successes=3), "by_object.hex_nut.successes"),
    (lambda d: d["by_object"].update(bolt=[1, 2]), "by_object.bolt"),
    (lambda d: d["by_clutter"].update({"2-5": d["by_clutter"]["1-3"]}), "by_clutter.2-5"),
    (lambda d: d["by_clutter"]["7-10"].update(ci95=None), "by_clutter.7-10.ci95"),
    (lambda d: d["intrusion"].pop("stops"), "intrusion.stops"),
    (lambda d: d["intrusion"].update(contact=0), "intrusion.contact"),
    (lambda d: d["intrusion"].update(min_distance_m="near"), "intrusion.min_distance_m"),
    (lambda d: d["intrusion"]["latency_s"].pop("max"), "intrusion.latency_s.max"),
    (lambda d: d["bootstrap"].update(method="BCa"), "bootstrap.method"),
    (lambda d: d.pop("params"), "params"),
    (lambda d: d.update(params=[]), "params"),
    (lambda d: d.pop("episodes"), "episodes"),
    (lambda d: d["episodes"].pop(), "episodes"),
    (lambda d: d["episodes"][1].update(end="crashed"), "episodes[1].end"),
    (lambda d: d["episodes"][0].pop("sim_time_s"), "episodes[0].sim_time_s"),
    (lambda d: d["episodes"][0].update(cleared="no"), "episodes[0].cleared"),
    (lambda d: d["episodes"][1].update(parts_picked=9), "episodes[1].parts_picked"),
    (lambda d: d.pop("warnings"), "warnings"),
    (lambda d: d.update(warnings=["ok", 3]), "warnings"),
])
def test_rejects_bad_documents(mutate, field):
    doc = copy.deepcopy(sim_report_fmt.load(GOLDEN))
    mutate(doc)
    with pytest.raises(InputError) as e:
        sim_report_fmt.validate(doc, "report.json")
    assert e.value.field == field and e.value.file == "report.json"
    assert field in str(e.value)


def test_null_figures_are_valid():
    doc = json.loads(GOLDEN.read_text())
    doc["intrusion"]["min_distance_m"] = None
    doc["by_object"]["(none)"]["ci95"] = [None, None]
    doc["by_object"]["(none)"].update(attempts=0, successes=0, success_rate=None)
    assert sim_report_fmt.validate(doc, "report.json") is doc
