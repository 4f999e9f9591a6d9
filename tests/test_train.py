"""The trainer (Algorithm 1 with a replay buffer), its config handling and the `train` command."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.protocol import Requirements
from hjbcheck.algorithms.registry import ALGORITHMS, AlgoSpec
from hjbcheck.support.config import (
    apply_overrides,
    field_keys,
    from_dict,
    parse_assignment,
    parse_value,
    read_toml,
    to_toml,
)
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import SECTIONS, RunConfig, TrainConfig, build_config
from hjbcheck.training.curves import curves_path
from hjbcheck.training.loop import train
from hjbcheck.training.probe import lqr_probe
from hjbcheck.training.replay import ReplayBuffer
from hjbcheck.training.runfile import load_run

torch.set_num_threads(1)
STUDY = Path(__file__).resolve().parents[1] / "studies" / "oscillator_vip.toml"


# --------------------------------------------------------------------------------------------
# A tiny stand-in algorithm with the VIP interface, so that the trainer is tested on its own
# --------------------------------------------------------------------------------------------


@dataclass
class StandInConfig:
    lr: float = 1e-2
    """Adam learning rate."""
    noise: float = 0.5
    """Exploration noise std (drawn from the global torch RNG, which the trainer must restore)."""
    batch_size: int = 16
    replay_size: int = 300
    widths: tuple[int, ...] = (3, 4)
    mode: str | None = None


class StandIn:
    """Quadratic critic V = -x'LL'x trained on the TD anchor, linear actor on the advantage."""

    name = "standin"
    models = None
    requirements = Requirements()

    def __init__(self, task, config, seed=0, device="cpu"):
        self.device = torch.device(device)
        g = torch.Generator().manual_seed(seed)
        n, m = task.state_dim, task.action_dim
        self.task, self.config = task, config
        self.L = torch.nn.Parameter(0.1 * torch.randn(n, n, generator=g))
        self.K = torch.nn.Parameter(torch.zeros(m, n))
        self.opt = torch.optim.Adam([self.L, self.K], lr=config.lr)
        self.reported: list[dict] = []  # what update returned, for the curve tests
        self.update_steps: list[int] = []  # the environment step each update was given

    def policy(self, x, dt=None):
        return -x @ self.K.T

    def act(self, x, dt, step, explore):
        u = self.policy(x)
        return u + self.config.noise * torch.randn(u.shape) if explore else u

    def value(self, x):
        return -torch.einsum("mi,ij,mj->m", x, self.L @ self.L.T, x)

    def value_grad(self, x):
        return -2.0 * x @ (self.L @ self.L.T)

    def update(self, batch, step):
        self.update_steps.append(step)
        x, x_next, R, dt = batch["x"], batch["x_next"], batch["R"], batch["dt"]
        target = R + torch.exp(-self.task.rho * dt) * self.value(x_next).detach()
        critic = ((self.value(x) - target) ** 2).mean()
        u = self.policy(x)
        adv = (self.value_grad(x).detach() * self.task.dynamics(x, u)).sum(1) + self.task.reward(x, u)
        self.opt.zero_grad()
        (critic - adv.mean()).backward()
        self.opt.step()
        out = {"critic": critic.item(), "actor": -adv.mean().item()}
        if self.config.mode == "late_actor" and len(self.reported) % 2 == 0:
            del out["actor"]  # a loss reported on some updates only (like VIP's delayed actor)
        self.reported.append(out)
        return out

    def state_dict(self):
        return {"L": self.L.detach().clone(), "K": self.K.detach().clone(),
                "opt": self.opt.state_dict()}

    def load_state_dict(self, d):
        with torch.no_grad():
            self.L.copy_(d["L"])
            self.K.copy_(d["K"])
        self.opt.load_state_dict(d["opt"])


@pytest.fixture
def standin(monkeypatch):
    monkeypatch.setitem(ALGORITHMS, "standin", AlgoSpec("standin", StandIn, StandInConfig))
    return "standin"


def _config(**train):
    base = {"n_envs": 2, "log_every": 20, "checkpoint_every": 40, "probe_states": 32}
    return RunConfig(train=TrainConfig(**{**base, **train}), algo=StandInConfig())


def _osc():
    return tasks.make("oscillator", episode_steps=30)


def _weights(run_or_algo):
    algo = getattr(run_or_algo, "algo", run_or_algo)
    return {k: v for k, v in algo.state_dict().items() if isinstance(v, torch.Tensor)}


def _assert_same(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys() and wa
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


# --------------------------------------------------------------------------------------------
# Config: dataclasses <-> TOML, dotted overrides
# --------------------------------------------------------------------------------------------


def test_parse_value_reads_toml_values_and_bare_words():
    assert parse_value("300") == 300 and parse_value("1e-3") == 1e-3
    assert parse_value("true") is True and parse_value("[0.01, 0.1]") == [0.01, 0.1]
    assert parse_value("tanh") == "tanh" and parse_value('"a b"') == "a b"
    assert parse_assignment("algo.lambda_g = 300") == ("algo.lambda_g", 300)
    for bad in ("algo.lambda_g", "=3", "algo.x="):
        with pytest.raises(UserError):
            parse_assignment(bad)


def test_overrides_are_type_checked_against_the_dataclass():
    sections = apply_overrides({}, ["train.n_envs=16", "algo.lr=1", "algo.widths=[5, 6]",
                                    "algo.mode=none", "task.rho=0.5"], SECTIONS)
    train_cfg = from_dict(TrainConfig, sections["train"], "train")
    algo_cfg = from_dict(StandInConfig, sections["algo"], "algo")
    assert train_cfg.n_envs == 16 and train_cfg.log_every == TrainConfig().log_every
    assert algo_cfg.lr == 1.0 and isinstance(algo_cfg.lr, float)
    assert algo_cfg.widths == (5, 6) and algo_cfg.mode is None
    assert sections["task"] == {"rho": 0.5}
    assert from_dict(StandInConfig, {"mode": "x"}, "algo").mode == "x"


@pytest.mark.parametrize("assignment, message", [
    ("train.n_env=16", "valid keys: train.n_envs"),
    ("train.n_envs=1.5", "train.n_envs must be int"),
    ("train.n_envs=true", "train.n_envs must be int"),
    ("train.n_envs=0", "must be >= 1"),
    ("algo.lr=fast", "algo.lr must be float"),
    ("algo.widths=3", "algo.widths must be"),
    ("algo.widths=[3, 1.5]", "algo.widths[1] must be int"),
    ("nope.x=1", "section one of train, algo, task"),
    ("n_envs=3", "section one of"),
])
def test_bad_overrides_raise_one_line_user_errors(assignment, message):
    with pytest.raises(UserError) as err:
        sections = apply_overrides({}, [assignment], SECTIONS)
        from_dict(TrainConfig, sections["train"], "train")
        from_dict(StandInConfig, sections["algo"], "algo")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_toml_round_trip(tmp_path):
    cfg = TrainConfig(n_envs=3, log_every=7)
    algo = StandInConfig(lr=0.5, widths=(2, 2))
    path = tmp_path / "c.toml"
    path.write_text(to_toml({"train": cfg, "algo": algo, "task": {"rho": 0.5}}))
    data = read_toml(path, SECTIONS)
    assert from_dict(TrainConfig, data["train"], "train") == cfg
    assert from_dict(StandInConfig, data["algo"], "algo") == algo
    assert data["task"] == {"rho": 0.5}
    assert "train.probe_states" in field_keys(TrainConfig, "train.")


def test_bad_toml_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nn_envs = 3\n")
    with pytest.raises(UserError, match="not valid TOML"):
        read_toml(bad, SECTIONS)
    bad.write_text("[trian]\nn_envs = 3\n")
    with pytest.raises(UserError, match="unknown section"):
        read_toml(bad, SECTIONS)
    with pytest.raises(UserError, match="does not exist"):
        read_toml(tmp_path / "missing.toml", SECTIONS)


def test_example_study_config_builds_and_names_only_real_keys():
    config, task_params = build_config("vip", STUDY)
    assert config.algo.variant == "vip"
    task = tasks.make("oscillator", **task_params)
    assert task.rho == 0.95
    with pytest.raises(UserError, match="contradicts"):
        build_config("vip-novgi", STUDY, sets=["algo.variant=vip"])
    assert build_config("vip-novgi", STUDY)[0].algo.variant == "vip-novgi"


# --------------------------------------------------------------------------------------------
# Replay buffer and LQR probe
# --------------------------------------------------------------------------------------------


def test_replay_buffer_is_a_ring_and_sampling_is_seeded():
    buf = ReplayBuffer(5, 2, 1, seed=3)
    for i in range(7):
        buf.add(x=np.full((1, 2), i), u=[[i]], r=[i], R=[i], x_next=np.full((1, 2), i), dt=[i])
    assert len(buf) == 5
    assert sorted(buf.data["r"].tolist()) == [2, 3, 4, 5, 6]
    twin = ReplayBuffer(5, 2, 1, seed=0)
    twin.load_state_dict(buf.state_dict())
    a, b = buf.sample(8), twin.sample(8)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(a["x"][:, 0], a["r"])  # rows stay aligned across keys


def _episodes_buffer(capacity=50, copies=3, steps=40, length=30, seed=0):
    """A ring buffer filled as the trainer fills it: `copies` rows per add, each copy's
    episodes of random lengths (at most `length`) ending at a time limit or a terminal state;
    x = (copy, global step, episode), x_next the next step's x within an episode."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, 3, 1, seed=seed)
    episode, left = np.zeros(copies), rng.integers(1, length, copies)
    ends = []
    for t in range(steps):
        x = np.stack([np.arange(copies), np.full(copies, t), episode], axis=1)
        left -= 1
        end = left == 0
        terminal = end & (rng.random(copies) < 0.5)
        x_next = np.stack([np.arange(copies), np.full(copies, t + 1), episode], axis=1)
        x_next[end, 1] = -1.0  # a state no later x repeats
        buf.add(x=x, u=np.zeros((copies, 1)), r=np.zeros(copies), R=np.zeros(copies),
                x_next=x_next, dt=np.ones(copies), terminal=terminal, end=end)
        ends.extend(end.tolist())
        episode[end] += 1
        left[end] = rng.integers(1, length, int(end.sum()))
    return buf, np.array(ends)


