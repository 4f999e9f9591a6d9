"""The continuous-time baselines train on the oscillator and their run files audit: a tiny run
of each through the trainer (updates included: on-policy rollouts fill), then `hjbcheck audit`
on it, whose critic is the method's V."""

from __future__ import annotations

import json
import math

import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run

torch.set_num_threads(1)

FAST = ["--states", "16", "--dt-grid", "0.05,0.2", "--slice-resolution", "5"]
SMALL = {
    "dpi": {"evaluation_steps": 3, "improvement_steps": 2},
    "ipi": {"replay_size": 8, "evaluation_steps": 2, "improvement_steps": 2, "segment_steps": 3},
    "hjbppo": {"replay_size": 8, "epochs": 2},
    "ctmbrl": {"ensemble_size": 2, "horizon_steps": 3, "actor_delay_steps": 4},
}
NETWORKS = {"critic_hidden": (8,), "actor_hidden": (8,), "model_hidden": (8,), "batch_size": 8}


@pytest.mark.parametrize("name", sorted(SMALL))
def test_a_tiny_run_trains_and_audits(name, tmp_path, capsys):
    spec = ALGORITHMS[name]
    fields = set(spec.config.__dataclass_fields__)
    config = spec.make_config({**{k: v for k, v in NETWORKS.items() if k in fields},
                               **SMALL[name]})
    task = tasks.make("oscillator", episode_steps=6)
    run_config = RunConfig(train=TrainConfig(n_envs=4, log_every=6, checkpoint_every=6,
                                             probe_states=16), algo=config)
    out = tmp_path / "run.pt"
    run = train(task, name, run_config, seed=1, steps=12, out=out, progress=False)
    assert run.algo.updates > 1  # replay: every step from the first batch; on-policy: rollouts
    assert all(math.isfinite(v) for k, v in run.curves.items() if k.startswith("loss/")
               for v in v[-1:])
    code = cli.main(["audit", str(out), "--out", str(tmp_path / "audit"), "--cache-dir",
                     str(tmp_path / "cache"), *FAST])
    capsys.readouterr()
    assert code in (0, 1)  # a verdict, pass or fail (a tiny run fails), not an error
    report = json.loads((tmp_path / "audit" / "audit.json").read_text())
    assert report["critic"]["source"].endswith(f"run.pt ({name}, seed 1, 12 steps)")
    assert math.isfinite(report["value"]["by_distribution"]["trajectory"]["rel_l2"])
    assert load_run(out).algo_name == name
