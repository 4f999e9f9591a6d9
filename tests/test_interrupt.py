"""Ctrl-C (SIGINT) and SIGTERM during `hjbcheck train` lose no work.

A real `python -m hjbcheck.cli train` process is interrupted once run.csv shows progress; it
must checkpoint the step it was in, exit 130 (143), and print the command that resumes; resuming
to the end gives the weights of an uninterrupted run, bit for bit (one thread, as both use).
"""

import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run

ROOT = Path(__file__).resolve().parents[1]
STEPS = 40
# Small and cheap: updates from the 2nd step, a tiny probe, a log row (and CSV line) every step.
SETS = {"algo.batch_size": 16, "train.probe_states": 4, "train.log_every": 1}


def _argv(out: Path) -> list[str]:
    argv = ["train", "oscillator", "--algo", "vip", "--seed", "5", "--steps", str(STEPS),
            "--out", str(out), "--quiet"]
    for k, v in SETS.items():
        argv += ["--set", f"{k}={v}"]
    return argv


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The same run without an interruption, in this process (one torch thread, conftest)."""
    out = tmp_path_factory.mktemp("reference") / "run.pt"
    config = RunConfig(train=TrainConfig(probe_states=4, log_every=1),
                       algo=get_algorithm("vip").make_config({"batch_size": 16}))
    train(tasks.make("oscillator"), "vip", config, seed=5, steps=STEPS, out=out, progress=False)
    return load_run(out)


def _csv_rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """{signum: (run file, finished process, run.csv rows)}: one training process per signal,
    started together (their imports overlap), each sent its signal once run.csv has rows of a
    few steps."""
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)}
    runs = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        out = tmp_path_factory.mktemp(signal.Signals(signum).name) / "run.pt"
        proc = subprocess.Popen([sys.executable, "-m", "hjbcheck.cli", *_argv(out)],
                                cwd=out.parent, env={**env, "HOME": str(out.parent)},
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        runs[signum] = (out, proc)
    pending = dict(runs)
    # Row 1 is step 0; a few more mean training is under way (the handlers are in place).
    while pending:
        for signum, (out, proc) in list(pending.items()):
            if _csv_rows(out.with_suffix(".csv")) >= 4 or proc.poll() is not None:
                proc.send_signal(signum)
                del pending[signum]
        time.sleep(0.02)
    done = {}
    for signum, (out, proc) in runs.items():
        stdout, stderr = proc.communicate()
        done[signum] = (out, subprocess.CompletedProcess(proc.args, proc.returncode, stdout,
                                                         stderr), _csv_rows(out.with_suffix(".csv")))
    return done


def _same_weights(a, b) -> None:
    sa, sb = a.algo.state_dict(), b.algo.state_dict()

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    fa, fb = dict(flat(sa)), dict(flat(sb))
    assert fa.keys() == fb.keys()
    for k, v in fa.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, fb[k]), k
        else:
            assert v == fb[k], k


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_checkpoints_the_step_and_resumes_bit_for_bit(interrupted, uninterrupted,
                                                                signum, status):
    out, done, rows = interrupted[signum]
    assert done.returncode == status, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr
    saved = load_run(out)
    assert 3 <= saved.steps < STEPS and saved.resume is not None
    # The checkpoint is of the step in progress: every row written is in it.
    assert rows - 1 == saved.steps and saved.curves["step"][-1] == saved.steps
    name = signal.Signals(signum).name
    assert lines[0].startswith(f"hjbcheck train: {name}: saved step {saved.steps} of {STEPS} "
                               f"to {out}; resume with: ")
    resume = shlex.split(lines[0].split("resume with: ", 1)[1])
    assert resume[:3] == [sys.executable, "-m", "hjbcheck.cli"]
    assert resume[3:] == [*_argv(out), "--resume"]

    assert cli.main(resume[3:]) == 0  # the printed command, in this process
    resumed = load_run(out)
    assert resumed.steps == STEPS
    _same_weights(resumed, uninterrupted)
    for key, column in uninterrupted.curves.items():
        if key != "time_s":
            np.testing.assert_array_equal(resumed.curves[key], column, err_msg=key)


def test_resume_command_drops_force_and_adds_resume_once(monkeypatch):
    from hjbcheck.commands.train import _resume_command

    monkeypatch.setattr(sys, "argv", ["/venv/bin/hjbcheck"])
    assert _resume_command(["train", "x", "--out", "a b/run.pt", "--forc"]) == \
        "/venv/bin/hjbcheck train x --out 'a b/run.pt' --resume"
    assert _resume_command(["train", "x", "--resume"]) == "/venv/bin/hjbcheck train x --resume"
