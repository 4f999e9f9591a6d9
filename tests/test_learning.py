"""Every algorithm learns: on a small linear-quadratic task, a few hundred of its own updates
take its policy towards the LQR gain (or its critic towards the value), by a stated factor.

The task is two-state, two-agent LQ (`lq_task`): x' = Ax + u with a damped oscillator's A,
each agent owning one input, reward -(x'Qx + u'Ru), discount rho; its discounted CARE
(analytic.lqr) gives the gain K* and the value V*(x) = -x'P x. Each method is driven through
its own `update` on batches from the exact simulator (hjbcheck.tasks.Simulator, Van Loan's
integral): off-policy methods on one fixed data set of random states and actions, on-policy
ones on rollouts of their own exploring policy, as the trainer would hand them. The errors
are relative L2 norms on fixed probe states, each measured before and after the updates:

    policy error = ||pi(X) - (-X K*')|| / ||X K*'||   (pi_0 near zero: about 1 at the start)
    value error  = ||V(X) - V*(X)|| / ||V*(X)||

`LEARNING` is the table of these tests (method, what it measures, updates, the factor by
which the error must fall); `MUTATIONS` plants, one at a time, the bugs issue 21 found that
no test caught, and each must make its method's learning test fail (tests below). Measured
factors and timings: docs/learning-tests.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch

from analytic import lqr
from analytic.problem import LinearQuadraticProblem
from hjbcheck.algorithms.baselines.dpi import dpi_lq
from hjbcheck.algorithms.baselines.ipi import closed_loop_segments, ipi_lq
from hjbcheck.algorithms.baselines.policy_iteration import kleinman_step
from hjbcheck.algorithms.protocol import SEQUENCE_KEY
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.tasks import Simulator

torch.set_num_threads(1)
F32 = torch.float32


def lq_task() -> LinearQuadraticProblem:
    """x' = [[0, 1], [-1, -0.5]] x + u, r = -(x'x + 0.5 u'u), rho 0.5, two agents (one input
    each), unbounded inputs, states in [-1, 1]^2."""
    return LinearQuadraticProblem(np.array([[0.0, 1.0], [-1.0, -0.5]]), np.eye(2), np.eye(2),
                                  0.5 * np.eye(2), rho=0.5, name="lq2", agent_actions=[[0], [1]])


TASK = lq_task()
LQR = lqr.solve_problem(TASK)
PROBE = TASK.sample_box(np.random.default_rng(1), 256)
PROBE_T = torch.as_tensor(PROBE, dtype=F32)
U_STAR = torch.as_tensor(LQR.control(PROBE), dtype=F32)
V_STAR = torch.as_tensor(LQR.value(PROBE), dtype=F32)


def policy_error(alg, dt: float = 0.05) -> float:
    """||pi(X) - u*(X)|| / ||u*(X)|| on the probe states."""
    u = alg.policy(PROBE_T, torch.full((len(PROBE),), dt))
    return float((u - U_STAR).norm() / U_STAR.norm())


def value_error(alg) -> float:
    """||V(X) - V*(X)|| / ||V*(X)|| on the probe states."""
    with torch.no_grad():
        return float((alg.value(PROBE_T) - V_STAR).norm() / V_STAR.norm())


G_STAR = torch.as_tensor(LQR.grad(PROBE), dtype=F32)


def gradient_error(alg) -> float:
    """||grad V(X) - grad V*(X)|| / ||grad V*(X)|| on the probe states."""
    return float((alg.value_grad(PROBE_T) - G_STAR).norm() / G_STAR.norm())


def _tensors(x, u, s) -> dict[str, torch.Tensor]:
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=F32)
    return {"x": t(x), "u": t(u), "r": t(s.reward_rate), "R": t(s.discounted_reward),
            "x_next": t(s.x_next), "dt": t(s.dt)}


def fixed_data(count: int = 4096, dt: float | None = None, seed: int = 0) -> dict:
    """`count` transitions from states uniform in the box and actions uniform in [-2, 2]^2
    (about twice the LQR action there), at the task's random dt or a fixed one."""
    rng = np.random.default_rng(seed)
    x = TASK.sample_box(rng, count)
    u = rng.uniform(-2.0, 2.0, (count, TASK.action_dim))
    return _tensors(x, u, Simulator(TASK, fixed_dt=dt, seed=seed).step(x, u))


