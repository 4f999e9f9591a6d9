"""VGI contraction (paper Theorem "Convergence of VGI") and the VGI fixed point along trajectories.

The VGI map (paper eq. vgi_eq) is affine in the next-state gradient,

    G(zeta) = grad_x r(x, u) dt + A zeta,     A(x, u, dt) = e^{-rho dt} (dx'/dx)',

so it contracts where the modulus ||A||_2 = e^{-rho dt} ||dx'/dx||_2 < 1 (the contraction_modulus).
The paper bounds it with the first-order map dx'/dx ~ I + f_x dt by

    e^{-rho dt} (1 + L_f dt),      L_f = max ||f_x||_2,

a bound that tends to 1 as dt -> 0, from above whenever L_f > rho: a small dt does not make
it < 1, only rho > L_f does. The sharper condition is the logarithmic norm: for the exact map,
||dx'/dx||_2 <= exp(integral of mu_2(f_x) over the step), mu_2(M) = lambda_max((M + M')/2), so

    rho > max mu_2(f_x)   =>   e^{-rho dt} ||dx'/dx||_2 < 1 for every dt

(along the step's trajectory; here evaluated over the audit's states, so a sufficient condition
on them, not a proof for the whole space).

The fixed point along a trajectory x_0, x_1, ... (x_k at time k dt) is the backward sweep
g_k = grad_x r(x_k, u_k) dt + A_k g_{k+1} from g_K = 0 at a horizon where the discounted tail is
negligible; with the exact model it tends to grad V* as dt -> 0 (a left Riemann sum of the
costate integral), and its distance from grad V* at a given dt is the bias of VGI targets there.

The audit's vgi_contraction section (`contraction_section`) has the modulus per grid dt of the
exact, first-order and learned maps over the audit's states, the paper's bound, the log-norm
condition and the fixed point per dt (`fixed_point_section`).
"""

from __future__ import annotations

import numpy as np

from analytic.problem import Problem
from hjbcheck.audit import callables
from hjbcheck.audit.callables import Audited
from hjbcheck.audit.metrics import finite_or_none, rel_l2
from hjbcheck.audit.records import Sampled, Skipped
from hjbcheck.audit.reference import Reference
from hjbcheck.audit.sections import (
    PRIMARY,
    AuditSettings,
    ContractionSection,
    FixedPointRow,
    FixedPointSection,
    LogNorm,
    ModulusCurve,
)

__all__ = [
    "contraction_modulus",
    "contraction_section",
    "fixed_point_section",
    "largest_contracting_dt",
    "log_norm",
    "log_norm_meaning",
    "modulus_summary",
    "paper_bound",
    "vgi_fixed_point",
]


def contraction_modulus(step_jacobian: np.ndarray, rho: float, dt) -> np.ndarray:
    """e^{-rho dt} ||dx'/dx||_2 per state: (M, n, n), dt scalar or (M,) -> (M,)."""
    norms = np.linalg.norm(step_jacobian, ord=2, axis=(1, 2))
    return np.exp(-rho * np.asarray(dt, dtype=float)) * norms


def paper_bound(lipschitz: float, rho: float, dt) -> np.ndarray:
    """The paper's bound e^{-rho dt} (1 + L_f dt)."""
    dt = np.asarray(dt, dtype=float)
    return np.exp(-rho * dt) * (1.0 + lipschitz * dt)


def log_norm(f_x: np.ndarray) -> np.ndarray:
    """mu_2(f_x) = largest eigenvalue of (f_x + f_x')/2, per state: (M, n, n) -> (M,)."""
    return np.linalg.eigvalsh(0.5 * (f_x + np.swapaxes(f_x, 1, 2)))[:, -1]


def log_norm_meaning(holds: bool) -> str:
    """What the log-norm test's outcome says (it is sufficient for contraction, not necessary)."""
    if holds:
        return "rho > max mu_2(f_x): the exact map contracts at every dt (on these states)"
    return ("rho <= max mu_2(f_x): a sufficient test only, so no conclusion; the modulus per dt "
            "says where the exact map contracts")


