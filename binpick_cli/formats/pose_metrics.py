"""Pose metrics (`binpick.pose_metrics` v1 JSON), written by `binpick evaluate` for a poses.json or a
BOP results CSV; FORMATS.md has the field table.

  {schema: binpick.pose_metrics, schema_version: 1, source: poses | bop_csv, images,
   params: {auc_max_m, add_fraction_of_diameter, iou_match, mssd_thresholds, mspd_thresholds_px, ...},
   overall: GROUP,
   classes: [{name, category_id, GROUP...}],             # by the ground truth's category
   objects: [{name, diameter_m, symmetric, GROUP...}],   # by object model
   warnings: [str]}
  GROUP = {counts: {targets, estimates, matched, misses, false_positives, failed, ignored},
           failures: {reason: count},
           te_median_m, te_mean_m, re_median_deg, re_mean_deg, normal_median_deg, normal_mean_deg,
           add_mean_m, adds_mean_m, mssd_median_m, mspd_median_px,       # over matched poses
           auc_add, auc_adds, auc, within_diameter_fraction,             # over targets (miss = fail)
           AR_MSSD, AR_MSPD, AR,                                         # BOP'19 recalls over targets
           te_std_m, re_std_deg, normal_std_deg}                         # optional (paper 000 Table 4's ±)
  curves: {thresholds_m: [T], all: [T], <object>: [T]}                  # optional: pass rate vs ADD(-S)

Errors are non-negative numbers or null (no matched pose); rates are in [0, 1] or null (no target).
Metres and degrees, pixels for MSPD.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import check_header, check_warnings, is_integer, is_number, read_document

SCHEMA = "binpick.pose_metrics"
SCHEMA_VERSION = 1
SOURCES = ("poses", "bop_csv")
COUNTS = ("targets", "estimates", "matched", "misses", "false_positives", "failed", "ignored")
ERRORS = ("te_median_m", "te_mean_m", "re_median_deg", "re_mean_deg", "normal_median_deg", "normal_mean_deg",
          "add_mean_m", "adds_mean_m", "mssd_median_m", "mspd_median_px")
STDS = ("te_std_m", "re_std_deg", "normal_std_deg")  # optional: files written before they existed lack them
RATES = ("auc_add", "auc_adds", "auc", "within_diameter_fraction", "AR_MSSD", "AR_MSPD", "AR")


def _count(v: Any) -> bool:
    return is_integer(v) and v >= 0


def _group(g: Any, source: str | Path, where: str) -> None:
    if not isinstance(g, dict):
        raise InputError("expected a mapping", file=source, field=where)
    counts = g.get("counts")
    if not isinstance(counts, dict):
        raise InputError("missing" if "counts" not in g else "expected a mapping", file=source, field=f"{where}.counts")
    for key in COUNTS:
        if key not in counts:
            raise InputError("missing", file=source, field=f"{where}.counts.{key}")
        if not _count(counts[key]):
            raise InputError(f"expected a non-negative integer, got {counts[key]!r}", file=source,
                             field=f"{where}.counts.{key}")
    failures = g.get("failures")
    if not isinstance(failures, dict) or not all(isinstance(k, str) and _count(v) for k, v in failures.items()):
        raise InputError("expected a mapping of reasons to counts", file=source, field=f"{where}.failures")
    for key in ERRORS:
        if key not in g:
            raise InputError("missing", file=source, field=f"{where}.{key}")
        if g[key] is not None and not (is_number(g[key]) and g[key] >= 0):
            raise InputError(f"expected a non-negative number or null, got {g[key]!r}", file=source,
                             field=f"{where}.{key}")
    for key in STDS:
        if g.get(key) is not None and not (is_number(g[key]) and g[key] >= 0):
            raise InputError(f"expected a non-negative number or null, got {g[key]!r}", file=source,
                             field=f"{where}.{key}")
    for key in RATES:
        if key not in g:
            raise InputError("missing", file=source, field=f"{where}.{key}")
        if g[key] is not None and not (is_number(g[key]) and 0.0 <= g[key] <= 1.0):
            raise InputError(f"expected a number in [0, 1] or null, got {g[key]!r}", file=source,
                             field=f"{where}.{key}")


def validate(doc: Any, source: str | Path) -> dict:
    """Check a pose-metrics document; raise InputError naming the first bad field."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    if doc.get("source") not in SOURCES:
        raise InputError(f"expected one of {', '.join(SOURCES)}, got {doc.get('source')!r}", file=source, field="source")
    if not _count(doc.get("images")):
        raise InputError("expected a non-negative integer", file=source, field="images")
    if not isinstance(doc.get("params"), dict):
        raise InputError("expected a mapping", file=source, field="params")
    if "overall" not in doc:
        raise InputError("missing", file=source, field="overall")
    _group(doc["overall"], source, "overall")
    for key in ("classes", "objects"):
        items = doc.get(key)
        if not isinstance(items, list):
            raise InputError("missing" if key not in doc else "expected a list", file=source, field=key)
        for i, g in enumerate(items):
            where = f"{key}[{i}]"
            _group(g, source, where)
            if not isinstance(g.get("name"), str):
                raise InputError("expected a string", file=source, field=f"{where}.name")
            if key == "classes" and not is_integer(g.get("category_id")):
                raise InputError("expected an integer", file=source, field=f"{where}.category_id")
            if key == "objects":
                if not (is_number(g.get("diameter_m")) and g["diameter_m"] > 0):
                    raise InputError("expected a positive number (metres)", file=source, field=f"{where}.diameter_m")
                if not isinstance(g.get("symmetric"), bool):
                    raise InputError("expected true or false", file=source, field=f"{where}.symmetric")
    if "curves" in doc:
        _curves(doc["curves"], source)
    check_warnings(doc, source)
    return doc


def _curves(curves: Any, source: str | Path) -> None:
    """Optional accuracy-threshold curves: thresholds_m (T,) increasing from 0, and per group name
    (all, object names) the pass rate (T,) in [0, 1]."""
    if not isinstance(curves, dict):
        raise InputError("expected a mapping", file=source, field="curves")
    t = curves.get("thresholds_m")
    if not (isinstance(t, list) and len(t) >= 2 and all(is_number(x) for x in t) and t[0] == 0
            and all(b > a for a, b in zip(t, t[1:]))):
        raise InputError("expected an increasing list of at least 2 numbers from 0", file=source,
                         field="curves.thresholds_m")
    if "all" not in curves:
        raise InputError("missing", file=source, field="curves.all")
    for name, v in curves.items():
        if name == "thresholds_m":
            continue
        if not (isinstance(v, list) and len(v) == len(t) and all(is_number(x) and 0.0 <= x <= 1.0 for x in v)):
            raise InputError(f"expected {len(t)} numbers in [0, 1]", file=source, field=f"curves.{name}")


def load(path: str | Path) -> dict:
    return validate(read_document(Path(path)), path)


def save(path: str | Path, doc: dict) -> None:
    """Validate, then write atomically (indented: a person reads it)."""
    validate(doc, path)
    write_json(path, doc)
