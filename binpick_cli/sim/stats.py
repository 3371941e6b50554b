"""Statistics of simulated picks (paper 002 §4.4): success rates with bootstrap 95 % intervals,
failure counts per category, stage-time percentiles, timing-budget violations, success by object and
by clutter, intrusion stops; and the report's other files (attempts.csv, the PNG plots).

Input records are the attempt and episode dicts stages/simulate_pick.py makes (FORMATS.md, "Simulated picks",
describes every field). Perception and planning times are wall seconds of our code, execution simulated seconds.
Undefined figures (no attempts, no values) are None, never NaN, so the report stays valid JSON.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from binpick_cli.formats.atomic import atomic_file
from binpick_cli.formats.sim_report import CLUTTER_BUCKETS, FAILURES, SCHEMA, SCHEMA_VERSION, TIMINGS

__all__ = ["FAILURES", "PERCENTILES", "DEFAULT_BUDGETS_S", "CSV_COLUMNS", "PLOT_FILES", "bootstrap_ci", "percentiles",
           "clutter_bucket", "summarize", "attempt_row", "write_attempts_csv", "plots"]

PERCENTILES = (50, 90, 95)
# paper 002 §4.4: 100 ms perception-to-planning budget, 1 s gate-to-gate pick-and-place budget
DEFAULT_BUDGETS_S = {"perception_to_plan_s": 0.1, "pick_s": 1.0}
BOOTSTRAP = {"method": "percentile", "confidence": 0.95, "n_resamples": 2000}
NO_OBJECT = "(none)"  # by_object key of attempts that chose no part (e.g. no_candidate)
# attempt-record fields copied as they are, then the flattened timings and the number of stops
_RECORD_COLUMNS = ("episode", "attempt", "capture", "first_attempt", "object_name", "parts_in_bin", "family",
                   "gripper", "candidate_rank", "score", "success", "failure", "phase", "picked_target", "lift_m",
                   "hold_s")
CSV_COLUMNS = _RECORD_COLUMNS + ("perception_s", "planning_s", "execution_s", "cycle_s", "stops", "recovery",
                                 "detail")
PLOT_FILES = ("cycle_time_hist.png", "success_by_clutter.png", "success_by_object.png")


def bootstrap_ci(values: Sequence[float] | np.ndarray, statistic: Callable = np.mean, confidence: float = 0.95,
                 n_resamples: int = 2000, seed: int = 0) -> tuple[float | None, float | None]:
    """Non-parametric bootstrap interval of statistic(values) (N,) (0/1 outcomes or floats):
    scipy.stats.bootstrap, percentile method (BCa is undefined on constant data, common for 0/1
    outcomes). (None, None) for N == 0; (v, v) for constant data (N == 1 included, which scipy
    refuses). Seeded: the same input gives the same interval."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return None, None
    if np.all(x == x[0]):
        v = float(statistic(x))
        return v, v
    from scipy.stats import bootstrap

    res = bootstrap((x,), statistic, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
                    rng=np.random.default_rng(seed))
    ci = res.confidence_interval
    return float(ci.low), float(ci.high)


