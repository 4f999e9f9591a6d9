"""The audit as text: the terminal summary table and report.md (tables, embedded figures)."""

from __future__ import annotations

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


def _table(header, rows) -> list:
    """Markdown table lines (a '|' inside a cell is escaped)."""
    def cell(c):
        return _fmt(c).replace("|", "\\|")

    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return out


def _plain(header, rows) -> list:
    """Aligned plain-text table lines."""
    cells = [list(header)] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def _section(d, key):
    s = d.get(key, {})
    return None if "skipped" in s else s


def _distribution_rows(d) -> list:
    def get(section, metric, dist):
        s = _section(d, section)
        return None if s is None else s["by_distribution"][dist].get(metric)

    rows = []
    for dist in ("trajectory", "box"):
        gt = d["ground_truth"]["by_distribution"][dist]
        rows.append([dist, gt["n_states"], gt["valid_fraction"],
                     get("value", "rel_l2", dist), get("gradient", "rel_l2", dist),
                     get("gradient", "cosine_mean", dist), get("policy", "rel_l2", dist),
                     get("hjb_residual", "rel_mean_abs", dist)])
    return rows


_DIST_HEADER = ["states", "n", "gt valid", "value rel_l2", "grad rel_l2", "grad cosine",
                "policy rel_l2", "residual rel"]


def _check_rows(d) -> list:
    return [[c["name"], c["value"], f"{c['op']} {_fmt(c['threshold'])}", c["status"]]
            for c in d["verdict"]["checks"]]


def _task_line(d) -> str:
    t = d["task"]
    return (f"task {t['name']}: n = {t['state_dim']}, {t['n_agents']} agents, rho = {t['rho']}, "
            f"dt in [{t['dt_range'][0]}, {t['dt_range'][1]}], u_max = {t['u_max']}")


def _gt_line(d) -> str:
    g = d["ground_truth"]
    cache = g.get("cache") or {}
    methods = ", ".join(f"{k} {v}" for k, v in g["methods"].items())
    hjb = g["self_check"]["hjb_residual"]["rel_mean_abs"]
    return (f"ground truth ({g['method']}): {methods} on trajectory states; "
            f"own HJB residual {_fmt(hjb)} (relative); cache {cache.get('status', '-')}")


def summary_table(d: dict) -> str:
    """The terminal summary."""
    lines = [f"hjbcheck audit of {d['critic']['source']}", _task_line(d), _gt_line(d), ""]
    lines += _plain(_DIST_HEADER, _distribution_rows(d))
    c = d["vgi_contraction"]
    lines += ["", "VGI contraction (max ||A|| per dt)"]
    rows = [["true map", *c["true"]["max"], c["true"]["largest_contracting_dt"]],
            ["first-order", *c["first_order"]["max"], c["first_order"]["largest_contracting_dt"]]]
    if "skipped" not in c["learned"]:
        rows.append(["learned", *c["learned"]["max"], c["learned"]["largest_contracting_dt"]])
    rows.append(["paper bound", *c["paper_bound"], None])
    lines += _plain(["dt", *[_fmt(x) for x in c["dt_grid"]], "largest dt < 1"], rows)
    ln = c["log_norm"]
    lines.append(f"log-norm condition rho = {_fmt(ln['rho'])} > max mu_2(f_x) = "
                 f"{_fmt(ln['mu2_max'])}: {'holds' if ln['condition_holds'] else 'fails'}")
    s = _section(d, "dt_sweep")
    if s is not None:
        lines += ["", f"dt sweep (mean return; optimal {_fmt(s['mean_optimal_return'])})"]
        rows = [[k, *v["mean_return"], v["random_dt"]["mean_return"]]
                for k, v in s["policies"].items()]
        lines += _plain(["dt", *[_fmt(x) for x in s["dt_grid"]], "random dt"], rows)
    lines += ["", "checks"]
    lines += _plain(["check", "value", "threshold", "status"], _check_rows(d))
    v = d["verdict"]
    lines += ["", "verdict: " + ("PASS" if v["pass"] else "FAIL: " + ", ".join(v["failed"]))]
    if "timings" in d:
        lines.append("time: " + ", ".join(f"{k} {t:.2f}s" for k, t in d["timings"].items()))
    return "\n".join(lines)


