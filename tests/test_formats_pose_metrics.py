"""Pose metrics file (binpick.pose_metrics): golden file, round trip, rejections naming the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.errors import InputError
from binpick_cli.formats import pose_metrics as pm_fmt
from binpick_cli.geometry import pose_errors as pe
from binpick_cli.geometry.rotations import matrix_from_axis_angle
from binpick_cli.stages import evaluate_poses as ep

GOLDEN = Path(__file__).parent / "golden" / "pose_metrics" / "pose_metrics_v1.json"


def _T(axis=(0, 0, 1), deg=0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_axis_angle(np.asarray(axis, float), np.radians(deg))
    T[:3, 3] = t
    return T


def _golden_case() -> dict:
    """Two objects (an asymmetric block, a pin with a half-turn symmetry about z) in two images: a
    5 mm shift, a symmetric flip plus 2 deg, a false positive, a failure, a crowd ground truth."""
    corners = np.array([[sx * 0.05, sy * 0.03, sz * 0.01] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    half_z = _T(deg=180)
    models = {
        "block": ep.Model("block", corners, float(np.linalg.norm([0.1, 0.06, 0.02])), pe.symmetry_transforms(), False),
        "pin": ep.Model("pin", corners * [0.5, 0.2, 1.0], float(np.linalg.norm([0.05, 0.012, 0.02])),
                        pe.symmetry_transforms([half_z]), True),
    }
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    n = np.array([0.0, 0.0, 1.0])
    g1 = _T((1, 0, 0), 170, (0.02, 0.01, 0.5))
    g2 = _T((0, 1, 1), 150, (-0.05, 0.03, 0.55))
    g3 = _T((1, 1, 0), 160, (0.08, -0.04, 0.6))
    case1 = ep.Case(K=K, width_px=640, gts=[
        ep.Gt(g1, "block", "block", 1, True, n), ep.Gt(g2, "pin", "pin", 2, True, n),
        ep.Gt(g3, "block", "block", 1, False, n)], ests=[
        ep.Est(g1 @ _T(t=(0.005, 0, 0)), "block", "block", 1, 0.9, gt=0),
        ep.Est(g2 @ half_z @ _T((1, 0, 0), 2), "pin", "pin", 2, 0.8, gt=1),
        ep.Est(g3, "block", "block", 1, 0.7, gt=2),  # pairs a crowd annotation: ignored
        ep.Est(g1 @ _T(t=(0, 0.3, 0)), "block", "block", 1, 0.2)])  # a false positive
    g4 = _T((0, 1, 0), 175, (0.0, 0.0, 0.45))
    case2 = ep.Case(K=K, width_px=640, gts=[ep.Gt(g4, "pin", "pin", 2, True, n)], ests=[
        ep.Est(None, "pin", "pin", 2, 0.6, failure="too_few_points", gt=0)])
    return ep.compute([case1, case2], models, ep.PoseParams(), "poses", [(1, "block"), (2, "pin")]).metrics


def test_golden_pose_metrics_file():
    """The checked-in file loads, and today's evaluation of the same synthetic case writes it exactly
    (regenerate: pm_fmt.save(GOLDEN, _golden_case()))."""
    golden = pm_fmt.load(GOLDEN)
    assert golden == json.loads(json.dumps(_golden_case()))
    o = golden["overall"]
    assert o["counts"] == {"targets": 3, "estimates": 5, "matched": 2, "misses": 1, "false_positives": 1, "failed": 1,
                           "ignored": 1}
    assert o["failures"] == {"too_few_points": 1}
    block = golden["objects"][0]
    assert block["te_mean_m"] == pytest.approx(0.005, abs=1e-12) and block["add_mean_m"] == pytest.approx(0.005)
    assert block["auc_add"] == pytest.approx(0.95, abs=1e-12)
    pin = golden["objects"][1]
    assert pin["re_median_deg"] == pytest.approx(2.0, abs=1e-9) and pin["symmetric"] is True
    assert pin["normal_median_deg"] == pytest.approx(2.0, abs=1e-9)
    # two paired poses: te 5 mm and 0 (a symmetric flip), normals off by 0 and 2 deg
    assert o["te_std_m"] == pytest.approx(0.0025, abs=1e-12)
    assert o["normal_std_deg"] == pytest.approx(1.0, abs=1e-9)
    t, rate = golden["curves"]["thresholds_m"], golden["curves"]["all"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(0.1) and len(rate) == len(t)
    assert all(b >= a for a, b in zip(rate, rate[1:])) and rate[-1] == pytest.approx(2 / 3)  # 2 of 3 targets posed


def test_round_trip(tmp_path):
    doc = _golden_case()
    pm_fmt.save(tmp_path / "pm.json", doc)
    assert pm_fmt.load(tmp_path / "pm.json") == json.loads(json.dumps(doc))


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema_version=2), "schema_version"),
    (lambda d: d.update(schema="binpick.metrics"), "schema"),
    (lambda d: d.update(source="guess"), "source"),
    (lambda d: d.pop("overall"), "overall"),
    (lambda d: d["overall"].pop("AR_MSSD"), "overall.AR_MSSD"),
    (lambda d: d["overall"]["counts"].pop("targets"), "overall.counts.targets"),
    (lambda d: d["overall"]["counts"].update(matched=-1), "overall.counts.matched"),
    (lambda d: d["classes"][1].update(auc=1.5), "classes[1].auc"),
    (lambda d: d["classes"][0].update(category_id="1"), "classes[0].category_id"),
    (lambda d: d["objects"][0].update(te_median_m=-0.1), "objects[0].te_median_m"),
    (lambda d: d["objects"][1].update(diameter_m=[0.1]), "objects[1].diameter_m"),
    (lambda d: d["objects"][1].update(symmetric="yes"), "objects[1].symmetric"),
    (lambda d: d.update(objects={}), "objects"),
    (lambda d: d["overall"].update(failures={"x": "1"}), "overall.failures"),
    (lambda d: d["overall"].update(te_std_m=-1.0), "overall.te_std_m"),
    (lambda d: d["curves"].update(all=[0.5]), "curves.all"),
    (lambda d: d["curves"].update(thresholds_m=[0.1, 0.0]), "curves.thresholds_m"),
    (lambda d: d["curves"].pop("all"), "curves.all"),
])
def test_rejections_name_the_field(tmp_path, mutate, field):
    doc = copy.deepcopy(_golden_case())
    mutate(doc)
    with pytest.raises(InputError) as exc:
        pm_fmt.validate(doc, "pm.json")
    assert exc.value.field == field
    path = tmp_path / "pm.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError):
        pm_fmt.load(path)
