"""Evaluation metrics (`binpick.metrics` v1 JSON), written by `binpick evaluate`; FORMATS.md has the
field table.

  {schema: binpick.metrics, schema_version: 1, max_dets, images,
   tasks: {bbox | segm | keypoints: {
     counts: {images, gts, dets},
     overall: {mAP50, mAP50_95, P, R},        # P, R at conf_threshold, mean over classes with GTs
     conf_threshold,                          # confidence where the mean-over-classes F1 peaks
     stats: {AP, AP50, ...},                  # COCOeval's summary vector, by name
     classes: [{category_id, name, mAP50, mAP50_95, P, R, gts, dets, ...}]}},
   warnings: [str]}

Metric values are numbers in [0, 1] or null where undefined (a class without ground truth: COCO's -1).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import write_json
from binpick_cli.formats.document import check_header, check_warnings, is_integer, is_number, read_document

SCHEMA = "binpick.metrics"
SCHEMA_VERSION = 1
TASKS = ("bbox", "segm", "keypoints")
METRICS = ("mAP50", "mAP50_95", "P", "R")
# names of COCOeval.stats, in its order, per iouType ("AR" is AR at max_dets)
STATS_DET = ("AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large", "AR1", "AR10", "AR", "AR_small",
             "AR_medium", "AR_large")
STATS_KPT = ("AP", "AP50", "AP75", "AP_medium", "AP_large", "AR", "AR50", "AR75", "AR_medium", "AR_large")


def stat_names(task: str) -> tuple[str, ...]:
    return STATS_KPT if task == "keypoints" else STATS_DET


def _mapping(doc: Any, key: str, source: str | Path, where: str) -> dict:
    if key not in doc:
        raise InputError("missing", file=source, field=f"{where}{key}")
    v = doc[key]
    if not isinstance(v, dict):
        raise InputError("expected a mapping", file=source, field=f"{where}{key}")
    return v


def _metric(doc: dict, key: str, source: str | Path, where: str) -> None:
    if key not in doc:
        raise InputError("missing", file=source, field=f"{where}{key}")
    v = doc[key]
    if v is not None and not (is_number(v) and 0.0 <= v <= 1.0):
        raise InputError(f"expected a number in [0, 1] or null, got {v!r}", file=source, field=f"{where}{key}")


def _count(doc: dict, key: str, source: str | Path, where: str) -> None:
    if key not in doc:
        raise InputError("missing", file=source, field=f"{where}{key}")
    if not is_integer(doc[key]) or doc[key] < 0:
        raise InputError(f"expected a non-negative integer, got {doc[key]!r}", file=source, field=f"{where}{key}")


def validate(doc: Any, source: str | Path) -> dict:
    """Check a metrics document; raise InputError naming the first bad field."""
    check_header(doc, SCHEMA, SCHEMA_VERSION, source)
    for key in ("max_dets", "images"):
        _count(doc, key, source, "")
    tasks = _mapping(doc, "tasks", source, "")
    for task, t in tasks.items():
        pre = f"tasks.{task}."
        if task not in TASKS:
            raise InputError(f"expected one of {', '.join(TASKS)}", file=source, field=f"tasks.{task}")
        if not isinstance(t, dict):
            raise InputError("expected a mapping", file=source, field=f"tasks.{task}")
        counts = _mapping(t, "counts", source, pre)
        for key in ("images", "gts", "dets"):
            _count(counts, key, source, pre + "counts.")
        overall = _mapping(t, "overall", source, pre)
        for key in METRICS:
            _metric(overall, key, source, pre + "overall.")
        _metric(t, "conf_threshold", source, pre)
        stats = _mapping(t, "stats", source, pre)
        for key in stat_names(task):
            _metric(stats, key, source, pre + "stats.")
        classes = t.get("classes")
        if not isinstance(classes, list):
            raise InputError("missing" if "classes" not in t else "expected a list", file=source, field=pre + "classes")
        for i, c in enumerate(classes):
            cpre = f"{pre}classes[{i}]."
            if not isinstance(c, dict):
                raise InputError("expected a mapping", file=source, field=cpre[:-1])
            if "category_id" not in c or not is_integer(c["category_id"]):
                raise InputError("expected an integer" if "category_id" in c else "missing", file=source,
                                 field=cpre + "category_id")
            if not isinstance(c.get("name"), str):
                raise InputError("expected a string" if "name" in c else "missing", file=source, field=cpre + "name")
            for key in METRICS:
                _metric(c, key, source, cpre)
            for key in ("gts", "dets"):
                _count(c, key, source, cpre)
    check_warnings(doc, source)
    return doc


def load(path: str | Path) -> dict:
    return validate(read_document(Path(path)), path)


def save(path: str | Path, doc: dict) -> None:
    """Validate, then write atomically (indented: a person reads it)."""
    validate(doc, path)
    write_json(path, doc)
