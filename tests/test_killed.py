"""`hjbcheck train` killed with SIGKILL (no handler runs) loses at most the steps since the last
checkpoint: resumed, it ends bit for bit where an uninterrupted run ends, and the run file on
disk is readable at every moment, checked by loading it over and over while the process trains.

The kill points are drawn from a seeded generator (a CSV row count to wait for, then a delay),
so every run of the suite kills at the same places as far as the machine's pace allows.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run, read_run_file

ROOT = Path(__file__).resolve().parents[1]
STEPS = 30
# A checkpoint every step (most chances to be killed inside a write), tiny networks.
TRAIN = {"probe_states": 4, "log_every": 1, "checkpoint_every": 1}
ALGO = {"batch_size": 16, "replay_size": 200, "critic_hidden": [8], "model_hidden": [8],
        "actor_hidden": [8]}


def _argv(out: Path) -> list[str]:
    argv = ["train", "oscillator", "--algo", "vip", "--seed", "4", "--steps", str(STEPS),
            "--out", str(out), "--quiet"]
    for section, values in (("train", TRAIN), ("algo", ALGO)):
        for k, v in values.items():
            argv += ["--set", f"{section}.{k}={v}"]
    return argv


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "run.pt"
    config = RunConfig(train=TrainConfig(**TRAIN), algo=get_algorithm("vip").make_config(ALGO))
    train(tasks.make("oscillator"), "vip", config, seed=4, steps=STEPS, out=out, progress=False)
    return load_run(out)


class _Poller(threading.Thread):
    """Loads the run file over and over; records every load and every failure."""

    def __init__(self, path: Path):
        super().__init__(daemon=True)
        self.path, self.loads, self.failures = path, 0, []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            if self.path.exists():
                try:
                    read_run_file(self.path)
                    self.loads += 1
                except UserError as exc:
                    if self.path.exists():  # (not: removed between the check and the load)
                        self.failures.append(str(exc))
            time.sleep(0.005)


def _rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def _kill_and_resume(out: Path, kills: int, seed: int) -> tuple[list[int], _Poller]:
    """Start `hjbcheck train` (with --resume once a run file exists), SIGKILL it at a drawn
    point, `kills` times; then finish the run in this process. Returns the steps on disk
    after each kill and the poller."""
    rng = random.Random(seed)
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(out.parent)}
    poller = _Poller(out)
    poller.start()
    on_disk = []
    try:
        for _ in range(kills):
            argv = _argv(out) + (["--resume"] if out.exists() else [])
            proc = subprocess.Popen([sys.executable, "-m", "hjbcheck.cli", *argv],
                                    cwd=out.parent, env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, text=True)
            target = _rows(out.with_suffix(".csv")) + rng.randint(1, STEPS // (kills + 1))
            while _rows(out.with_suffix(".csv")) < target and proc.poll() is None:
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.2))
            proc.send_signal(signal.SIGKILL)
            _, stderr = proc.communicate()
            assert proc.returncode in (-signal.SIGKILL, 0), stderr  # 0: it finished first
            on_disk.append(load_run(out).steps if out.exists() else 0)
    finally:
        poller.stop.set()
        poller.join()
    assert cli.main(_argv(out) + (["--resume"] if out.exists() else [])) == 0
    return on_disk, poller


def _assert_same_run(resumed, reference) -> None:
    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    a, b = dict(flat(resumed.algo.state_dict())), dict(flat(reference.algo.state_dict()))
    assert a.keys() == b.keys()
    for k, v in a.items():
        if hasattr(v, "shape"):
            assert v.dtype == b[k].dtype and v.shape == b[k].shape and bool((v == b[k]).all()), k
        else:
            assert v == b[k], k
    assert resumed.steps == reference.steps == STEPS
    for key, column in reference.curves.items():
        if key != "time_s":
            np.testing.assert_array_equal(resumed.curves[key], column, err_msg=key)


def _check(tmp_path, uninterrupted, kills: int, seed: int) -> None:
    out = tmp_path / "run.pt"
    on_disk, poller = _kill_and_resume(out, kills, seed)
    assert poller.failures == [], poller.failures[:3]
    assert poller.loads > 0 and all(0 <= s <= STEPS for s in on_disk)
    assert any(0 < s < STEPS for s in on_disk), on_disk  # a kill landed inside training
    _assert_same_run(load_run(out), uninterrupted)


def test_killed_training_resumes_bit_for_bit(tmp_path, uninterrupted):
    _check(tmp_path, uninterrupted, kills=1, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_training_killed_three_times_resumes_bit_for_bit(tmp_path, uninterrupted, seed):
    _check(tmp_path, uninterrupted, kills=3, seed=seed)
