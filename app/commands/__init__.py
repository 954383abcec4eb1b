"""One module per CLI subcommand.

Each module defines ``register(subparsers) -> None``, which adds its parser and sets
``func=run`` via ``parser.set_defaults``; ``run(args) -> int`` returns the exit code.
User mistakes are raised as :class:`rainfall_core.errors.RainfallError`; `app.cli` prints them
as one line and exits non-zero.
"""

# Order shown in `rainfall --help`.
COMMANDS = ("simulate", "inspect", "features", "train", "tune", "evaluate", "predict", "experiment", "serve", "demo")
