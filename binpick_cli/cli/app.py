"""The typer app and the single place where errors become exit codes (0 ok, 1 stage failed, 2 bad input)."""

from __future__ import annotations

import signal
import sys

import typer
from rich.markup import escape

try:  # typer >= 0.22 ships its own copy of click
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover - older typer uses click itself
    from click import exceptions as click_exc

from binpick_cli import __version__
from binpick_cli.cli import console
from binpick_cli.errors import BinpickError

app = typer.Typer(name="binpick", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="binpick: from a CAD model to ranked, collision-checked grasps, validated in simulation.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"binpick {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """binpick: from a CAD model to ranked, collision-checked grasps, validated in simulation."""


def _register() -> None:
    from binpick_cli.cli import annotate_convert, estimate_pose, evaluate, infer, render_dataset, train
    from binpick_cli.cli import calibrate_handeye, rank_grasps, report, simulate_pick

    render_dataset.register(app)
    annotate_convert.register(app)
    train.register(app)
    infer.register(app)
    evaluate.register(app)
    estimate_pose.register(app)
    calibrate_handeye.register(app)
    rank_grasps.register(app)
    simulate_pick.register(app)
    report.register(app)


_register()


def _terminate(signum, frame) -> None:
    # SIGTERM (from make, CI or a batch scheduler) unwinds like Ctrl-C, so atomic outputs clean up
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `binpick` console script."""
    signal.signal(signal.SIGTERM, _terminate)
    try:
        # without standalone mode, typer returns the exit code of typer.Exit (130 for Ctrl-C)
        rc = app(args=argv, prog_name="binpick", standalone_mode=False)
        if isinstance(rc, int) and not isinstance(rc, bool):
            if rc == 130:
                console.console.print("interrupted")
            sys.exit(rc)
    except BinpickError as exc:
        if console.VERBOSITY["level"] >= 1:
            console.console.print_exception()
        # escaped: messages quote values such as [fx, fy, cx, cy] that rich would take for markup
        console.console.print(f"[bold red]error:[/bold red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except typer.Abort:
        console.console.print("interrupted")
        sys.exit(130)
    except KeyboardInterrupt:
        console.console.print("interrupted")
        sys.exit(130)
    except click_exc.ClickException as exc:
        exc.show()
        sys.exit(2 if isinstance(exc, click_exc.UsageError) else exc.exit_code)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    return 0
