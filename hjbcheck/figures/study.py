"""The per-study figures of `hjbcheck figures STUDY_DIR`: variants over seeds.

From a study directory of `hjbcheck study` (results.json, each finished run's audit.json and
run file):

- metrics: per variant, mean ± std over the seeds of each metric some run of the study has
  (`PANELS`: the analytic audit's value, gradient and policy relative L2 errors and return
  gap; an environment task's Monte-Carlo value error and finite-difference gradient error,
  each seed's with its audit's uncertainty as an error bar, the gradient cosine and the
  evaluation return), every seed's value as a point;
- paired: per variant, the difference to the baseline variant on the same seed (mean ± std,
  every seed's difference as a point), 0 marked;
- dt sweep: per variant, mean ± std over the seeds of the mean discounted return at each fixed
  dt of the audits' sweep, beside the optimum and with the return gap per dt (analytic audit),
  or beside the return under the task's random dt (Monte-Carlo audit);
- learning curves: per variant, the training return against environment steps, mean ± std
  over the seeds and each seed's curve.

The means and spreads are those of hjbcheck.study.aggregate (the numbers of results.md), with
the baseline the study's first variant or the one asked for. The training return and the
return from the audit's own states (mc_return) get no metrics panel: the first is at each
method's training dt and exploring, the second over states that differ from run to run, so
neither compares variants (the learning curves show the first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hjbcheck.audit.sections import AUDITED, DtSweepSection, SweepCurve
from hjbcheck.figures.run import check_numbers
from hjbcheck.support import plotting
from hjbcheck.support.errors import UserError

__all__ = ["PANELS", "StudyData", "Sweep", "dt_sweep_figure", "learning_curves",
           "learning_curves_figure", "metrics_figure", "paired_figure", "run_file",
           "study_data"]

# metric -> (axis label, how it is measured or None, the metric of its uncertainty or None):
# the metrics the figures can show, in this order; a study's figures show those some run of it
# has.
PANELS = {
    "value_rel_l2": ("value error ‖V − V*‖ / ‖V*‖", None, None),
    "gradient_rel_l2": ("gradient error ‖∇V − ∇V*‖ / ‖∇V*‖", None, None),
    "policy_rel_l2": ("policy error ‖u − u*‖ / ‖u*‖", None, None),
    "return_gap": ("return gap (V*(x0) − J) / |V*(x0)|", None, None),
    "mc_value_rel_err": ("value error ‖V − V_MC‖ / ‖V_MC‖", "Monte Carlo",
                         "mc_value_uncertainty"),
    "fd_gradient_rel_err": ("gradient error ‖∇V − ∇V_FD‖ / ‖∇V_FD‖", "finite differences",
                            "fd_gradient_uncertainty"),
    "fd_gradient_cosine": ("gradient cosine cos(∇V, ∇V_FD)", "mean over the audit's states",
                           None),
    "eval_return": ("evaluation return (discounted)",
                    "deterministic policy, the task's episodes", None),
}
# Signed or not an error: linear axes, whatever the values.
_LINEAR = ("fd_gradient_cosine", "eval_return")
# The training curves' return and its x axis (hjbcheck.training.loop.Trainer.log_row).
RETURN, STEPS = "return_discounted", "transitions"


@dataclass
class Sweep:
    """One audit's dt sweep: the mean discounted return per fixed dt, with the return gap and
    optimum (analytic audit) or the return under the task's random dt (Monte-Carlo audit)."""

    dt_grid: list
    mean_return: list
    return_gap: list | None = None
    optimal: float | None = None
    random_dt: float | None = None
    dt_range: tuple | None = None
    lqr_gap: list | None = None
    """The optimal (LQR) law's return gap under the same hold (linear-quadratic tasks)."""


