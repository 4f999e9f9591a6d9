"""The environment audit's report.md, its terminal summary and its figures.

Each function reads the typed sections (hjbcheck.audit.environment.sections: None for a number
that was not finite, Skipped for a part that was not measured), which read back from audit.json
alike (MonteCarloAudit.from_json), so that a report can be rebuilt from the file and the task's
name (audit.json keeps the task's parameters, and an adapted analytic task is named apart). The
figures are the analytic audit's kinds (hjbcheck.audit.figures.contraction_figure,
dt_sweep_figure).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hjbcheck.audit.environment.sections import (
    ConstantCritic,
    Contraction,
    DtSweep,
    GradientBaseline,
    GradientComparison,
    HJBResidual,
    ModelAccuracy,
    MonteCarloAudit,
    PairedReturn,
    PathwiseComparison,
)
from hjbcheck.audit.records import Skipped

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FIGURES", "figures", "report_markdown", "summary_table"]

# the figures of a Monte-Carlo audit: file stem -> what it draws
FIGURES = {"contraction": "the VGI modulus per dt, simulator and learned Jacobians",
           "dt_sweep": "the policy's return per fixed dt and under the task's random dt"}


def _rollouts(repeats: int, mean: float | None) -> str:
    """A gradient reference's rollouts per state: all alike, or "auto"'s spread."""
    if mean is None or mean == repeats:
        return f"{repeats} rollouts per state"
    return f"up to {repeats} rollouts per state (mean {mean:.3g}: auto spends them where needed)"


def _num(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def _baseline_cells(base: ConstantCritic | GradientBaseline | Skipped) -> str:
    if isinstance(base, Skipped):
        return "- | -"
    return f"{_num(base.rel_l2)} | {_num(base.skill)}"


def _summary(audit: MonteCarloAudit) -> list[str]:
    value, grad = audit.sections.value, audit.sections.gradient
    ct = value.continuous_time
    lines = [("| quantity | reference | relative L2 error | uncertainty | best constant critic "
              "| skill |"), "|---|---|---|---|---|---|",
             (f"| V | {value.reference} ({value.repeats} rollouts per state) | "
              f"{_num(value.rel_l2)} | {_num(value.uncertainty)} | "
              f"{_baseline_cells(value.constant_critic)} |")]
    if isinstance(ct, Skipped):
        lines.append("| V | continuous_time | skipped | | | |")
    else:
        lines.append(f"| V | continuous_time (dt {ct.dt:g}, Richardson) | {_num(ct.rel_l2)} | "
                     f"{_num(ct.uncertainty)} | | |")
    if isinstance(grad, GradientComparison):
        every = grad.groups.get("all")
        grad_base = every.constant_critic if every else Skipped("no gradient")
        lines.append(f"| grad V | {grad.reference} ({grad.method}, up to {grad.repeats} "
                     f"rollouts per state, common random numbers) | "
                     f"{_num(every.rel_l2 if every else None)} | "
                     f"{_num(every.uncertainty if every else None)} | "
                     f"{_baseline_cells(grad_base)} |")
    else:
        lines.append("| grad V | skipped | | | | |")
    path = audit.sections.pathwise_gradient
    if isinstance(path, PathwiseComparison):
        row = path.groups.get("all")
        lines.append(f"| grad V | pathwise ({path.law}, up to {path.repeats} repeats) | "
                     f"{_num(row.rel_l2 if row else None)} | "
                     f"{_num(row.uncertainty if row else None)} | - | - |")
    return lines


def _no_better(what: str, base: ConstantCritic | GradientBaseline | Skipped) -> list[str]:
    """A sentence where the critic is no better than a constant (skill <= 0)."""
    if isinstance(base, Skipped) or base.skill is None or base.skill > 0:
        return []
    return [(f"The critic's {what} is no better than the best constant critic's (skill "
            f"{_num(base.skill)} <= 0)."), ""]


def _baselines(audit: MonteCarloAudit) -> list[str]:
    value, grad = audit.sections.value, audit.sections.gradient
    lines = [("Baselines: the best constant critic is c = mean of the reference over the "
              "states (it minimises ||V_ref - c||); a constant's gradient is 0, so its "
              "gradient error is 1. skill = 1 - error^2 / constant's error^2: 1 exact, 0 no "
              "better than the constant (hjbcheck.audit.environment.baselines)."), ""]
    if isinstance(value.constant_critic, ConstantCritic):
        lines += [f"Best constant: c = {_num(value.constant_critic.constant)}.", ""]
    lines += _no_better("V", value.constant_critic)
    if isinstance(grad, GradientComparison):
        for name, group in grad.groups.items():
            lines += _no_better(f"grad V ({name})", group.constant_critic)
    return lines


def _pathwise(section: PathwiseComparison | Skipped) -> list[str]:
    lines = ["## Pathwise gradient", ""]
    if isinstance(section, Skipped):
        return [*lines, f"Skipped: {section.reason}.", ""]
    every = list(section.groups)
    lines += [(f"grad V against the pathwise gradient of the policy's return (forward "
               f"sensitivities along recorded rollouts, hjbcheck.audit.environment.pathwise) "
               f"at {section.states} states under {section.law}, "
               f"{_rollouts(section.repeats, section.repeats_mean)}, "
               f"horizon {section.horizon:.3g} s; {section.terminated} states left out (a "
               f"terminal state before the horizon). Step Jacobians: {section.jacobians}. "
               f"Uncertainty: {section.uncertainty_terms}. Method: pathwise."), "",
              "| coordinates | relative L2 error | uncertainty | mean cosine |",
              "|---|---|---|---|"]
    for name in every:
        g = section.groups[name]
        lines.append(f"| {name} | {_num(g.rel_l2)} | {_num(g.uncertainty)} | "
                     f"{_num(g.cosine_mean)} |")
    match = section.agreement
    lines.append("")
    if isinstance(match, Skipped):
        lines += [f"Beside the finite differences: skipped: {match.reason}.", ""]
    else:
        rule = f" ({match.criterion})" if match.criterion else ""
        count = "" if match.within is None else f" ({match.within} states)"
        lines += [(f"Beside the finite differences (pathwise under {match.law}, their "
                   f"process): agree within the combined uncertainty{rule} at "
                   f"{_num(match.fraction_within)} of {match.states} states{count}; relative L2 "
                   f"difference {_num(match.rel_l2_difference)} (combined uncertainty "
                   f"{_num(match.uncertainty)}), mean cosine {_num(match.cosine_mean)}."), ""]
    return lines


def _references(audit: MonteCarloAudit) -> list[str]:
    """What each reference is, and why one was skipped."""
    value, grad = audit.sections.value, audit.sections.gradient
    ct = value.continuous_time
    lines = ["## References", "",
             (f"- **{value.reference}** (primary; the verdict's): the discounted return of the "
              f"run's deterministic policy under {value.law}, noise and other agents at their "
              f"per-step law, terminal states ending the return; {value.repeats} rollouts per "
              f"state, horizon {value.horizon:.3g} s; uncertainty = truncation bound + 2 "
              f"standard errors (largest standard error {_num(value.max_standard_error)}, "
              f"largest truncation bound {_num(value.max_truncation_bound)}). The reference's "
              f"mean over the states is {_num(value.reference_mean)}.")]
    if isinstance(ct, Skipped):
        lines.append(f"- **continuous_time**: skipped: {ct.reason}.")
    else:
        lines.append(f"- **continuous_time** (a second reference, not the process trained "
                     f"on): {ct.law}; {ct.repeats} rollouts per state; uncertainty adds "
                     f"|V_dt - V_2dt| (largest {_num(ct.max_interval_error)}).")
    if isinstance(grad, GradientComparison):
        lines.append(f"- **gradient**: central differences (h = {grad.step:g}, checked at h / 2) "
                     f"of the {grad.reference} returns ({grad.law}), every +-h shift stepped "
                     f"with the same seed and rows (common random numbers), "
                     f"{_rollouts(grad.repeats, grad.repeats_mean)}; uncertainty = step "
                     "error + 2 standard errors + truncation.")
    elif isinstance(grad, Skipped):
        lines.append(f"- **gradient**: skipped: {grad.reason}.")
    return [*lines, ""]


def summary_table(audit: MonteCarloAudit) -> str:
    """The terminal summary: V and grad V against their references (named), with the
    uncertainty.

    Parameters
    ----------
    audit : MonteCarloAudit
    """
    return "\n".join(_summary(audit))


def _residual(section: HJBResidual) -> list[str]:
    sim = section.simulator
    lines = ["## HJB residual along the policy's trajectories", "",
             (f"R = r(x, u) + grad V . f(x, u) - rho V at {section.states} states, u = "
              f"{section.action}, divided by rho mean |V| = {_num(section.scale)}; f and r "
              f"from the simulator (f by {sim.drift}) and from the learned "
              "models. Method: finite_difference."), "",
             "| f, r from | mean | RMS | p05 | p50 | p95 | uncertainty (RMS) |",
             "|---|---|---|---|---|---|---|"]
    learned = section.learned_model
    # the learned models are evaluated exactly: their uncertainty is 0
    rows = [("simulator", sim, sim.rel_uncertainty_rms),
            ("learned models", learned,
             None if isinstance(learned, Skipped) or learned.uncertainty_rms != 0 else 0.0)]
    for label, part, unc in rows:
        if isinstance(part, Skipped):
            lines.append(f"| {label} | skipped: {part.reason} | | | | | |")
            continue
        cells = [_num(getattr(part, f"rel_{k}")) for k in ("mean", "rms", "p05", "p50", "p95")]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_num(unc)} |")
    return [*lines, ""]


def _model(section: ModelAccuracy | Skipped) -> list[str]:
    lines = ["## Learned-model accuracy across dt", ""]
    if isinstance(section, Skipped):
        return [*lines, f"Skipped: {section.reason}.", ""]
    zero = section.dt_zero
    every = list(zero)  # "all", then the task's coordinate groups
    lines += [(f"The learned one-step map against the simulator at {section.states} states "
               f"(relative L2 errors; {section.errors}). The Jacobian reference is central "
               f"differences of the simulator (step {_num(section.jacobian_step)}, checked "
               "at half of it: the +- column); dt 0 compares the learned rate f_hat(x, u, 0) "
               "with the simulator's drift. Method: finite_difference."), "",
              _row(["dt", *(f"increment {g}" for g in every),
                    *(f"Jacobian {g}" for g in every), "Jacobian +-"]),
              _row(["---"] * (2 + 2 * len(every)))]
    lines.append(_row(["0 (rate)", *(_num(zero[g].rate_rel_l2) for g in every),
                       *([""] * len(every)), f"rate +- {_num(zero['all'].uncertainty)}"]))
    for row in section.by_dt:
        g = row.groups
        lines.append(_row([f"{row.dt:g}", *(_num(g[k].increment_rel_l2) for k in every),
                           *(_num(g[k].jacobian_rel_l2) for k in every),
                           _num(g["all"].jacobian_uncertainty)]))
    lines += ["", (f"Reward model against the simulator's reward rate: relative L2 error "
              f"{_num(section.reward_rel_l2)}."), ""]
    return lines


def _contraction(section: Contraction) -> list[str]:
    sim, learned = section.simulator, section.learned
    lines = ["## VGI contraction with the learned Jacobian", "",
             (f"||A||_2 = {section.modulus} at {section.states} states (hjbcheck.audit"
              ".contraction), with the learned next_state's Jacobian and with the simulator's "
              "(central differences, +- its bound). Method: finite_difference."), ""]
    head = "| dt | simulator max | +- | simulator share < 1 |"
    rule = "|---|---|---|---|"
    if not isinstance(learned, Skipped):
        head += " learned max | learned p95 | learned share < 1 |"
        rule += "---|---|---|"
    lines += [head, rule]
    for i, dt in enumerate(section.dt_grid):
        row = (f"| {dt:g} | {_num(sim.max[i])} | {_num(sim.uncertainty_max[i])} | "
               f"{_num(sim.fraction_below_1[i])} |")
        if not isinstance(learned, Skipped):
            row += (f" {_num(learned.max[i])} | {_num(learned.p95[i])} | "
                    f"{_num(learned.fraction_below_1[i])} |")
        lines.append(row)
    lines.append("")
    if isinstance(learned, Skipped):
        lines += [f"Learned: skipped: {learned.reason}.", ""]
    return lines


def _sweep(section: DtSweep) -> list[str]:
    lines = ["## Return under a dt sweep", "",
             (f"Discounted return of the deterministic policy from {section.states} initial "
              f"states (one rollout each, horizon {section.horizon:.3g} s) at each fixed dt "
              "and under the task's random dt; standard error of the mean over the states. "
              "Method: monte_carlo."), "",
             "| dt | mean return | standard error | truncation bound |", "|---|---|---|---|"]
    for i, dt in enumerate(section.dt_grid):
        lines.append(f"| {dt:g} | {_num(section.mean_return[i])} | "
                     f"{_num(section.standard_error[i])} | "
                     f"{_num(section.truncation_bound[i])} |")
    rnd = section.random_dt
    lo, hi = rnd.dt_range
    lines += [(f"| U({lo:g}, {hi:g}) | {_num(rnd.mean_return)} | "
              f"{_num(rnd.standard_error)} | |"), ""]
    return lines + _sweep_baselines(section)


def _paired(p: PairedReturn) -> list[str]:
    return [f"{_num(p.mean_return)} ± {_num(p.standard_error)}",
            f"{_num(p.difference)} ± {_num(p.paired_standard_error)}"]


def _no_better_policy(name: str, where: str, p: PairedReturn) -> list[str]:
    """A sentence where the policy is no better than a reference policy: its paired difference
    is <= 0, or not resolved (within 2 paired standard errors of 0)."""
    if p.difference is None:
        return []
    if p.difference <= 0:
        return [(f"{where}: the policy is no better than the {name} (policy - {name} = "
                f"{_num(p.difference)} ± {_num(p.paired_standard_error)}).")]
    if p.paired_standard_error is not None and p.difference <= 2 * p.paired_standard_error:
        return [(f"{where}: the policy is not resolved from the {name} (policy - {name} = "
                f"{_num(p.difference)} ± {_num(p.paired_standard_error)}, within 2 paired "
                "standard errors).")]
    return []


def _sweep_baselines(section: DtSweep) -> list[str]:
    if isinstance(section.baselines, Skipped):
        return [f"Baselines: {section.baselines.reason}.", ""]
    refs = list(section.baselines.values())
    lines = [("Beside it, the reference policies from the same states under the same seed (the "
              "same dt, noise and other agents' draws, row by row): mean return ± standard "
              "error, and the paired difference policy - reference ± its standard error (of "
              "the per-state differences). "
              + " ".join(f"{r.policy}: {r.law}." for r in refs)), "",
             _row(["dt", *(c for r in refs for c in (r.policy, f"policy - {r.policy}"))]),
             _row(["---"] * (1 + 2 * len(refs)))]
    lo, hi = section.random_dt.dt_range
    for i, dt in enumerate(section.dt_grid):
        lines.append(_row([f"{dt:g}", *(c for r in refs for c in _paired(r.fixed_dt[i]))]))
    lines += [_row([f"U({lo:g}, {hi:g})", *(c for r in refs for c in _paired(r.random_dt))]),
              ""]
    words = [w for r in refs for w in
             _no_better_policy(r.policy, "Under the task's dt law", r.random_dt)]
    return lines + ([" ".join(words), ""] if words else [])


def report_markdown(audit: MonteCarloAudit, task_name: str) -> str:
    """report.md: what was compared with what, the summary table, the four sections.

    Parameters
    ----------
    audit : MonteCarloAudit
    task_name : str
        The audited task's name (Task.name).
    """
    s, settings = audit.sections, audit.settings
    lines = [f"# Monte-Carlo audit of {audit.source}", "",
             (f"Task {task_name}: no analytic ground truth, so the critic (trained by "
              f"{audit.critic.algorithm}) is compared with the discounted return of the run's "
              f"own deterministic policy from {settings.states} states along its trajectories "
              "under the task's own dt law, the process the critic learned "
              "(hjbcheck.audit.environment.references); every number names its reference."),
             "", *_summary(audit), "", *_references(audit), *_baselines(audit),
             *_pathwise(s.pathwise_gradient),
             *_residual(s.hjb_residual), *_model(s.model), *_contraction(s.vgi_contraction),
             *_sweep(s.dt_sweep)]
    return "\n".join(lines)


def figures(audit: MonteCarloAudit, task_name: str) -> dict[str, Figure]:
    """{name: matplotlib Figure} of FIGURES: the contraction modulus and the dt sweep.

    Parameters
    ----------
    audit : MonteCarloAudit
    task_name : str
        The audited task's name (Task.name), in the titles.
    """
    from hjbcheck.audit import figures as audit_figures

    title = f"{audit.source} · task {task_name}"
    label = audit.critic.algorithm  # the audited policy, in the sweep's legend
    c, s = audit.sections.vgi_contraction, audit.sections.dt_sweep
    curves = {"simulator (central differences)": (c.simulator.max, c.simulator.p95)}
    if not isinstance(c.learned, Skipped):
        curves["learned next_state"] = (c.learned.max, c.learned.p95)
    return {
        "contraction": audit_figures.contraction_figure(c.dt_grid, curves, dt_range=c.dt_range,
                                               title=title),
        "dt_sweep": audit_figures.dt_sweep_figure(s.dt_grid, {label: s.mean_return}, None,
                                         {label: s.random_dt.mean_return},
                                         s.random_dt.dt_range, title=title),
    }
