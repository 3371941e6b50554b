"""Model checkpoint (`binpick.checkpoint` v1): golden files, save / load round trip, rejections.

A real state dict is 12 MB even for the smallest network (scale n, det only, one class), so the
golden files freeze the rest: `header_v1.json` is a checkpoint minus its `state_dict` (what
`to_dict` writes around the weights), and `tiny_v1.pt` is a v1 file as torch.save wrote it, with
that header and two stand-in tensors (old files must keep loading with weights_only=True).
Regenerate both, only on purpose: `.venv/bin/python tests/test_formats_checkpoint.py`.

Covered in tests/test_infer.py, not repeated here: random bytes as a checkpoint and a state dict
with mis-shaped tensors, both through the CLI."""

from __future__ import annotations

import copy
import json
import os
import pickle
from pathlib import Path

import pytest
import torch

from binpick_cli.errors import InputError
from binpick_cli.formats import checkpoint as ckpt_fmt
from binpick_cli.models.config import NetConfig

GOLDEN = Path(__file__).parent / "golden" / "checkpoint"
HEADER = GOLDEN / "header_v1.json"
TINY = GOLDEN / "tiny_v1.pt"


def golden_checkpoint(state_dict: dict) -> ckpt_fmt.Checkpoint:
    """Three classes with 4, 2 and 0 keypoints (K = 4 slots); the first is symmetric under a half
    turn (corners 1, 2, 3, 4 -> 3, 4, 1, 2); the second's spare slots stay in place."""
    cats = [
        {"id": 1, "name": "usb_pack_front", "supercategory": "usb_pack",
         "keypoints": ["corner_1", "corner_2", "corner_3", "corner_4"],
         "skeleton": [[1, 2], [2, 3], [3, 4], [4, 1]], "kpt_oks_sigmas": [0.05, 0.05, 0.05, 0.05]},
        {"id": 2, "name": "bracket", "supercategory": "l_bracket", "keypoints": ["tip", "heel"],
         "skeleton": [[1, 2]], "flip_pairs": []},
        {"id": 5, "name": "spacer", "supercategory": "spacer"},
    ]
    return ckpt_fmt.Checkpoint(config=NetConfig(num_classes=3, num_keypoints=4), state_dict=state_dict,
                               categories=cats, input_size=320,
                               kpt_perms=[[[0, 1, 2, 3], [2, 3, 0, 1]], [[0, 1, 2, 3]], [[0, 1, 2, 3]]])


def tiny_state_dict() -> dict:
    return {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "n": torch.tensor(7)}


def header_of(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "state_dict"}


def write_golden() -> None:
    GOLDEN.mkdir(parents=True, exist_ok=True)
    header = header_of(ckpt_fmt.to_dict(golden_checkpoint({})))
    HEADER.write_text(json.dumps(header, indent=1) + "\n")
    ckpt_fmt.save(TINY, golden_checkpoint(tiny_state_dict()))


@pytest.fixture(scope="module")
def header() -> dict:
    return json.loads(HEADER.read_text())


def save_raw(path: Path, d) -> Path:
    torch.save(d, path)
    return path


# -- golden files and round trip ------------------------------------------------------------------


def test_golden_header_is_what_to_dict_writes(header):
    assert header["schema"] == "binpick.checkpoint" and header["schema_version"] == 1
    assert header == json.loads(json.dumps(header_of(ckpt_fmt.to_dict(golden_checkpoint({})))))


def test_golden_v1_file_still_loads(header):
    ck = ckpt_fmt.load(TINY)
    assert json.loads(json.dumps(header_of(ckpt_fmt.to_dict(ck)))) == header
    assert ck.config == NetConfig(num_classes=3, num_keypoints=4)
    assert ck.class_names == ["usb_pack_front", "bracket", "spacer"]
    assert ck.train is None
    for k, v in tiny_state_dict().items():
        assert torch.equal(ck.state_dict[k], v)
    # plain torch reads it too, without binpick's classes
    raw = torch.load(TINY, map_location="cpu", weights_only=True)
    assert header_of(raw) == header


