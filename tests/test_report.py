"""binpick report: a run folder assembled from every stage's golden file, the page read back from
it (numbers from the files, not typed in), the Markdown golden file, sections of missing stages,
rejections, and the page in a real headless browser (Debian's chromium through selenium)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.cli import main
from binpick_cli.errors import InputError
from binpick_cli.formats import dataset as dataset_fmt
from binpick_cli.formats import report as report_fmt
from binpick_cli.stages import report as stage

GOLDEN = Path(__file__).parent / "golden"
GOLDEN_MD = GOLDEN / "report" / "report_v1.md"


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "binpick_cli", *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "COLUMNS": "100"})


def _png(path: Path, seed: int, size=(120, 160)) -> None:
    import cv2

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rng.integers(0, 255, (*size, 3), dtype=np.uint8))


def _coco(n_images: int, start_id: int = 0) -> dict:
    cats = [{"id": 1, "name": "usb_pack_front", "keypoints": ["c1", "c2", "c3", "c4"]},
            {"id": 2, "name": "usb_pack_back", "keypoints": ["c1", "c2", "c3", "c4"]}]
    doc = dataset_fmt.empty_coco(cats)
    aid = 1
    for i in range(n_images):
        doc["images"].append({"id": start_id + i, "file_name": f"rgb/{i:06d}.png", "width": 160, "height": 120,
                              "style": "dr" if i % 2 == 0 else "photoreal"})
        for k in range(3 + i):
            doc["annotations"].append({"id": aid, "image_id": start_id + i, "category_id": 1 + (k % 2),
                                       "bbox": [10.0, 10.0, 20.0, 30.0], "area": 600.0, "iscrowd": int(k == 0),
                                       "visib_fract": [0.05, 0.5, 0.9, 1.0, 0.7][k % 5]})
            aid += 1
    return doc


def make_run(root: Path) -> Path:
    """A RUN_DIR in demo.mk's layout whose every file is a stage's golden file or made here."""
    run = root / "run"
    (run / "dataset").mkdir(parents=True)
    dataset_fmt.save_coco(run / "dataset" / "coco.json", _coco(3))
    for i in range(2):
        _png(run / "dataset" / "preview" / f"{i:06d}.png", i)
    for split, coco in (("train", _coco(2)), ("val", _coco(1, 2))):
        (run / "splits" / split).mkdir(parents=True)
        dataset_fmt.save_coco(run / "splits" / split / "coco.json", coco)
    (run / "train").mkdir()
    (run / "train" / "results.csv").write_text(
        "epoch,train/total,val/total,val/bbox_mAP50,val/segm_mAP50,val/keypoints_mAP50\n"
        "1,20.5,19.0,0.10,0.05,0.01\n2,14.25,13.5,0.40,0.30,0.20\n3,11.0,12.0,0.62,0.51,0.33\n")
    (run / "train" / "meta.json").write_text(json.dumps({
        "schema": "binpick.meta", "schema_version": 1, "tool": "binpick", "tool_version": "0.1.0", "stage": "train",
        "seed": 0, "params": {"scale": "n", "input_size": 320, "batch_size": 16, "tasks": ["det", "seg", "kpt"]},
        "inputs": [], "stop_reason": "max_time_s", "epochs_done": 3, "best_epoch": 3}))
    (run / "predictions.json").write_text("[]")
    phases = {"read": 20.0, "pre": 0.75, "forward": 191.25, "post": 12.5, "encode": 7.5, "total": 232.0}
    (run / "predictions.json.meta.json").write_text(json.dumps({
        "schema": "binpick.meta", "schema_version": 1, "tool": "binpick", "tool_version": "0.1.0", "stage": "infer",
        "seed": 0, "params": {}, "inputs": [],
        "model": {"file": "usb_pack.pt", "format": "checkpoint", "input_size": 320,
                  "config": {"scale": "n", "tasks": ["det", "seg", "kpt"]}, "device": "cpu"},
        "categories": [{"id": 1, "name": "usb_pack_front"}, {"id": 2, "name": "usb_pack_back"}],
        "timing_ms": {"summary": {k: {"mean": v, "p50": v - 0.25, "p90": v + 1.0} for k, v in phases.items()},
                      "per_image": [{"image_id": 2}]}}))
    shutil.copy(GOLDEN / "metrics" / "metrics_v1.json", run / "metrics.json")
    _png(run / "plots" / "detection" / "pr_bbox.png", 7)
    shutil.copy(GOLDEN / "poses" / "poses_v1.json", run / "poses.json")
    shutil.copy(GOLDEN / "pose_metrics" / "pose_metrics_v1.json", run / "pose_metrics.json")
    shutil.copy(GOLDEN / "grasps" / "grasps_v1.json", run / "grasps.json")
    _png(run / "grasps_overlay" / "000003.png", 3)
    (run / "sim").mkdir()
    shutil.copy(GOLDEN / "sim_report_v1.json", run / "sim" / "report.json")
    _png(run / "sim" / "cycle_time_hist.png", 9)
    return run


@pytest.fixture()
def run_dir(tmp_path) -> Path:
    return make_run(tmp_path)


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def test_report_of_a_full_run(run_dir, tmp_path):
    out = tmp_path / "out" / "report.html"
    assert main(["report", str(run_dir), "-o", str(out), "-q"]) in (0, None)
    info = report_fmt.load(out)
    assert info["sections"] == list(report_fmt.SECTIONS)
    md, files, meta = report_fmt.companions(out)
    pngs = sorted(p.name for p in files.glob("*.png"))
    assert info["images"] == len(pngs) == len(re.findall(r"!\[", _text(md)))
    assert {"dataset_preview_000000.png", "dataset_preview_000001.png", "dataset_visibility.png",
            "model_losses.png", "model_val_map.png", "accuracy_pr_bbox.png", "poses_add_curve.png",
            "grasps_overlay_000003.png", "sim_failures.png", "sim_cycle_time_hist.png"} <= set(pngs)
    m = json.loads(_text(meta))
    assert m["stage"] == "report" and {Path(i["path"]).name for i in m["inputs"]} >= {
        "metrics.json", "pose_metrics.json", "grasps.json", "report.json", "coco.json"}
    html = _text(out)
    assert "This run has no" not in html  # every section found its input


def test_numbers_come_from_the_files(run_dir, tmp_path):
    """Change a figure in each stage's file: the page follows."""
    metrics = json.loads(_text(run_dir / "metrics.json"))
    metrics["tasks"]["bbox"]["overall"]["mAP50"] = 0.4321
    (run_dir / "metrics.json").write_text(json.dumps(metrics))
    pmx = json.loads(_text(run_dir / "pose_metrics.json"))
    pmx["classes"][0].update(te_mean_m=0.012345, te_std_m=0.00125)
    (run_dir / "pose_metrics.json").write_text(json.dumps(pmx))
    sim = json.loads(_text(run_dir / "sim" / "report.json"))
    sim.update(success_rate_first_attempt=0.8766, ci95_first_attempt=[0.5, 0.9999])
    sim["failures"]["slip_during_lift"] = 42
    (run_dir / "sim" / "report.json").write_text(json.dumps(sim))
    out = tmp_path / "r.html"
    stage.run(run_dir, out, stage.Params())
    md = _text(out.with_suffix(".md"))
    assert "| Box mAP50 (held-out set) | 0.432 |" in md
    assert "| block | this run | 0.00 ± 0.00 | 12.35 ± 1.25 |" in md  # mm, from metres
    assert "0.877 [0.500, 1.000]" in md and "| slip_during_lift | 42 |" in md
    assert "0.877 [0.500, 1.000]" in _text(out)
    # the paper's figures stay the paper's, and are labelled so
    assert "| Front side of USB pack | paper 000 | 0.974 | 0.962 | 0.971 |" in md


