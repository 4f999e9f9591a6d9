"""Paper Figure "Value gradient comparison" (appendix "Value Gradient Comparison").

Three 3-D surfaces of grad_x V along one trajectory of the coupled oscillator: (a) the ground
truth, (b) VIP w/ VGI, (c) VIP w/o VGI. The surface height is the gradient component dV/dx_i,
over the decision step k of the trajectory (one axis) and the component index i (x1, v1, x2,
v2; the other axis). As in the paper, all three are evaluated on the same trajectory: an
episode from one initial state of the task's initial distribution (`--seed`), under the
optimal control held over each decision interval, dt drawn from the task's dt range. With
`--ground-truth lqr` (the default) that is u* = -Kx and every state of it must have LQR as its
ground truth (input bound inactive along its optimal trajectory); `auto` takes u* and grad V*
from trajectory optimisation where the bound is active. The titles give each critic's largest
absolute error against the ground truth (the paper reports < 0.02 with VGI and frequently
> 0.08 without). The drawing is hjbcheck.figures.run' (as in `hjbcheck figures`).

    python paper_figs/fig_gradient_surface.py --vip runs/vip.pt --novgi runs/novgi.pt \\
        --out figs/gradient_surface.png
"""

from __future__ import annotations

import argparse
import sys

from _common import colours, load_runs, parse_args, run_main, save

from hjbcheck.figures import run as run_figures


def build(paths: dict, seed: int = 0, steps: int | None = None, ground_truth="lqr",
          device="cpu"):
    """The trajectory, the ground truth and the critics' gradients on it; return the figure."""
    runs = load_runs(paths, device)
    data = run_figures.surface_data(runs, seed, steps, ground_truth)
    for label, err in data.max_abs_error.items():
        print(f"{label}: max |grad V - grad V*| = {err:.4g} over {len(data.states)} steps x "
              f"{data.truth.shape[1]} components")
    return run_figures.gradient_surface_figure(data, colours(runs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vip", required=True, help="run file of VIP with VGI (--algo vip)")
    p.add_argument("--novgi", required=True, help="run file of VIP without VGI (--algo vip-novgi)")
    p.add_argument("--out", required=True, help="PNG to write (and the PDF beside it)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial state and dt draws (0)")
    p.add_argument("--steps", type=int, help="decision steps (default: the task's episode length)")
    p.add_argument("--ground-truth", choices=("lqr", "auto"), default="lqr",
                   help="lqr: u* = -Kx, refused where the bound is active (default); auto: "
                        "trajectory optimisation there")
    p.add_argument("--device", default="cpu", help="torch device of the critics (cpu)")
    args = parse_args(p, argv)
    save(build({"VIP w/ VGI": args.vip, "VIP w/o VGI": args.novgi}, args.seed, args.steps,
               args.ground_truth, args.device), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