def fixed_sequences(count: int = 1024, length: int = 4, seed: int = 1) -> dict:
    """`count` sequences of `length` transitions from states uniform in the box, a fresh
    action uniform in [-2, 2]^2 and dt per interval: each key (count, length, ...)."""
    rng = np.random.default_rng(seed)
    sim = Simulator(TASK, seed=seed)
    x = TASK.sample_box(rng, count)
    rows = []
    for _ in range(length):
        u = rng.uniform(-2.0, 2.0, (count, TASK.action_dim))
        s = sim.step(x, u)
        rows.append(_tensors(x, u, s))
        x = s.x_next
    return {k: torch.stack([r[k] for r in rows], dim=1) for k in rows[0]}


def minibatches(data: dict, size: int, seed: int = 0):
    """Endless uniform minibatches of `data`, seeded."""
    g = torch.Generator().manual_seed(seed)
    count = len(data["x"])
    while True:
        idx = torch.randint(count, (size,), generator=g)
        yield {k: v[idx] for k, v in data.items()}


def own_rollout(alg, sim: Simulator, copies: int, steps: int, step: int) -> dict:
    """`steps` decision steps of `copies` copies under the method's exploring policy at
    environment step `step` (rows in collection order, `copies` per step, as the trainer hands
    an on-policy method its buffer), from states uniform in the box."""
    x = TASK.sample_box(sim.rng, copies)
    rows = []
    for k in range(steps):
        dt = sim.draw_dt(copies)
        u = alg.act(torch.as_tensor(x, dtype=F32), torch.as_tensor(dt, dtype=F32),
                    step + k * copies, explore=True).numpy().astype(float)
        s = sim.step(x, u, dt)
        rows.append(_tensors(x, u, s))
        x = s.x_next
    return {k: torch.cat([r[k] for r in rows]) for k in rows[0]}


# --------------------------------------------------------------------------------------------
# The learning tests, one per method
# --------------------------------------------------------------------------------------------

Plant = Callable[[pytest.MonkeyPatch, Any], None]

# The value of the initial policy pi_0 = 0 (the actors start near zero): what a critic
# evaluates while its policy is held.
P0 = kleinman_step(TASK.A, TASK.B, TASK.Q, TASK.R, TASK.rho, np.zeros((2, 2)))[0]
V_ZERO = torch.as_tensor(-np.einsum("mi,ij,mj->m", PROBE, P0, PROBE), dtype=F32)


def value_zero_error(alg) -> float:
    """||V(X) - V_0(X)|| / ||V_0(X)||, V_0 the value of the zero policy (Lyapunov)."""
    with torch.no_grad():
        return float((alg.value(PROBE_T) - V_ZERO).norm() / V_ZERO.norm())


ERRORS = {"policy": policy_error, "value": value_error, "value of pi_0": value_zero_error}


@dataclass(frozen=True)
class Learning:
    """One learning test.

    Attributes
    ----------
    name : str
        The registry name of the method.
    config : dict
        Its [algo] settings; every default that matters here is set explicitly.
    error : str
        What falls (a key of ERRORS).
    updates : int
        Calls of `update`.
    factor : float
        The error must fall below its initial value / factor.
    drive : {"replay", "rollout"}
        Minibatches of one fixed data set of random transitions, or the method's own rollouts
        of `copies` x `steps` transitions (one update each).
    dt : float or None
        The fixed decision interval (discrete-time methods), else the task's random dt.
    """

    name: str
    config: dict
    error: str
    updates: int
    factor: float
    drive: str = "replay"
    dt: float | None = None
    copies: int = 16
    steps: int = 25
    seed: int = 0