def test_markdown_golden_file(run_dir, tmp_path):
    """The Markdown of the golden run, byte for byte (regenerate: write the normalised text to
    GOLDEN_MD)."""
    out = tmp_path / "report.html"
    stage.run(run_dir, out, stage.Params())
    text = _text(out.with_suffix(".md")).replace(str(run_dir), "RUN_DIR")
    if os.environ.get("BINPICK_REGENERATE_GOLDEN"):
        GOLDEN_MD.parent.mkdir(exist_ok=True)
        GOLDEN_MD.write_text(text, encoding="utf-8")
    assert text == _text(GOLDEN_MD)


def test_missing_stages_keep_their_sections(tmp_path):
    run = tmp_path / "run"
    (run / "sim").mkdir(parents=True)
    shutil.copy(GOLDEN / "sim_report_v1.json", run / "sim" / "report.json")
    out = tmp_path / "r.html"
    page = stage.run(run, out, stage.Params())
    assert [s.id for s in page.sections] == list(report_fmt.SECTIONS)
    assert report_fmt.load(out)["sections"] == list(report_fmt.SECTIONS)
    missing = [s.id for s in page.sections if any(getattr(b, "kind", "") == "missing" for b in s.blocks)]
    assert missing == ["dataset", "model", "accuracy", "latency", "poses", "grasps"]
    assert "metrics.json (binpick evaluate" in _text(out)


