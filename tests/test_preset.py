"""The paper's settings as one preset (`--preset paper`), and the switches it needs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.hjb import instantaneous_advantage, value_and_grad
from hjbcheck.algorithms.vip import VIP, DefectsConfig, VIPConfig, critic_loss
from hjbcheck.support.config import field_keys, to_toml
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import Simulator, make
from hjbcheck.training.config import PRESETS, RunConfig, TrainConfig, build_config
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run, save_run

torch.set_num_threads(1)

# --------------------------------------------------------------------------------------------
# The simulator's integrators
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["oscillator", "coupled_duffing"])
def test_euler_is_one_explicit_step_with_the_left_point_reward(name):
    task = make(name)
    sim = Simulator(task, seed=0, integrator="euler")
    rng = np.random.default_rng(1)
    x = sim.reset(5)
    u = task.clip_action(rng.normal(size=(5, task.action_dim)))
    dt = rng.uniform(0.01, 0.1, size=5)
    step = sim.step(x, u, dt)
    np.testing.assert_allclose(step.x_next, x + dt[:, None] * task.dynamics(x, u), rtol=1e-12)
    np.testing.assert_allclose(step.discounted_reward, dt * task.reward(x, u), rtol=1e-12)
    # Euler's error against the default integrator is first order in dt.
    exact = Simulator(task, seed=0).step(x, u, dt)
    gap = np.abs(step.x_next - exact.x_next).max()
    assert 0 < gap < 0.1 * np.abs(exact.x_next - x).max()


def test_rk4_on_a_linear_task_is_close_to_its_exact_step():
    task = make("oscillator")
    x = Simulator(task, seed=0).reset(4)
    u = np.full((4, task.action_dim), 2.0)
    exact = Simulator(task, integrator="exact").step(x, u, 0.1)
    rk4 = Simulator(task, integrator="rk4").step(x, u, 0.1)
    np.testing.assert_allclose(rk4.x_next, exact.x_next, atol=1e-9)
    np.testing.assert_allclose(rk4.discounted_reward, exact.discounted_reward, rtol=1e-7)


# --------------------------------------------------------------------------------------------
# The preset
# --------------------------------------------------------------------------------------------

STUDIES = Path(__file__).resolve().parents[1] / "studies"

# The paper's values, written out here from the paper's text (not read from PRESETS), so
# that a preset that drifts from the paper fails.
PAPER_ALGO = {
    "loss_scale": "paper", "lambda_anchor": 1.0, "lambda_g": 1.0,
    "residual_action": "data", "vgi_action": "data", "vgi_quadrature": "left",
    "state_jitter": 0.0, "anchor_reward": "left",
    "activation": "tanh", "critic_hidden": (128, 128), "model_hidden": (128, 128),
    "model_activation": "relu", "actor_hidden": (128, 128, 64), "actor_activation": "relu",
    "actor_baseline": "none", "advantage_normalisation": "none", "actor_delay_steps": 0,
    "lr_critic": 1e-3, "lr_actor": 1e-4, "lr_dynamics": 1e-3, "lr_reward": 1e-3,
    "lr_final_fraction": 1.0, "tau": 0.001, "replay_size": 10_000, "exploration_steps": 1000,
}


def test_the_paper_preset_sets_every_listed_field_to_the_paper_value():
    config, task_params = build_config("vip", preset="paper")
    assert config.preset == "paper" and task_params == {}
    got = {k: getattr(config.algo, k) for k in PAPER_ALGO}
    assert got == PAPER_ALGO
    assert config.algo.defects == DefectsConfig() and config.algo.variant == "vip"
    assert config.train.checkpoint_every == 1000
    # Every departure of the defaults is among the preset's keys.
    defaults = VIPConfig()
    departures = {k for k, v in PAPER_ALGO.items() if getattr(defaults, k) != v}
    assert departures == {
        "loss_scale", "lambda_anchor", "residual_action", "vgi_action", "vgi_quadrature",
        "state_jitter", "anchor_reward", "model_activation", "actor_baseline",
        "advantage_normalisation", "actor_delay_steps", "lr_final_fraction"}
    assert set(PRESETS["paper"]["sections"]["algo"]) == set(PAPER_ALGO)
    assert build_config("vip-novgi", preset="paper")[0].algo.variant == "vip-novgi"


def test_config_files_and_set_override_the_preset(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[algo]\nlambda_g = 3.0\nlr_actor = 2e-4\n')
    config, _ = build_config("vip", path, sets=["algo.lr_actor=5e-4"], preset="paper")
    assert (config.algo.lambda_g, config.algo.lr_actor) == (3.0, 5e-4)
    assert config.algo.loss_scale == "paper"  # the rest stays the preset's


def test_preset_errors():
    with pytest.raises(UserError, match="for --algo vip or vip-novgi"):
        build_config("maddpg", preset="paper")
    with pytest.raises(UserError, match="unknown preset"):
        build_config("vip", preset="nonsense")


def test_paper_study_file_equals_the_preset_applied_to_the_defaults():
    study, task_params = build_config("vip", STUDIES / "paper_oscillator.toml")
    preset, _ = build_config("vip", preset="paper")
    assert study.train == preset.train
    assert study.algo == preset.algo
    # Its [task] table is the paper's oscillator, which is the task's default.
    assert tasks.make("oscillator", **task_params).params() == tasks.make("oscillator").params()


def test_default_study_file_equals_the_defaults():
    config, task_params = build_config("vip", STUDIES / "oscillator_vip.toml")
    assert config.train == TrainConfig() and config.algo == VIPConfig()
    assert tasks.make("oscillator", **task_params).params() == tasks.make("oscillator").params()


def test_training_20_steps_with_the_paper_preset_records_it(tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", {"train": cli.COMMANDS["train"]})
    out = tmp_path / "run.pt"
    assert cli.main(["train", "oscillator", "--algo", "vip", "--preset", "paper", "--steps",
                     "20", "--quiet", "--out", str(out), "--set", "algo.batch_size=32",
                     "--set", "train.probe_states=8", "--set", "train.log_every=10"]) == 0
    run = load_run(out)
    assert run.config.preset == "paper"
    assert {k: getattr(run.config.algo, k) for k in PAPER_ALGO} == PAPER_ALGO
    # The actors trained from the first update (actor_delay_steps = 0).
    assert math.isfinite(run.curves["loss/actor"][-1])
    assert all(math.isfinite(v) for v in run.curves["grad_rel_l2_lqr"])
    assert torch.load(out, weights_only=True)["config"]["preset"] == "paper"


def test_the_trainer_passes_the_integrator_to_the_simulator(tmp_path):
    task = tasks.make("oscillator")
    config = RunConfig(train=TrainConfig(n_envs=2, probe_states=4, integrator="euler"),
                       algo=VIPConfig(batch_size=64, critic_hidden=(8,), model_hidden=(8,),
                                      actor_hidden=(8,)))
    train(task, "vip", config, seed=0, steps=3, out=tmp_path / "run.pt", progress=False)
    replay = torch.load(tmp_path / "run.pt", weights_only=True)["resume"]["replay"]["data"]
    x, u, dt = (replay[k].double().numpy() for k in ("x", "u", "dt"))
    np.testing.assert_allclose(replay["x_next"].double().numpy(),
                               x + dt[:, None] * task.dynamics(x, u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(replay["R"].double().numpy(), dt * task.reward(x, u), rtol=1e-5)
    with pytest.raises(UserError, match="train.integrator"):
        TrainConfig(integrator="midpoint")


# --------------------------------------------------------------------------------------------
# The switches the preset needs
# --------------------------------------------------------------------------------------------


def _batch(task, count=64, seed=0):
    sim = Simulator(task, seed=seed)
    rng = np.random.default_rng(seed)
    x = sim.reset(count) + rng.normal(scale=0.2, size=(count, task.state_dim))
    u = task.clip_action(rng.normal(scale=3.0, size=(count, task.action_dim)))
    s = sim.step(x, u)
    d = torch.get_default_dtype()
    return {k: torch.as_tensor(v, dtype=d) for k, v in
            {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
             "dt": s.dt}.items()}


def test_anchor_reward_left_is_r_dt_and_exact_is_the_step_integral():
    task = tasks.make("oscillator")
    batch = _batch(task)
    vip = VIP(task, VIPConfig(oracle=True, critic_hidden=(16,)), seed=0)
    x, r, R, x_next, dt = (batch[k] for k in ("x", "r", "R", "x_next", "dt"))
    with torch.no_grad():
        V, V_next = vip.critic(x), vip.critic_target(x_next)
    for mode, step_reward in (("exact", R), ("left", r * dt)):
        config = VIPConfig(oracle=True, anchor_reward=mode, residual_action="data",
                           vgi_action="data", state_jitter=0.0)
        _, parts = critic_loss(vip.critic, vip.critic_target, vip.dynamics, vip.reward_model,
                               batch, task.rho, config)
        expected = ((V - step_reward - torch.exp(-task.rho * dt) * V_next) ** 2).mean()
        assert parts["anchor"] == pytest.approx(expected.item(), rel=1e-5)
    assert not torch.allclose(R, r * dt)  # the two differ on this batch


@pytest.mark.parametrize("baseline, normalisation", [("none", "none"), ("none", "rms"),
                                                     ("counterfactual", "none"),
                                                     ("counterfactual", "rms")])
def test_actor_loss_is_eq_agent_i_loss_with_the_chosen_baseline(baseline, normalisation):
    task = tasks.make("oscillator")
    batch = _batch(task, seed=1)
    config = VIPConfig(oracle=True, critic_hidden=(16,), actor_hidden=(8,),
                       actor_baseline=baseline, advantage_normalisation=normalisation)
    vip = VIP(task, config, seed=2)
    state = vip.generator.get_state()
    out = vip.update_actor(dict(batch))
    # The same step by hand: the same draws, A from the exact model, -A log pi per agent.
    fresh = VIP(task, config, seed=2)
    fresh.generator.set_state(state)
    x, dt = batch["x"], batch["dt"]
    std = fresh._std(fresh.env_step)
    mean = fresh._mean_action(x, dt)
    u = mean + std * torch.randn(mean.shape, generator=fresh.generator, dtype=mean.dtype)
    V, grad_V = value_and_grad(fresh.critic, x)

    def advantage(a):
        a = task.clip_action(a)
        return instantaneous_advantage(V, grad_V, task.dynamics(x, a), task.reward(x, a),
                                       task.rho)

    loss = 0.0
    for actor, acts in zip(fresh.actors, task.agent_actions):
        acts = list(acts)
        adv = advantage(u.detach())
        if baseline == "counterfactual":
            cf = u.detach().clone()
            cf[:, acts] = mean.detach()[:, acts]
            adv = adv - advantage(cf)
        if normalisation == "rms":
            adv = adv / adv.pow(2).mean().sqrt()
        loss = loss - (adv * actor.log_prob(x, dt, u.detach()[:, acts], std[acts])).mean()
    assert out["actor"] == pytest.approx(loss.item(), rel=1e-5)


def test_actor_activation_reaches_the_policy_networks():
    task = tasks.make("oscillator")
    for name, cls in (("relu", torch.nn.ReLU), ("tanh", torch.nn.Tanh)):
        vip = VIP(task, VIPConfig(actor_activation=name, actor_hidden=(8, 8)), seed=0)
        kinds = {type(m) for a in vip.actors for m in a.net if not isinstance(m, torch.nn.Linear)}
        assert kinds == {cls}


# --------------------------------------------------------------------------------------------
# Defects and old run files
# --------------------------------------------------------------------------------------------


def test_defects_are_a_sub_config_and_the_old_keys_are_refused_with_the_new_name(tmp_path):
    config, _ = build_config("vip", sets=["algo.defects.vgi_jacobian=rate",
                                          "algo.defects.vgi_reward_sign=-1"])
    assert config.algo.defects == DefectsConfig(vgi_jacobian="rate", vgi_reward_sign=-1.0)
    assert "algo.defects.vgi_jacobian" in field_keys(VIPConfig, "algo.")
    with pytest.raises(UserError, match=r"algo.vgi_jacobian is now algo.defects.vgi_jacobian"):
        build_config("vip", sets=["algo.vgi_jacobian=rate"])
    path = tmp_path / "old.toml"
    path.write_text("[algo]\nvgi_reward_sign = -1.0\n")
    with pytest.raises(UserError, match="algo.defects.vgi_reward_sign"):
        build_config("vip", path)
    with pytest.raises(UserError, match="algo.defects.vgi_reward_sign must be 1 or -1"):
        DefectsConfig(vgi_reward_sign=0.5)
    with pytest.raises(UserError, match="algo.defects.vgi_jacobian"):
        build_config("vip", sets=["algo.defects.vgi_jacobian=jac"])
    # TOML round trip of the nested table.
    path.write_text(to_toml({"algo": config.algo}))
    assert "[algo.defects]" in path.read_text()
    assert build_config("vip", path)[0].algo == config.algo


def _small_run(path, **algo):
    task = tasks.make("oscillator")
    config = VIPConfig(critic_hidden=(8,), model_hidden=(8,), actor_hidden=(8,), **algo)
    save_run(path, task=task, algo_name="vip", algo=VIP(task, config, seed=0),
             config=RunConfig(train=TrainConfig(), algo=config), seed=0, steps=0, curves={})


def test_old_run_files_keep_the_behaviour_they_were_trained_with(tmp_path):
    path = tmp_path / "old.pt"
    _small_run(path, defects=DefectsConfig(vgi_jacobian="rate", vgi_reward_sign=-1.0))
    data = torch.load(path, weights_only=True)
    # A file from before the defects table and the new keys, and before presets.
    algo = data["config"]["algo"]
    algo.update(algo.pop("defects"))
    for key in ("anchor_reward", "actor_activation", "actor_baseline",
                "advantage_normalisation"):
        del algo[key]
    del data["config"]["train"]["integrator"], data["config"]["preset"]
    torch.save(data, path)
    run = load_run(path)
    assert run.config.algo.defects == DefectsConfig(vgi_jacobian="rate", vgi_reward_sign=-1.0)
    assert (run.config.algo.anchor_reward, run.config.algo.actor_activation,
            run.config.algo.actor_baseline, run.config.algo.advantage_normalisation) == \
        ("exact", "relu", "counterfactual", "rms")
    assert run.config.train.integrator == "auto" and run.config.preset is None