def percentiles(values: Sequence[float] | np.ndarray) -> dict[str, float | None]:
    """{p50, p90, p95, mean, max} of values (numpy's linear percentiles); None entries for no values."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    keys = [f"p{q}" for q in PERCENTILES] + ["mean", "max"]
    if x.size == 0:
        return dict.fromkeys(keys)
    figures = [float(v) for v in np.percentile(x, PERCENTILES)] + [float(x.mean()), float(x.max())]
    return dict(zip(keys, figures))


def clutter_bucket(parts_in_bin: int) -> str:
    """Name of the clutter bucket ("1-3", "4-6", "7-10", "11+") of a part count."""
    for name, lo, hi in CLUTTER_BUCKETS:
        if (lo is None or parts_in_bin >= lo) and (hi is None or parts_in_bin <= hi):
            return name
    raise AssertionError(parts_in_bin)  # the buckets cover every integer


def _rate(successes: int, n: int) -> float | None:
    return successes / n if n else None


def _group(success: np.ndarray, seed: int) -> dict[str, Any]:
    lo, hi = bootstrap_ci(success, seed=seed, confidence=BOOTSTRAP["confidence"], n_resamples=BOOTSTRAP["n_resamples"])
    n, k = int(success.size), int(success.sum())
    return {"attempts": n, "successes": k, "success_rate": _rate(k, n), "ci95": [lo, hi]}


def _cycle(a: dict) -> float:
    t = a["timing_s"]
    return t["perception"] + t["planning"] + t["execution"]


def summarize(attempts: list[dict], episodes: list[dict], budgets: dict[str, float] | None = None, seed: int = 0, *,
              params: dict | None = None, warnings: list[str] | None = None) -> dict[str, Any]:
    """The report.json document (binpick.sim_report v1) of attempt and episode records.

    budgets: {"perception_to_plan_s", "pick_s"} seconds (default DEFAULT_BUDGETS_S); an attempt over
    a budget counts as a violation even when its pick succeeded (paper 002 §4.4). `seed` seeds the
    bootstrap intervals; `params` (the run's resolved parameters) and `warnings` are stored as given.
    """
    budgets = dict(DEFAULT_BUDGETS_S if budgets is None else budgets)
    success = np.array([bool(a["success"]) for a in attempts], dtype=np.float64)
    first = np.array([bool(a["first_attempt"]) for a in attempts], dtype=bool)
    n = len(attempts)
    t = {key: np.array([a["timing_s"][key] for a in attempts], dtype=np.float64)
         for key in ("perception", "planning", "execution")}
    t["perception_to_plan"] = t["perception"] + t["planning"]
    t["cycle"] = t["perception_to_plan"] + t["execution"]

    parts_initial = sum(int(e["parts_initial"]) for e in episodes)
    parts_picked = sum(int(e["parts_picked"]) for e in episodes)
    sim_time_s = sum(float(e["sim_time_s"]) for e in episodes)
    ci_kw = {"seed": seed, "confidence": BOOTSTRAP["confidence"], "n_resamples": BOOTSTRAP["n_resamples"]}

    failures = dict.fromkeys(FAILURES, 0)
    for a in attempts:
        if a["failure"] is not None:
            failures[a["failure"]] += 1  # a category outside FAILURES is a bug of the producer: KeyError

    by_object: dict[str, dict] = {}
    names = [NO_OBJECT if a["object_name"] is None else a["object_name"] for a in attempts]
    for name in sorted(set(names)):
        by_object[name] = _group(success[[m == name for m in names]], seed)
    rates = [g["success_rate"] for name, g in by_object.items() if name != NO_OBJECT]
    buckets = [clutter_bucket(int(a["parts_in_bin"])) for a in attempts]
    by_clutter = {name: _group(success[[b == name for b in buckets]], seed)
                  for name, _, _ in CLUTTER_BUCKETS if name in buckets}

    stops = [s for a in attempts for s in a["stops"]]
    # the closest any intruder came to the arm over whole episodes (not only while it was stopped):
    # that is what says "no contact"
    distances = [float(e["min_intruder_distance_m"]) for e in episodes if e.get("min_intruder_distance_m") is not None]

    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "attempts": n,
        "success_rate_first_attempt": _rate(int(success[first].sum()), int(first.sum())),
        "ci95_first_attempt": list(bootstrap_ci(success[first], **ci_kw)),
        "success_rate": _rate(int(success.sum()), n),
        "ci95": list(bootstrap_ci(success, **ci_kw)),
        # macro average over objects (paper 002 §4.4: per class, then macro and micro); micro = success_rate
        "success_rate_macro": float(np.mean(rates)) if rates else None,
        "attempts_per_part": n / parts_picked if parts_picked else None,
        "picks_per_sim_hour": parts_picked / sim_time_s * 3600.0 if sim_time_s > 0 else None,
        "counts": {"episodes": len(episodes), "attempts": n, "parts_initial": parts_initial,
                   "parts_picked": parts_picked, "bins_cleared": sum(bool(e["cleared"]) for e in episodes),
                   # picks that lifted another part than the grasp's target (counted as picks)
                   "picked_other_part": sum(a.get("picked_target") is False and bool(a["success"]) for a in attempts)},
        "failures": failures,
        "timing_s": {key: percentiles(t[key]) for key in TIMINGS},
        "budget_violations": {
            "perception_to_plan": int(np.sum(t["perception_to_plan"] > budgets["perception_to_plan_s"])),
            "pick": int(np.sum(t["cycle"] > budgets["pick_s"])),
            "budgets_s": budgets,
        },
        "by_object": by_object,
        "by_clutter": by_clutter,
        "intrusion": {
            "stops": len(stops),
            "attempts_with_stops": sum(bool(a["stops"]) for a in attempts),
            "latency_s": percentiles([s["latency_s"] for s in stops]),
            "min_distance_m": min(distances) if distances else None,
            "contact": any(d <= 0 for d in distances),
        },
        "bootstrap": {**BOOTSTRAP, "seed": seed},
        "params": {} if params is None else params,
        "episodes": list(episodes),
        "warnings": [] if warnings is None else list(warnings),
    }


def _cell(v: Any) -> Any:
    """CSV text of a value: empty for None, true / false for booleans, repr for floats (exact round trip)."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # shortest text that reads back to the same float (numpy's repr names its type)
    return v


def attempt_row(a: dict) -> dict[str, Any]:
    """One attempt record flattened to the CSV_COLUMNS (Python values, before the CSV text)."""
    row = {key: a.get(key) for key in _RECORD_COLUMNS}
    # a singulation before the pick, then a recovery after a failure, in the order they happened
    moves = [("singulate", a["singulation"])] if a.get("singulation") else []
    if a.get("recovery"):
        moves.append((a["recovery"]["kind"], a["recovery"]))
    recovery = "; ".join(k + ("" if m.get("done") else " (not reached)") for k, m in moves) or None
    row.update(perception_s=a["timing_s"]["perception"], planning_s=a["timing_s"]["planning"],
               execution_s=a["timing_s"]["execution"], cycle_s=_cycle(a), stops=len(a["stops"]), recovery=recovery,
               detail="; ".join(a["detail"]) if a.get("detail") else None)
    return row


def write_attempts_csv(path: str | Path, attempts: list[dict]) -> Path:
    """attempts.csv: a header of CSV_COLUMNS, then one row per attempt, written atomically."""
    path = Path(path)
    with atomic_file(path, "w") as fh:
        # "\n" line ends like binpick's other text files (csv's default is "\r\n")
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, lineterminator="\n")
        w.writeheader()
        for a in attempts:
            w.writerow({k: _cell(v) for k, v in attempt_row(a).items()})
    return path