@pytest.mark.parametrize("capacity", [50, 51, 200])
def test_replay_sequences_follow_one_copy_and_cross_no_episode_end(capacity):
    """Every stored stretch of 3 transitions of one copy's episode is a possible start, and
    only those (a brute-force enumeration of the chronological record), through the ring's
    wrap (capacity 50 and 51: not a multiple of the 3 copies; 200: not yet full)."""
    copies, length = 3, 3
    buf, ends = _episodes_buffer(capacity, copies)
    total = len(ends)
    first = total - len(buf)  # the oldest stored transition, in add order
    expected = [j for j in range(len(buf) - (length - 1) * copies)
                if not ends[first + j: first + j + (length - 1) * copies: copies].any()]
    assert buf.sequence_starts(length, copies).tolist() == expected
    seq = buf.sample_sequences(500, length, copies)
    assert seq["x"].shape == (500, length, 3) and seq["dt"].shape == (500, length)
    assert torch.equal(seq["x"][:, 1:], seq["x_next"][:, :-1])  # contiguous, one episode
    assert torch.equal(seq["x"][:, 1:, 1], seq["x"][:, :-1, 1] + 1)
    assert (seq["x"][:, :, 0] == seq["x"][:, :1, 0]).all()  # one copy
    # Uniform among the starts: 500 draws meet each of the at most 48 (a miss: p < 1e-3).
    stored = buf.data["x"][buf._chronological()]
    assert {tuple(r) for r in seq["x"][:, 0].tolist()} == \
        {tuple(stored[j].tolist()) for j in expected}
    twin = ReplayBuffer(capacity, 3, 1, seed=9)
    twin.load_state_dict(buf.state_dict())
    a, b = buf.sample_sequences(8, length, copies), twin.sample_sequences(8, length, copies)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_replay_sequences_need_one_stored_and_old_buffers_have_none():
    buf = ReplayBuffer(10, 1, 1, seed=0)
    row = {"x": np.zeros((2, 1)), "u": np.zeros((2, 1)), "r": np.zeros(2), "R": np.zeros(2),
           "x_next": np.zeros((2, 1)), "dt": np.ones(2)}
    buf.add(**row)
    with pytest.raises(UserError, match="no sequence of 2 transitions"):
        buf.sample_sequences(4, 2, 2)
    buf.add(**row)
    assert len(buf.sequence_starts(2, 2)) == 2
    buf.add(**row, terminal=np.ones(2))  # without `end`, a terminal state ends the episode
    buf.add(**row)
    assert buf.sequence_starts(3, 2).tolist() == [0, 1]  # ending in it, not crossing it
    state = buf.state_dict()
    del state["episode_end"]  # a run file from before sequences: its episode ends unknown
    old = ReplayBuffer(10, 1, 1, seed=0)
    old.load_state_dict(state)
    assert len(old.sequence_starts(2, 2)) == 0 and len(old.sequence_starts(1, 2)) == 8


