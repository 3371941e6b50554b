"""Fuzzing annotate-convert readers: corrupted files of every format must give exit 2 (InputError)
or, with --lenient, a clean report, never any other exception (a traceback for the user)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from binpick_cli.errors import InputError
from binpick_cli.stages import annotate_convert as stage
from binpick_cli.stages import render_dataset

JSON_FORMATS = ["binpick", "coco", "bop", "via", "labelme", "dope"]
TEXT_FORMATS = ["yolo-seg", "yolo-pose"]
CATEGORIES = None  # written next to the fixtures, for formats that need one
JUNK = [None, -1, 0, 1e12, -3.5, "", "x", [], {}, [1, 2], [[1, 2, 3]], {"a": 1}, True]


class Fixtures:
    """One small valid dataset per format, all written from the same rendered scenes (lazily)."""

    def __init__(self, root: Path):
        import yaml

        self.root = root
        render_dataset.run(root / "binpick", render_dataset.Params(
            objects=("soap",), num_images=2, min_objects=2, max_objects=3, image_width_px=96, image_height_px=72,
            workers=1, preview_images=0, camera_height_m=(0.75, 0.75), camera_tilt_deg=(0.0, 0.0)), seed=3)
        # (a high camera sees the whole bin, so every cuboid corner is in the image: DOPE needs all 9)
        coco = json.loads((root / "binpick" / "coco.json").read_text())
        cats = {"schema": "binpick.categories", "schema_version": 1,
                "categories": [{k: c[k] for k in ("id", "name", "keypoints", "skeleton")} for c in coco["categories"]]}
        self.categories = root / "cats.yaml"
        self.categories.write_text(yaml.safe_dump(cats))

    def __getitem__(self, fmt: str) -> Path:
        if not (self.root / fmt).exists():
            stage.run([self.root / "binpick"], self.root / fmt, stage.Params(to_format=fmt))
        return self.root / fmt


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory) -> Fixtures:
    return Fixtures(tmp_path_factory.mktemp("fuzz"))


def label_files(folder: Path, fmt: str) -> list[Path]:
    if fmt in TEXT_FORMATS:
        return sorted(p for p in folder.rglob("*.txt")) + sorted(folder.glob("*.yaml"))
    return sorted(p for p in folder.rglob("*.json") if p.name != "meta.json")


def mutate_json(value, draw):
    """`value` with one node (chosen by `draw`) replaced by junk or removed."""
    if isinstance(value, dict) and value and draw(st.booleans()):
        key = draw(st.sampled_from(sorted(value, key=str)))
        if draw(st.booleans()):
            value = dict(value)
            value[key] = mutate_json(value[key], draw)
        else:
            value = {k: v for k, v in value.items() if k != key}
        return value
    if isinstance(value, list) and value and draw(st.booleans()):
        i = draw(st.integers(0, len(value) - 1))
        value = list(value)
        value[i] = mutate_json(value[i], draw)
        return value
    return draw(st.sampled_from(JUNK))


def run_both(src: Path, fmt: str, cats: Path, tmp: Path) -> None:
    for lenient in (False, True):
        params = stage.Params(from_format=fmt, lenient=lenient, categories=str(cats))
        try:
            stage.compute([src], params)
        except InputError:
            pass  # exit 2 with a message: the right answer to a corrupted file


@pytest.mark.parametrize("fmt", JSON_FORMATS + TEXT_FORMATS)
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_corrupted_files_never_crash(fixtures, tmp_path, fmt, data):
    src = tmp_path / "src"
    if src.exists():
        shutil.rmtree(src)
    shutil.copytree(fixtures[fmt], src)
    files = label_files(src, fmt)
    target = data.draw(st.sampled_from(files))
    text = target.read_text()
    how = data.draw(st.sampled_from(["truncate", "structure", "bytes"] if target.suffix == ".json" else
                                    ["truncate", "bytes", "tokens"]))
    if how == "truncate":
        text = text[: data.draw(st.integers(0, max(0, len(text) - 1)))]
    elif how == "bytes":
        i = data.draw(st.integers(0, max(0, len(text) - 1)))
        text = text[:i] + data.draw(st.sampled_from(["\x00", "]", "{", "-", "9e999", "nan", ",", " x "])) + text[i + 1:]
    elif how == "structure":
        text = json.dumps(mutate_json(json.loads(text), data.draw))
    else:
        lines = text.splitlines() or [""]
        k = data.draw(st.integers(0, len(lines) - 1))
        lines[k] = data.draw(st.sampled_from(["", "7 0.5 0.5", "0 nan 0.2 0.3", "0 1.5 0.2 0.3 0.1 0.1 0.4",
                                             "x y z", "0 " + "0.1 " * 7, "-1 0.1 0.1 0.2 0.2 0.3 0.1"]))
        text = "\n".join(lines)
    target.write_text(text)
    run_both(src, fmt, fixtures.categories, tmp_path)
