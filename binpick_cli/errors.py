"""Typed errors of binpick; the CLI maps them to exit codes in one place (cli/app.py).

InputError (exit 2): bad usage, bad parameters, or an input file that fails validation. The message
names the file, the field and what was expected, on one line.
StageError (exit 1): valid input, but the stage cannot proceed (a simulation that never settles...).
"""

from __future__ import annotations

from pathlib import Path


class BinpickError(Exception):
    exit_code = 1


class StageError(BinpickError):
    exit_code = 1


class InputError(BinpickError):
    exit_code = 2

    def __init__(self, message: str, *, file: str | Path | None = None, field: str | None = None):
        self.file = str(file) if file is not None else None
        self.field = field
        self.detail = message
        where = ""
        if self.file and self.field:
            where = f"{self.file}: {self.field}: "
        elif self.file:
            where = f"{self.file}: "
        elif self.field:
            where = f"{self.field}: "
        super().__init__(f"{where}{message}")