def test_lqr_probe_matches_the_lqr_value_on_valid_states():
    task = _osc()
    probe = lqr_probe(task, 64)
    assert len(probe.states) == 64  # the paper's initial states keep |Kx| < u_max
    P = probe.solution.P

    class Exact:
        def value(self, x):
            return -torch.einsum("mi,ij,mj->m", x, torch.tensor(P, dtype=x.dtype), x)

        def value_grad(self, x):
            return -2.0 * x @ torch.tensor(P, dtype=x.dtype)

    err = probe.errors(Exact())
    assert err["grad_rel_l2_lqr"] < 1e-6 and err["value_rel_l2_lqr"] < 1e-6
    assert err["lqr_probe_states"] == 64
    # Under a tight bound the trajectories that would saturate are left out.
    tight = lqr_probe(tasks.make("oscillator", u_max=7.0), 64)
    assert 0 < len(tight.states) < 64
    assert lqr_probe(tasks.make("coupled_duffing"), 8) is None


# --------------------------------------------------------------------------------------------
# Training: determinism, resume, curves
# --------------------------------------------------------------------------------------------


def test_same_seed_gives_identical_weights(standin, tmp_path):
    a = train(_osc(), standin, _config(), seed=5, steps=60, out=tmp_path / "a.pt", progress=False)
    b = train(_osc(), standin, _config(), seed=5, steps=60, out=tmp_path / "b.pt", progress=False)
    c = train(_osc(), standin, _config(), seed=6, steps=60, out=tmp_path / "c.pt", progress=False)
    _assert_same(a, b)
    assert not torch.equal(a.algo.L, c.algo.L)
    assert all(a.curves[k] == b.curves[k] for k in a.curves if k != "time_s")