def trained(case: Learning, updates: int, overrides: dict | None = None,
            plant: Plant | None = None, monkeypatch: pytest.MonkeyPatch | None = None
            ) -> tuple[Any, float]:
    """The method of `case` (with `overrides` of its config and a bug planted, optional)
    after `updates` updates, and its error before them."""
    torch.manual_seed(case.seed)
    spec = get_algorithm(case.name)
    alg = spec.build(TASK, spec.make_config({**case.config, **(overrides or {})}), seed=case.seed)
    if plant is not None:
        assert monkeypatch is not None
        plant(monkeypatch, alg)
    before = ERRORS[case.error](alg)
    if case.drive == "replay":
        batches = minibatches(fixed_data(dt=case.dt, seed=case.seed),
                              alg.config.batch_size, case.seed)
        need = alg.requirements
        sequences = minibatches(fixed_sequences(length=need.sequence_length, seed=case.seed + 1),
                                need.sequence_batch, case.seed + 1) \
            if need.sequence_length else None
        for k in range(updates):
            batch = next(batches)
            if sequences is not None:  # the replay's sequences beside the transitions
                batch[SEQUENCE_KEY] = next(sequences)
            alg.update(batch, k)
    else:
        sim = Simulator(TASK, fixed_dt=case.dt, seed=case.seed)
        per = case.copies * case.steps
        for k in range(updates):
            alg.update(own_rollout(alg, sim, case.copies, case.steps, k * per), (k + 1) * per)
    return alg, before


def run_learning(case: Learning, overrides: dict | None = None,
                 plant: Plant | None = None, monkeypatch: pytest.MonkeyPatch | None = None
                 ) -> tuple[float, float, float]:
    """The learning test's numbers: (initial error, final error, seconds)."""
    start = time.perf_counter()
    alg, before = trained(case, case.updates, overrides, plant, monkeypatch)
    return before, ERRORS[case.error](alg), time.perf_counter() - start


SMALL = {"critic_hidden": [32, 32], "actor_hidden": [32, 32]}
DDPG = {**SMALL, "lr_actor": 3e-3, "lr_critic": 3e-3, "tau": 0.05, "batch_size": 64,
        "train_dt": 0.05}
PI = {**SMALL, "lr_actor": 1e-2, "lr_critic": 1e-2, "batch_size": 64}
PPO = {**SMALL, "lr_actor": 1e-2, "lr_critic": 1e-2, "batch_size": 100, "replay_size": 400,
       "epochs": 10, "exploration_std": 0.5, "exploration_steps": 100_000}
CTMBRL = {**SMALL, "model_hidden": [32, 32], "ensemble_size": 1, "model_substeps": 1,
          "horizon_steps": 4, "imagination_dt": 0.05, "lr_actor": 1e-2, "lr_critic": 3e-3,
          "lr_model": 3e-3, "batch_size": 32, "reward": "exact"}
VIP = {**SMALL, "oracle": True, "actor_delay_steps": 0, "lr_actor": 1e-3, "batch_size": 64,
       "lr_decay_steps": 1e9}