def _edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _no_outputs(tmp_path: Path, out: Path) -> None:
    md, files, meta = report_fmt.companions(out)
    assert not out.exists() and not md.exists() and not files.exists() and not meta.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("break_it, where", [
    (lambda r: (r / "metrics.json").write_text(json.dumps({"schema": "binpick.metrics", "schema_version": 1})),
     "metrics.json"),
    (lambda r: (r / "sim" / "report.json").write_text("{not json"), "report.json"),
    (lambda r: (r / "train" / "results.csv").write_text("epoch,train/total\n1,abc\n"), "results.csv"),
    (lambda r: _edit_json(r / "predictions.json.meta.json", lambda m: m["timing_ms"]["summary"].update(
        forward={"mean": "fast"})), "timing_ms.summary.forward"),
    (lambda r: _edit_json(r / "predictions.json.meta.json", lambda m: m["timing_ms"]["summary"].pop("post")),
     "timing_ms.summary.post"),
    (lambda r: _edit_json(r / "predictions.json.meta.json", lambda m: m["model"].update(config=[1])), "model"),
    (lambda r: _edit_json(r / "predictions.json.meta.json", lambda m: m.update(categories=[{"id": 1}])),
     "categories"),
    (lambda r: _edit_json(r / "train" / "meta.json", lambda m: m.update(params=[])), "params"),
    (lambda r: (r / "train" / "results.csv").write_text("epoch,train/total\n1,2.0,3.0\n"), "row 2"),
    (lambda r: (r / "train" / "results.csv").write_bytes(b"epoch\n\xff\xfe\n"), "UTF-8"),
    (lambda r: _edit_json(r / "pose_metrics.json", lambda m: m["curves"].pop("all")), "curves.all"),
])
def test_bad_inputs_exit_2_and_write_nothing(run_dir, tmp_path, break_it, where):
    break_it(run_dir)
    out = tmp_path / "o" / "report.html"
    out.parent.mkdir()
    r = cli("report", str(run_dir), "-o", str(out))
    assert r.returncode == 2 and where in r.stderr + r.stdout
    assert len((r.stderr + r.stdout).strip().splitlines()) == 1  # one line, no traceback
    _no_outputs(tmp_path, out)


def test_run_dir_errors(tmp_path):
    (tmp_path / "o").mkdir()
    for args, words in ((["report", str(tmp_path / "nope"), "-o", str(tmp_path / "o" / "r.html")], "RUN_DIR"),
                        (["report", str(tmp_path / "o"), "-o", str(tmp_path / "o" / "r.html")], "holds none"),
                        (["report", str(tmp_path), "-o", str(tmp_path / "o" / "r.pdf")], ".html")):
        r = cli(*args)
        assert r.returncode == 2 and words in r.stderr + r.stdout
    assert list((tmp_path / "o").iterdir()) == []


def test_bad_params_exit_2(run_dir, tmp_path):
    r = cli("report", str(run_dir), "-o", str(tmp_path / "r.html"), "--set", "preview_imagez=2")
    assert r.returncode == 2 and "preview_images" in r.stderr + r.stdout
    r = cli("report", str(run_dir), "-o", str(tmp_path / "r.html"), "--set", "image_max_width_px=10")
    assert r.returncode == 2 and "image_max_width_px" in r.stderr + r.stdout
    assert not (tmp_path / "r.html").exists()


