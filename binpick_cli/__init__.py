"""binpick: a command-line tool chain for industrial random bin-picking."""

__version__ = "0.1.0"