def test_stand_in_weights_are_another_architecture():
    with pytest.raises(InputError) as e:
        ckpt_fmt.build_model(ckpt_fmt.load(TINY), TINY)
    assert e.value.field == "state_dict" and "missing" in str(e.value) and e.value.exit_code == 2


def test_save_then_load_round_trips_a_real_network(header, tmp_path):
    from binpick_cli.models.net import MultiTaskNet

    torch.manual_seed(0)
    net = MultiTaskNet(NetConfig(num_classes=3, num_keypoints=4)).eval()
    train = {"epoch": 3, "step": 0, "history": [{"epoch": 1, "train/box": 0.5}],
             "optimizer": {"state": {0: {"exp_avg": torch.ones(2)}}, "param_groups": [{"lr": 0.002, "params": [0]}]}}
    ck = golden_checkpoint(net.state_dict())
    ck.train = train
    path = tmp_path / "model.pt"
    ckpt_fmt.save(path, ck)
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary left

    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert set(raw) == {*header, "state_dict", "train"}
    assert json.loads(json.dumps(header_of({k: v for k, v in raw.items() if k != "train"}))) == header

    back = ckpt_fmt.load(path)
    assert back.config == ck.config and back.categories == ck.categories and back.kpt_perms == ck.kpt_perms
    assert back.input_size == 320 and back.normalisation == {"scale": 1.0 / 255.0, "pad_value": 114}
    assert back.train["history"] == train["history"]
    assert torch.equal(back.train["optimizer"]["state"][0]["exp_avg"], torch.ones(2))
    model = ckpt_fmt.build_model(back, path)
    assert not model.training
    for k, v in net.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k


# -- rejections -----------------------------------------------------------------------------------


def _set(d, path, value):
    *head, last = path
    for k in head:
        d = d[k]
    d[last] = value


def _del(d, path):
    *head, last = path
    for k in head:
        d = d[k]
    del d[last]