def largest_contracting_dt(dt_grid, max_modulus) -> float | None:
    """The largest grid dt such that max ||A|| < 1 at it and at every smaller grid dt."""
    best = None
    for dt, m in sorted(zip(dt_grid, max_modulus)):
        if m is None or not m < 1.0:
            break
        best = float(dt)
    return best


def modulus_summary(dt_grid, moduli: list) -> dict:
    """max and p95 of the modulus per dt, and the largest contracting grid dt."""
    mx = [finite_or_none(np.max(m)) for m in moduli]
    return {
        "max": mx,
        "p95": [finite_or_none(np.percentile(m, 95)) for m in moduli],
        "largest_contracting_dt": largest_contracting_dt(dt_grid, mx),
    }


def vgi_fixed_point(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The backward sweep g_k = b_k + A_k g_{k+1}, g_K = 0.

    Parameters
    ----------
    A : ndarray (J, K, n, n)
        A_k = e^{-rho dt} (dx_{k+1}/dx_k)' along each of J trajectories.
    b : ndarray (J, K, n)
        b_k = grad_x r(x_k, u_k) dt.

    Returns
    -------
    ndarray (J, K, n)
        g_k for k = 0..K-1.
    """
    J, K, n = b.shape
    g = np.zeros((J, K, n))
    nxt = np.zeros((J, n))
    for k in range(K - 1, -1, -1):  # a recursion in k; batched over trajectories
        nxt = b[:, k] + np.einsum("jab,jb->ja", A[:, k], nxt)
        g[:, k] = nxt
    return g


def _contraction_states(ref: Reference, fns: Audited, dt_policy: float):
    """The states of every distribution with valid ground truth and the actions there (the
    policy's, else u*)."""
    X, U = [], []
    for truth in ref.distributions.values():
        v = truth.valid
        X.append(truth.states[v])
        U.append(truth.control[v] if fns.policy is None else fns.policy(truth.states[v],
                                                                         dt_policy))
    return np.concatenate(X), np.concatenate(U)


def _curve(grid, moduli, label: str) -> ModulusCurve:
    return ModulusCurve(**modulus_summary(grid, moduli), map=label)


def _true_jacobians(true_next, X, U, dt):
    """dx'/dx of the exact one-step map at (X, U, dt): (M, n, n)."""
    dts = np.broadcast_to(np.asarray(dt, float), (X.shape[0],))
    return true_next.value_and_jacobian(X, U, dts)[1]


def contraction_section(task: Problem, ref: Reference, fns: Audited, cfg: AuditSettings
                        ) -> ContractionSection:
    """The contraction modulus per grid dt of the exact, first-order and learned maps, the
    paper's bound, the log-norm condition and the VGI fixed point.

    Parameters
    ----------
    task, ref, fns, cfg : Problem, Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    """
    mod = fns.models
    grid = cfg.dt_grid
    X, U = _contraction_states(ref, fns, cfg.policy_dt)
    eye = np.eye(task.state_dim)[None]

    def per_state(Xc, Uc):
        """||f_x||_2, mu_2(f_x) and the moduli per dt of a chunk: (M,) numbers only, so that no
        (M, n, n) Jacobian of all states is ever held."""
        f_x = task.jacobians(Xc, Uc)["f_x"]
        out = {"L_f": np.linalg.norm(f_x, ord=2, axis=(1, 2)), "mu": log_norm(f_x)}
        for k, dt in enumerate(grid):
            out[f"true.{k}"] = contraction_modulus(
                _true_jacobians(fns.true_next, Xc, Uc, dt), task.rho, dt)
            out[f"first.{k}"] = contraction_modulus(eye + dt * f_x, task.rho, dt)
            if mod is not None:
                Jl = mod.next_state.value_and_jacobian(Xc, Uc, np.full(Xc.shape[0], dt))[1]
                out[f"learned.{k}"] = contraction_modulus(Jl, task.rho, dt)
        return out

    rows = callables.in_chunks(per_state, (X, U))
    L_f = float(np.max(rows["L_f"]))
    mu = rows["mu"]
    holds = bool(task.rho > mu.max())
    true_mod = [rows[f"true.{k}"] for k in range(len(grid))]
    first_mod = [rows[f"first.{k}"] for k in range(len(grid))]
    learned_mod = [rows[f"learned.{k}"] for k in range(len(grid))] if mod is not None else []
    learned: ModulusCurve | Skipped = (_curve(grid, learned_mod, "learned next_state")
                                       if mod is not None else Skipped("no models given"))
    in_range = [i for i, dt in enumerate(grid) if task.dt_range[0] <= dt <= task.dt_range[1]]
    learned_max: float | None | Skipped = Skipped("no models given")
    if isinstance(learned, ModulusCurve):
        in_range_max = [learned.max[i] for i in in_range]
        learned_max = (Skipped("no grid dt in the task's dt range") if not in_range_max
                       else None if None in in_range_max
                       else max(m for m in in_range_max if m is not None))
    return ContractionSection(
        dt_grid=list(grid),
        true=_curve(grid, true_mod, "exact one-step map"),
        first_order=_curve(grid, first_mod, "I + f_x dt"),
        learned=learned,
        paper_bound=[finite_or_none(b) for b in paper_bound(L_f, task.rho, grid)],
        lipschitz_f=L_f,
        log_norm=LogNorm(mu2_max=finite_or_none(mu.max()), rho=task.rho,
                         condition_holds=holds, meaning=log_norm_meaning(holds)),
        learned_max_in_dt_range=learned_max,
        fixed_point=fixed_point_section(task, ref, fns, cfg.seed),
        **Sampled.how(" + ".join(ref.distributions), X.shape[0], cfg.seed,
                      "spectral norm; actions: " + ("policy" if fns.policy is not None
                                                    else "u*")),
    )


def fixed_point_section(task: Problem, ref: Reference, fns: Audited, seed: int
                        ) -> FixedPointSection:
    """The VGI fixed point along optimal trajectories, per dt, against grad V*.

    Parameters
    ----------
    task : Problem
        The audited task.
    ref : Reference
        The reference data, whose fixed_point paths are swept.
    fns : Audited
        The true one-step map and, where given, the learned models.
    seed : int
        The audit's seed (recorded: the paths are the reference's).
    """
    mod, true_next = fns.models, fns.true_next
    rows = []
    task_dt = float(np.mean(task.dt_range))
    for path in ref.fixed_point:
        J, K, n = path.states.shape
        X = path.states.reshape(-1, n)
        U = path.controls.reshape(J * K, -1)
        dts = np.full(X.shape[0], path.dt)
        decay = np.exp(-task.rho * path.dt)
        valid = path.truth.valid.reshape(J, -1)
        g_true = path.truth.grad.reshape(J, -1, n)
        models = [("true", true_next,
                   lambda X, U: callables.in_chunks(task.jacobians, (X, U))["r_x"])]
        if mod is not None:
            models.append(("learned", mod.next_state,
                           lambda X, U: mod.reward.value_and_jacobian(X, U)[1].reshape(X.shape)))
        errors = {}
        for label, step_fn, reward_grad in models:
            Jac = step_fn.value_and_jacobian(X, U, dts)[1].reshape(J, K, n, n)
            A = decay * np.swapaxes(Jac, 2, 3)
            b = reward_grad(X, U).reshape(J, K, n) * path.dt
            g = vgi_fixed_point(A, b)[:, path.compare]
            errors[f"{label}_rel_l2"] = finite_or_none(rel_l2(g[valid], g_true[valid]))
        rows.append(FixedPointRow(dt=path.dt, steps=K, trajectories=J, **errors))
    out = FixedPointSection(
        by_dt=rows,
        **Sampled.how(f"optimal trajectories (the first of the {PRIMARY} distribution)",
                      sum(int(p.truth.valid.sum()) for p in ref.fixed_point), seed,
                      "backward sweep g_k = r_x dt + e^{-rho dt} (dx'/dx)' g_{k+1}, g_K = 0"),
        horizon=ref.horizon,
        compared_in=[0.0, ref.episode_time])
    if rows:
        nearest = min(rows, key=lambda e: abs(e.dt - task_dt))
        out.task_dt = nearest.dt
        out.true_rel_l2_at_task_dt = nearest.true_rel_l2
        if mod is not None:
            out.learned_rel_l2_at_task_dt = nearest.learned_rel_l2
    return out
