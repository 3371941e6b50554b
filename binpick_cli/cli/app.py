"""The typer app and the single place where errors become exit codes (0 ok, 1 stage failed, 2 bad input)."""

from __future__ import annotations

import sys

import click
import typer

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
    from binpick_cli.cli import render_dataset

    render_dataset.register(app)


_register()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `binpick` console script."""
    try:
        app(args=argv, prog_name="binpick", standalone_mode=False)
    except BinpickError as exc:
        if console.VERBOSITY["level"] >= 1:
            console.console.print_exception()
        console.console.print(f"[bold red]error:[/bold red] {exc}", markup=True, highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        console.console.print("interrupted")
        sys.exit(130)
    except KeyboardInterrupt:
        console.console.print("interrupted")
        sys.exit(130)
    except click.exceptions.ClickException as exc:
        exc.show()
        sys.exit(2 if isinstance(exc, click.exceptions.UsageError) else exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    return 0
