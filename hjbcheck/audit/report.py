"""The audit as text: the terminal summary table and report.md (tables, embedded figures)."""

from __future__ import annotations

from hjbcheck.audit.contraction import log_norm_meaning
from hjbcheck.audit.records import Skipped
from hjbcheck.audit.sections import (
    Audit,
    ComparedRun,
    ContractionSection,
    DtSweepSection,
    LogNorm,
    ModulusCurve,
    SweepCurve,
    TruthCoverage,
)
from hjbcheck.audit.verdict import CHECKS

__all__ = ["report_markdown", "summary_table"]


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if x == 0.0:
            return "0"
        if abs(x) >= 1e4 or abs(x) < 1e-3:
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return str(x)


def _markdown_table(header, rows) -> list:
    """Markdown table lines (a '|' inside a cell is escaped)."""
    def cell(c):
        return _fmt(c).replace("|", "\\|")

    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return out


def _text_table(header, rows) -> list:
    """Aligned plain-text table lines (the terminal summary)."""
    cells = [list(header)] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def _measured(section):
    """The section, or None where it was skipped."""
    return None if isinstance(section, Skipped) else section


def _checked(a: Audit, dist: str) -> bool:
    """Does a check of the verdict (not skipped) read this distribution's numbers?"""
    return any(c.status != "skipped" and dist in CHECKS[c.name].reads
               for c in a.verdict.checks if c.name in CHECKS)


def _distribution_rows(a: Audit) -> list:
    def get(section, metric, dist):
        s = _measured(section)
        return None if s is None else getattr(s.by_distribution[dist], metric)

    rows = []
    for dist in ("trajectory", "box"):
        gt = a.ground_truth.by_distribution[dist]
        rows.append([dist, gt.n_states, gt.valid_fraction,
                     get(a.value, "rel_l2", dist), get(a.gradient, "rel_l2", dist),
                     get(a.gradient, "cosine_mean", dist), get(a.policy, "rel_l2", dist),
                     get(a.hjb_residual, "rel_mean_abs", dist),
                     "yes" if _checked(a, dist) else "no (reported)"])
    return rows


_DIST_HEADER = ["states", "n", "gt valid", "value rel_l2", "grad rel_l2", "grad cosine",
                "policy rel_l2", "residual rel", "checked"]


def _check_rows(a: Audit) -> list:
    return [[c.name, c.value, f"{c.op} {_fmt(c.threshold)}", c.status]
            for c in a.verdict.checks]


def _task_line(a: Audit) -> str:
    t = a.task
    return (f"task {t.name}: n = {t.state_dim}, {t.n_agents} agents, rho = {t.rho}, "
            f"dt in [{t.dt_range[0]}, {t.dt_range[1]}], u_max = {t.u_max}")


def _cache(a: Audit) -> dict:
    return a.ground_truth.cache or {}


def _methods(coverage: TruthCoverage) -> str:
    """"lqr 12, trajopt 4 (valid: lqr 12, trajopt 1; 3 excluded)": states per method, and
    where some are invalid, the valid ones (every metric's states) and how many are left out."""
    text = ", ".join(f"{k} {v}" for k, v in coverage.method.items())
    valid = coverage.valid_by_method
    if isinstance(valid, Skipped):  # an audit.json written before the valid counts
        return text
    excluded = coverage.n_states - sum(valid.values())
    if excluded:
        text += (" (valid: " + ", ".join(f"{k} {v}" for k, v in valid.items())
                 + f"; {excluded} excluded from every metric)")
    return text


def _gt_line(a: Audit) -> str:
    g = a.ground_truth
    hjb = g.self_check.hjb_residual.rel_mean_abs
    return (f"ground truth ({g.method}): {_methods(g.primary_metrics)} on {g.primary} states; "
            f"own HJB residual {_fmt(hjb)} (relative); cache {_cache(a).get('status', '-')}")


def _dt_limit(curve: ModulusCurve, grid) -> str:
    """The largest contracting grid dt, saying so where the grid ended before the modulus did."""
    dt = curve.largest_contracting_dt
    if dt is None:
        return f"none (not at dt {_fmt(min(grid))})"
    if dt >= max(grid):
        return f">= {_fmt(dt)} (grid end)"
    return _fmt(dt)