def test_params_select_what_is_shown(run_dir, tmp_path):
    out = tmp_path / "r.html"
    page = stage.run(run_dir, out, stage.Params(preview_images=1, grasp_images=0, title="cell 3"))
    names = {f.name for f in page.figures()}
    assert "dataset_preview_000000.png" in names and "dataset_preview_000001.png" not in names
    assert not any(n.startswith("grasps_overlay") for n in names)
    assert "<title>cell 3</title>" in _text(out)
    # an input set to "" is left out, though its file is there (e.g. a train run of an older model)
    page = stage.run(run_dir, out, stage.Params(train_run=""))
    assert "model_losses.png" not in {f.name for f in page.figures()}
    assert "No training run in this folder" in _text(out)


def test_rerun_replaces_the_outputs(run_dir, tmp_path):
    out = tmp_path / "r.html"
    stage.run(run_dir, out, stage.Params())
    first = _text(out.with_suffix(".md"))
    (run_dir / "dataset" / "preview" / "000001.png").unlink()
    stage.run(run_dir, out, stage.Params())
    md, files, _ = report_fmt.companions(out)
    assert not (files / "dataset_preview_000001.png").exists() and _text(md) != first


@pytest.mark.parametrize("edit, field", [
    (lambda h: h.replace('content="binpick.report 1"', 'content="binpick.report 2"'), "meta binpick-schema"),
    (lambda h: h.replace('<section id="poses">', '<section id="posez">'), "section poses"),
    (lambda h: h.replace('src="data:image/png;base64,', 'src="figure.png#', 1), "img[0].src"),
    (lambda h: h.replace('src="data:image/png;base64,', 'src="data:image/png;base64,AAAA', 1), "img[0].src"),
    (lambda h: h.replace("</head>", '<link rel="stylesheet" href="https://example.org/x.css"></head>'), "link"),
])
def test_page_validation_names_the_field(run_dir, tmp_path, edit, field):
    out = tmp_path / "r.html"
    stage.run(run_dir, out, stage.Params())
    with pytest.raises(InputError) as exc:
        report_fmt.validate_html(edit(_text(out)), "r.html")
    assert exc.value.field == field


def test_help():
    r = cli("report", "--help")
    assert r.returncode == 0 and "RUN_DIR" in r.stdout and "Table 1" in r.stdout


# -- in a real browser ------------------------------------------------------------------------------
def _browser():
    """A headless chromium driven by selenium through Debian's chromedriver (no driver download)."""
    need = os.environ.get("BINPICK_REQUIRE_BROWSER") == "1"
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        if need:
            raise
        pytest.skip("selenium is not installed (pip install -e .[test])")
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        if need:
            pytest.fail("chromium and chromedriver are required (make setup installs them)")
        pytest.skip("Debian's chromium / chromium-driver are not installed (make setup installs them)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,900"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=opts)


def test_report_in_a_headless_browser(run_dir, tmp_path):
    out = tmp_path / "report.html"
    page = stage.run(run_dir, out, stage.Params())
    browser = _browser()
    try:
        browser.get(out.as_uri())
        assert browser.title == page.title
        sections = browser.execute_script(
            "return Array.from(document.querySelectorAll('main > section')).map(s => ({id: s.id, "
            "h: s.getBoundingClientRect().height, title: s.querySelector('h2').innerText, "
            "visible: getComputedStyle(s).display !== 'none'}))")
        assert [s["id"] for s in sections] == list(report_fmt.SECTIONS)
        assert [s["title"] for s in sections] == [s.title for s in page.sections]
        assert all(s["visible"] and s["h"] > 50 for s in sections)
        images = browser.execute_script(
            "return Array.from(document.images).map(i => ({ok: i.complete && i.naturalWidth > 0, "
            "w: i.naturalWidth, shown: i.getBoundingClientRect().width}))")
        assert len(images) == len(page.figures()) > 5
        assert all(i["ok"] and i["shown"] > 0 for i in images), images  # no broken (missing) image
        # every nav link lands on its section
        links = browser.execute_script("return Array.from(document.querySelectorAll('nav a')).map(a => a.hash)")
        assert links == [f"#{s}" for s in report_fmt.SECTIONS]
        # the table the paper sets beside ours is there, as rendered text
        text = browser.find_element("id", "accuracy").text
        assert "Front side of USB pack" in text and "this run" in text
    finally:
        browser.quit()
