"""`python -m binpick_cli` runs the `binpick` command."""

from binpick_cli.cli import main

main()
