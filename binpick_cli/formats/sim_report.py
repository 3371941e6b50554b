"""Simulated-pick report: `report.json` (binpick.sim_report v1), written by simulate-pick from its
attempt and episode records (sim/stats.py `summarize`). See FORMATS.md for every field.

  {schema: binpick.sim_report, schema_version: 1,
   attempts, success_rate_first_attempt, ci95_first_attempt, success_rate, ci95, success_rate_macro,
   attempts_per_part, picks_per_sim_hour,
   counts: {episodes, attempts, parts_initial, parts_picked, bins_cleared},
   failures: {<every FAILURES category>: int},
   timing_s: {perception | planning | execution | perception_to_plan | cycle: {p50, p90, p95, mean, max}},
   budget_violations: {perception_to_plan, pick, budgets_s: {perception_to_plan_s, pick_s}},
   by_object: {name: GROUP}, by_clutter: {"1-3" | "4-6" | "7-10" | "11+": GROUP},
   intrusion: {stops, attempts_with_stops, latency_s: {p50, ...}, min_distance_m, contact},
   bootstrap: {method, confidence, n_resamples, seed},
   params, episodes: [episode records], warnings: [str]}
  GROUP = {attempts, successes, success_rate, ci95}

Rates are in [0, 1], null where undefined (no attempts); times in seconds, null without values.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NoReturn

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import check_header, check_warnings, is_integer, is_number, read_document

SCHEMA = "binpick.sim_report"
SCHEMA_VERSION = 1
# failure categories of a pick attempt (paper 002 §4.3), in report order; sim/stats.py re-exports it
FAILURES = ("no_candidate", "pose_rejected", "unreachable", "collision_before_contact", "missed_grasp",
            "slip_during_lift", "drop_during_transport", "gripper_saturation", "timeout")
PERCENTILE_KEYS = ("p50", "p90", "p95", "mean", "max")
TIMINGS = ("perception", "planning", "execution", "perception_to_plan", "cycle")
# parts in the bin at capture time: (name, lowest, highest or None)
CLUTTER_BUCKETS = (("1-3", None, 3), ("4-6", 4, 6), ("7-10", 7, 10), ("11+", 11, None))
EPISODE_ENDS = ("empty", "failure_limit", "max_attempts")
COUNTS = ("episodes", "attempts", "parts_initial", "parts_picked", "bins_cleared", "picked_other_part")


def _fail(message: str, source, field: str) -> NoReturn:
    raise InputError(message, file=source, field=field)


def _get(doc: dict, key: str, source, pre: str) -> Any:
    if key not in doc:
        _fail("missing", source, pre + key)
    return doc[key]


def _mapping(doc: dict, key: str, source, pre: str) -> dict:
    v = _get(doc, key, source, pre)
    if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
        _fail("expected a mapping with string keys", source, pre + key)
    return v


def _count(doc: dict, key: str, source, pre: str) -> int:
    v = _get(doc, key, source, pre)
    if not is_integer(v) or v < 0:
        _fail(f"expected a non-negative integer, got {v!r}", source, pre + key)
    return v


def _rate(doc: dict, key: str, source, pre: str) -> None:
    v = _get(doc, key, source, pre)
    if v is not None and not (is_number(v) and 0.0 <= v <= 1.0):
        _fail(f"expected a number in [0, 1] or null, got {v!r}", source, pre + key)


def _non_negative(doc: dict, key: str, source, pre: str, nullable: bool = True) -> None:
    v = _get(doc, key, source, pre)
    if (v is None and nullable) or (is_number(v) and v >= 0):
        return
    _fail(f"expected a non-negative number{' or null' if nullable else ''}, got {v!r}", source, pre + key)


def _ci(doc: dict, key: str, source, pre: str) -> None:
    v = _get(doc, key, source, pre)
    ok = isinstance(v, list) and len(v) == 2 and (
        v == [None, None] or (all(is_number(x) and 0.0 <= x <= 1.0 for x in v) and v[0] <= v[1]))
    if not ok:
        _fail(f"expected [lo, hi] with 0 <= lo <= hi <= 1, or [null, null], got {v!r}", source, pre + key)


def _percentiles(doc: dict, key: str, source, pre: str) -> None:
    p = _mapping(doc, key, source, pre)
    for k in PERCENTILE_KEYS:
        _non_negative(p, k, source, f"{pre}{key}.")


def _group(g: Any, source, pre: str) -> None:
    if not isinstance(g, dict):
        _fail("expected a mapping {attempts, successes, success_rate, ci95}", source, pre)
    n = _count(g, "attempts", source, pre + ".")
    if _count(g, "successes", source, pre + ".") > n:
        _fail(f"expected at most attempts ({n}), got {g['successes']}", source, f"{pre}.successes")
    _rate(g, "success_rate", source, pre + ".")
    _ci(g, "ci95", source, pre + ".")


def _episode(e: Any, source, pre: str) -> None:
    if not isinstance(e, dict):
        _fail("expected a mapping (an episode record)", source, pre)
    if not is_integer(_get(e, "episode", source, pre + ".")):
        _fail("expected an integer", source, f"{pre}.episode")
    if not is_integer(_get(e, "seed", source, pre + ".")):
        _fail("expected an integer", source, f"{pre}.seed")
    for key in ("parts_initial", "parts_picked", "attempts"):
        _count(e, key, source, pre + ".")
    if e["parts_picked"] > e["parts_initial"]:
        _fail(f"expected at most parts_initial ({e['parts_initial']}), got {e['parts_picked']}", source,
              f"{pre}.parts_picked")
    if not isinstance(_get(e, "cleared", source, pre + "."), bool):
        _fail("expected true or false", source, f"{pre}.cleared")
    if _get(e, "end", source, pre + ".") not in EPISODE_ENDS:
        _fail(f"expected one of {', '.join(EPISODE_ENDS)}, got {e['end']!r}", source, f"{pre}.end")
    for key in ("sim_time_s", "wall_time_s"):
        _non_negative(e, key, source, pre + ".", nullable=False)


def validate(doc: Any, source: str | Path) -> dict:
    """Check a report.json document; raise InputError naming the first bad field."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    n = _count(doc, "attempts", source, "")
    for key in ("success_rate_first_attempt", "success_rate", "success_rate_macro"):
        _rate(doc, key, source, "")
    for key in ("ci95_first_attempt", "ci95"):
        _ci(doc, key, source, "")
    for key in ("attempts_per_part", "picks_per_sim_hour"):
        _non_negative(doc, key, source, "")

    counts = _mapping(doc, "counts", source, "")
    for key in COUNTS:
        _count(counts, key, source, "counts.")
    if counts["attempts"] != n:
        _fail(f"expected the top-level attempts ({n}), got {counts['attempts']}", source, "counts.attempts")
    if counts["parts_picked"] > counts["parts_initial"]:
        _fail(f"expected at most parts_initial ({counts['parts_initial']}), got {counts['parts_picked']}", source,
              "counts.parts_picked")
    if counts["bins_cleared"] > counts["episodes"]:
        _fail(f"expected at most episodes ({counts['episodes']}), got {counts['bins_cleared']}", source,
              "counts.bins_cleared")

    failures = _mapping(doc, "failures", source, "")
    for key in failures:
        if key not in FAILURES:
            _fail(f"unknown failure category; expected one of {', '.join(FAILURES)}", source, f"failures.{key}")
    for key in FAILURES:
        _count(failures, key, source, "failures.")

    timing = _mapping(doc, "timing_s", source, "")
    for key in TIMINGS:
        _percentiles(timing, key, source, "timing_s.")

    violations = _mapping(doc, "budget_violations", source, "")
    for key in ("perception_to_plan", "pick"):
        if _count(violations, key, source, "budget_violations.") > n:
            _fail(f"expected at most attempts ({n}), got {violations[key]}", source, f"budget_violations.{key}")
    budgets = _mapping(violations, "budgets_s", source, "budget_violations.")
    for key in ("perception_to_plan_s", "pick_s"):
        v = _get(budgets, key, source, "budget_violations.budgets_s.")
        if not (is_number(v) and v > 0):
            _fail(f"expected a positive number of seconds, got {v!r}", source, f"budget_violations.budgets_s.{key}")

    for name, g in _mapping(doc, "by_object", source, "").items():
        _group(g, source, f"by_object.{name}")
    buckets = [b[0] for b in CLUTTER_BUCKETS]
    for name, g in _mapping(doc, "by_clutter", source, "").items():
        if name not in buckets:
            _fail(f"expected one of the buckets {', '.join(buckets)}", source, f"by_clutter.{name}")
        _group(g, source, f"by_clutter.{name}")

    intrusion = _mapping(doc, "intrusion", source, "")
    _count(intrusion, "stops", source, "intrusion.")
    _count(intrusion, "attempts_with_stops", source, "intrusion.")
    _percentiles(intrusion, "latency_s", source, "intrusion.")
    v = _get(intrusion, "min_distance_m", source, "intrusion.")
    if v is not None and not is_number(v):  # may be < 0: a penetration depth
        _fail(f"expected a number in metres or null, got {v!r}", source, "intrusion.min_distance_m")
    if not isinstance(_get(intrusion, "contact", source, "intrusion."), bool):
        _fail("expected true or false", source, "intrusion.contact")

    boot = _mapping(doc, "bootstrap", source, "")
    if _get(boot, "method", source, "bootstrap.") != "percentile":
        _fail(f"expected 'percentile', got {boot['method']!r}", source, "bootstrap.method")
    conf = _get(boot, "confidence", source, "bootstrap.")
    if not (is_number(conf) and 0 < conf < 1):
        _fail(f"expected a number in (0, 1), got {conf!r}", source, "bootstrap.confidence")
    _count(boot, "n_resamples", source, "bootstrap.")
    if not is_integer(_get(boot, "seed", source, "bootstrap.")):
        _fail("expected an integer", source, "bootstrap.seed")

    _mapping(doc, "params", source, "")
    episodes = _get(doc, "episodes", source, "")
    if not isinstance(episodes, list):
        _fail("expected a list of episode records", source, "episodes")
    for i, e in enumerate(episodes):
        _episode(e, source, f"episodes[{i}]")
    if len(episodes) != counts["episodes"]:
        _fail(f"expected counts.episodes ({counts['episodes']}) records, got {len(episodes)}", source, "episodes")
    _get(doc, "warnings", source, "")
    check_warnings(doc, source)
    return doc


def load(path: str | Path) -> dict:
    return validate(read_document(Path(path)), path)


def save(path: str | Path, doc: dict) -> None:
    """Validate, then write atomically."""
    validate(doc, path)
    write_json(path, doc)