def test_every_update_is_given_its_environment_step(standin, tmp_path):
    # 2 episodes per step and 16 per batch: the buffer holds a batch after step 7 (0-based).
    run = train(_osc(), standin, _config(updates_per_step=2), seed=1, steps=20,
                out=tmp_path / "r.pt", progress=False)
    assert run.algo.update_steps == [k for k in range(7, 20) for _ in range(2)]


def test_resume_equals_uninterrupted(standin, tmp_path):
    # 70 steps is mid-episode (30 steps each) and off the checkpoint grid (40).
    full = train(_osc(), standin, _config(), seed=1, steps=140, out=tmp_path / "full.pt",
                 progress=False)
    train(_osc(), standin, _config(), seed=1, steps=70, out=tmp_path / "part.pt", progress=False)
    assert load_run(tmp_path / "part.pt").steps == 70
    resumed = train(_osc(), standin, _config(), seed=1, steps=140, out=tmp_path / "part.pt",
                    resume=True, progress=False)
    _assert_same(full, resumed)
    _assert_same(full, load_run(tmp_path / "part.pt"))
    a, b = load_run(tmp_path / "full.pt").resume, load_run(tmp_path / "part.pt").resume
    for k in a["replay"]["data"]:
        assert torch.equal(a["replay"]["data"][k], b["replay"]["data"][k])
    assert a["simulator_rng"] == b["simulator_rng"]