# key -> the learning test. Required factors: about half the measured one for the fast
# learners, a fifth to a third below it for the slow (docs/learning-tests.md).
LEARNING: dict[str, Learning] = {
    "vip": Learning("vip", VIP, "policy", 300, 3.0),
    "vip-novgi": Learning("vip-novgi", VIP, "policy", 300, 3.0),
    "vip-pathwise": Learning("vip", {**VIP, "actor_gradient": "pathwise"}, "policy", 300, 3.0),
    "vip-lookahead": Learning("vip", {**VIP, "actor_gradient": "pathwise", "actor_lookahead": 3},
                              "policy", 300, 3.0),
    "dpi": Learning("dpi", {**PI, "model": "exact", "evaluation_steps": 20,
                            "improvement_steps": 20}, "policy", 300, 4.0),
    "dpi-learned": Learning("dpi", {**PI, "model": "learned", "model_hidden": [32, 32],
                                    "evaluation_steps": 20, "improvement_steps": 20},
                            "policy", 560, 4.0),
    "ipi": Learning("ipi", {**PI, "model": "exact", "evaluation_steps": 40,
                            "improvement_steps": 20, "replay_size": 400}, "policy", 10, 3.0,
                    drive="rollout"),
    "hjbppo": Learning("hjbppo", PPO, "policy", 8, 1.4, drive="rollout"),
    # The policy held (lr_actor 1e-9) and TD(0) targets: the value regression alone propagates
    # the value one step per rollout; the HJB residual ties V to its own gradient everywhere.
    "hjbppo-critic": Learning("hjbppo", {**PPO, "lr_actor": 1e-9, "gae_lambda": 0.0,
                                         "exploration_std": 0.05},
                              "value of pi_0", 8, 3.0, drive="rollout"),
    "ctmbrl": Learning("ctmbrl", {**CTMBRL, "actor_delay_steps": 30}, "policy", 150, 1.4),
    # The model fitted to sequences of 4 transitions (the authors' fit), 8 per update.
    "ctmbrl-sequence": Learning("ctmbrl", {**CTMBRL, "actor_delay_steps": 30,
                                           "model_fit": "sequence", "sequence_length": 4},
                                "policy", 150, 1.4),
    # The actors wait beyond the last update: the critic evaluates pi_0 on imagined returns
    # over H = 1 s, short of the value by e^{-rho H} V(x_H) (e^{-rho H} = 0.61) without the bootstrap.
    "ctmbrl-critic": Learning("ctmbrl", {**CTMBRL, "actor_delay_steps": 10**6,
                                         "horizon_steps": 5, "imagination_dt": 0.2,
                                         "tau": 0.2, "lr_critic": 2e-2},
                              "value of pi_0", 120, 3.0),
    "maddpg": Learning("maddpg", DDPG, "policy", 400, 2.0, dt=0.05),
    "maddpg-torchrl": Learning("maddpg-torchrl", DDPG, "policy", 400, 2.0, dt=0.05),
    "matd3": Learning("matd3", DDPG, "policy", 400, 1.5, dt=0.05),
    "mappo": Learning("mappo", {**PPO, "train_dt": 0.05}, "policy", 8, 1.5, drive="rollout",
                      dt=0.05),
}


def learns(case: Learning, before: float, after: float) -> bool:
    """The learning test's criterion: the error fell by the case's factor."""
    return after < before / case.factor


@pytest.mark.parametrize("key", sorted(LEARNING))
def test_each_method_learns_the_lq_task(key):
    case = LEARNING[key]
    if case.name in ("mappo", "matd3", "maddpg-torchrl"):
        pytest.importorskip("torchrl")
    before, after, seconds = run_learning(case)
    assert learns(case, before, after), (
        f"{key}: {case.error} error {before:.3f} -> {after:.3f} in {case.updates} updates "
        f"({seconds:.1f} s); it must fall below {before / case.factor:.3f}")


def test_the_quadratic_feature_forms_reach_the_lqr_gain():
    """dpi_lq and ipi_lq (IPI from exact closed-loop segments and B, R only): from K_0 = 0 the
    gain's error falls from 1 to rounding in 6 improvements (measured 6e-16 and 8e-16:
    Newton's quadratic rate, 0.25, 0.02, 2e-4, 1e-8 on the way)."""
    X = TASK.sample_box(np.random.default_rng(0), 20)
    K0 = np.zeros((2, 2))
    dpi = dpi_lq(TASK.A, TASK.B, TASK.Q, TASK.R, TASK.rho, K0, X, 7)
    ipi = ipi_lq(TASK.B, TASK.R, TASK.rho, K0, closed_loop_segments(TASK), X, 0.5, 7)
    for its in (dpi, ipi):
        errors = [np.linalg.norm(it.K - LQR.K) / np.linalg.norm(LQR.K) for it in its]
        assert errors[0] == pytest.approx(1.0)
        assert errors[-1] < 1e-10 * errors[0]


def mappo_behaviour_log_probs(overrides: dict | None = None, plant: Plant | None = None,
                              monkeypatch: pytest.MonkeyPatch | None = None) -> list[float]:
    """|kl| between the behaviour log-probabilities and the policy's at the first PPO
    minibatch of each of 4 MAPPO updates of LEARNING["mappo"] with a std that decays from the
    first rollout on (by 40% per rollout at first): 0 when both are the same policy (the std
    changes after the epochs)."""
    case = LEARNING["mappo"]
    spec = get_algorithm("mappo")
    decaying = {"exploration_steps": 0, "exploration_decay_steps": 800.0}
    alg = spec.build(TASK, spec.make_config({**case.config, **decaying, **(overrides or {})}),
                     seed=0)
    if plant is not None:
        assert monkeypatch is not None
        plant(monkeypatch, alg)
    first: list[float] = []
    loss, calls = alg.loss, []

    def recorded(td):
        out = loss(td)
        if not calls:
            first.append(abs(float(out["kl_approx"])))
        calls.append(1)
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(alg, "loss", recorded)
        sim = Simulator(TASK, fixed_dt=case.dt, seed=0)
        per = case.copies * case.steps
        for k in range(4):
            calls.clear()
            alg.update(own_rollout(alg, sim, case.copies, case.steps, k * per), (k + 1) * per)
    return first


