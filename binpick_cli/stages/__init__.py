"""One module per stage: a frozen Params dataclass, a pure compute() in memory, a file-level run()."""