@dataclass
class StudyData:
    """What the study figures draw.

    Attributes
    ----------
    name, task : str
    variants : list of str
        In the study's order.
    baseline : str
    metrics : list of str
        The metrics of PANELS some finished run has.
    per_seed : dict
        {variant: {seed: {metric: value}}} of the finished runs (the metrics and their
        uncertainties).
    per_variant, paired : dict
        hjbcheck.study.aggregate's {variant: {metric: {n, mean, std, min, max}}}, the paired
        differences against `baseline`.
    sweeps : dict
        {variant: {seed: Sweep}} of the finished runs whose audit swept dt.
    curves : dict
        {variant: {seed: (environment steps, training return)}} of the finished runs with a
        run file or run.csv.
    training_dt : dict
        {variant: the fixed dt it trains at, None (the task's dt law) or "unknown" (read from
        run.csv)}.
    episodes : int or None
        Episodes of the evaluation return (the study's Monte-Carlo audit setting).
    """

    name: str
    task: str
    variants: list
    baseline: str
    metrics: list
    per_seed: dict
    per_variant: dict
    paired: dict
    sweeps: dict
    curves: dict
    training_dt: dict
    episodes: int | None = None


def _sweep(audit, where) -> Sweep | None:
    """The Sweep of an analytic Audit or a Monte-Carlo audit.json dict (None: none swept)."""
    if isinstance(audit, dict):
        section = audit.get("dt_sweep")
        if not isinstance(section, dict) or "mean_return" not in section:
            return None
        try:
            random = section.get("random_dt") or {}
            sweep = Sweep(dt_grid=list(section["dt_grid"]), mean_return=section["mean_return"],
                          random_dt=random.get("mean_return"),
                          dt_range=tuple(random["dt_range"]) if "dt_range" in random else None)
        except (AttributeError, KeyError, TypeError) as exc:
            raise UserError(f"{where}: malformed dt_sweep ({type(exc).__name__}: {exc})") \
                from None
        check_numbers([sweep.random_dt, *(sweep.dt_range or ())], where, "random_dt")
    else:
        section = audit.dt_sweep
        if not isinstance(section, DtSweepSection) or section.mean_return is None:
            return None
        curve = section.policies[AUDITED]
        law = section.lqr_law
        sweep = Sweep(dt_grid=list(section.dt_grid), mean_return=curve.mean_return,
                      return_gap=curve.return_gap, optimal=section.mean_optimal_return,
                      lqr_gap=law.return_gap if isinstance(law, SweepCurve) else None)
        check_numbers([sweep.optimal], where, "mean_optimal_return")
    grid = check_numbers(sweep.dt_grid, where, "dt_grid", none=False)
    for what, values in (("mean_return", sweep.mean_return), ("return_gap", sweep.return_gap),
                         ("lqr_law.return_gap", sweep.lqr_gap)):
        if values is not None and len(check_numbers(values, where, what)) != len(grid):
            raise UserError(f"{where}: malformed dt_sweep ({what} is not as long as the dt "
                            "grid)")
    return sweep