def report_markdown(d: dict) -> str:
    """report.md: every section as a table, the figures embedded, how each number was made."""
    g = d["ground_truth"]
    st = d["settings"]
    v = d["verdict"]
    out = [f"# hjbcheck audit: {d['task']['name']}", "",
           (f"Critic: `{d['critic']['source']}` (gradients by {d['critic']['differentiation']}, "
           f"{d['critic']['input']} input). Schema `{d['schema']}`."), "",
           f"**Verdict: {'PASS' if v['pass'] else 'FAIL'}**"
           + ("" if v["pass"] else " (failed: " + ", ".join(f"`{n}`" for n in v["failed"]) + ")"),
           "", _task_line(d) + ".", "",
           (f"Settings: {st['states']} states per distribution, seed {st['seed']}, dt grid "
           f"{st['dt_grid']}, policy evaluated at dt = {_fmt(st['policy_dt'])}, rollout horizon "
           f"{_fmt(st['horizon'])} (episode time {_fmt(st['episode_time'])})."), ""]

    out += ["## Checks", "", "Thresholds are the defaults unless set with `--threshold key=value`.",
            ""]
    out += _table(["check", "value", "threshold", "status", "meaning"],
                  [[*r, c["doc"]] for r, c in zip(_check_rows(d), v["checks"])])

    out += ["", "## Ground truth", ""]
    out += [f"- method: {g['method']}; per state on the trajectory distribution: "
            + ", ".join(f"{k} {n}" for k, n in g["methods"].items()),
            (f"- trajectory distribution: {g['state_distributions']['trajectory']} "
            f"(trajectories: {g['trajectories']['method']}, dropped {g['trajectories']['dropped']})"),
            f"- box distribution: {g['state_distributions']['box']}",
            f"- cache: {(g.get('cache') or {}).get('status')} (key `{(g.get('cache') or {}).get('key')}`)"]
    sc = g["self_check"]
    out += ["", ("Self-check (every audit): the HJB residual of the ground truth with the task's "
            "f, r and rho, relative to mean |r|."), ""]
    out += _table(["states", "valid", "rel mean |R*|", "max |R*|"],
                  [[k, g["by_distribution"][k]["valid_fraction"], s["rel_mean_abs"], s["max_abs"]]
                   for k, s in sc["by_distribution"].items()])
    extra = []
    if "care_residual" in sc:
        extra.append(f"CARE relative residual {_fmt(sc['care_residual'])}")
    extra.append(f"trajectory optimisation on {sc['trajopt_states']} states, ok fraction "
                 f"{_fmt(sc['trajopt_ok_fraction'])}")
    out += ["", "; ".join(extra) + "."]

    out += ["", "## Value, gradient, policy, HJB residual", ""]
    out += _table(_DIST_HEADER, _distribution_rows(d))
    out += ["", (f"Gradients by {d['gradient']['differentiation']}. Errors are over the states "
            "with valid ground truth; rel_l2 = ||a - b|| / ||b||. The residual uses "
            f"{d['hjb_residual']['action']} and the true f, r.")]
    p = _section(d, "policy")
    if p is None:
        out += ["", f"Policy: skipped ({d['policy']['skipped']})."]
    else:
        out += ["", (f"Return under the task's random dt: {_fmt(p['return'])} against the optimal "
                f"{_fmt(p['optimal_return'])} (gap {_fmt(p['return_gap'])}), "
                f"{p['return_how']['count']} initial states.")]
    lm = d["hjb_residual"]["learned_model"]
    if "skipped" in lm:
        out += ["", f"Residual with the learned model: skipped ({lm['skipped']})."]
    else:
        out += ["", (f"Residual with the learned model: relative {_fmt(lm['rel_mean_abs'])}, "
                f"max {_fmt(lm['max_abs'])}.")]
    if "residual_map" in d.get("figures", {}):
        sl = d["hjb_residual"]["slice"]
        out += ["", (f"Slice over x[{sl['dims'][0]}], x[{sl['dims'][1]}] (other coordinates 0), "
                f"{sl['resolution']}x{sl['resolution']} grid:"), "",
                f"![HJB residual]({d['figures']['residual_map']})", "",
                f"![gradient error]({d['figures']['gradient_error_map']})"]

    out += ["", "## Learned model", ""]
    m = _section(d, "model")
    if m is None:
        out.append(f"Skipped ({d['model']['skipped']}).")
    else:
        rows = [[k, *(s[c] for c in ("dynamics_rel_l2", "next_state_rel_l2", "rate_rel_l2",
                                     "jacobian_rel_l2", "reward_rel_l2",
                                     "reward_grad_rel_l2"))]
                for k, s in m["by_distribution"].items()]
        out += _table(["states", "dynamics", "next state", "rate", "jacobian", "reward",
                       "reward gradient"], rows)
        out += ["", "; ".join(f"{k}: {t}" for k, t in m["normalisation"].items()) + "."]

    c = d["vgi_contraction"]
    out += ["", "## VGI contraction", "",
            ("Modulus ||A||_2 = e^{-rho dt} ||dx'/dx||_2 over "
            f"{c['count']} states ({c['method']}); the paper's bound e^{{-rho dt}}(1 + L_f dt) "
            f"with L_f = {_fmt(c['lipschitz_f'])}. The bound tends to 1 as dt -> 0, so a small dt "
            "does not make it < 1; the log-norm condition decides."), ""]
    rows = [["true map (max)", *c["true"]["max"], c["true"]["largest_contracting_dt"]],
            ["true map (p95)", *c["true"]["p95"], None],
            ["first-order (max)", *c["first_order"]["max"],
             c["first_order"]["largest_contracting_dt"]]]
    if "skipped" not in c["learned"]:
        rows += [["learned (max)", *c["learned"]["max"], c["learned"]["largest_contracting_dt"]],
                 ["learned (p95)", *c["learned"]["p95"], None]]
    rows.append(["paper bound", *c["paper_bound"], None])
    out += _table(["dt", *[_fmt(x) for x in c["dt_grid"]], "largest dt < 1"], rows)
    ln = c["log_norm"]
    out += ["", (f"Log-norm condition: rho = {_fmt(ln['rho'])} > max mu_2(f_x) = "
            f"{_fmt(ln['mu2_max'])}: **{'holds' if ln['condition_holds'] else 'fails'}** "
            f"({ln['meaning']})."), ""]
    fp = c["fixed_point"]
    out += [(f"VGI fixed point ({fp['method']}) along {fp['count']} compared states of optimal "
            f"trajectories, horizon {_fmt(fp['horizon'])}, against grad V* (relative L2):"), ""]
    has_learned = any("learned_rel_l2" in r for r in fp["by_dt"])
    out += _table(["dt", "true model", *(["learned model"] if has_learned else [])],
                  [[r["dt"], r["true_rel_l2"], *([r["learned_rel_l2"]] if has_learned else [])]
                   for r in fp["by_dt"]])
    if "contraction" in d.get("figures", {}):
        out += ["", f"![contraction]({d['figures']['contraction']})"]

    out += ["", "## dt sensitivity", ""]
    s = _section(d, "dt_sweep")
    if s is None:
        out.append(f"Skipped ({d['dt_sweep']['skipped']}).")
    else:
        rows = [[k, *v["mean_return"], v["random_dt"]["mean_return"]]
                for k, v in s["policies"].items()]
        rows.append(["optimal V*(x0)", *[s["mean_optimal_return"]] * (len(s["dt_grid"]) + 1)])
        out += _table(["dt", *[_fmt(x) for x in s["dt_grid"]], "random dt"], rows)
        out += ["", (f"Mean discounted return over {s['count']} initial states, horizon "
                f"{_fmt(s['horizon'])}, zero-order hold."), ""]
        if "dt_sweep" in d.get("figures", {}):
            out += [f"![dt sweep]({d['figures']['dt_sweep']})"]

    if "timings" in d:
        out += ["", "## Time", ""]
        out += _table(["part", "seconds"], [[k, t] for k, t in d["timings"].items()])
        cost = g.get("uncached_cost_s") or {}
        if cost:
            out += ["", "Computing the ground truth without the cache took: "
                    + ", ".join(f"{k} {t:.2f} s" for k, t in cost.items()) + "."]
    return "\n".join(out) + "\n"
