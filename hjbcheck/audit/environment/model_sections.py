"""The environment audit's model-based sections: HJB residual, model accuracy, VGI contraction, dt.

Beside the Monte-Carlo value and gradient (hjbcheck.audit.environment.monte_carlo), a run of a
task without analytic truth is audited at the same states, those along its own deterministic
policy's trajectories (monte_carlo.sample_states), with the actions u = clip(pi(x, dt_mid)) at
the middle of the task's dt range. The reference is the simulator itself, differenced
(hjbcheck.audit.environment.finite_differences), and every number comes with the error of that
estimate. Each section is a typed record (hjbcheck.audit.environment.sections).

- `residual_section`: the HJB residual R = r(x, u) + grad V(x) . f(x, u) - rho V(x), once with
  the simulator's drift (finite differences, step checked by halving) and its reward rate, and
  once with the run's learned models (f_hat = rate(x, u, dt=0), as VIP takes it, and r_hat;
  absent with the reason for a model-free algorithm): mean, RMS, quantiles, normalised by
  rho mean |V| over the states (a per-state ratio is unbounded where V crosses 0). The
  simulator residual's uncertainty per state is sum_i |dV/dx_i| err(f_i).
- `model_section`: the learned one-step map against the simulator's, over a grid of dt that
  covers the task's range and beyond: the increment x' - x (relative L2 error, per coordinate
  group), the Jacobian dx'/dx - I (against central differences of the simulator, with their
  error), and at dt = 0 the learned rate against the simulator's drift; the reward model's
  rate against the simulator's.
- `contraction_section`: the VGI map's modulus ||A||_2 = e^{-rho dt} ||dx'/dx||_2 per dt
  (hjbcheck.audit.contraction, the analytic audit's math) with the learned Jacobian and with
  the simulator's (whose error bounds the modulus's: | ||J||_2 - ||J_est||_2 | <= ||J -
  J_est||_F), and the fraction of states where it is < 1.
- `dt_sweep_section`: the deterministic policy's discounted return from initial states at each
  fixed dt of a grid (hjbcheck.tasks.rollout) and under the task's own random dt, with
  the standard error of the mean over the states and the truncation bound. Beside each,
  the zero action's and the task's scripted policy's on the same rollouts (baselines).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit import contraction as vgi
from hjbcheck.audit.callables import BatchFunction, require_finite
from hjbcheck.audit.environment import baselines
from hjbcheck.audit.environment.finite_differences import (
    Drift,
    StepJacobian,
    check_dts,
    simulator_drift,
    simulator_jacobian,
    time_grid,
)
from hjbcheck.audit.environment.monte_carlo import (
    Policy,
    coordinate_groups,
    critic_of,
    sample_states,
)
from hjbcheck.audit.environment.pathwise import (
    PATHWISE_STATES,
    PATHWISE_TAIL,
    pathwise_section,
    policy_jacobian_of,
)
from hjbcheck.audit.environment.references import FIXED_REPEATS, audit_run
from hjbcheck.audit.environment.repeats import GRADIENT_AUTO_START, GRADIENT_REPEATS
from hjbcheck.audit.environment.sections import (
    Contraction,
    ContractionCurve,
    DtSweep,
    EnvironmentSections,
    GradientComparison,
    HJBResidual,
    LearnedResidual,
    ModelAccuracy,
    ModelRow,
    RandomDtSweep,
    RateError,
    SimulatorContraction,
    SimulatorResidual,
    StepError,
    ValueComparison,
)
from hjbcheck.audit.metrics import finite_or_none, rel_l2
from hjbcheck.audit.records import Skipped
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import EnvironmentTask
from hjbcheck.tasks.rollout import DtLaw, rollout

__all__ = [
    "MAX_SWEEP_STEPS",
    "LearnedModels",
    "audit_environment",
    "contraction_section",
    "default_dts",
    "dt_sweep_section",
    "model_based_sections",
    "model_section",
    "residual_section",
    "residual_statistics",
]

Groups = Mapping[str, Sequence[int]]
QUANTILES = (5, 25, 50, 75, 95)
# Steps per rollout of the dt sweep: beyond this a dt is a typo (1e-6 for 1e-2), not a study.
MAX_SWEEP_STEPS = 100_000


def default_dts(env: EnvironmentTask) -> list[float]:
    """dt_min / 2, dt_min, the middle, dt_max, 1.5 dt_max and 2 dt_max of the task's range,
    on its time grid (whole frames, at least one).

    Parameters
    ----------
    env : EnvironmentTask
        Its dt_range and time grid (`finite_differences.time_grid`).
    """
    lo, hi = env.dt_range
    dts = [lo / 2, lo, (lo + hi) / 2, hi, 1.5 * hi, 2 * hi]
    grid = time_grid(env)
    if grid is not None:
        dts = [max(1, round(dt / grid)) * grid for dt in dts]
    # 12 digits: 1.5 x 0.15 is 0.225 in the report, not 0.22499999999999998
    return check_dts(env, [float(f"{dt:.12g}") for dt in dts], "the default dt grid")


class LearnedModels:
    """A run's learned (dynamics, reward) models as numpy functions (BatchFunction), probed.

    Parameters
    ----------
    models : (dynamics, reward)
        Objects with next_state(x, u, dt), rate(x, u, dt) and reward(x, u).
    probe_x, probe_u : ndarray
        A small batch to find the input kind on.
    probe_dt : float
    device : str
    """

    def __init__(self, models, probe_x: np.ndarray, probe_u: np.ndarray, probe_dt: float,
                 device="cpu"):
        dynamics, reward = models
        n = probe_x.shape[1]
        dt = np.full(len(probe_x), float(probe_dt))
        self.next_state = BatchFunction(dynamics.next_state, "dynamics model",
                                        (probe_x, probe_u, dt), device, outputs=n)
        self.rate = BatchFunction(dynamics.rate, "dynamics model rate", (probe_x, probe_u, dt),
                                  device, outputs=n)
        self.reward = BatchFunction(reward.reward, "reward model", (probe_x, probe_u), device,
                                    outputs=1)


def residual_statistics(residual: np.ndarray, scale: float) -> dict:
    """mean, RMS, mean |R|, max |R| and the quantiles of R, each also divided by `scale`
    (the rel_ keys; None where `scale` is not positive), as ResidualStatistics' fields.

    Parameters
    ----------
    residual : ndarray (M,)
        The residual per state.
    scale : float
        The normalisation (rho mean |V|).
    """
    r = np.asarray(residual, dtype=float)
    stats = {"mean": float(np.mean(r)), "rms": float(np.sqrt(np.mean(r ** 2))),
             "mean_abs": float(np.mean(np.abs(r))), "max_abs": float(np.max(np.abs(r))),
             **{f"p{q:02d}": float(np.percentile(r, q)) for q in QUANTILES}}
    rel = {f"rel_{k}": finite_or_none(v / scale) if scale > 0 else None
           for k, v in stats.items()}
    return {k: finite_or_none(v) for k, v in stats.items()} | rel


def _hjb(rho, value, grad, rate, reward) -> np.ndarray:
    return reward + np.einsum("mi,mi->m", grad, rate) - rho * value


def residual_section(rho: float, value: np.ndarray, grad: np.ndarray, states: np.ndarray,
                     actions: np.ndarray, drift: Drift, learned: LearnedModels | None,
                     no_models: str, action: str) -> HJBResidual:
    """The HJB residual of the critic with the simulator's drift and with the learned models
    (see the module docstring).

    Parameters
    ----------
    rho : float
        The discount rate.
    value : ndarray (M,)
        The critic's V at the states.
    grad : ndarray (M, n)
        The critic's grad V at the states.
    states : ndarray (M, n)
    actions : ndarray (M, m)
        The actions held at the states.
    drift : Drift
        The simulator's drift and reward rate there, with the drift's error.
    learned : LearnedModels or None
        The run's learned models; None for a model-free run.
    no_models : str
        Why there are no learned models, when `learned` is None.
    action : str
        How the actions were chosen (for the report).
    """
    scale = rho * float(np.mean(np.abs(value)))
    res_sim = _hjb(rho, value, grad, drift.value, drift.reward_rate)
    bound = np.sum(np.abs(grad) * drift.error, axis=1)  # per state, from the drift's error
    simulator = SimulatorResidual(
        **residual_statistics(res_sim, scale),
        uncertainty_rms=finite_or_none(np.sqrt(np.mean(bound ** 2))),
        uncertainty_max=finite_or_none(np.max(bound)),
        rel_uncertainty_rms=(finite_or_none(np.sqrt(np.mean(bound ** 2)) / scale)
                             if scale > 0 else None),
        drift=(f"forward differences of the simulator at h = {drift.steps[0]:g} s "
               f"and h / 2, Richardson-extrapolated; error |D(h) - D(h/2)|"),
        reward="the simulator's reward rate at the step's start")
    learned_model: LearnedResidual | Skipped
    if learned is None:
        learned_model = Skipped(no_models)
    else:
        zero = np.zeros(len(value))
        rate = learned.rate(states, actions, zero).reshape(states.shape)
        reward = learned.reward(states, actions).reshape(-1)
        require_finite(rate, "dynamics model rate", "audit states", states)
        require_finite(reward, "reward model", "audit states", states)
        learned_model = LearnedResidual(
            **residual_statistics(_hjb(rho, value, grad, rate, reward), scale),
            uncertainty_rms=0.0, model="learned rate f_hat(x, u, dt=0) and reward r_hat(x, u)")
    return HJBResidual(
        method="finite_difference", states=len(value), action=action,
        normalisation="rho mean |V| over the states", scale=finite_or_none(scale),
        uncertainty=("simulator: per state sum_i |dV/dx_i| err(f_i) from the drift's "
                     "halving; learned: none (the models are evaluated exactly)"),
        simulator=simulator, learned_model=learned_model)


def _group_rows(groups: Groups, n: int) -> dict[str, list[int]]:
    return {"all": list(range(n)), **{k: list(v) for k, v in groups.items()}}


def _ratio(num: float, den: float) -> float | None:
    return finite_or_none(num / den) if den > 0 else None


def model_section(states: np.ndarray, actions: np.ndarray, drift: Drift,
                  jacobians: Sequence[StepJacobian], learned: LearnedModels | None,
                  groups: Groups, no_models: str) -> ModelAccuracy | Skipped:
    """The learned model against the simulator at each dt of `jacobians` and at dt = 0 (the
    rate against the drift); Skipped(no_models) without learned models.

    Parameters
    ----------
    states : ndarray (M, n)
    actions : ndarray (M, m)
        The actions held at the states.
    drift : Drift
        The simulator's drift and reward rate at (states, actions).
    jacobians : sequence of StepJacobian
        The simulator's steps and Jacobians at each dt of the grid.
    learned : LearnedModels or None
    groups : mapping of str to sequence of int
        Coordinate groups compared apart besides "all".
    no_models : str
        Why there are no learned models, when `learned` is None.
    """
    if learned is None:
        return Skipped(no_models)
    M, n = states.shape
    rows = _group_rows(groups, n)
    eye = np.eye(n)[None]
    rate = learned.rate(states, actions, np.zeros(M)).reshape(M, n)
    at_zero = {}
    for name, idx in rows.items():
        ref = drift.value[:, idx]
        norm = float(np.linalg.norm(ref))
        at_zero[name] = RateError(
            rate_rel_l2=finite_or_none(rel_l2(rate[:, idx], ref)),
            uncertainty=_ratio(float(np.linalg.norm(drift.error[:, idx])), norm))
    by_dt = []
    for jac in jacobians:
        dts = np.full(M, jac.dt)
        xn, J = learned.next_state.value_and_jacobian(states, actions, dts)
        require_finite(xn, "dynamics model", f"audit states at dt {jac.dt:g}", states)
        groups_at_dt = {}
        for name, idx in rows.items():
            inc_ref = (jac.next_state - states)[:, idx]
            j_ref = (jac.value - eye)[:, idx, :]
            j_norm = float(np.linalg.norm(j_ref))
            groups_at_dt[name] = StepError(
                increment_rel_l2=finite_or_none(rel_l2((xn - states)[:, idx], inc_ref)),
                jacobian_rel_l2=finite_or_none(rel_l2((J - eye)[:, idx, :], j_ref)),
                jacobian_uncertainty=_ratio(float(np.linalg.norm(jac.error[:, idx, :])),
                                            j_norm))
        by_dt.append(ModelRow(dt=jac.dt, groups=groups_at_dt))
    reward = learned.reward(states, actions).reshape(-1)
    return ModelAccuracy(
        method="finite_difference", states=M,
        reference=("the simulator: its step x'(x, u, dt) (set_state, step), its Jacobian by "
                   "central differences (steps checked by halving) and its drift"),
        uncertainty=("Jacobian: ||err|| / ||J_sim - I|| from the halving; increment: none "
                     "(the simulator's own step is the reference)"),
        errors=("increment: ||dx_hat - dx|| / ||dx||, dx = x' - x; Jacobian: ||J_hat - J|| "
                "/ ||J - I||; rows of a coordinate group"),
        jacobian_step=jacobians[0].step if jacobians else None,
        dt_zero=at_zero, by_dt=by_dt,
        reward_rel_l2=finite_or_none(rel_l2(reward, drift.reward_rate)))


def contraction_section(rho: float, jacobians: Sequence[StepJacobian],
                        learned: LearnedModels | None, states: np.ndarray, actions: np.ndarray,
                        dt_range, no_models: str) -> Contraction:
    """||A||_2 = e^{-rho dt} ||dx'/dx||_2 per dt with the simulator's and the learned Jacobian
    (hjbcheck.audit.contraction), at the states and held actions.

    Parameters
    ----------
    rho : float
        The discount rate.
    jacobians : sequence of StepJacobian
        The simulator's Jacobians at each dt of the grid.
    learned : LearnedModels or None
    states : ndarray (M, n)
    actions : ndarray (M, m)
        The actions held at the states.
    dt_range : (float, float)
        The task's dt range (the learned maximum inside it is reported).
    no_models : str
        Why there are no learned models, when `learned` is None.
    """
    grid = [j.dt for j in jacobians]
    sim = [vgi.contraction_modulus(j.value, rho, j.dt) for j in jacobians]
    sim_err = [math.exp(-rho * j.dt) * np.linalg.norm(j.error, axis=(1, 2)) for j in jacobians]

    def below_1(moduli: list) -> list[float | None]:
        return [finite_or_none(np.mean(m < 1.0)) for m in moduli]

    simulator = SimulatorContraction(
        **vgi.modulus_summary(grid, sim), map="simulator step (central differences)",
        fraction_below_1=below_1(sim),
        uncertainty_max=[finite_or_none(np.max(e)) for e in sim_err])
    out = Contraction(
        method="finite_difference", states=len(states), dt_grid=grid, dt_range=list(dt_range),
        modulus="e^{-rho dt} ||dx'/dx||_2, spectral norm, actions held",
        uncertainty=("simulator: per state e^{-rho dt} ||err(J)||_F from the "
                     "Jacobian's halving (bounds the modulus's error); learned: none"),
        simulator=simulator, learned=Skipped(no_models))
    if learned is not None:
        moduli = []
        for j in jacobians:
            J = learned.next_state.value_and_jacobian(states, actions,
                                                      np.full(len(states), j.dt))[1]
            moduli.append(vgi.contraction_modulus(J, rho, j.dt))
        out.learned = ContractionCurve(**vgi.modulus_summary(grid, moduli),
                                       map="learned next_state (autograd)",
                                       fraction_below_1=below_1(moduli))
        lo, hi = dt_range
        inside = [m for dt, m in zip(grid, out.learned.max) if lo <= dt <= hi]
        out.learned_max_in_dt_range = (None if not inside or None in inside
                                       else max(inside))  # type: ignore[type-var]
    return out


def _check_sweep(dts: Sequence[float], horizon: float) -> None:
    if horizon / min(dts) > MAX_SWEEP_STEPS:
        raise UserError(f"--sweep-dt {min(dts):g} takes {horizon / min(dts):.3g} steps per "
                        f"rollout over the {horizon:.3g} s horizon; the sweep allows "
                        f"{MAX_SWEEP_STEPS:g} (dt >= {horizon / MAX_SWEEP_STEPS:.2g})")


def dt_sweep_section(env: EnvironmentTask, policy: Policy, initial: np.ndarray,
                     dts: Sequence[float], horizon: float, seed: int) -> DtSweep:
    """The policy's discounted return from `initial` states at each fixed dt and under the
    task's random dt: the mean, its standard error over the states (None for one state) and
    the truncation bound e^{-rho T} max |r| / rho; beside each, the reference policies' on
    the same states and draws with the paired difference (baselines.sweep_baselines).

    Parameters
    ----------
    env : EnvironmentTask
        Stepped in place; its state and seed are overwritten.
    policy : callable (x (M, n), dt (M,)) -> u (M, m)
    initial : ndarray (M, n)
        The initial states, one rollout each.
    dts : sequence of float
        The fixed dt of the sweep.
    horizon : float
        Rollout length in time, T.
    seed : int
        Seeds every rollout alike.
    """
    if not (math.isfinite(horizon) and horizon > 0):
        raise UserError(f"the dt sweep's horizon must be positive, got {horizon}")
    count = len(initial)
    tail = math.exp(-env.rho * horizon) / env.rho
    _check_sweep(dts, horizon)

    def stats(returns: np.ndarray) -> tuple[float | None, float | None]:
        se = returns.std(ddof=1) / math.sqrt(count) if count > 1 else float("nan")
        return finite_or_none(np.mean(returns)), finite_or_none(se)

    means, errors, truncation, fixed = [], [], [], []
    for dt in dts:
        r = rollout(env, policy, initial, seed=seed, horizon=horizon, law=DtLaw(float(dt)))
        mean, se = stats(r.returns)
        means.append(mean)
        errors.append(se)
        truncation.append(finite_or_none(tail * np.max(r.reward_max)))
        fixed.append(r.returns)
    random_returns = rollout(env, policy, initial, seed=seed, horizon=horizon).returns
    random_mean, random_se = stats(random_returns)
    return DtSweep(
        method="monte_carlo", states=count, horizon=horizon, dt_grid=list(dts),
        initial_states="the task's initial distribution (reset), one rollout per state",
        uncertainty=("standard error of the mean over the states (2 of them and the "
                     "truncation bound make the stated interval); the same states and "
                     "seed at every dt, so differences between dt are sharper"),
        mean_return=means, standard_error=errors, truncation_bound=truncation,
        random_dt=RandomDtSweep(mean_return=random_mean, standard_error=random_se,
                                dt_range=list(env.dt_range)),
        baselines=baselines.sweep_baselines(env, initial, dts, horizon, seed, fixed,
                                            random_returns))


def model_based_sections(env: EnvironmentTask, policy: Policy, critic: Callable,
                         states: np.ndarray, models, *, model_dts: Sequence[float],
                         sweep_dts: Sequence[float], sweep_states: int, horizon: float,
                         groups: Groups, seed: int = 0, no_models: str = "no learned models",
                         device="cpu", tick: Callable[[str], None] | None = None) -> dict:
    """All four sections at `states` (M, n) of the environment `env`, by their audit.json key
    (hjb_residual, model, vgi_contraction, dt_sweep).

    Parameters
    ----------
    env : EnvironmentTask
        Stepped in place; its state and seed are overwritten.
    policy : callable (x, dt) -> u
    critic : callable x (M, n) -> (V (M,), grad V (M, n)), numpy
    states : ndarray (M, n)
    models : (dynamics, reward) or None
    model_dts, sweep_dts : sequence of float
        The dt grids of the model and contraction sections and of the dt sweep.
    sweep_states : int
        Initial states of the dt sweep.
    horizon : float
        The dt sweep's rollout length.
    groups : mapping
        Coordinate groups of the model section ({"positions": [...], "velocities": [...]}).
    seed : int
    no_models : str
        What the sections say where models is None.
    device : str
        Where the models' inputs go.
    tick : callable, optional
        Called with "model sections" and "dt sweep" once each is measured (progress).
    """
    model_dts = check_dts(env, model_dts, "--model-dts")
    sweep_dts = check_dts(env, sweep_dts, "--sweep-dt")
    dt_mid = float(np.mean(env.dt_range))
    actions = env.clip_action(np.asarray(policy(states, np.full(len(states), dt_mid)),
                                         dtype=float))
    value, grad = critic(states)
    learned = None if models is None else LearnedModels(models, states[:2], actions[:2],
                                                          dt_mid, device)
    drift = simulator_drift(env, states, actions, seed=seed)
    jacobians = [simulator_jacobian(env, states, actions, dt, seed=seed) for dt in model_dts]
    action = f"clip(pi(x, dt={dt_mid:g}))"
    env.seed(int(seed))
    initial = env.reset(int(sweep_states))
    out: dict = {
        "hjb_residual": residual_section(env.rho, value, grad, states, actions, drift, learned,
                                         no_models, action),
        "model": model_section(states, actions, drift, jacobians, learned, groups, no_models),
        "vgi_contraction": contraction_section(env.rho, jacobians, learned, states, actions,
                                               env.dt_range, no_models),
    }
    if tick is not None:
        tick("model sections")
    out["dt_sweep"] = dt_sweep_section(env, policy, initial, sweep_dts, horizon, seed)
    if tick is not None:
        tick("dt sweep")
    return out


class _Progress:
    """A progress line per audit section on stderr with an ETA (hjbcheck.support.progress
    .StepProgress), the work counted in rollout row-steps (rows x decision steps, the
    simulator's cost) so that the ETA weighs a gradient's 4 n rollouts against one value's."""

    def __init__(self, enabled: bool, work: dict[str, float]):
        from hjbcheck.support.progress import StepProgress

        self.work, self.done = work, 0.0
        self.bar = StepProgress("audit", 0, max(1, round(sum(work.values()))), enabled,
                                unit="rollout row-steps")
        self.counts: dict[str, int] = {}
        self.spent: dict[str, float] = {}

    def tick(self, section: str, parts: int = 1) -> None:
        """One of `parts` equal pieces of `section` is done; a line once it all is. A piece
        past the `parts` (auto repeats adding rollouts) adds its work to the total."""
        self.counts[section] = self.counts.get(section, 0) + 1
        piece = self.work.get(section, 0.0) / parts
        self.done += piece
        if self.counts[section] > parts:
            self.bar.total = round(self.bar.total + piece)
        finished = self.counts[section] == parts
        self.bar.label = f"audit: {section}" + (
            "" if finished else " (auto: more rollouts)" if self.counts[section] > parts
            else f" {self.counts[section]}/{parts}")
        self.bar.show(round(self.done), {}, log_row=finished)

    def advance(self, section: str, amount: float) -> None:
        """`amount` row-steps of the running `section` are done: the line is redrawn on a
        terminal (a log gets the section's line from `finish`). Work past the section's
        estimate (auto repeats) adds to the total."""
        spent = self.spent.get(section, 0.0) + amount
        self.spent[section] = spent
        self.done += amount
        if spent > self.work.get(section, 0.0):
            self.bar.total = round(self.bar.total + amount)
        self.bar.label = f"audit: {section}"
        self.bar.show(round(self.done), {})

    def finish(self, section: str) -> None:
        """The `advance`d section is done: its unspent estimate leaves the total, a line."""
        self.bar.total = max(1, round(self.bar.total - max(
            0.0, self.work.get(section, 0.0) - self.spent.get(section, 0.0))))
        self.bar.label = f"audit: {section}"
        self.bar.show(round(self.done), {}, log_row=True)

    def skip(self, section: str) -> None:
        """`section` will not run: its work leaves the total."""
        self.bar.total = max(1, round(self.bar.total - self.work.pop(section, 0.0)))

    def close(self) -> None:
        self.bar.close()


def pathwise_step_cost(env) -> int:
    """Rollout row-steps one pathwise row-step costs, for the ETA: the default step
    Jacobian's 4 (n + m) + 1 replayed steps (EnvironmentTask.step_jacobian; MuJoCo's frame
    differences cost about as much per frame)."""
    return 4 * (env.state_dim + env.action_dim) + 1


def _work(env, count, repeats, dt, gradient, pathwise, model_dts, sweep_dts, sweep_count,
          horizon, gradient_repeats):
    """Each section's rollout row-steps, for the ETA (the mean dt of the task's law; "auto"
    repeats counted at their start, so the ETA grows where they must)."""
    from hjbcheck.audit.environment.monte_carlo import AUTO_START

    mean_dt = float(np.mean(env.dt_range))
    rows = count * (FIXED_REPEATS if repeats is None else repeats)
    gradient_rows = count * (GRADIENT_AUTO_START if gradient_repeats is None
                             else gradient_repeats)
    n = env.state_dim
    value_rows = count * (AUTO_START if repeats is None else repeats)
    work = {"value": value_rows * horizon / mean_dt,
            "continuous_time": rows * (horizon / dt + horizon / (2 * dt)),
            "model sections": count * (2 + len(model_dts) * (4 * n + 1)),
            "dt sweep": sweep_count * (sum(horizon / d for d in sweep_dts) + horizon / mean_dt)}
    if gradient:  # 4 n rollouts over twice the horizon (tail_tolerance 1e-6)
        work["gradient"] = 4 * n * gradient_rows * 2 * horizon / mean_dt
    if pathwise:  # its states' rollouts over its horizon, each step PATHWISE_STEP_COST
        work["pathwise"] = (min(count, PATHWISE_STATES) * gradient_rows / count
                            * math.log(1.0 / PATHWISE_TAIL) / env.rho / mean_dt
                            * pathwise_step_cost(env))
    return work


def audit_environment(run, *, count: int = 32, dt: float = 0.01, seed: int = 0,
                      repeats: int | None = None, gradient: bool = True,
                      pathwise: bool = True, gradient_repeats: int | None = GRADIENT_REPEATS,
                      model_dts: Sequence[float] | None = None,
                      sweep_dts: Sequence[float] | None = None, sweep_states: int | None = None,
                      tail_tolerance: float = 1e-3, progress: bool = False
                      ) -> EnvironmentSections:
    """The whole audit of a run without analytic truth: the value and gradient references
    (references.audit_run) and the four model-based sections, at the same `count` states
    along the run's deterministic policy.

    Parameters
    ----------
    run : Run
        hjbcheck.training.runfile.Run (an analytic task is stepped through its adapter).
    count, dt, seed, repeats, gradient
        As references.audit_run.
    pathwise : bool
        The pathwise gradient's section (pathwise.pathwise_section, its defaults), beside
        the finite differences (their agreement) where both are taken.
    gradient_repeats : int or None
        Rollouts per state of both gradient references; None ("auto",
        hjbcheck.audit.environment.repeats.auto_repeats): until each one's stated uncertainty
        is at most 10% of ||grad V||.
    model_dts, sweep_dts : sequence of float, optional
        The dt grids of the model/contraction sections and of the dt sweep; default
        `default_dts` of the task.
    sweep_states : int, optional
        Initial states of the dt sweep (default `count`).
    tail_tolerance : float
        The dt sweep's horizon is ln(1 / tail_tolerance) / rho.
    progress : bool
        A progress line per section with an ETA on stderr.

    Returns
    -------
    EnvironmentSections
        The typed sections (hjbcheck.audit.environment.sections), gradient absent unless
        asked for.
    """
    from hjbcheck import tasks

    env = tasks.environment(run.task, seed)
    if not 0 < tail_tolerance < 1:
        raise UserError(f"tail_tolerance must be in (0, 1), got {tail_tolerance}")
    sweep_count = count if sweep_states is None else int(sweep_states)
    model_dts = default_dts(env) if model_dts is None else check_dts(env, model_dts,
                                                                     "--model-dts")
    sweep_dts = default_dts(env) if sweep_dts is None else check_dts(env, sweep_dts,
                                                                     "--sweep-dt")
    horizon = math.log(1.0 / tail_tolerance) / env.rho
    _check_sweep(sweep_dts, horizon)
    bar = _Progress(progress, _work(env, count, repeats, dt, gradient, pathwise, model_dts,
                                    sweep_dts, sweep_count, horizon, gradient_repeats))
    policy = policy_of(run.algo)
    states = sample_states(env, policy, count, seed)

    def tick(section: str) -> None:
        bar.tick(section, 2 * env.state_dim if section == "gradient" else 1)

    # audit_run's sections are audit.json's dicts: read as the records they are
    estimates: dict = {}  # the finite differences' estimate, for the pathwise agreement
    mc = audit_run(run, dt=dt, seed=seed, repeats=repeats, gradient=gradient, states=states,
                   tick=tick, estimates=estimates, gradient_repeats=gradient_repeats)
    if "skipped" in mc["value"]["continuous_time"]:
        bar.skip("continuous_time")
    sections = model_based_sections(
        env, policy, critic_of(run.algo), states, run.algo.models, model_dts=model_dts,
        sweep_dts=sweep_dts, sweep_states=sweep_count,
        horizon=horizon, groups=coordinate_groups(run.task) or {}, seed=seed,
        no_models=f"{run.algo_name} learns no models (model-free); the simulator's parts stand",
        device=str(run.algo.device), tick=bar.tick)
    if "gradient" in mc:
        g = mc["gradient"]
        sections["gradient"] = (Skipped(g["skipped"]) if "skipped" in g
                                else GradientComparison.from_json(g, "gradient"))
    if pathwise:
        sections["pathwise_gradient"] = pathwise_section(
            env, policy, policy_jacobian_of(run.algo, env.u_max), critic_of(run.algo)(states)[1],
            states, coordinate_groups(run.task), seed=seed, repeats=gradient_repeats,
            finite=estimates.get("finite_differences"),
            tick=lambda rows: bar.advance("pathwise", rows * pathwise_step_cost(env)))
        bar.finish("pathwise")
    bar.close()
    return EnvironmentSections(value=ValueComparison.from_json(mc["value"], "value"),
                               **sections)