def _run_curves(path) -> tuple[tuple[np.ndarray, np.ndarray], float | str | None] | None:
    """((environment steps, training return), the fixed training dt, None for the task's dt
    law) of a run file; from the run.csv beside it where the run file is gone (the dt then
    "unknown"); None where neither is there."""
    import csv

    from hjbcheck.training.curves import curves_path
    from hjbcheck.training.runfile import read_run_file

    dt: float | str | None = "unknown"
    try:
        if path.is_file():
            data = read_run_file(path)
            curves = data["curves"]
            algo = data["config"].get("algo") or {}
            dt = None if algo.get("train_dt") is None else float(algo["train_dt"])
        elif curves_path(path).is_file():
            path = curves_path(path)
            with open(path, encoding="utf-8", newline="") as fh:
                rows = list(csv.DictReader(fh))
            curves = {k: [float(r[k]) for r in rows] for k in (STEPS, RETURN)}
        else:
            return None
        x = np.asarray(curves[STEPS], dtype=float)
        y = np.asarray(curves[RETURN], dtype=float)
    except (AttributeError, KeyError, OSError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: malformed curves ({type(exc).__name__}: {exc})") from None
    if x.shape != y.shape or x.ndim != 1 or not len(x) or not np.all(np.isfinite(x)):
        raise UserError(f"{path}: malformed curves (steps and return of different lengths or "
                        "steps not finite)")
    return (x, y), dt


def run_file(study, variant: str, seed: int):
    """A study run's run file, by the study's layout (beside its audit directory)."""
    return study.audit_path(variant, seed).parent.parent / "run.pt"


def study_data(study, baseline: str | None = None) -> StudyData:
    """StudyData of a figure_inputs.StudyInput; UserError for an unknown baseline."""
    from hjbcheck.study import aggregate

    variants = list(study.algos)
    baseline = variants[0] if baseline is None else baseline
    if baseline not in variants:
        raise UserError(f"--baseline {baseline!r}: not a variant of study {study.name} "
                        f"({', '.join(variants)})")
    records = study.results["runs"]
    wanted = list(PANELS) + [u for _, _, u in PANELS.values() if u]
    per_seed: dict = {v: {} for v in variants}
    try:
        for r in records:
            if r["status"] == "ok":
                metrics = {m: r["metrics"].get(m) for m in wanted}
                check_numbers(list(metrics.values()), study.path / "results.json", "a metric")
                per_seed[r["variant"]][int(r["seed"])] = metrics
        agg = aggregate(records, [baseline] + [v for v in variants if v != baseline])
        episodes = study.results["study"].get("audit", {}).get("episodes")
    except (AttributeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise UserError(f"{study.path / 'results.json'}: malformed runs "
                        f"({type(exc).__name__}: {exc})") from None
    shown = [m for m in PANELS
             if any(s.get(m) is not None for runs in per_seed.values() for s in runs.values())]
    sweeps: dict = {v: {} for v in variants}
    curves: dict = {v: {} for v in variants}
    dts: dict = {v: {} for v in variants}
    training_dt: dict = {}
    for (variant, seed), audit in study.audits.items():
        sweep = _sweep(audit, study.audit_path(variant, seed))
        if sweep is not None:
            sweeps[variant][seed] = sweep
        logged = _run_curves(run_file(study, variant, seed))
        if logged is not None:
            curves[variant][seed], dts[variant][seed] = logged
    for v in variants:
        known = {dt for dt in dts[v].values() if dt != "unknown"}
        if len(known) > 1:
            raise UserError(f"study {study.name}, variant {v}: its runs trained at different "
                            f"fixed dt ({', '.join(map(str, known))})")
        training_dt[v] = known.pop() if known else "unknown" if dts[v] else None
    return StudyData(name=study.name, task=study.task, variants=variants, baseline=baseline,
                     metrics=shown, per_seed=per_seed, per_variant=agg["per_variant"],
                     paired=agg["paired"], sweeps=sweeps, curves=curves,
                     training_dt=training_dt,
                     episodes=episodes if isinstance(episodes, int) else None)


def _values(values) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


def _spread_panel(ax, labels, stats: dict, points: dict, colours: dict, ylabel: str,
                  errors: dict | None = None) -> None:
    """Mean ± std per label (error bars) with each seed's value as a point beside them (with
    its own uncertainty, errors {label: [float or None]}, as a bar where given)."""
    for k, label in enumerate(labels):
        s = stats[label]
        colour = colours[label]
        ys = _values(points[label])
        xs = k + 0.18 + np.linspace(-0.06, 0.06, len(ys)) if len(ys) > 1 else np.full(1, k + 0.18)
        if len(ys):
            yerr = None if errors is None else np.nan_to_num(_values(errors[label]))
            ax.errorbar(xs[: len(ys)], ys, yerr=yerr, fmt="o", color=colour, ms=4, alpha=0.6,
                        mfc="none", elinewidth=0.8, capsize=2)
        if s["n"]:
            ax.errorbar([k], [s["mean"]], yerr=[[s["std"] or 0.0], [s["std"] or 0.0]], fmt="s",
                        color=colour, capsize=4, ms=7)
    # the seeds behind each mean (0: no finished run yet)
    ax.set_xticks(range(len(labels)), [f"{label} ({stats[label]['n']})" for label in labels],
                  rotation=30, ha="right")
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.grid(axis="y", alpha=0.3)


def _legend(fig, note: str) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="s", ls="", color="0.3", label="mean ± std over seeds"),
               Line2D([], [], marker="o", ls="", color="0.3", mfc="none", label=note)]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=8)


def _panel_width(labels: int) -> float:
    """Inches per panel: room for the labels' ticks."""
    return max(3.3, 1.4 + 0.5 * labels)