def test_mappos_ppo_epochs_start_from_the_behaviour_policy():
    """Each update's first minibatch sees ratio 1 (kl 0) although the std decays between
    rollouts: old and new log-probabilities are of the same policy."""
    pytest.importorskip("torchrl")
    kl = mappo_behaviour_log_probs()
    assert max(kl) < 1e-6, kl


# --------------------------------------------------------------------------------------------
# Planted bugs: each must make its method's learning test fail
# --------------------------------------------------------------------------------------------


def flip_loss_sign(optimizer_attribute: str) -> Plant:
    """The loss of the optimiser's parameters with its sign flipped: every gradient negated
    before the step (Adam's step is odd in the gradient, so this is exactly the flipped loss)."""

    def plant(monkeypatch, alg):
        optimizer = getattr(alg, optimizer_attribute)
        step = optimizer.step

        def flipped_step(*args, **kwargs):
            for group in optimizer.param_groups:
                for p in group["params"]:
                    if p.grad is not None:
                        p.grad.neg_()
            return step(*args, **kwargs)

        monkeypatch.setattr(optimizer, "step", flipped_step)

    return plant


def _negated_advantage(monkeypatch, alg):
    """HJBPPO's actor on -A: PPO-clip's surrogate with the advantage negated."""
    from hjbcheck.algorithms.baselines import hjbppo

    clipped = hjbppo.ppo_clip_objective
    monkeypatch.setattr(hjbppo, "ppo_clip_objective",
                        lambda logp, logp_old, advantage, clip:
                        clipped(logp, logp_old, -advantage, clip))


def _no_bootstrap(monkeypatch, alg):
    """CT-MBRL's critic target J alone: the target network's V(x_H) is 0."""
    monkeypatch.setattr(alg.critic_target, "forward",
                        lambda x: torch.zeros(len(x), dtype=x.dtype, device=x.device))


def _std_changed_before_the_epochs(monkeypatch, alg):
    """MAPPO's next std set after the behaviour log-probabilities and before the PPO epochs:
    old and new log-probabilities on different stds."""
    from hjbcheck.algorithms.exploration import exploration_std

    rollout, update = alg.rollout, alg.update

    def early_update(batch, step):
        def early_rollout(b):
            td = rollout(b)
            alg.head.std = exploration_std(alg.config, int(step))
            return td

        monkeypatch.setattr(alg, "rollout", early_rollout)
        return update(batch, step)

    monkeypatch.setattr(alg, "update", early_update)


def _no_input_coupling(monkeypatch, alg):
    """IPI's improvement without grad V' G(x) u: the reward alone."""
    monkeypatch.setattr(alg, "hamiltonian", lambda x, u, grad_V: alg.reward_model.reward(x, u))


@dataclass(frozen=True)
class Mutation:
    """A planted bug: the test `key` (a LEARNING key, or "mappo-behaviour"), which passes
    without it, run with the bug: a `plant` applied to the built method, or a setting among
    `overrides` of its config."""

    bug: str
    key: str
    plant: Plant | None = None
    overrides: dict | None = None


