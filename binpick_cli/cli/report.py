"""`binpick report`: thin wrapper over binpick_cli.stages.report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from binpick_cli.cli import common, console

HELP = """One page that tells a pipeline run's story, read from the run's own files.

RUN_DIR is the folder of a run laid out as pipelines/demo.mk writes it (each
input's path is a parameter, relative to RUN_DIR: dataset, eval_dataset,
train_run, predictions, metrics, poses, pose_metrics, grasps,
grasp_overlays, sim). Sections: overview, dataset (counts, visibility,
preview overlays), model (training curves or the checkpoint used), detection
accuracy in paper 000 Table 1 form beside the paper's numbers, latency in
Table 3 form, pose errors in Table 4 form with the ADD(-S) curve, grasp
overlays with sub-scores and rejection reasons, and the simulated picks
(success with 95 % intervals, failure breakdown, timing, cycle-time
histogram). A stage the run lacks leaves its section with a line that says
so.

Writes OUT (.html: one self-contained file, images inline), the same report
as Markdown beside it (OUT with .md, figures in OUT-stem_files/) and
OUT.meta.json.

Examples:

  binpick report demo_out/demo -o demo_out/demo/report.html

  binpick report runs/cell3 -o cell3.html --set sim=sim_2f140 --set preview_images=8
"""


def register(app: typer.Typer) -> None:
    @app.command("report", help=HELP)
    @common.stage_options
    def report(
        run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR", help="Folder of a pipeline run.")],
        out: common.Out,
        *, opts: common.StageOptions,
    ) -> None:
        from binpick_cli.formats import report as report_fmt
        from binpick_cli.stages import report as stage

        p = opts.resolve(stage.Params)
        if p is None:
            return
        page = stage.run(run_dir, out, p, progress=lambda msg: console.info(escape(msg)))
        console.debug(escape(stage.summary(page)))
        md, files, _ = report_fmt.companions(out)
        missing = [s.title for s in page.sections if any(getattr(b, "kind", "") == "missing" for b in s.blocks)]
        if missing:
            console.info(f"not in this run: {escape(', '.join(missing))}")
        console.info(f"wrote {out.resolve()} (and {md.name}, {files.name}/)")
