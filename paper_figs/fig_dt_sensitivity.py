"""Paper Figures "CT-MARL and DT-MARL performance under different time intervals" and
"Average Return under Different dt in Coupled Oscillator".

Mean discounted return of the VIP policy and of the MADDPG baseline against the decision
interval dt (every rollout holds each action for one fixed dt), beside the optimal return
V*(x0) (LQR, the continuous-time optimum), the LQR law clip(-Kx) under the same hold (what
sampling alone costs an optimal feedback) and, as points with bars over the task's dt range,
the returns under the task's random dt.

Each of --vip and --maddpg is a run file, whose policy is rolled out here from the task's
initial states (hjbcheck.figures.run.dt_sweep_from_runs, over the audit's horizon), or the
audit.json that `hjbcheck audit` wrote for it, whose dt_sweep section is plotted as it is.
Give both as run files or both as audit.json files (the two computations use different
initial states). Each file must be a run (or the audit of a run) of the method its option
names.

    python paper_figs/fig_dt_sensitivity.py --vip runs/vip.pt --maddpg runs/maddpg.pt \\
        --out figs/dt_sensitivity.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from _common import check_audit_labels, colours, load_audits, load_runs, parse_args, run_main, save

from hjbcheck.audit import figures as audit_figures
from hjbcheck.figures import run as run_figures
from hjbcheck.support.errors import UserError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vip", required=True, help="VIP run file (--algo vip) or its audit.json")
    p.add_argument("--maddpg", required=True, help="MADDPG run file (--algo maddpg) or its audit.json")
    p.add_argument("--out", required=True, help="PNG to write (and the PDF beside it)")
    p.add_argument("--dt", type=float, nargs="+", default=list(run_figures.DT_GRID),
                   help=f"dt grid for run files (default "
                        f"{' '.join(map(str, run_figures.DT_GRID))})")
    p.add_argument("--states", type=int, default=256, help="initial states for run files (256)")
    p.add_argument("--seed", type=int, default=0, help="seed of initial states and dt draws (0)")
    p.add_argument("--device", default="cpu", help="torch device of the policies (cpu)")
    args = parse_args(p, argv)
    paths = {"VIP": args.vip, "MADDPG": args.maddpg}
    kinds = {Path(path).suffix == ".json" for path in paths.values()}
    if len(kinds) != 1:
        raise UserError("give --vip and --maddpg both as run files or both as audit.json files")
    if kinds == {True}:
        loaded = load_audits(paths)
        sweep = run_figures.dt_sweep_from_audits(loaded, paths)
        check_audit_labels(loaded, paths)
    else:
        loaded = load_runs(paths, args.device)
        sweep = run_figures.dt_sweep_from_runs(loaded, args.dt, args.states, args.seed)
        for label, returns in sweep.returns.items():
            print(f"{label}: mean return " + ", ".join(
                f"dt {dt:g}: {r:.4g}" for dt, r in zip(sweep.dt_grid, returns)))
    fig = audit_figures.dt_sweep_figure(sweep.dt_grid, sweep.returns, sweep.optimal, sweep.random_dt,
                                  sweep.dt_range, sweep.reference, colours=colours(loaded))
    save(fig, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