class SequenceStandIn(StandIn):
    """The stand-in asking for sequences of 4 transitions, 8 per batch; it keeps them."""

    requirements = Requirements(sequence_length=4, sequence_batch=8)

    def update(self, batch, step):
        self.sequences = [*getattr(self, "sequences", []), batch["sequence"]]
        return super().update(batch, step)


def test_sequences_handed_to_a_method_stay_in_one_episode_and_resume_exactly(tmp_path,
                                                                              monkeypatch):
    """Through 3 episodes of 30 steps per copy (two copies): every sequence is contiguous
    (each x the previous x_next: a sequence across an episode end would meet the reset
    state), and a resumed run draws the same ones."""
    monkeypatch.setitem(ALGORITHMS, "seqstandin",
                        AlgoSpec("seqstandin", SequenceStandIn, StandInConfig))
    full = train(_osc(), "seqstandin", _config(), seed=3, steps=90, out=tmp_path / "full.pt",
                 progress=False)
    seqs = full.algo.sequences
    assert len(seqs) == 90 - 7 and seqs[0]["x"].shape == (8, 4, 4)  # the 4-state oscillator
    for seq in seqs:
        assert torch.equal(seq["x"][:, 1:], seq["x_next"][:, :-1])
    train(_osc(), "seqstandin", _config(), seed=3, steps=50, out=tmp_path / "part.pt",
          progress=False)
    resumed = train(_osc(), "seqstandin", _config(), seed=3, steps=90,
                    out=tmp_path / "part.pt", resume=True, progress=False)
    _assert_same(full, resumed)


def test_resume_after_a_crash_equals_uninterrupted(standin, tmp_path, monkeypatch):
    full = train(_osc(), standin, _config(), seed=2, steps=130, out=tmp_path / "full.pt",
                 progress=False)
    calls = {"n": 0}
    update = StandIn.update

    def crashing(self, batch, step):
        calls["n"] += 1
        if calls["n"] == 100:
            raise RuntimeError("power cut")
        return update(self, batch, step)

    monkeypatch.setattr(StandIn, "update", crashing)
    with pytest.raises(RuntimeError, match="power cut"):
        train(_osc(), standin, _config(), seed=2, steps=130, out=tmp_path / "crash.pt",
              progress=False)
    monkeypatch.setattr(StandIn, "update", update)
    assert load_run(tmp_path / "crash.pt").steps == 80  # the last checkpoint before the crash
    resumed = train(_osc(), standin, _config(), seed=2, steps=130, out=tmp_path / "crash.pt",
                    resume=True, progress=False)
    _assert_same(full, resumed)


def test_resume_reads_a_checkpoint_with_one_loss_count_for_all_keys(standin, tmp_path,
                                                                   monkeypatch):
    # Run files before per-key loss counts stored one int. log_every 30 and a crash after the
    # step-40 checkpoint leave that checkpoint inside a log row, with losses accumulated.
    config = _config(log_every=30)
    full = train(_osc(), standin, config, seed=4, steps=60, out=tmp_path / "full.pt",
                 progress=False)
    update = StandIn.update
    calls = {"n": 0}

    def crashing(self, batch, step):
        calls["n"] += 1
        if calls["n"] == 40:
            raise RuntimeError("power cut")
        return update(self, batch, step)

    monkeypatch.setattr(StandIn, "update", crashing)
    with pytest.raises(RuntimeError, match="power cut"):
        train(_osc(), standin, config, seed=4, steps=60, out=tmp_path / "old.pt", progress=False)
    monkeypatch.setattr(StandIn, "update", update)
    data = torch.load(tmp_path / "old.pt", weights_only=True)
    counts = data["resume"]["loss_counts"]
    assert data["steps"] == 40 and counts and len(set(counts.values())) == 1
    data["resume"]["loss_counts"] = next(iter(counts.values()))  # the old format
    torch.save(data, tmp_path / "old.pt")
    resumed = train(_osc(), standin, config, seed=4, steps=60, out=tmp_path / "old.pt",
                    resume=True, progress=False)
    assert np.array_equal(resumed.curves["loss/critic"], full.curves["loss/critic"],
                          equal_nan=True)


