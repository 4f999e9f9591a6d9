"""The per-study figures of `hjbcheck figures STUDY_DIR`: variants over seeds.

From a study directory of `hjbcheck study` (results.json and each finished run's audit.json):

- metrics: per variant, mean ± std over the seeds of each headline metric (the audit's value,
  gradient and policy relative L2 errors and the return gap), every seed's value as a point;
- paired: per variant, the difference to the baseline variant on the same seed (mean ± std,
  every seed's difference as a point), 0 marked;
- dt sweep: per variant, mean ± std over the seeds of the mean discounted return at each fixed
  dt of the audits' sweep, beside the optimum, and the return gap per dt.

The means and spreads are those of hjbcheck.study.aggregate (the numbers of results.md), with
the baseline the study's first variant or the one asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hjbcheck import figures
from hjbcheck.audit.sections import AUDITED, DtSweepSection
from hjbcheck.errors import UserError
from hjbcheck.paper_figures import check_numbers

__all__ = ["HEADLINE", "StudyData", "dt_sweep_figure", "metrics_figure", "paired_figure",
           "study_data"]

# metric -> axis label: the headline metrics the figures show (all dimensionless)
HEADLINE = {"value_rel_l2": "value error ‖V − V*‖ / ‖V*‖",
            "gradient_rel_l2": "gradient error ‖∇V − ∇V*‖ / ‖∇V*‖",
            "policy_rel_l2": "policy error ‖u − u*‖ / ‖u*‖",
            "return_gap": "return gap (V*(x0) − J) / |V*(x0)|"}


@dataclass
class StudyData:
    """What the study figures draw.

    Attributes
    ----------
    name, task : str
    variants : list of str
        In the study's order.
    baseline : str
    per_seed : dict
        {variant: {seed: {metric: value}}} of the finished runs.
    per_variant, paired : dict
        hjbcheck.study.aggregate's {variant: {metric: {n, mean, std, min, max}}}, the paired
        differences against `baseline`.
    sweeps : dict
        {variant: {seed: DtSweepSection}} of the finished runs whose audit swept dt.
    """

    name: str
    task: str
    variants: list
    baseline: str
    per_seed: dict
    per_variant: dict
    paired: dict
    sweeps: dict


def study_data(study, baseline: str | None = None) -> StudyData:
    """StudyData of a figure_inputs.StudyInput; UserError for an unknown baseline."""
    from hjbcheck.study import aggregate

    variants = list(study.algos)
    baseline = variants[0] if baseline is None else baseline
    if baseline not in variants:
        raise UserError(f"--baseline {baseline!r}: not a variant of study {study.name} "
                        f"({', '.join(variants)})")
    records = study.results["runs"]
    per_seed: dict = {v: {} for v in variants}
    try:
        for r in records:
            if r["status"] == "ok":
                metrics = {m: r["metrics"].get(m) for m in HEADLINE}
                check_numbers(list(metrics.values()), study.path / "results.json", "a metric")
                per_seed[r["variant"]][int(r["seed"])] = metrics
        agg = aggregate(records, [baseline] + [v for v in variants if v != baseline])
    except (AttributeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise UserError(f"{study.path / 'results.json'}: malformed runs "
                        f"({type(exc).__name__}: {exc})") from None
    sweeps: dict = {v: {} for v in variants}
    for (variant, seed), audit in study.audits.items():
        sweep = audit.dt_sweep
        if isinstance(sweep, DtSweepSection) and sweep.mean_return is not None:
            where = study.audit_path(variant, seed)
            curve = sweep.policies[AUDITED]
            grid = check_numbers(sweep.dt_grid, where, "dt_grid", none=False)
            for what, values in (("mean_return", curve.mean_return),
                                 ("return_gap", curve.return_gap)):
                if len(check_numbers(values, where, what)) != len(grid):
                    raise UserError(f"{where}: malformed dt_sweep ({what} is not as long as "
                                    "the dt grid)")
            check_numbers([sweep.mean_optimal_return], where, "mean_optimal_return")
            sweeps[variant][seed] = sweep
    return StudyData(name=study.name, task=study.task, variants=variants, baseline=baseline,
                     per_seed=per_seed, per_variant=agg["per_variant"], paired=agg["paired"],
                     sweeps=sweeps)


def _values(values) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


def _spread_panel(ax, labels, stats: dict, points: dict, colours: dict, ylabel: str) -> None:
    """Mean ± std per label (error bars) with each seed's value as a point beside them."""
    for k, label in enumerate(labels):
        s = stats[label]
        colour = colours[label]
        ys = _values(points[label])
        xs = k + 0.18 + np.linspace(-0.06, 0.06, len(ys)) if len(ys) > 1 else np.full(1, k + 0.18)
        if len(ys):
            ax.plot(xs[: len(ys)], ys, "o", color=colour, ms=4, alpha=0.6, mfc="none")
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


