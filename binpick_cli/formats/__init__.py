"""File formats of binpick artifacts: one module per artifact (load / save / validate).

FORMATS.md beside this file is the written specification.
"""
