"""report.md tables and PNG figures of the environment audit's model-based sections.

Each function reads the sections as written to audit.json (plain JSON: None for a number that
was not finite; {"skipped": reason} for a part that was not measured), so that a report can
be rebuilt from the file alone. The figures are the analytic audit's kinds
(hjbcheck.figures.plot.contraction_figure, dt_sweep_figure).
"""

from __future__ import annotations

from matplotlib.figure import Figure

from hjbcheck.figures import plot as figs

__all__ = ["figures", "report_lines"]


def _num(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def _residual(section: dict) -> list[str]:
    lines = ["## HJB residual along the policy's trajectories", "",
             (f"R = r(x, u) + grad V . f(x, u) - rho V at {section['states']} states, u = "
              f"{section['action']}, divided by rho mean |V| = {_num(section['scale'])}; f and r "
              f"from the simulator (f by {section['simulator']['drift']}) and from the learned "
              "models. Method: finite_difference."), "",
             "| f, r from | mean | RMS | p05 | p50 | p95 | uncertainty (RMS) |",
             "|---|---|---|---|---|---|---|"]
    for label, key in (("simulator", "simulator"), ("learned models", "learned_model")):
        part = section[key]
        if "skipped" in part:
            lines.append(f"| {label} | skipped: {part['skipped']} | | | | | |")
            continue
        unc = part.get("rel_uncertainty_rms", 0.0 if part["uncertainty_rms"] == 0 else None)
        cells = [_num(part[f"rel_{k}"]) for k in ("mean", "rms", "p05", "p50", "p95")]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_num(unc)} |")
    return [*lines, ""]


def _model(section: dict) -> list[str]:
    lines = ["## Learned-model accuracy across dt", ""]
    if "skipped" in section:
        return [*lines, f"Skipped: {section['skipped']}.", ""]
    every = list(section["dt_zero"])  # "all", then the task's coordinate groups
    lines += [(f"The learned one-step map against the simulator at {section['states']} states "
               f"(relative L2 errors; {section['errors']}). The Jacobian reference is central "
               f"differences of the simulator (step {_num(section['jacobian_step'])}, checked "
               "at half of it: the +- column); dt 0 compares the learned rate f_hat(x, u, 0) "
               "with the simulator's drift. Method: finite_difference."), "",
              _row(["dt", *(f"increment {g}" for g in every),
                    *(f"Jacobian {g}" for g in every), "Jacobian +-"]),
              _row(["---"] * (2 + 2 * len(every)))]
    zero = section["dt_zero"]
    lines.append(_row(["0 (rate)", *(_num(zero[g]["rate_rel_l2"]) for g in every),
                       *([""] * len(every)), f"rate +- {_num(zero['all']['uncertainty'])}"]))
    for row in section["by_dt"]:
        lines.append(_row([f"{row['dt']:g}", *(_num(row[g]["increment_rel_l2"]) for g in every),
                           *(_num(row[g]["jacobian_rel_l2"]) for g in every),
                           _num(row["all"]["jacobian_uncertainty"])]))
    lines += ["", (f"Reward model against the simulator's reward rate: relative L2 error "
              f"{_num(section['reward_rel_l2'])}."), ""]
    return lines


def _contraction(section: dict) -> list[str]:
    sim, learned = section["simulator"], section["learned"]
    lines = ["## VGI contraction with the learned Jacobian", "",
             (f"||A||_2 = {section['modulus']} at {section['states']} states (hjbcheck.audit"
              ".contraction), with the learned next_state's Jacobian and with the simulator's "
              "(central differences, +- its bound). Method: finite_difference."), ""]
    head = "| dt | simulator max | +- | simulator share < 1 |"
    rule = "|---|---|---|---|"
    if "skipped" not in learned:
        head += " learned max | learned p95 | learned share < 1 |"
        rule += "---|---|---|"
    lines += [head, rule]
    for i, dt in enumerate(section["dt_grid"]):
        row = (f"| {dt:g} | {_num(sim['max'][i])} | {_num(sim['uncertainty_max'][i])} | "
               f"{_num(sim['fraction_below_1'][i])} |")
        if "skipped" not in learned:
            row += (f" {_num(learned['max'][i])} | {_num(learned['p95'][i])} | "
                    f"{_num(learned['fraction_below_1'][i])} |")
        lines.append(row)
    lines.append("")
    if "skipped" in learned:
        lines += [f"Learned: skipped: {learned['skipped']}.", ""]
    return lines


def _sweep(section: dict) -> list[str]:
    lines = ["## Return under a dt sweep", "",
             (f"Discounted return of the deterministic policy from {section['states']} initial "
              f"states (one rollout each, horizon {section['horizon']:.3g} s) at each fixed dt "
              "and under the task's random dt; standard error of the mean over the states. "
              "Method: monte_carlo."), "",
             "| dt | mean return | standard error | truncation bound |", "|---|---|---|---|"]
    for i, dt in enumerate(section["dt_grid"]):
        lines.append(f"| {dt:g} | {_num(section['mean_return'][i])} | "
                     f"{_num(section['standard_error'][i])} | "
                     f"{_num(section['truncation_bound'][i])} |")
    rnd = section["random_dt"]
    lo, hi = rnd["dt_range"]
    lines += [(f"| U({lo:g}, {hi:g}) | {_num(rnd['mean_return'])} | "
              f"{_num(rnd['standard_error'])} | |"), ""]
    return lines


def report_lines(doc: dict) -> list[str]:
    """The report.md lines of the sections in doc (audit.json's dict) that it holds."""
    lines: list[str] = []
    for key, render in (("hjb_residual", _residual), ("model", _model),
                        ("vgi_contraction", _contraction), ("dt_sweep", _sweep)):
        if key in doc:
            lines += render(doc[key])
    return lines


def figures(doc: dict, label: str, title: str) -> dict[str, Figure]:
    """{"contraction": ..., "dt_sweep": ...} for the sections doc holds; `label` names the
    audited policy in the sweep's legend."""
    out = {}
    if "vgi_contraction" in doc:
        c = doc["vgi_contraction"]
        curves = {"simulator (central differences)": (c["simulator"]["max"],
                                                      c["simulator"]["p95"])}
        if "skipped" not in c["learned"]:
            curves["learned next_state"] = (c["learned"]["max"], c["learned"]["p95"])
        out["contraction"] = figs.contraction_figure(c["dt_grid"], curves,
                                                     dt_range=c["dt_range"], title=title)
    if "dt_sweep" in doc:
        s = doc["dt_sweep"]
        out["dt_sweep"] = figs.dt_sweep_figure(
            s["dt_grid"], {label: s["mean_return"]}, None,
            {label: s["random_dt"]["mean_return"]}, s["random_dt"]["dt_range"], title=title)
    return out