BAD = {
    # case: (edit of the valid header, field named in the error)
    "wrong_schema": (lambda d: _set(d, ["schema"], "binpick.metrics"), "schema"),
    "wrong_version": (lambda d: _set(d, ["schema_version"], 2), "schema_version"),
    "version_as_text": (lambda d: _set(d, ["schema_version"], "1"), "schema_version"),
    "missing_config": (lambda d: _del(d, ["config"]), "config"),
    "missing_state_dict": (lambda d: _del(d, ["state_dict"]), "state_dict"),
    "missing_categories": (lambda d: _del(d, ["categories"]), "categories"),
    "missing_input_size": (lambda d: _del(d, ["input_size"]), "input_size"),
    "missing_kpt_perms": (lambda d: _del(d, ["kpt_perms"]), "kpt_perms"),
    "config_unknown_field": (lambda d: _set(d, ["config", "depth"], 3), "config"),
    "config_bad_scale": (lambda d: _set(d, ["config", "scale"], "x"), "config"),
    "config_tasks_not_a_list": (lambda d: _set(d, ["config", "tasks"], 5), "config"),
    "fewer_categories": (lambda d: d["categories"].pop(), "categories"),
    "more_categories": (lambda d: d["categories"].append({"id": 9, "name": "extra"}), "categories"),
    "category_without_name": (lambda d: _del(d, ["categories", 2, "name"]), "categories[2]"),
    "keypoint_names_over_K": (lambda d: _set(d, ["categories", 1, "keypoints"], list("abcde")),
                              "categories[1].keypoints"),
    "keypoints_not_a_list": (lambda d: _set(d, ["categories", 1, "keypoints"], 4), "categories[1].keypoints"),
    "input_size_not_multiple_of_32": (lambda d: _set(d, ["input_size"], 300), "input_size"),
    "input_size_below_32": (lambda d: _set(d, ["input_size"], 0), "input_size"),
    "input_size_float": (lambda d: _set(d, ["input_size"], 320.0), "input_size"),
    "kpt_perms_per_class_count": (lambda d: d["kpt_perms"].pop(), "kpt_perms"),
    "kpt_perms_not_a_permutation": (lambda d: _set(d, ["kpt_perms", 0, 1], [2, 2, 0, 1]), "kpt_perms[0]"),
    "kpt_perms_wrong_length": (lambda d: _set(d, ["kpt_perms", 1, 0], [0, 1]), "kpt_perms[1]"),
    "kpt_perms_identity_not_first": (lambda d: _set(d, ["kpt_perms", 0], [[2, 3, 0, 1], [0, 1, 2, 3]]),
                                     "kpt_perms[0]"),
    "kpt_perms_empty": (lambda d: _set(d, ["kpt_perms", 2], []), "kpt_perms[2]"),
    "kpt_perms_row_not_a_list": (lambda d: _set(d, ["kpt_perms", 2], [[0, 1, 2, 3], 5]), "kpt_perms[2]"),
    "kpt_perms_float_indices": (lambda d: _set(d, ["kpt_perms", 2], [[0.0, 1.0, 2.0, 3.0]]), "kpt_perms[2]"),
    "state_dict_not_a_mapping": (lambda d: _set(d, ["state_dict"], [torch.zeros(1)]), "state_dict"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_checkpoint_is_input_error_naming_the_field(header, tmp_path, case):
    edit, field = BAD[case]
    d = {**copy.deepcopy(header), "state_dict": tiny_state_dict()}
    edit(d)
    path = save_raw(tmp_path / "model.pt", d)
    with pytest.raises(InputError) as e:
        ckpt_fmt.load(path)
    assert e.value.field == field, str(e.value)
    assert e.value.file == str(path) and e.value.exit_code == 2


def test_not_a_mapping(tmp_path):
    with pytest.raises(InputError) as e:
        ckpt_fmt.load(save_raw(tmp_path / "model.pt", [1, 2, 3]))
    assert e.value.field == "schema"


@pytest.mark.parametrize("case", ["empty", "truncated"])
def test_corrupted_file(tmp_path, case):
    path = tmp_path / "model.pt"
    if case == "empty":
        path.write_bytes(b"")
    else:
        data = TINY.read_bytes()
        path.write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError, match="cannot load as a checkpoint") as e:
        ckpt_fmt.load(path)
    assert e.value.exit_code == 2


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        ckpt_fmt.load(tmp_path / "nope.pt")


class _Payload:
    """Unpickling this would create a folder: weights_only=True must refuse before that."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


def _pickle_with_object(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "code_ran"
    header = json.loads(HEADER.read_text())
    path = save_raw(tmp_path / "model.pt", {**header, "state_dict": {"w": torch.zeros(1)}, "x": _Payload(marker)})
    with pytest.raises(pickle.UnpicklingError):  # the file is indeed what it should be refused as
        torch.load(path, weights_only=True)
    assert not marker.exists()
    return path, marker


def test_pickled_object_is_refused_without_running_it(tmp_path):
    path, marker = _pickle_with_object(tmp_path)
    with pytest.raises(InputError, match="cannot load as a checkpoint") as e:
        ckpt_fmt.load(path)
    assert e.value.exit_code == 2 and e.value.file == str(path)
    assert not marker.exists()


def test_pickled_object_exits_2_from_the_cli(tmp_path, capsys):
    import cv2
    import numpy as np

    from binpick_cli.cli import console
    from binpick_cli.cli.app import main

    path, marker = _pickle_with_object(tmp_path)
    img = tmp_path / "img.png"
    assert cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    before = sorted(p.name for p in tmp_path.iterdir())
    try:
        with pytest.raises(SystemExit) as e:
            main(["infer", str(path), str(img), "-o", str(tmp_path / "preds.json")])
    finally:
        console.set_verbosity(0, False)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "model.pt" in err and "cannot load as a checkpoint" in err and "Traceback" not in err
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before


if __name__ == "__main__":
    write_golden()
    print(f"wrote {HEADER} and {TINY}")