def metrics_figure(data: StudyData, colours: dict):
    """One panel per headline metric: each variant's mean ± std and its seeds."""
    fig = figures.new_figure(_panel_width(len(data.variants)) * len(HEADLINE), 4.0)
    axes = fig.subplots(1, len(HEADLINE), squeeze=False)[0]
    for ax, (metric, ylabel) in zip(axes, HEADLINE.items()):
        stats = {v: data.per_variant[v][metric] for v in data.variants}
        points = {v: [m.get(metric) for _, m in sorted(data.per_seed[v].items())]
                  for v in data.variants}
        _spread_panel(ax, data.variants, stats, points, colours, ylabel)
        if all(s["min"] > 0 for s in stats.values() if s["n"]):
            ax.set_yscale("log")
    fig.suptitle(f"study {data.name} (task {data.task}): per variant over seeds", fontsize=10)
    _legend(fig, "one seed; (n): seeds of the mean")
    return fig


def paired_figure(data: StudyData, colours: dict):
    """One panel per headline metric: each variant minus the baseline on the same seed."""
    others = [v for v in data.variants if v != data.baseline]
    if not others:
        raise UserError(f"study {data.name} has one variant; paired differences need two")
    fig = figures.new_figure(_panel_width(len(others)) * len(HEADLINE), 4.0)
    axes = fig.subplots(1, len(HEADLINE), squeeze=False)[0]
    base = data.per_seed[data.baseline]
    for ax, (metric, ylabel) in zip(axes, HEADLINE.items()):
        stats = {v: data.paired[v][metric] for v in others}
        points = {}
        for v in others:
            diffs = []
            for seed, m in sorted(data.per_seed[v].items()):
                a, b = m.get(metric), base.get(seed, {}).get(metric)
                if a is not None and b is not None:
                    diffs.append(a - b)
            points[v] = diffs
        _spread_panel(ax, others, stats, points, colours, f"Δ {ylabel}")
        ax.axhline(0.0, color=colours[data.baseline], lw=1.0, ls="--")
    fig.suptitle(f"study {data.name}: variant − {data.baseline} on the same seed (dashed: "
                 f"{data.baseline})", fontsize=10)
    _legend(fig, "one seed's difference; (n): seeds of the mean")
    return fig


def dt_sweep_figure(data: StudyData, colours: dict):
    """Mean return ± std over seeds per fixed dt for each variant (with the optimum), and
    the return gap per dt; UserError when no audit of the study swept dt."""
    swept = [v for v in data.variants if data.sweeps[v]]
    if not swept:
        raise UserError(f"study {data.name}: no audit with a dt sweep")
    fig = figures.new_figure(11.0, 4.4)
    ax_ret, ax_gap = fig.subplots(1, 2)
    optima: dict = {}
    for v in swept:
        sweeps = list(data.sweeps[v].values())
        grids = {tuple(s.dt_grid) for s in sweeps}
        if len(grids) != 1:
            raise UserError(f"study {data.name}, variant {v}: its audits swept different dt grids")
        dt = np.array(sweeps[0].dt_grid)
        returns = np.array([_values(s.policies[AUDITED].mean_return) for s in sweeps])
        gaps = np.array([_values(s.policies[AUDITED].return_gap) for s in sweeps])
        for ax, y in ((ax_ret, returns), (ax_gap, gaps)):
            mean = np.mean(y, axis=0)
            std = np.std(y, axis=0, ddof=1) if len(y) > 1 else np.zeros_like(mean)
            ax.plot(dt, mean, "-o", color=colours[v], ms=4, label=f"{v} ({len(y)} seeds)")
            ax.fill_between(dt, mean - std, mean + std, color=colours[v], alpha=0.15, lw=0)
        for s in sweeps:
            if s.mean_optimal_return is not None:
                optima.setdefault(round(s.mean_optimal_return, 12), []).append(v)
    for k, (value, names) in enumerate(optima.items()):
        who = "" if len(optima) == 1 else f" of {', '.join(sorted(set(names)))}"
        ax_ret.axhline(value, color=figures.TRUTH_COLOUR, ls=(0, (1, 1 + k)),
                       label=f"optimal V*(x0){who}")
    ax_ret.set_ylabel("mean discounted return")
    ax_ret.set_title("return (mean ± std over seeds)", fontsize=9)
    ax_gap.set_ylabel("return gap (V*(x0) − J) / |V*(x0)|")
    ax_gap.axhline(0.0, color=figures.TRUTH_COLOUR, lw=0.8)
    ax_gap.set_title("return gap (mean ± std over seeds)", fontsize=9)
    for ax in (ax_ret, ax_gap):
        ax.set_xlabel("decision interval dt (s, held fixed in each rollout)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"study {data.name} (task {data.task}): return against decision interval",
                 fontsize=10)
    return fig
