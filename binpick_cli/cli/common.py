"""Options shared by every subcommand and the one place that resolves parameters for a stage."""

from __future__ import annotations

import functools
import inspect
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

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


@dataclass(frozen=True)
class StageOptions:
    """The options every stage command takes (--params, --set, --print-params, --seed, --device, -v, -q),
    handed to the command as one object by @stage_options."""

    params_file: Path | None = None
    sets: tuple[str, ...] = ()
    print_params: bool = False
    seed: int = 0
    device: str = "cpu"
    verbose: int = 0
    quiet: bool = False

    def set_verbosity(self) -> None:
        console.set_verbosity(self.verbose, self.quiet)

    def resolve(self, params_cls: type, extra_sets: list[str] | tuple[str, ...] = ()) -> Any | None:
        """Set verbosity, check --device, resolve the stage's parameters from defaults, --params, then
        --set, then `extra_sets` (what the command's own options set: they win); print them and return
        None for --print-params."""
        self.set_verbosity()
        check_device(self.device)
        p = params_mod.resolve(params_cls, self.params_file, [*self.sets, *extra_sets])
        if self.print_params:
            typer.echo(params_mod.to_yaml(p), nl=False)
            return None
        return p


# (parameter name, annotation, default): the typer parameters @stage_options adds, in --help order
_OPTIONS: tuple[tuple[str, Any, Any], ...] = (
    ("params_file", ParamsFile, None),
    ("set_", Set, None),
    ("print_params", PrintParams, False),
    ("seed", Seed, 0),
    ("device", Device, "cpu"),
    ("verbose", Verbose, 0),
    ("quiet", Quiet, False),
)


def stage_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Give a command the shared stage options, after its own: `func`'s last parameter, the keyword-only
    `opts` (a StageOptions), is replaced in the signature typer reads by the seven typer parameters of
    _OPTIONS; the wrapper gathers their values into one StageOptions and passes it as `opts`.
    Apply under @app.command:

        @app.command("name", help=HELP)
        @common.stage_options
        def name(src: ..., out: common.Out, *, opts: common.StageOptions) -> None:
            p = opts.resolve(stage.Params, sets)
    """
    sig = inspect.signature(func, eval_str=True)
    params = list(sig.parameters.values())
    if not params or params[-1].name != "opts" or params[-1].kind is not inspect.Parameter.KEYWORD_ONLY:
        raise TypeError(f"{func.__qualname__}: @stage_options needs a last, keyword-only parameter `opts`")
    names = [name for name, _, _ in _OPTIONS]
    if clash := set(names) & {p.name for p in params}:
        raise TypeError(f"{func.__qualname__}: parameters {sorted(clash)} are @stage_options' own")
    added = [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=default, annotation=ann)
             for name, ann, default in _OPTIONS]

    @functools.wraps(func)
    def wrapper(**kwargs: Any) -> Any:
        values = {name: kwargs.pop(name) for name in names}
        opts = StageOptions(params_file=values["params_file"], sets=tuple(values["set_"] or ()),
                            print_params=values["print_params"], seed=values["seed"], device=values["device"],
                            verbose=values["verbose"], quiet=values["quiet"])
        return func(**kwargs, opts=opts)

    # typer reads inspect.signature(), which stops at __signature__ instead of following __wrapped__ to func;
    # the annotations are the evaluated ones (typer does not evaluate a __signature__'s strings)
    signature = sig.replace(parameters=[*params[:-1], *added])
    wrapper.__signature__ = signature  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in signature.parameters.values()}
    return wrapper
