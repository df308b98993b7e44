"""One module per ``rowpilot`` subcommand: ``add_parser(sub)`` and ``run(args)``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any


def load_machine_or_report(path: str | Path) -> Any:
    """The machine file, or None after printing every problem to stderr."""
    from pipeline.config.loader import ConfigError
    from pipeline.config.machine import load_machine

    try:
        return load_machine(Path(path))
    except ConfigError as exc:
        for p in exc.problems:
            print(p, file=sys.stderr)
        return None
