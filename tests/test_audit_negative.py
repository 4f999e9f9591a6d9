"""The audit catches the known defects of published implementations when they are planted.

Critics are trained with VIP's own critic loss (hjbcheck.algorithms.vip: residual, anchor and VGI) on
transitions of the optimal policy of the oscillator, with the task's exact models (oracle), so
that the only difference between the runs is the planted defect:

- defects.vgi_jacobian = "rate": the VGI target built with the Jacobian of the rate, not of the
  one-step map (the identity is missing);
- defects.vgi_reward_sign = -1: the reward gradient enters the VGI target with the wrong sign.

The fast tests start from the exact critic (a quadratic form at the CARE solution) and train it
briefly: the correct loss keeps it where it is, each defect drives it off, and the audit's verdict
says so. They use eq. critic_loss as the paper writes it with lambda_g = 300, the weight at which
VGI matters on this task (docs/algorithms/vip.md, "Loss scales"); with the default relative
scaling the correct loss itself moves the exact critic (see
test_relative_scaling_moves_the_exact_critic). The slow tests train VIP's network from scratch.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import hjbcheck
from analytic import lqr
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.algorithms.vip import VIP, DefectsConfig, VIPConfig, critic_loss
from hjbcheck.tasks import Simulator, make

torch.set_num_threads(1)

AUDIT = {"states": 128, "slice_resolution": 5, "dt_grid": (0.05,)}
PAPER_VGI = {"loss_scale": "paper", "lambda_g": 300.0}
# The critic evaluates the data's (LQR) policy: the paper's data-action residual and VGI target.
DATA_ACTIONS = {"residual_action": "data", "vgi_action": "data", "vgi_quadrature": "left",
                "state_jitter": 0.0}
DEFECTS = {"rate": {"defects": DefectsConfig(vgi_jacobian="rate")},
           "sign": {"defects": DefectsConfig(vgi_reward_sign=-1.0)}}


class QuadraticCritic(torch.nn.Module):
    """V(x) = -x'LL'x with a trainable Cholesky factor L."""

    def __init__(self, P):
        super().__init__()
        self.L = torch.nn.Parameter(torch.linalg.cholesky(torch.as_tensor(P)))

    def forward(self, x):
        return -torch.einsum("mi,ij,mj->m", x, self.L @ self.L.T, x)


@pytest.fixture(scope="module")
def task():
    return make("oscillator")


@pytest.fixture(scope="module")
def sol(task):
    return lqr.solve_problem(task)


@pytest.fixture(scope="module")
def transitions(task, sol):
    """64 episodes of the LQR policy (optimal on these states) at the task's random dt."""
    sim = Simulator(task, seed=0)
    x = sim.reset(64)
    rows = {k: [] for k in ("x", "u", "r", "R", "x_next", "dt")}
    for _ in range(task.episode_steps):
        u = task.clip_action(-x @ sol.K.T)
        step = sim.step(x, u)
        for key, v in (("x", x), ("u", u), ("r", step.reward_rate),
                       ("R", step.discounted_reward), ("x_next", step.x_next), ("dt", step.dt)):
            rows[key].append(v)
        x = step.x_next
    return {k: torch.as_tensor(np.concatenate(v)) for k, v in rows.items()}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("gt-cache")


def _policy(sol):
    K = torch.as_tensor(sol.K)
    return lambda x, dt: -x @ K.to(x.dtype).T


def _train_quadratic(task, sol, data, updates, **config):
    """The exact critic trained `updates` steps on VIP's critic loss (Adam, soft target)."""
    config = VIPConfig(oracle=True, **DATA_ACTIONS, **config)
    critic = QuadraticCritic(sol.P)
    target = copy.deepcopy(critic).requires_grad_(False)
    optim = torch.optim.Adam(critic.parameters(), lr=config.lr_critic)
    model = TrueModel(task)
    gen = torch.Generator().manual_seed(0)
    count = data["x"].shape[0]
    for _ in range(updates):
        idx = torch.randint(0, count, (config.batch_size,), generator=gen)
        loss, _ = critic_loss(critic, target, model, model, {k: v[idx] for k, v in data.items()},
                              task.rho, config)
        optim.zero_grad()
        loss.backward()
        optim.step()
        with torch.no_grad():
            for p, q in zip(critic.parameters(), target.parameters()):
                q.lerp_(p, config.tau)
    return critic


def _audit(critic, task, sol, cache_dir):
    return hjbcheck.audit_critic(critic, task, _policy(sol), TrueModel(task), cache_dir=cache_dir,
                                 **AUDIT)


def test_correct_vgi_keeps_the_exact_critic_and_passes(task, sol, transitions, cache_dir):
    critic = _train_quadratic(task, sol, transitions, 600, **PAPER_VGI)
    res = _audit(critic, task, sol, cache_dir)
    assert res.passed, res.failed_checks
    assert res.to_dict()["gradient"]["rel_l2"] < 0.05


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_planted_vgi_defect_is_flagged(task, sol, transitions, cache_dir, defect):
    critic = _train_quadratic(task, sol, transitions, 600, **PAPER_VGI, **DEFECTS[defect])
    res = _audit(critic, task, sol, cache_dir)
    assert not res.passed
    assert "gradient.rel_l2" in res.failed_checks
    assert res.to_dict()["gradient"]["rel_l2"] > 0.5


def test_relative_scaling_moves_the_exact_critic(task, sol, transitions, cache_dir):
    # With config.loss_scale = "relative" (VIP's default) every term is a norm, not a square:
    # its gradient keeps unit size at the term's own minimum, and the VGI target's O(dt^2)
    # bias (5 % at dt 0.05 here) then pulls the exact critic away. The audit shows it.
    res = _audit(_train_quadratic(task, sol, transitions, 600), task, sol, cache_dir)
    assert res.to_dict()["gradient"]["rel_l2"] > 0.1
    assert "gradient.rel_l2" in res.failed_checks


# ---------------------------------------------------------------------------------------------
# From scratch: VIP's critic network and update, oracle models, optimal-policy data
# ---------------------------------------------------------------------------------------------


def _train_vip_critic(task, data, updates, **config):
    vip = VIP(task, VIPConfig(oracle=True, **DATA_ACTIONS, **config), seed=0)
    data = {k: v.to(vip.dtype) for k, v in data.items()}
    gen = torch.Generator().manual_seed(0)
    count = data["x"].shape[0]
    for _ in range(updates):
        idx = torch.randint(0, count, (vip.config.batch_size,), generator=gen)
        vip.update_critic({k: v[idx] for k, v in data.items()})
    return vip


@pytest.mark.slow
def test_defects_trained_from_scratch_are_flagged(task, sol, transitions, cache_dir):
    errors = {}
    for name, defect in {"correct": {}, **DEFECTS}.items():
        vip = _train_vip_critic(task, transitions, 8000, **PAPER_VGI, **defect)
        res = _audit(vip.critic, task, sol, cache_dir)
        errors[name] = res.to_dict()["gradient"]["rel_l2"]
        if name != "correct":
            assert "gradient.rel_l2" in res.failed_checks, (name, errors)
    # The correct run is far closer to grad V* than either defective run.
    assert errors["correct"] < 0.5 * min(errors["rate"], errors["sign"]), errors