def _label(metric: str, bars: bool = False) -> str:
    """The axis label of a metric; `bars`: with what a seed's error bar is."""
    label, how, uncertainty = PANELS[metric]
    notes = [n for n in (how, "a seed's bar: its uncertainty" if bars and uncertainty else None)
             if n]
    return f"{label}\n({'; '.join(notes)})" if notes else label


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _panels(data: StudyData, labels: int):
    if not data.metrics:
        raise UserError(f"study {data.name}: no finished run has a metric to draw")
    fig = plotting.new_figure(_panel_width(labels) * len(data.metrics), 4.0)
    return fig, fig.subplots(1, len(data.metrics), squeeze=False)[0]


def metrics_figure(data: StudyData, colours: dict):
    """One panel per metric of the study: each variant's mean ± std and its seeds."""
    fig, axes = _panels(data, len(data.variants))
    for ax, metric in zip(axes, data.metrics):
        uncertainty = PANELS[metric][2]
        stats = {v: data.per_variant[v][metric] for v in data.variants}
        runs = {v: [m for _, m in sorted(data.per_seed[v].items())] for v in data.variants}
        points = {v: [m.get(metric) for m in runs[v]] for v in data.variants}
        errors = None if uncertainty is None else \
            {v: [m.get(uncertainty) for m in runs[v]] for v in data.variants}
        _spread_panel(ax, data.variants, stats, points, colours, _label(metric, True), errors)
        # log where the errors span decades; within a factor 3 a linear axis reads better
        ran = [s for s in stats.values() if s["n"]]
        if metric not in _LINEAR and ran and min(s["min"] for s in ran) > 0 and \
                max(s["max"] for s in ran) > 3 * min(s["min"] for s in ran):
            ax.set_yscale("log")
    fig.suptitle(f"study {data.name} (task {data.task}): per variant over seeds", fontsize=10)
    _legend(fig, "one seed; (n): seeds of the mean")
    return fig


def paired_figure(data: StudyData, colours: dict):
    """One panel per metric of the study: each variant minus the baseline on the same seed."""
    others = [v for v in data.variants if v != data.baseline]
    if not others:
        raise UserError(f"study {data.name} has one variant; paired differences need two")
    fig, axes = _panels(data, len(others))
    base = data.per_seed[data.baseline]
    for ax, metric in zip(axes, data.metrics):
        stats = {v: data.paired[v][metric] for v in others}
        points = {}
        for v in others:
            diffs = []
            for seed, m in sorted(data.per_seed[v].items()):
                a, b = m.get(metric), base.get(seed, {}).get(metric)
                if a is not None and b is not None:
                    diffs.append(a - b)
            points[v] = diffs
        _spread_panel(ax, others, stats, points, colours, f"Δ {_label(metric)}")
        ax.axhline(0.0, color=colours[data.baseline], lw=1.0, ls="--")
    fig.suptitle(f"study {data.name}: variant − {data.baseline} on the same seed (dashed: "
                 f"{data.baseline})", fontsize=10)
    _legend(fig, "one seed's difference; (n): seeds of the mean")
    return fig