def _bars(ax, groups: dict[str, dict], xlabel: str) -> None:
    """Success rate per group, its attempt count above each bar."""
    names = list(groups)
    rates = [groups[k]["success_rate"] or 0.0 for k in names]
    bars = ax.bar(range(len(names)), rates, color="tab:blue")
    for bar, k in zip(bars, names):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 0.01, f"n={groups[k]['attempts']}",
                ha="center", va="bottom", fontsize=8)
    many = len(names) > 4  # long object names would overlap
    ax.set_xticks(range(len(names)), names, rotation=30 if many else 0, ha="right" if many else "center")
    ax.set(xlabel=xlabel, ylabel="success rate", ylim=(0, 1.1))
    if not names:
        ax.text(0.5, 0.5, "no attempts", ha="center", va="center", transform=ax.transAxes)
    ax.grid(axis="y", alpha=0.3)


def plots(out_dir: str | Path, attempts: list[dict], report: dict) -> list[Path]:
    """cycle_time_hist.png (cycle times, pick budget line), success_by_clutter.png and
    success_by_object.png (success rate per group, attempt counts on the bars) in out_dir; each
    written atomically, no timestamp in the PNG metadata. Returns the paths in PLOT_FILES order."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # the Agg backend, without pyplot's global state
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    budget_s = report["budget_violations"]["budgets_s"]["pick_s"]
    paths = []
    for name in PLOT_FILES:
        fig = Figure(figsize=(6.4, 4.8), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        if name == "cycle_time_hist.png":
            cycles = [_cycle(a) for a in attempts]
            if cycles:
                ax.hist(cycles, bins=min(30, max(5, len(cycles) // 3)), color="tab:blue", alpha=0.8)
            else:
                ax.text(0.5, 0.5, "no attempts", ha="center", va="center", transform=ax.transAxes)
            over = report["budget_violations"]["pick"]
            ax.axvline(budget_s, color="tab:red", linestyle="--", label=f"pick budget {budget_s:g} s ({over} over)")
            ax.set(xlabel="cycle time (perception + planning + execution), s", ylabel="attempts",
                   title="cycle time per attempt")
            ax.legend(loc="upper right", fontsize=8)
        elif name == "success_by_clutter.png":
            _bars(ax, report["by_clutter"], "parts in the bin at capture")
            ax.set_title("success rate by clutter")
        else:
            _bars(ax, report["by_object"], "object")
            ax.set_title("success rate by object")
        fig.tight_layout()
        path = out_dir / name
        with atomic_file(path, "wb") as fh:
            fig.savefig(fh, format="png", metadata={"Software": None})
        paths.append(path)
    return paths