MUTATIONS = [
    Mutation("DPI's improvement descends H", "dpi", flip_loss_sign("actor_optim")),
    Mutation("HJBPPO's critic without its HJB residual", "hjbppo-critic",
             overrides={"lambda_hjb": 0.0}),
    Mutation("HJBPPO's advantage negated", "hjbppo", _negated_advantage),
    Mutation("CT-MBRL's actor loss sign flipped", "ctmbrl", flip_loss_sign("actor_optim")),
    Mutation("CT-MBRL's target without its value bootstrap", "ctmbrl-critic", _no_bootstrap),
    Mutation("MADDPG's actor loss sign flipped", "maddpg", flip_loss_sign("actor_opt")),
    # It does not fail "mappo" (measured: error 1.0 -> 0.64 with it, 0.69 without): its bias
    # on the ratios leaves the mean's gradient's direction. The behaviour check catches it.
    Mutation("MAPPO's std changed before the PPO epochs", "mappo-behaviour",
             _std_changed_before_the_epochs),
    Mutation("IPI's input-coupled term removed", "ipi", _no_input_coupling),
    Mutation("VIP's pathwise actor ascending -A", "vip-pathwise", flip_loss_sign("actor_optim")),
    Mutation("VIP's lookahead actor ascending -J", "vip-lookahead", flip_loss_sign("actor_optim")),
]


@pytest.mark.parametrize("mutation", MUTATIONS, ids=lambda m: m.bug)
def test_each_planted_bug_fails_its_test(mutation, monkeypatch):
    if mutation.key == "mappo-behaviour":
        pytest.importorskip("torchrl")
        kl = mappo_behaviour_log_probs(mutation.overrides, mutation.plant, monkeypatch)
        assert max(kl) > 1e-3, f"{mutation.bug}: kl {kl} still passes"
        return
    case = LEARNING[mutation.key]
    if case.name in ("mappo", "matd3", "maddpg-torchrl"):
        pytest.importorskip("torchrl")
    before, after, _ = run_learning(case, mutation.overrides, mutation.plant, monkeypatch)
    assert not learns(case, before, after), (
        f"{mutation.bug}: {case.error} error {before:.3f} -> {after:.3f} still passes "
        f"{mutation.key}'s learning test")


# --------------------------------------------------------------------------------------------
# The neural DPI and IPI converge, with the exact model and with a learned one
# --------------------------------------------------------------------------------------------

IPI_LEARNED = Learning("ipi", {**PI, "model": "learned", "model_hidden": [32, 32],
                               "evaluation_steps": 40, "improvement_steps": 20,
                               "replay_size": 400}, "policy", 40, 1.0, drive="rollout")


@pytest.mark.slow
@pytest.mark.parametrize("key, iterations, policy_tol, gradient_tol", [
    ("dpi", 120, 0.05, 0.05),          # measured 0.010, 0.009 (1-3.7% from iteration 40 on)
    ("dpi-learned", 60, 0.10, 0.10),   # measured 0.050, 0.059
    ("ipi", 40, 0.15, 0.20),           # measured 0.092, 0.119
    ("ipi-learned", 40, 0.60, 0.30),   # measured 0.474, 0.215: the on-policy data identify G poorly
])
def test_neural_policy_iteration_converges(key, iterations, policy_tol, gradient_tol):
    """The policy's error against K* and the critic's gradient error against grad V* after
    `iterations` policy iterations (DPI: evaluation_steps + improvement_steps updates each;
    IPI: one update each). The default suite's variants are the learning tests above."""
    case = IPI_LEARNED if key == "ipi-learned" else LEARNING[key]
    per = (case.config["evaluation_steps"] + case.config["improvement_steps"]
           if case.name == "dpi" else 1)
    alg, _ = trained(case, iterations * per)
    assert policy_error(alg) < policy_tol
    assert gradient_error(alg) < gradient_tol


if __name__ == "__main__":  # the tables of docs/learning-tests.md
    for key, case in LEARNING.items():
        b, a, s = run_learning(case)
        print(f"| {key} | {case.error} | {b:.3f} | {a:.3f} | {b / a:.1f} | {case.factor:g} | "
              f"{case.updates} | {s:.1f} |", flush=True)
    for m in MUTATIONS:
        with pytest.MonkeyPatch.context() as mp:
            if m.key == "mappo-behaviour":
                kl = mappo_behaviour_log_probs(m.overrides, m.plant, mp)
                print(f"| {m.bug} | {m.key} | first-minibatch kl {max(kl):.3g} |", flush=True)
                continue
            case = LEARNING[m.key]
            b, a, s = run_learning(case, m.overrides, m.plant, mp)
            print(f"| {m.bug} | {m.key} | {case.error} error {b:.3f} -> {a:.3f} (must fall "
                  f"below {b / case.factor:.3f}) |", flush=True)
