"""What the paper's figure scripts share: loading the runs their options name, main().

The figures are hjbcheck.figures.run' (the per-run figures of `hjbcheck figures`); each
script names its runs by method (--vip, --novgi, --maddpg) and checks that every file is a run
of that method, of one task. Figures are written atomically as PNG (the --out path) and PDF
beside it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from analytic.problem import ProblemError
from hjbcheck.audit.sections import read_audit
from hjbcheck.figures import inputs as figure_inputs
from hjbcheck.figures import run as run_figures
from hjbcheck.support import plotting
from hjbcheck.support.errors import UserError
from hjbcheck.support.files import check_writable, write_bytes
from hjbcheck.training.runfile import load_run


def load_runs(paths: dict, device="cpu") -> dict:
    """{label: Run} for {label: path}: each a run of the algorithm its label names, one task."""
    runs = {label: load_run(path, device) for label, path in paths.items()}
    for label, run in runs.items():
        figure_inputs.check_label(label, run.algo_name, paths[label])
    run_figures.check_same_task({label: run.task.params() for label, run in runs.items()},
                                  paths)
    return runs


def load_audits(paths: dict) -> dict:
    """{label: Audit} read from {label: audit.json path}, of one task."""
    audits = {label: read_audit(path) for label, path in paths.items()}
    run_figures.audits_of_one_task(audits, paths)
    return audits


def check_audit_labels(audits: dict, paths: dict) -> None:
    """UserError unless each audit ({label: Audit}) audits a run of the algorithm its label
    names (where its critic's source names one)."""
    for label, audit in audits.items():
        figure_inputs.check_label(label, figure_inputs.audit_algorithm(audit), paths[label])


def colours(runs: dict) -> dict:
    """The figures' colour per label ({label: Run or Audit}), by the runs' algorithms."""
    return plotting.method_colours({label: figure_inputs.claimed_algorithm(label)
                                   for label in runs})


def save(fig, out) -> None:
    """The figure as PNG at `out` and as PDF beside it, each atomically."""
    data = plotting.render(fig)
    write_bytes(out, data["png"])
    write_bytes(Path(out).with_suffix(".pdf"), data["pdf"])
    print(f"wrote {out} and {Path(out).with_suffix('.pdf')}")


def parse_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """The script's arguments, with --out checked before anything is loaded or computed (one
    line and exit status 2 through run_main when it cannot be written)."""
    args = parser.parse_args(argv)
    check_writable(args.out)
    if Path(args.out).suffix.lower() != ".png":
        raise UserError(f"--out {args.out}: give a .png path (the PDF is written beside it)")
    return args


def run_main(main, argv=None) -> int:
    """main(argv) with bad input reported in one line on stderr and exit status 2."""
    try:
        return int(main(argv) or 0)
    except ProblemError as exc:  # UserError included
        sys.stderr.write(f"error: {exc}\n")
        return 2