def _mean_std(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample std over the seeds (axis 0); 0 spread for one seed."""
    mean = np.mean(y, axis=0)
    return mean, np.std(y, axis=0, ddof=1) if len(y) > 1 else np.zeros_like(mean)


def dt_sweep_figure(data: StudyData, colours: dict):
    """Mean return ± std over seeds per fixed dt for each variant, with the optimum and the
    return gap per dt (analytic audits) or the return under the task's random dt (Monte-Carlo
    audits); UserError when no audit of the study swept dt."""
    swept = [v for v in data.variants if data.sweeps[v]]
    if not swept:
        raise UserError(f"study {data.name}: no audit with a dt sweep")
    analytic = all(s.return_gap is not None for v in swept for s in data.sweeps[v].values())
    fig = plotting.new_figure(11.0 if analytic else 6.6, 4.4)
    ax_ret, *rest = fig.subplots(1, 2 if analytic else 1, squeeze=False)[0]
    optima: dict = {}
    gap_means = []
    for v in swept:
        sweeps = list(data.sweeps[v].values())
        grids = {tuple(s.dt_grid) for s in sweeps}
        if len(grids) != 1:
            raise UserError(f"study {data.name}, variant {v}: its audits swept different dt grids")
        dt = np.array(sweeps[0].dt_grid)
        series = [(ax_ret, np.array([_values(s.mean_return) for s in sweeps]))]
        if analytic:
            series.append((rest[0], np.array([_values(s.return_gap) for s in sweeps])))
        for ax, y in series:
            mean, std = _mean_std(y)
            if ax is not ax_ret:
                gap_means.append(mean)
            ax.plot(dt, mean, "-o", color=colours[v], ms=4, label=f"{v} ({_seeds(len(y))})")
            ax.fill_between(dt, mean - std, mean + std, color=colours[v], alpha=0.15, lw=0)
        for s in sweeps:
            if s.optimal is not None:
                optima.setdefault(round(s.optimal, 12), []).append(v)
        random = [s.random_dt for s in sweeps if s.random_dt is not None]
        ranges = {s.dt_range for s in sweeps if s.dt_range}
        if random and len(ranges) == 1:
            lo, hi = next(iter(ranges))
            ax_ret.plot([lo, hi], [np.mean(random)] * 2, color=colours[v], lw=2.5, ls=":",
                        label=f"{v}: under the task's random dt")
    for k, (value, names) in enumerate(optima.items()):
        who = "" if len(optima) == 1 else f" of {', '.join(sorted(set(names)))}"
        ax_ret.axhline(value, color=plotting.TRUTH_COLOUR, ls=(0, (1, 1 + k)),
                       label=f"optimal V*(x0){who}")
    ax_ret.set_ylabel("mean discounted return")
    ax_ret.set_title("return (mean ± std over seeds)" + (
        "" if analytic else "; dotted: under the task's random dt, over its range"), fontsize=9)
    if analytic:
        ax_gap = rest[0]
        ax_gap.set_ylabel("return gap (V*(x0) − J) / |V*(x0)|")
        ax_gap.set_title("return gap (mean ± std over seeds)", fontsize=9)
        # log where the methods' gaps span decades (a linear axis flattens the small ones); a
        # spread reaching below zero is clipped at the axis
        low, high = min(float(np.min(m)) for m in gap_means), max(float(np.max(m))
                                                                  for m in gap_means)
        laws = {(tuple(s.dt_grid), tuple(s.lqr_gap)) for v in swept
                for s in data.sweeps[v].values() if s.lqr_gap is not None}
        if len(laws) == 1:  # one law curve when every audit held it on the same states
            grid, gaps = next(iter(laws))
            law = np.array(gaps)
            line, = ax_gap.plot(np.array(grid), law, color=plotting.TRUTH_COLOUR, ls="--",
                                lw=1.2, label="LQR law clip(−Kx), same hold")
            ax_gap.legend(handles=[line], fontsize=7, loc="upper left")
            low = min(low, float(np.min(law))) if np.all(law > 0) else 0.0
        if low > 0 and high > 30 * low:
            ax_gap.set_yscale("log")
            ax_gap.set_title("return gap (mean ± std over seeds; log scale)", fontsize=9)
        else:
            ax_gap.axhline(0.0, color=plotting.TRUTH_COLOUR, lw=0.8)
    for ax in (ax_ret, *rest):
        ax.set_xlabel("decision interval dt (s, held fixed in each rollout)")
        ax.grid(alpha=0.3)
    # one legend for both panels (the same variants), below them
    handles, _ = ax_ret.get_legend_handles_labels()
    fig.legend(handles=handles, fontsize=7, loc="outside lower center",
               ncol=min(len(handles), 4 if analytic else 2))  # as wide as the panels
    # one panel is narrower than a long study and task name: the title on two lines there
    fig.suptitle(f"study {data.name} (task {data.task}):" + (" " if analytic else "\n")
                 + "return against decision interval", fontsize=10)
    return fig


def _on_grid(runs: dict) -> tuple[np.ndarray, np.ndarray, str]:
    """(grid, returns (seeds, grid), how) of {seed: (steps, return)}: the logged steps where
    every seed logged the same ones, else the union of the seeds' steps within the range every
    seed covers; each seed's finite returns interpolated linearly onto it (a log interval in
    which no episode ended, as with episodes longer than the interval, has none)."""
    curves = [runs[s] for s in sorted(runs)]
    first = curves[0][0]
    same = all(np.array_equal(x, first) for x, _ in curves)
    if same and all(np.isfinite(y).all() for _, y in curves):
        return first, np.array([y for _, y in curves]), "the steps every seed logged"
    if same:
        grid = first
    else:
        lo, hi = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
        grid = np.unique(np.concatenate([x[(x >= lo) & (x <= hi)] for x, _ in curves]))
    y = []
    for x, r in curves:
        ok = np.isfinite(r)
        y.append(np.interp(grid, x[ok], r[ok], left=np.nan, right=np.nan) if ok.any()
                 else np.full(len(grid), np.nan))
    return grid, np.array(y), ("linear interpolation of each seed's finite logged returns onto "
                               + ("the steps every seed logged" if same else
                                  "the union of the seeds' logged steps (within the range all "
                                  "cover)"))


def learning_curves(data: StudyData) -> dict:
    """{variant: {steps, mean, std, seeds, per_seed, grid, training_dt}} of the variants with
    finished runs: the training return over seeds on one grid of environment steps
    (`_on_grid`); the mean and std are NaN at a step where some seed has no return (no
    episode of it ended in that log interval)."""
    out = {}
    for v in data.variants:
        if not data.curves[v]:
            continue
        grid, y, how = _on_grid(data.curves[v])
        mean, std = _mean_std(y)  # NaN where any seed's is: the mean of all seeds or none
        out[v] = {"steps": grid.tolist(), "mean": mean.tolist(), "std": std.tolist(),
                  "seeds": sorted(data.curves[v]), "per_seed": y.tolist(), "grid": how,
                  "training_dt": data.training_dt[v]}
    return out


def learning_curves_figure(data: StudyData, colours: dict, curves: dict | None = None):
    """Per variant the training return against environment steps: the mean over the seeds
    with a ± std band and each seed's curve thin, in the variant's colour; where the study has
    it, the evaluation return (deterministic policy, the task's own dt law) at the last step.
    `curves` is learning_curves(data) (computed here when None)."""
    curves = learning_curves(data) if curves is None else curves
    if not curves:
        raise UserError(f"study {data.name}: no finished run with training curves")
    fig = plotting.new_figure(7.6, 5.4)
    ax = fig.subplots()
    evaluated = False
    for k, (v, c) in enumerate(curves.items()):
        x, mean, std = (np.asarray(c[key], dtype=float) for key in ("steps", "mean", "std"))
        colour = colours[v]
        for y in c["per_seed"]:
            ax.plot(x, y, color=colour, lw=0.6, alpha=0.45)
        dt = c["training_dt"]
        at = ("the task's dt law" if dt is None else "a dt run.csv does not say"
              if dt == "unknown" else f"fixed dt {dt:g}")
        ax.plot(x, mean, color=colour, lw=2.0, marker="." if len(x) < 30 else None,
                label=f"{v} ({_seeds(len(c['seeds']))}; trained at {at})")
        ax.fill_between(x, mean - std, mean + std, color=colour, alpha=0.18, lw=0)
        final = [m.get("eval_return") for _, m in sorted(data.per_seed[v].items())]
        final = [f for f in final if f is not None]
        if final and len(x):
            evaluated = True
            # beside the curves' end, the variants side by side
            at_x = x[-1] * (1.0 + 0.015 * (k + 1))
            s = data.per_variant[v]["eval_return"]
            ax.errorbar([at_x], [s["mean"]], yerr=[[s["std"] or 0.0], [s["std"] or 0.0]],
                        fmt="D", color=colour, ms=6, capsize=3, mec="k", mew=0.6)
    ax.set_xlabel("environment steps (transitions, over all environment copies)")
    ax.set_ylabel("discounted return from the episode's start")
    ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    handles, _ = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color="0.4", lw=0.6, label="one seed"))
    if evaluated:
        episodes = f"{data.episodes} " if data.episodes else ""
        handles.append(Line2D([], [], marker="D", ls="", color="0.5", mec="k", mew=0.6,
                              label=f"evaluation: deterministic policy, {episodes}episodes at "
                                    "the task's dt, mean ± std over seeds"))
    # below the axes: inside, it hides the curves it names
    fig.legend(handles=handles, fontsize=7, loc="outside lower center", ncol=2)
    fig.suptitle(f"study {data.name} (task {data.task}): training return, mean ± std over "
                 "seeds", fontsize=10)
    ax.set_title("the exploring policy's episodes that ended in each log interval, at the "
                 "training's dt\n(a fixed-dt method's return is at its own dt)", fontsize=8)
    return fig