def test_resume_refuses_other_settings(standin, tmp_path):
    out = tmp_path / "r.pt"
    train(_osc(), standin, _config(), seed=1, steps=40, out=out, progress=False)
    before = out.read_bytes()
    with pytest.raises(UserError, match="seed"):
        train(_osc(), standin, _config(), seed=2, steps=80, out=out, resume=True, progress=False)
    with pytest.raises(UserError, match="train.n_envs"):
        train(_osc(), standin, _config(n_envs=3), seed=1, steps=80, out=out, resume=True,
              progress=False)
    with pytest.raises(UserError, match="task.rho"):
        train(tasks.make("oscillator", episode_steps=30, rho=0.5), standin, _config(), seed=1,
              steps=80, out=out, resume=True, progress=False)
    with pytest.raises(UserError, match="below"):
        train(_osc(), standin, _config(), seed=1, steps=20, out=out, resume=True, progress=False)
    with pytest.raises(UserError, match="exists"):
        train(_osc(), standin, _config(), seed=1, steps=80, out=out, progress=False)
    with pytest.raises(UserError, match="does not exist"):
        train(_osc(), standin, _config(), seed=1, steps=80, out=tmp_path / "no.pt", resume=True,
              progress=False)
    assert out.read_bytes() == before
    train(_osc(), standin, _config(), seed=3, steps=20, out=out, force=True, progress=False)
    assert load_run(out).seed == 3


def test_curves_and_csv(standin, tmp_path):
    out = tmp_path / "run.pt"
    run = train(_osc(), standin, _config(), seed=0, steps=70, out=out, progress=False)
    assert run.curves["step"] == [0, 20, 40, 60, 70]
    assert run.curves["transitions"][-1] == 140
    with open(curves_path(out)) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(run.curves)
    for k, col in run.curves.items():
        got = [float(r[k]) for r in rows]
        assert np.allclose(got, col, equal_nan=True), k
    # The counters are written as integers ("12", not "12.0"): run.csv's format.
    assert all(r[k].isdigit() for r in rows for k in ("step", "transitions", "updates"))
    # The untrained row has no losses yet; later rows do. Episodes (30 steps) end by step 40.
    assert math.isnan(run.curves["loss/critic"][0]) and math.isfinite(run.curves["loss/critic"][2])
    assert math.isnan(run.curves["return_discounted"][1])
    assert run.curves["return_discounted"][2] < 0
    assert all(math.isfinite(v) for v in run.curves["grad_rel_l2_lqr"])
    loaded = load_run(out).curves
    assert loaded.keys() == run.curves.keys()
    assert all(np.array_equal(loaded[k], run.curves[k], equal_nan=True) for k in loaded)


def test_a_loss_reported_on_some_updates_is_averaged_over_those(standin, tmp_path):
    config = _config()
    config.algo.mode = "late_actor"
    run = train(_osc(), standin, config, seed=0, steps=40, out=tmp_path / "run.pt",
                progress=False)
    reported = run.algo.reported
    first = reported[: int(run.curves["updates"][1])]
    actor = [r["actor"] for r in first if "actor" in r]
    assert 0 < len(actor) < len(first)
    assert run.curves["loss/actor"][1] == pytest.approx(np.mean(actor))
    assert run.curves["loss/critic"][1] == pytest.approx(np.mean([r["critic"] for r in first]))


