"""A loss or a weight that stops being finite stops training: one line naming it and the step,
exit status 3, and the run file keeps the last good checkpoint (nothing non-finite is saved)."""

from __future__ import annotations

import contextlib
import io
import math

import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.algorithms.vip import VIP
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import EXIT_DIVERGED, TrainingDiverged, _non_finite_tensor, train
from hjbcheck.training.runfile import load_run, read_run_file

# Tiny networks; one minibatch after 2 steps (n_envs 8), so the first update is at step 2.
SETS = {"algo.batch_size": 16, "algo.replay_size": 200, "algo.critic_hidden": "[8]",
        "algo.model_hidden": "[8]", "algo.actor_hidden": "[8]", "train.probe_states": 4,
        "train.checkpoint_every": 4, "train.log_every": 2}


def _argv(out, *extra) -> list[str]:
    argv = ["train", "oscillator", "--algo", "vip", "--seed", "2", "--steps", "20", "--out",
            str(out), "--quiet"]
    for k, v in SETS.items():
        argv += ["--set", f"{k}={v}"]
    return argv + list(extra)


def _main(argv) -> tuple[int, list[str]]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = cli.main(argv)
    return status, err.getvalue().splitlines()


def _all_finite(path) -> bool:
    return _non_finite_tensor(read_run_file(path)["state_dict"]) is None


def test_a_huge_learning_rate_diverges_with_exit_3(tmp_path):
    """A real divergence (algo.lr_critic = 1e30): the critic's losses overflow within a few
    updates."""
    out = tmp_path / "run.pt"
    status, err = _main(_argv(out, "--set", "algo.lr_critic=1e30", "--set",
                              "train.checkpoint_every=1"))
    assert status == EXIT_DIVERGED == 3
    assert len(err) == 1 and err[0].startswith("hjbcheck train: training diverged at step "), err
    step = int(err[0].split("at step ")[1].split(":")[0])
    assert "loss critic" in err[0] and f"keeps the last good checkpoint (step {step - 1})" in err[0]
    assert load_run(out).steps == step - 1 and _all_finite(out)


def _planted(monkeypatch, at_update: int, plant):
    """VIP.update, with `plant(algo, losses)` applied to the result of update `at_update`."""
    real = VIP.update
    count = {"n": 0}

    def update(self, batch, step):
        losses = real(self, batch, step)
        count["n"] += 1
        if count["n"] == at_update:
            losses = plant(self, dict(losses))
        return losses

    monkeypatch.setattr(VIP, "update", update)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_loss_names_the_loss_and_the_step(tmp_path, monkeypatch, value):
    # Update 6 is made at step 7 (updates at steps 2, 3, ...): after the checkpoint at step 4.
    _planted(monkeypatch, 6, lambda algo, losses: {**losses, "critic_vgi": value})
    out = tmp_path / "run.pt"
    status, err = _main(_argv(out))
    assert status == 3 and len(err) == 1, err
    assert f"diverged at step 7: loss critic_vgi = {value}" in err[0], err
    assert f"{out} keeps the last good checkpoint (step 4)" in err[0]
    run = load_run(out)
    assert run.steps == 4 and run.resume is not None and _all_finite(out)
    assert max(run.curves["step"]) == 4  # no row of the diverged steps


def test_a_non_finite_weight_is_found_before_it_is_saved(tmp_path, monkeypatch):
    """Finite losses, but a weight set to inf by the update of step 6: that step's log row
    finds it (before a loss is computed with it); the step-8 checkpoint is never written."""
    def plant(algo, losses):
        with torch.no_grad():
            next(algo.critic.parameters()).view(-1)[0] = math.inf
        return losses

    _planted(monkeypatch, 5, plant)
    out = tmp_path / "run.pt"
    status, err = _main(_argv(out))
    assert status == 3 and len(err) == 1, err
    assert "diverged at step 6: the tensor critic." in err[0] and "= inf" in err[0], err
    assert load_run(out).steps == 4 and _all_finite(out)


def test_divergence_before_any_checkpoint_says_so(tmp_path, monkeypatch):
    _planted(monkeypatch, 1, lambda algo, losses: {**losses, "critic": math.nan})
    config = RunConfig(train=TrainConfig(probe_states=4, checkpoint_every=100),
                       algo=get_algorithm("vip").make_config({"batch_size": 16,
                                                              "critic_hidden": [8]}))
    out = tmp_path / "run.pt"
    with pytest.raises(TrainingDiverged) as info:
        train(tasks.make("oscillator"), "vip", config, seed=0, steps=10, out=out,
              progress=False)
    assert info.value.step == 2 and info.value.saved_step is None
    assert f"no checkpoint was written to {out}" in str(info.value)
    assert not out.exists()


def test_non_finite_tensor_finds_nested_entries():
    state = {"a": {"w": torch.ones(3), "n": torch.tensor([1, 2])}, "b": [1.0],
             "c": {"d": torch.tensor([0.0, float("nan")])}}
    assert _non_finite_tensor(state) == "c.d = nan"
    assert _non_finite_tensor({"a": state["a"]}) is None