def _contraction_rows(c: ContractionSection, p95: bool) -> list:
    rows = []
    for label, curve in (("true map", c.true), ("first-order", c.first_order),
                         ("learned", c.learned)):
        if not isinstance(curve, ModulusCurve):
            continue
        rows.append([f"{label} (max)" if p95 else label, *curve.max,
                     _dt_limit(curve, c.dt_grid)])
        if p95 and label != "first-order":
            rows.append([f"{label} (p95)", *curve.p95, None])
    rows.append(["paper bound", *c.paper_bound, None])
    return rows


def _log_norm_line(ln: LogNorm) -> str:
    # the explanation follows the outcome (a /1 file may hold the old, fixed text)
    return (f"log-norm condition rho = {_fmt(ln.rho)} > max mu_2(f_x) = {_fmt(ln.mu2_max)}: "
            f"{'holds' if ln.condition_holds else 'fails'}; "
            f"{log_norm_meaning(ln.condition_holds).partition(': ')[2]}")


def _sweep_rows(s: DtSweepSection) -> list:
    return [[k, *v.mean_return, v.random_dt.mean_return] for k, v in s.policies.items()]


_COMPARED_HEADER = ["run", "value rel_l2", "grad rel_l2", "grad cosine", "policy rel_l2",
                    "return gap", "residual rel", "verdict"]


def _compared_rows(a: Audit) -> list:
    """This run and the compared ones, each by its own audit on the same states."""
    if not isinstance(a.compared, dict):
        return []
    rows = [ComparedRun.of(a)]
    labels = ["audited"] + list(a.compared)
    rows += list(a.compared.values())

    def cell(x):
        return "-" if isinstance(x, Skipped) else x

    return [[label, r.value_rel_l2, r.gradient_rel_l2, r.gradient_cosine_mean,
             cell(r.policy_rel_l2), cell(r.return_gap), r.residual_rel_mean_abs,
             "PASS" if r.passed else f"FAIL ({len(r.failed)} checks)"]
            for label, r in zip(labels, rows)]


def summary_table(a: Audit) -> str:
    """The terminal summary."""
    lines = [f"hjbcheck audit of {a.critic.source}", _task_line(a), _gt_line(a), ""]
    lines += _text_table(_DIST_HEADER, _distribution_rows(a))
    c = a.vgi_contraction
    lines += ["", "VGI contraction (max ||A|| per dt)"]
    lines += _text_table(["dt", *[_fmt(x) for x in c.dt_grid], "max ||A|| < 1 up to"],
                    _contraction_rows(c, p95=False))
    lines.append(_log_norm_line(c.log_norm))
    s = _measured(a.dt_sweep)
    if s is not None:
        lines += ["", f"dt sweep (mean return; optimal {_fmt(s.mean_optimal_return)})"]
        lines += _text_table(["dt", *[_fmt(x) for x in s.dt_grid], "random dt"], _sweep_rows(s))
    compared = _compared_rows(a)
    if compared:
        lines += ["", f"compared runs (each critic audited on the same {a.value.primary} states)"]
        lines += _text_table(_COMPARED_HEADER, compared)
    lines += ["", "checks"]
    lines += _text_table(["check", "value", "threshold", "status"], _check_rows(a))
    v = a.verdict
    lines += ["", "verdict: " + ("PASS" if v.passed else "FAIL: " + ", ".join(v.failed))]
    if isinstance(a.timings, dict):
        lines.append("time: " + ", ".join(f"{k} {t:.2f}s" for k, t in a.timings.items()))
    return "\n".join(lines)


