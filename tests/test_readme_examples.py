"""Every `binpick render-dataset` example in the README runs (shrunk to one small image)."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
SHRINK = ["--set", "num_images=1", "--set", "image_width_px=160", "--set", "image_height_px=120",
          "--set", "workers=1", "-q"]


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```\n(.*?)```", text, flags=re.S)
    lines = "\n".join(blocks).replace("\\\n", " ").splitlines()
    cmds = []
    for line in lines:
        line = line.split("  #")[0].strip()
        for part in line.split("&&"):
            part = part.strip()
            if part.startswith("binpick render-dataset"):
                cmds.append(part)
    return cmds


def test_readme_has_examples():
    assert len(readme_commands()) >= 6


def test_readme_examples_run(tmp_path):
    (tmp_path / "data").symlink_to(REPO / "data")  # examples use repository-relative paths
    for cmd in readme_commands():
        args = shlex.split(cmd)[1:]
        if "--merge" not in args:
            args += SHRINK
        res = subprocess.run([sys.executable, "-m", "binpick_cli", *args], cwd=tmp_path, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, f"{cmd}\n{res.stderr}"
    assert (tmp_path / "out" / "usb2" / "coco.json").is_file()
