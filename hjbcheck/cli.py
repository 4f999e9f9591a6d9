"""`hjbcheck train | audit | groundtruth | ...`: the command line.

Each subcommand lives in its own module of hjbcheck.commands, which provides
`add_arguments(parser)` and `run(args) -> int`. Only the module of the subcommand given is
imported, so that `hjbcheck --help` and `hjbcheck groundtruth --help` never load torch. Bad
input (a UserError or ProblemError raised anywhere below) is reported in one line on stderr with
exit status 2 and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from analytic.problem import ProblemError

__all__ = ["COMMANDS", "build_parser", "main"]

# subcommand -> (module, one-line help)
COMMANDS = {
    "train": ("hjbcheck.commands.train", "train VIP (or an ablation or baseline) on a task and save run.pt"),
    "groundtruth": ("hjbcheck.commands.groundtruth", "write ground truth (value, gradient, control) for states of a task"),
    "audit": ("hjbcheck.commands.audit", "audit a run against ground truth: audit.json, report.md, figures"),
    "study": ("hjbcheck.commands.study", "train and audit every run of a study file; results per variant"),
    "figures": ("hjbcheck.commands.figures", "draw the figures of runs, audits and studies (PNG, PDF)"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints the usage too)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


class _Version(argparse.Action):
    """--version: the package version and the source's git commit (computed only when asked)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from hjbcheck.support import provenance

        sys.stdout.write(f"hjbcheck {provenance.version()} ({provenance.source_commit()})\n")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that subcommand's options are added (and its module
    imported), otherwise every subcommand's."""
    parser = _Parser(prog="hjbcheck", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=_Version,
                        help="print the version and the git commit of the source, then exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if command is None or command == name:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # The top level has no option that takes a value: the first word that is not an option is
    # the subcommand.
    command = next((a for a in argv if not a.startswith("-")), "")
    parser = build_parser(command if command in COMMANDS else "")
    args = parser.parse_args(argv)
    args._argv = argv  # the command line as given, for the resume hint of an interrupted train
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except ProblemError as exc:
        sys.stderr.write(f"hjbcheck {args.command}: error: {exc}\n")
        return 2
    except MemoryError:  # sizes a machine cannot hold; files are written atomically, at the end
        sys.stderr.write(f"hjbcheck {args.command}: error: out of memory: the sizes asked for "
                         "(states, grid resolution, steps per dt) exceed this machine; ask for "
                         "fewer\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"hjbcheck {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
