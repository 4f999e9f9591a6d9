"""`hjbcheck audit RUN.pt`: audit a run against ground truth; audit.json, report.md, figures.

Exit status: 0 done; 1 done, but --strict and a threshold failed; 2 bad input (missing,
truncated, foreign or unsafe run file, unknown task, bad option values), one line on stderr and
nothing written.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

from hjbcheck.audit.core import DEFAULT_DT_GRID, audit_critic
from hjbcheck.audit.environment.writer import (
    DEFAULT_DT,
    DEFAULT_GRADIENT_REPEATS,
    DEFAULT_REPEATS,
    DEFAULT_STATES,
    FD_MAX_COORDINATES,
    GRADIENT_CHOICES,
    check_settings,
)
from hjbcheck.audit.result import default_out_dir
from hjbcheck.audit.sections import ComparedRun, RunSource
from hjbcheck.audit.verdict import DEFAULT_THRESHOLDS, parse_thresholds
from hjbcheck.groundtruth import TRAJOPT_OPTIONS, check_options
from hjbcheck.support import threads
from hjbcheck.support.config import parse_device
from hjbcheck.support.errors import UserError
from hjbcheck.support.files import check_writable

__all__ = ["add_arguments", "run"]

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="the run file (run.pt) to audit")
    p.add_argument("--out", default=None,
                   help="output directory (default: <run dir>/<run stem>-audit)")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when a threshold check fails")
    p.add_argument("--compare", nargs="+", default=[], metavar="OTHER.pt",
                   help="other runs of the same task: their policies join the dt sweep and "
                        "their critics are audited on the same states")
    p.add_argument("--states", type=int, default=512,
                   help="states per distribution (trajectory, box); default 512")
    p.add_argument("--seed", type=int, default=0, help="seed of the audit's draws (default 0)")
    p.add_argument("--dt-grid", default=",".join(f"{d:g}" for d in DEFAULT_DT_GRID),
                   help="comma-separated dt values of the contraction table and dt sweep")
    p.add_argument("--slice", default=None, metavar="I,J",
                   help="the two state coordinates of the maps (default: the first two "
                        "positions, velocities at 0)")
    p.add_argument("--slice-resolution", type=int, default=31,
                   help="grid points per axis of the maps (default 31)")
    p.add_argument("--threshold", action="append", default=[], metavar="KEY=VALUE",
                   help="set a check's threshold (repeatable); defaults: "
                        + ", ".join(f"{k}={v:g}" for k, v in DEFAULT_THRESHOLDS.items()))
    p.add_argument("--cache-dir", default=None,
                   help="ground-truth cache directory (default $HJBCHECK_CACHE or "
                        "~/.cache/hjbcheck)")
    p.add_argument("--no-cache", action="store_true",
                   help="neither read nor write the ground-truth cache")
    p.add_argument("--device", default="cpu", help="torch device of the networks (default cpu)")
    threads.add_argument(p)
    p.add_argument("--mc-states", type=int, default=DEFAULT_STATES, metavar="N",
                   help="environment tasks (no analytic truth): states of the Monte-Carlo audit "
                        "(default %(default)s)")
    p.add_argument("--mc-dt", type=float, default=DEFAULT_DT, metavar="DT",
                   help="environment tasks: fixed decision interval of the continuous-time "
                        "reference's rollouts, checked at 2 DT (default %(default)s)")
    p.add_argument("--mc-repeats", default=DEFAULT_REPEATS, metavar="N|auto",
                   help="environment tasks: Monte-Carlo rollouts per state under the task's "
                        "law for the value; auto: until its stated uncertainty is at most 2%% "
                        "(default %(default)s)")
    p.add_argument("--gradient-repeats", default=DEFAULT_GRADIENT_REPEATS, metavar="N|auto",
                   help="environment tasks: rollouts per state of the gradient references "
                        "(finite differences and pathwise), >= 2; auto: doubled where needed "
                        "until each one's stated uncertainty is at most 10%% of ||grad V|| "
                        "(at most 256 per state; docs/reliability.md says the cost) "
                        "(default %(default)s)")
    p.add_argument("--model-dts", default=None, metavar="DT,...",
                   help="environment tasks: comma-separated dt of the learned-model accuracy "
                        "and VGI contraction sections (default: dt_min/2, dt_min, middle, "
                        "dt_max, 1.5 and 2 dt_max of the task's range)")
    p.add_argument("--sweep-dt", default=None, metavar="DT,...",
                   help="environment tasks: comma-separated fixed dt of the return sweep "
                        "(default as --model-dts)")
    p.add_argument("--gradient", choices=GRADIENT_CHOICES, default="auto",
                   help="environment tasks: the gradient references; finite-differences costs "
                        "6 n rollouts per state, pathwise one per state and repeat (auto: both "
                        f"up to {FD_MAX_COORDINATES} state coordinates, pathwise alone above; "
                        "default %(default)s)")
    p.add_argument("--gt-set", action="append", default=[], metavar="KEY=VALUE", dest="gt_set",
                   help="a trajectory-optimisation ground-truth option (repeatable), e.g. "
                        "--gt-set horizon=20 --gt-set intervals=80; keys: "
                        + ", ".join(TRAJOPT_OPTIONS))


def _floats(text: str, option: str) -> list:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{option} {text!r}: expected comma-separated numbers") from None
    if not values:
        raise UserError(f"{option} {text!r}: expected at least one number")
    return values


def _slice(text):
    if text is None:
        return None
    try:
        dims = [int(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"--slice {text!r}: expected two coordinates I,J") from None
    if len(dims) != 2:
        raise UserError(f"--slice {text!r}: expected two coordinates I,J")
    return dims



def _gt_options(items) -> dict:
    """--gt-set KEY=VALUE items to checked ground-truth options (values read as JSON)."""
    options = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"--gt-set {item!r}: expected KEY=VALUE, e.g. --gt-set horizon=20")
        if key in options:
            raise UserError(f"--gt-set {key} is given twice")
        try:
            options[key] = json.loads(text)
        except json.JSONDecodeError:
            options[key] = text
    return check_options(options)


def _policy_and_models(run):
    return run.algo.policy, run.algo.models


def _monte_carlo(args, run, out_dir: Path, model_dts, sweep_dts) -> int:
    """An environment task: its Monte-Carlo audit (hjbcheck.audit.environment.write_audit)."""
    from hjbcheck.audit.environment import report, write_audit

    audit = write_audit(run, out_dir, states=args.mc_states, dt=args.mc_dt,
                        repeats=args.mc_repeats, gradient_repeats=args.gradient_repeats,
                        seed=args.seed, model_dts=model_dts,
                        sweep_dts=sweep_dts, gradient=args.gradient, source=args.run,
                        progress=True)
    print(report.summary_table(audit))
    print(f"wrote {out_dir / 'audit.json'}, {out_dir / 'report.md'} and {len(report.FIGURES)} "
          "figures")
    return 0


def run(args) -> int:
    # Every option is checked and every file loaded before anything is computed or written.
    from hjbcheck.training.runfile import load_run

    threads.set_threads(args.threads)
    if args.seed < 0:  # numpy's generators take non-negative seeds only
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    dt_grid = _floats(args.dt_grid, "--dt-grid")
    slice_dims = _slice(args.slice)
    thresholds = parse_thresholds(args.threshold)
    gt_options = _gt_options(args.gt_set)
    device = parse_device(args.device)
    out_dir = check_writable(args.out or default_out_dir(args.run), kind="dir")
    check_settings(args.mc_states, args.mc_dt, args.mc_repeats, args.gradient_repeats)
    model_dts = None if args.model_dts is None else _floats(args.model_dts, "--model-dts")
    sweep_dts = None if args.sweep_dt is None else _floats(args.sweep_dt, "--sweep-dt")
    main = load_run(args.run, device=device)
    if not main.task.capabilities.analytic_dynamics:
        if args.compare or args.strict or args.threshold:
            raise UserError(f"{args.run}: task {main.task.name!r} has no analytic ground truth; "
                            "its Monte-Carlo audit takes no --compare, --strict or --threshold")
        return _monte_carlo(args, main, out_dir, model_dts, sweep_dts)
    if args.model_dts is not None or args.sweep_dt is not None or args.gradient != "auto":
        raise UserError(f"--model-dts, --sweep-dt and --gradient apply to environment tasks; "
                        f"{main.task.name!r} has analytic ground truth (use --dt-grid)")
    others = {}
    for path in args.compare:
        other = load_run(path, device=device)
        if other.task.params() != main.task.params():
            raise UserError(f"{path}: a run of another task (or other task parameters) than "
                            f"{args.run}; --compare needs runs of the same task")
        label = f"{other.algo_name} ({Path(path).name})"
        if label in others:
            label = f"{other.algo_name} ({path})"
        others[label] = (path, other)
    policy, models = _policy_and_models(main)
    audit = functools.partial(
        audit_critic, states=args.states, seed=args.seed, thresholds=thresholds,
        dt_grid=dt_grid, slice_dims=slice_dims, slice_resolution=args.slice_resolution,
        cache_dir=args.cache_dir, cache=not args.no_cache, device=str(device),
        ground_truth_options=gt_options)
    result = audit(main.critic, main.task, policy, models, source=RunSource.of(args.run, main),
                   compare={label: _policy_and_models(o)[0] for label, (_, o) in others.items()})
    # Each compared run's own critic, policy and models on the same states and ground truth
    # (the cache entry the first audit wrote), under the same thresholds.
    compared = {}
    for label, (path, other) in others.items():
        o_policy, o_models = _policy_and_models(other)
        o_result = audit(other.critic, main.task, o_policy, o_models, timings=False,
                         source=RunSource.of(path, other))
        compared[label] = ComparedRun.of(o_result.audit)
    if compared:
        result.audit.compared = compared
    written = result.write(out_dir)
    print(result.summary_table())
    print(f"\nwrote {written['audit']}, {written['report']} and "
          f"{len(written) - 2} figures in {out_dir}")
    if args.strict and not result.passed:
        sys.stderr.write("hjbcheck audit: --strict: failed " + ", ".join(result.failed_checks)
                         + "\n")
        return 1
    return 0