def report_markdown(a: Audit) -> str:
    """report.md: every section as a table, the figures embedded, how each number was made."""
    g = a.ground_truth
    st = a.settings
    v = a.verdict
    figures = a.figures if isinstance(a.figures, dict) else {}
    out = [f"# hjbcheck audit: {a.task.name}", "",
           (f"Critic: `{a.critic.source}` ("
            + (f"trained by {a.critic.algorithm}; " if a.critic.algorithm else "")
            + f"gradients by {a.critic.differentiation}, {a.critic.input} input). "
            f"Schema `{a.schema}`."), "",
           f"**Verdict: {'PASS' if v.passed else 'FAIL'}**"
           + ("" if v.passed else " (failed: " + ", ".join(f"`{n}`" for n in v.failed) + ")"),
           "", _task_line(a) + ".", "",
           (f"Settings: {st.states} states per distribution, seed {st.seed}, dt grid "
           f"{list(st.dt_grid)}, policy evaluated at dt = {_fmt(st.policy_dt)}, rollout horizon "
           f"{_fmt(st.horizon)} (episode time {_fmt(st.episode_time)})."), ""]

    out += ["## Checks", "", "Thresholds are the defaults unless set with `--threshold key=value`.",
            ""]
    out += _markdown_table(["check", "value", "threshold", "status", "meaning"],
                  [[*r, c.doc] for r, c in zip(_check_rows(a), v.checks)])

    out += ["", "## Ground truth", ""]
    cache = _cache(a)
    out += [f"- method: {g.method}; per state on the {g.primary} distribution: "
            + _methods(g.primary_metrics),
            (f"- trajectory distribution: {g.state_distributions['trajectory']} "
            f"(trajectories: {g.trajectories['method']}, dropped {g.trajectories['dropped']})"),
            f"- box distribution: {g.state_distributions['box']}",
            f"- cache: {cache.get('status')} (key `{cache.get('key')}`)"]
    sc = g.self_check
    out += ["", ("Self-check (every audit): the HJB residual of the ground truth with the task's "
            "f, r and rho, relative to mean |r|."), ""]
    out += _markdown_table(["states", "valid", "rel mean |R*|", "max |R*|"],
                  [[k, g.by_distribution[k].valid_fraction, s.rel_mean_abs, s.max_abs]
                   for k, s in sc.by_distribution.items()])
    extra = []
    if not isinstance(sc.care_residual, Skipped):
        extra.append(f"CARE relative residual {_fmt(sc.care_residual)}")
    extra.append(f"trajectory optimisation on {sc.trajopt_states} states, ok fraction "
                 f"{_fmt(sc.trajopt_ok_fraction)}")
    out += ["", "; ".join(extra) + "."]

    out += ["", "## Value, gradient, policy, HJB residual", ""]
    out += _markdown_table(_DIST_HEADER, _distribution_rows(a))
    out += ["", (f"Gradients by {a.gradient.primary_metrics.differentiation}. Errors are over "
            "the states with valid ground truth; rel_l2 = ||a - b|| / ||b||. The residual uses "
            f"{a.hjb_residual.action} and the true f, r.")]
    p = a.policy
    if isinstance(p, Skipped):
        out += ["", f"Policy: skipped ({p.reason})."]
    else:
        out += ["", (f"Return under the task's random dt: {_fmt(p.return_)} against the optimal "
                f"{_fmt(p.optimal_return)} (gap {_fmt(p.return_gap)}), "
                f"{p.return_how.count} initial states.")]
    lm = a.hjb_residual.learned_model
    if isinstance(lm, Skipped):
        out += ["", f"Residual with the learned model: skipped ({lm.reason})."]
    else:
        lp = lm.primary_metrics
        out += ["", (f"Residual with the learned model: relative {_fmt(lp.rel_mean_abs)}, "
                f"max {_fmt(lp.max_abs)}.")]
    if "residual_map" in figures:
        sl = a.hjb_residual.slice
        names = a.task.names()
        out += ["", (f"Slice over {names[sl.dims[0]]}, {names[sl.dims[1]]} (state coordinates "
                f"{sl.dims[0]}, {sl.dims[1]}; the others 0), {sl.resolution}x{sl.resolution} "
                "grid; the dashed outline is the hull of the trajectory states projected onto "
                "these two coordinates:"), "",
                f"![HJB residual]({figures['residual_map']})"]
        if "gradient_error_map" in figures:
            out += ["", f"![value and gradient error]({figures['gradient_error_map']})"]

    out += ["", "## Learned model", ""]
    m = a.model
    if isinstance(m, Skipped):
        out.append(f"Skipped ({m.reason}).")
    else:
        rows = [[k, s.dynamics_rel_l2, s.next_state_rel_l2, s.rate_rel_l2, s.jacobian_rel_l2,
                 s.reward_rel_l2, s.reward_grad_rel_l2] for k, s in m.by_distribution.items()]
        out += _markdown_table(["states", "dynamics", "next state", "rate", "jacobian", "reward",
                       "reward gradient"], rows)
        out += ["", "; ".join(f"{k}: {t}" for k, t in m.normalisation.items()) + "."]

    c = a.vgi_contraction
    out += ["", "## VGI contraction", "",
            ("Modulus ||A||_2 = e^{-rho dt} ||dx'/dx||_2 over "
            f"{c.count} states ({c.method}); the paper's bound e^{{-rho dt}}(1 + L_f dt) "
            f"with L_f = {_fmt(c.lipschitz_f)}. The bound tends to 1 as dt -> 0, so a small dt "
            "does not make it < 1; the log-norm condition decides."), ""]
    out += _markdown_table(["dt", *[_fmt(x) for x in c.dt_grid], "max ||A|| < 1 up to"],
                  _contraction_rows(c, p95=True))
    ln = c.log_norm
    out += ["", (f"Log-norm condition: rho = {_fmt(ln.rho)} > max mu_2(f_x) = "
            f"{_fmt(ln.mu2_max)}: **{'holds' if ln.condition_holds else 'fails'}** "
            f"({log_norm_meaning(ln.condition_holds).partition(': ')[2]})."), ""]
    fp = c.fixed_point
    out += [(f"VGI fixed point ({fp.method}) along {fp.count} compared states of optimal "
            f"trajectories, horizon {_fmt(fp.horizon)}, against grad V* (relative L2):"), ""]
    has_learned = any(not isinstance(r.learned_rel_l2, Skipped) for r in fp.by_dt)
    out += _markdown_table(["dt", "true model", *(["learned model"] if has_learned else [])],
                  [[r.dt, r.true_rel_l2, *([r.learned_rel_l2] if has_learned else [])]
                   for r in fp.by_dt])
    if "contraction" in figures:
        out += ["", f"![contraction]({figures['contraction']})"]

    out += ["", "## dt sensitivity", ""]
    s = a.dt_sweep
    if isinstance(s, Skipped):
        out.append(f"Skipped ({s.reason}).")
    else:
        rows = _sweep_rows(s)
        if isinstance(s.lqr_law, SweepCurve):
            rows.append(["LQR law clip(-Kx)", *s.lqr_law.mean_return,
                         s.lqr_law.random_dt.mean_return])
        rows.append(["optimal V*(x0)", *[s.mean_optimal_return] * (len(s.dt_grid) + 1)])
        out += _markdown_table(["dt", *[_fmt(x) for x in s.dt_grid], "random dt"], rows)
        out += ["", (f"Mean discounted return over {s.count} initial states, horizon "
                f"{_fmt(s.horizon)}, zero-order hold."), ""]
        if "dt_sweep" in figures:
            out += [f"![dt sweep]({figures['dt_sweep']})"]

    compared = _compared_rows(a)
    if compared:
        out += ["", "## Compared runs", "",
                (f"Each compared run's critic, policy and models audited like this one: the same "
                 f"{a.value.primary} states and ground truth, the same thresholds."), ""]
        out += _markdown_table(_COMPARED_HEADER, compared)
        out += [""] + [f"- {label}: `{r.source}`" for label, r in
                       (a.compared.items() if isinstance(a.compared, dict) else ())]

    if isinstance(a.timings, dict):
        out += ["", "## Time", ""]
        out += _markdown_table(["part", "seconds"], [[k, t] for k, t in a.timings.items()])
        cost = g.uncached_cost_s or {}
        if cost:
            out += ["", "Computing the ground truth without the cache took: "
                    + ", ".join(f"{k} {t:.2f} s" for k, t in cost.items()) + "."]
    return "\n".join(out) + "\n"