def test_nonlinear_task_trains_without_lqr_columns(standin, tmp_path):
    task = tasks.make("coupled_duffing")
    run = train(task, standin, _config(), seed=0, steps=25, out=tmp_path / "d.pt", progress=False)
    assert "grad_rel_l2_lqr" not in run.curves and math.isfinite(run.curves["loss/critic"][-1])


# --------------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------------


@pytest.fixture
def train_cli(monkeypatch):
    """hjbcheck.cli.main with only the train command registered (other commands are tested by
    their own modules and need not import here)."""
    monkeypatch.setattr(cli, "COMMANDS", {"train": cli.COMMANDS["train"]})
    return cli.main


def _cli(tmp_path, *extra, algo="maddpg"):
    return cli.main(["train", "oscillator", "--algo", algo, "--steps", "3", "--quiet",
                     "--out", str(tmp_path / "run.pt"), "--set", "algo.batch_size=4",
                     "--set", "train.probe_states=8", *extra])


def test_cli_trains_then_refuses_to_overwrite(train_cli, tmp_path, capsys):
    assert _cli(tmp_path, "--task-set", "episode_steps=2") == 0
    out = tmp_path / "run.pt"
    assert "grad V rel L2 vs LQR" in capsys.readouterr().out
    before = out.read_bytes()
    assert _cli(tmp_path, "--task-set", "episode_steps=2") == 2
    err = capsys.readouterr().err
    assert "exists" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == before
    assert _cli(tmp_path, "--task-set", "episode_steps=2", "--steps", "5", "--resume") == 0
    assert load_run(out).steps == 5


def test_cli_threads_are_applied_and_recorded_in_the_run(train_cli, tmp_path):
    try:
        assert _cli(tmp_path, "--task-set", "episode_steps=2", "--threads", "2") == 0
        assert load_run(tmp_path / "run.pt").versions["torch_threads"] == "2"
    finally:
        torch.set_num_threads(1)  # the suite's setting (conftest)


@pytest.mark.parametrize("extra, message", [
    (["--set", "algo.train_dt=fast"], "algo.train_dt must be float"),
    (["--set", "algo.nonsense=1"], "valid keys"),
    (["--task-set", "nonsense=1"], "nonsense"),
    (["--task-set", "rho=-1"], "rho"),
    (["--config", "missing.toml"], "does not exist"),
    (["--steps", "0"], "steps"),
    (["--resume"], "does not exist"),
    (["--device", "tpu9"], "device"),
    (["--threads", "0"], "--threads must be >= 1"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(train_cli, tmp_path, capsys, extra, message):
    assert _cli(tmp_path, *extra) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_cli_help_says_what_steps_count(train_cli, capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "environment steps in total" in text and "train.updates_per_step" in text


# --------------------------------------------------------------------------------------------
# VIP itself: training must bring grad V towards the LQR gradient
# --------------------------------------------------------------------------------------------


def _vip_grad_errors(tmp_path, steps):
    """grad V error against LQR along a default VIP run (seed 111), from step 0."""
    config = RunConfig(train=TrainConfig(n_envs=8, log_every=steps // 4, probe_states=128),
                       algo=ALGORITHMS["vip"].make_config())
    run = train(tasks.make("oscillator"), "vip", config, seed=111, steps=steps,
                out=tmp_path / "vip.pt", progress=False)
    return run.curves["grad_rel_l2_lqr"]


def test_short_vip_run_lowers_the_gradient_error_against_lqr(tmp_path):
    errors = _vip_grad_errors(tmp_path, 400)
    assert errors[-1] < errors[0], errors


@pytest.mark.slow
def test_default_vip_run_gets_grad_v_within_10_percent_of_lqr(tmp_path):
    # docs/algorithms/vip.md: 4% on average over seeds 111-120 at 5000 steps; 10% leaves room
    # for another machine's floating point without letting a regression pass.
    errors = _vip_grad_errors(tmp_path, 5000)
    assert errors[-1] < 0.10, errors
