"""The run file: round trip, and every way a file can be wrong (missing, truncated, foreign,
other version, unknown task or algorithm, unsafe pickle), through load_run and the CLI."""

from __future__ import annotations

import io
import os
import pickle

import numpy as np
import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.baselines import MADDPG, MADDPGConfig
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.algorithms.vip import VIP, VIPConfig
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.runfile import FORMAT, load_run, read_run_file, save_run

torch.set_num_threads(1)

SMALL_VIP = VIPConfig(critic_hidden=(16, 16), model_hidden=(16,), actor_hidden=(8,),
                      batch_size=8, replay_size=64)
SMALL_MADDPG = MADDPGConfig(critic_hidden=(16,), actor_hidden=(8,), batch_size=8, replay_size=64)


def _save(path, algo_name="vip", task=None, config=None, seed=3):
    task = task or tasks.make("oscillator", rho=0.5)
    config = config or (SMALL_MADDPG if algo_name == "maddpg" else SMALL_VIP)
    spec = ALGORITHMS[algo_name]
    config = spec.make_config({k: v for k, v in vars(config).items() if k != "variant"})
    algo = spec.build(task, config, seed=seed)
    curves = {"step": [0, 10], "grad_rel_l2_lqr": [1.0, 0.5]}
    save_run(path, task=task, algo_name=algo_name, algo=algo,
             config=RunConfig(train=TrainConfig(n_envs=3), algo=config), seed=seed, steps=10,
             curves=curves)
    return algo, task


@pytest.mark.parametrize("algo_name", ["vip", "vip-novgi", "maddpg"])
def test_round_trip_gives_identical_outputs(tmp_path, algo_name):
    path = tmp_path / "run.pt"
    algo, task = _save(path, algo_name)
    run = load_run(path)
    assert run.algo_name == algo_name and run.seed == 3 and run.steps == 10
    assert run.task.params() == task.params() and run.task.rho == 0.5
    assert run.config.train.n_envs == 3 and run.config.algo.batch_size == 8
    assert run.curves == {"step": [0.0, 10.0], "grad_rel_l2_lqr": [1.0, 0.5]}
    assert set(run.versions) == {"hjbcheck", "hjbcheck_source", "torch", "numpy", "python",
                                 "torch_threads", "blas_threads"}
    assert run.resume is None and run.created
    x = torch.randn(7, task.state_dim)
    dt = torch.full((7,), 0.05)
    assert torch.equal(run.algo.value(x), algo.value(x))
    assert torch.equal(run.algo.value_grad(x), algo.value_grad(x))
    assert torch.equal(run.algo.policy(x, dt), algo.policy(x, dt))
    # The critic takes tensors (differentiable) and numpy batches (numpy out).
    assert torch.equal(run.critic(x), algo.value(x))
    v = run.critic(x.double().numpy())
    assert isinstance(v, np.ndarray) and v.shape == (7,)
    np.testing.assert_allclose(v, algo.value(x).detach().numpy(), rtol=1e-6)
    if algo_name.startswith("vip"):
        assert run.algo.name == algo_name


def test_a_run_file_that_predates_a_config_key_keeps_the_behaviour_it_was_trained_with(tmp_path):
    path = tmp_path / "old.pt"
    _save(path)
    data = torch.load(path, weights_only=True)
    for key in VIPConfig.RUN_FILE_FALLBACKS:
        del data["config"]["algo"][key]
    torch.save(data, path)
    config = load_run(path).config.algo
    assert (config.model_activation, config.lr_final_fraction, config.actor_delay_steps) == \
        ("relu", 1.0, 0)
    # a file that has the keys keeps its own values
    _save(path := tmp_path / "new.pt")
    assert load_run(path).config.algo.model_activation == SMALL_VIP.model_activation == "silu"


def test_run_file_holds_only_plain_data(tmp_path):
    path = tmp_path / "run.pt"
    _save(path)
    data = torch.load(path, weights_only=True)
    assert data["format"] == FORMAT
    assert set(data) == {"format", "algo", "seed", "steps", "task", "config", "state_dict",
                         "curves", "versions", "created", "resume"}
    assert data["task"]["kind"] == "oscillator"
    assert set(data["config"]) == {"train", "algo", "preset"}


def _rewrite(path, **changes):
    data = torch.load(path, weights_only=True)
    data.update(changes)
    torch.save(data, path)


