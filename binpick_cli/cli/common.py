"""Options shared by every subcommand and the one place that resolves parameters for a stage."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from binpick_cli import params as params_mod
from binpick_cli.cli import console
from binpick_cli.errors import InputError

Out = Annotated[Path, typer.Option("-o", "--out", help="Output path (written atomically).")]
ParamsFile = Annotated[Optional[Path], typer.Option("--params", help="YAML file of parameters (overrides defaults).")]
Set = Annotated[Optional[list[str]], typer.Option("--set", help="key=value parameter override (repeatable; YAML values).")]
PrintParams = Annotated[bool, typer.Option("--print-params", help="Print the resolved parameters as YAML and exit.")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed; same inputs + params + seed give the same outputs.")]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:N or auto (stages without torch ignore it).")]
Verbose = Annotated[int, typer.Option("-v", "--verbose", count=True, help="More logging; -v also shows tracebacks.")]
Quiet = Annotated[bool, typer.Option("-q", "--quiet", help="No progress bars or logs.")]


DEVICE_RE = re.compile(r"^(cpu|auto|cuda(:\d+)?)$")


def check_device(device: str) -> str:
    if not DEVICE_RE.match(device):
        raise InputError(f"expected cpu, auto, cuda or cuda:N, got {device!r}", field="--device")
    return device


def resolve(params_cls: type, params_file: Path | None, sets: list[str] | None, print_params: bool,
            verbose: int, quiet: bool, device: str = "cpu") -> Any | None:
    """Set verbosity, check --device, resolve the stage's parameters; print them and return None
    for --print-params."""
    console.set_verbosity(verbose, quiet)
    check_device(device)
    p = params_mod.resolve(params_cls, params_file, sets or [])
    if print_params:
        typer.echo(params_mod.to_yaml(p), nl=False)
        return None
    return p
