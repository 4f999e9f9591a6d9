"""Paper Figure "V and grad_x V contour using VIP w/ VGI and w/o VGI in d1-d2 frame".

Two rows of three contour panels over the d1-d2 frame, the plane of the two agents' positions
(d1 = x1, d2 = x2, the velocities 0, over the task's state box):

    row 1   V:          ground truth   VIP w/ VGI   VIP w/o VGI
    row 2   |grad_x V|: ground truth   VIP w/ VGI   VIP w/o VGI

The gradient panels show the Euclidean norm of the whole gradient, |grad_x V| over all four
state coordinates (the paper's panels are scalar maps of grad_x V; the norm is the one scalar
that counts every component). Each row has one colour scale, so the critics' scales compare on
sight. LQR is the ground truth only where the input bound stays inactive along the optimal
trajectory (analytic.lqr.bound_validity): with `--ground-truth lqr` (the default) the rest of
the ground-truth panels is blank; `--ground-truth auto` fills it by CasADi trajectory
optimisation (hjbcheck.groundtruth.compute; `--processes` spreads it over workers). The
relative L2 errors in the titles are over the points with a valid ground truth. The drawing is
hjbcheck.figures.run' (`hjbcheck figures` draws it too, with the difference panels).

    python paper_figs/fig_value_contours.py --vip runs/vip.pt --novgi runs/novgi.pt \\
        --out figs/value_contours.png
"""

from __future__ import annotations

import argparse
import sys

from _common import colours, load_runs, parse_args, run_main, save

from hjbcheck.figures import run as run_figures


def build(paths: dict, resolution: int, dims=None, ground_truth="lqr", processes=1,
          device="cpu"):
    """Evaluate the ground truth and the runs' critics on the slice; return the figure."""
    runs = load_runs(paths, device)
    data = run_figures.contour_data(runs, resolution, dims, ground_truth, processes)
    for label, e in data.errors.items():
        print(f"{label}: V rel. L2 error {e['value_rel_l2']:.3g}, grad rel. L2 error "
              f"{e['gradient_rel_l2']:.3g} over {data.valid_count} valid slice states")
    return run_figures.value_contours_figure(data, colours(runs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vip", required=True, help="run file of VIP with VGI (--algo vip)")
    p.add_argument("--novgi", required=True, help="run file of VIP without VGI (--algo vip-novgi)")
    p.add_argument("--out", required=True, help="PNG to write (and the PDF beside it)")
    p.add_argument("--resolution", type=int, default=61, help="grid points per axis (61)")
    p.add_argument("--dims", type=int, nargs=2, metavar=("D1", "D2"),
                   help="state coordinates of the frame (default: the first two positions)")
    p.add_argument("--ground-truth", choices=("lqr", "auto"), default="lqr",
                   help="lqr: blank where the input bound is active (default); auto: "
                        "trajectory optimisation there")
    p.add_argument("--processes", type=int, default=1,
                   help="worker processes of the trajectory optimisation (1)")
    p.add_argument("--device", default="cpu", help="torch device of the critics (cpu)")
    args = parse_args(p, argv)
    save(build({"VIP w/ VGI": args.vip, "VIP w/o VGI": args.novgi}, args.resolution,
               args.dims, args.ground_truth, args.processes, args.device), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
