"""The subcommands: each module parses its arguments and calls library functions, nothing else.

Each provides `add_arguments(parser)` and `run(args) -> int` (hjbcheck.cli dispatches to them).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

__all__ = ["command_line"]


def command_line(argv) -> str:
    """`argv` as a command to type again: the program as this one was started (`hjbcheck`, its
    path, or `python -m hjbcheck.cli`), then the arguments, quoted for a shell."""
    prog = Path(sys.argv[0])
    if prog.name == "cli.py" and prog.parent.name == "hjbcheck":  # python -m hjbcheck.cli
        program = [sys.executable, "-m", "hjbcheck.cli"]
    else:
        program = [sys.argv[0] if prog.name == "hjbcheck" else "hjbcheck"]
    return shlex.join(program + list(argv))