def _bad_files(tmp_path):
    """(name, writer, expected message) for every kind of bad file."""
    good = tmp_path / "good.pt"
    _save(good)
    blob = good.read_bytes()

    def truncated(p):
        p.write_bytes(blob[: len(blob) // 2])

    def empty(p):
        p.write_bytes(b"")

    def text(p):
        p.write_text("hello, not a run\n")

    def foreign(p):
        torch.save({"weights": torch.zeros(3)}, p)

    def a_list(p):
        torch.save([1, 2, 3], p)

    def other_version(p):
        p.write_bytes(blob)
        _rewrite(p, format="hjbcheck.run/99")

    def unknown_task(p):
        p.write_bytes(blob)
        data = torch.load(p, weights_only=True)
        _rewrite(p, task={**data["task"], "kind": "pendulum_on_mars"})

    def bad_task_params(p):
        p.write_bytes(blob)
        data = torch.load(p, weights_only=True)
        _rewrite(p, task={**data["task"], "rho": -1.0})

    def unknown_algo(p):
        p.write_bytes(blob)
        _rewrite(p, algo="alphazero")

    def missing_field(p):
        p.write_bytes(blob)
        data = torch.load(p, weights_only=True)
        del data["state_dict"]
        torch.save(data, p)

    def wrong_weights(p):
        # A VIP state dict under a config with other widths.
        p.write_bytes(blob)
        data = torch.load(p, weights_only=True)
        data["config"]["algo"]["critic_hidden"] = [32, 32]
        torch.save(data, p)

    def bad_config(p):
        p.write_bytes(blob)
        data = torch.load(p, weights_only=True)
        data["config"]["algo"]["lambda_g"] = "lots"
        torch.save(data, p)

    return [
        ("truncated", truncated, "truncated or corrupt"),
        ("empty", empty, "truncated or corrupt"),
        ("text", text, "truncated or corrupt"),
        ("foreign", foreign, "not an hjbcheck run"),
        ("a_list", a_list, "not an hjbcheck run"),
        ("other_version", other_version, "hjbcheck.run/99"),
        ("unknown_task", unknown_task, "pendulum_on_mars"),
        ("bad_task_params", bad_task_params, "rho"),
        ("unknown_algo", unknown_algo, "alphazero"),
        ("missing_field", missing_field, "state_dict"),
        ("wrong_weights", wrong_weights, "weights do not fit"),
        ("bad_config", bad_config, "algo.lambda_g"),
    ]


def test_bad_files_raise_one_line_user_errors(tmp_path):
    with pytest.raises(UserError, match="no such run file"):
        load_run(tmp_path / "missing.pt")
    with pytest.raises(UserError, match="not a file"):
        load_run(tmp_path)
    for name, write, message in _bad_files(tmp_path):
        path = tmp_path / f"{name}.pt"
        write(path)
        with pytest.raises(UserError) as err:
            load_run(path)
        assert message in str(err.value), name
        assert "\n" not in str(err.value), name


class _Evil:
    """Unpickling this runs code: it would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _unsafe_files(tmp_path, marker):
    zip_format = tmp_path / "evil_zip.pt"
    torch.save({"format": FORMAT, "payload": _Evil(marker)}, zip_format)
    raw = tmp_path / "evil_raw.pt"
    with open(raw, "wb") as fh:
        pickle.dump({"format": FORMAT, "payload": _Evil(marker)}, fh)
    buf = io.BytesIO()
    torch.save(_Evil(marker), buf)
    bare = tmp_path / "evil_bare.pt"
    bare.write_bytes(buf.getvalue())
    return [zip_format, raw, bare]


def test_unsafe_pickles_are_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    for path in _unsafe_files(tmp_path, marker):
        with pytest.raises(UserError, match="refused") as err:
            read_run_file(path)
        assert "\n" not in str(err.value)
        assert not marker.exists(), path.name
    # Sanity: the payload does run code when unpickled unsafely.
    with open(tmp_path / "evil_raw.pt", "rb") as fh:
        pickle.load(fh)
    assert marker.exists()


def test_cli_bad_run_files_exit_2_and_nothing_is_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", {"train": cli.COMMANDS["train"]})
    marker = tmp_path / "pwned"
    files = _unsafe_files(tmp_path, marker) + [tmp_path / "missing.pt"]
    for name, write, _ in _bad_files(tmp_path):
        path = tmp_path / f"{name}.pt"
        write(path)
        files.append(path)
    for path in files:
        before = path.read_bytes() if path.exists() else None
        listing = sorted(os.listdir(tmp_path))
        code = cli.main(["train", "oscillator", "--algo", "vip", "--steps", "2", "--quiet",
                         "--out", str(path), "--resume"])
        err = capsys.readouterr().err
        assert code == 2, path.name
        assert len(err.strip().splitlines()) == 1, (path.name, err)
        assert (path.read_bytes() if path.exists() else None) == before, path.name
        assert sorted(os.listdir(tmp_path)) == listing, path.name
    assert not marker.exists()


def test_maddpg_run_refuses_foreign_state(tmp_path):
    path = tmp_path / "m.pt"
    algo, _ = _save(path, "maddpg")
    data = torch.load(path, weights_only=True)
    data["config"]["algo"]["shared_critic"] = False  # two critics expected, one saved
    torch.save(data, path)
    with pytest.raises(UserError, match="weights do not fit"):
        load_run(path)
    assert isinstance(algo, MADDPG) and isinstance(algo.config, MADDPGConfig)


def test_vip_round_trip_preserves_training_state(tmp_path):
    # After some updates the optimiser state and counters must survive too.
    task = tasks.make("oscillator")
    algo = VIP(task, SMALL_VIP, seed=0)
    sim = tasks.Simulator(task, seed=0)
    x = sim.reset(8)
    u = algo.act(torch.as_tensor(x, dtype=torch.float32), torch.full((8,), 0.05), 0, explore=True)
    s = sim.step(x, u.numpy(), 0.05)
    batch = {"x": x, "u": u.numpy(), "r": s.reward_rate, "R": s.discounted_reward,
             "x_next": s.x_next, "dt": s.dt}
    batch = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in batch.items()}
    algo.update(batch, step=0)
    path = tmp_path / "v.pt"
    save_run(path, task=task, algo_name="vip", algo=algo,
             config=RunConfig(train=TrainConfig(), algo=SMALL_VIP), seed=0, steps=1, curves={})
    run = load_run(path)
    algo.update(batch, step=1)
    run.algo.update(batch, step=1)
    xs = torch.randn(5, 4)
    assert torch.equal(run.algo.value(xs), algo.value(xs))
