"""The `binpick` command: one thin typer module per subcommand. Only this package imports typer and rich."""

from binpick_cli.cli.app import app, main

__all__ = ["app", "main"]
