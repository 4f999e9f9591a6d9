"""Temporaries that a SIGKILL during an atomic write leaves behind (.NAME.XXXXXXXX.tmp beside
NAME, hjbcheck.support.files.atomic_path) are removed by the next holder of the lock that guards NAME
(the run file's lock in `hjbcheck train`, the study directory's in `hjbcheck study`), and by
nobody else: not while their writer may live, never another file's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hjbcheck import study as hstudy
from hjbcheck import tasks
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.support import files, locks
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run

ROOT = Path(__file__).resolve().parents[1]

# A process that starts an atomic write of each path given and is SIGKILLed inside it.
KILLED_WRITE = """
import contextlib, os, signal, sys
from hjbcheck.support.files import atomic_path
with contextlib.ExitStack() as stack:
    for name in sys.argv[1:]:
        tmp = stack.enter_context(atomic_path(name))
        tmp.write_bytes(b"half a file")
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _killed_write(*paths: Path) -> list[Path]:
    """The temporaries of a write of each path killed by SIGKILL (no handler, no cleanup)."""
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITE, *map(str, paths)],
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), check=False)
    assert proc.returncode == -signal.SIGKILL
    left = [t for p in paths for t in files.temporaries(p)]
    assert len(left) == len(paths), left
    return left


def test_temporaries_match_only_the_atomic_writes_of_that_name(tmp_path):
    names = [".run.pt.abc_0123.tmp", ".run.pt.zzzzzzzz.tmp",  # run.pt's
             ".run.pt.abcdefg.tmp", ".run.pt.ABCDEFGH.tmp",  # not mkstemp's names
             ".run.pt.bak.abcdefgh.tmp", ".xrun.pt.abcdefgh.tmp", "run.pt.abcdefgh.tmp",
             ".run.pt.lock", ".run.pt.abcdefgh.tmpx", "run.pt"]
    for n in names:
        (tmp_path / n).write_text("x")
    assert [p.name for p in files.temporaries(tmp_path / "run.pt")] == names[:2]
    assert files.temporaries(tmp_path / "missing" / "run.pt") == []
    # atomic_path's own temporaries are of that pattern
    with files.atomic_path(tmp_path / "run.pt") as tmp:
        assert tmp in files.temporaries(tmp_path / "run.pt")


def test_the_next_lock_holder_removes_a_killed_writers_temporaries(tmp_path):
    guarded, other = tmp_path / "results.json", tmp_path / "other.json"
    left = _killed_write(guarded, other)
    lock = tmp_path / ".x.lock"
    with locks.exclusive_lock(lock, "busy", guards=[guarded]):
        assert files.temporaries(guarded) == []
        assert files.temporaries(other) == [left[1]]  # not guarded by this lock: kept
        # a writer under the lock keeps its temporary while a second process is refused
        with files.atomic_path(guarded) as tmp:
            second = ("import sys; from pathlib import Path; from hjbcheck.support.locks import "
                      "exclusive_lock\ntry:\n"
                      f"    with exclusive_lock(Path({str(lock)!r}), 'busy', "
                      f"guards=[Path({str(guarded)!r})]): sys.exit(0)\n"
                      "except Exception as exc: sys.exit(str(exc))")
            probe = subprocess.run(
                [sys.executable, "-c", second],
                env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                check=False)
            assert probe.returncode == 1 and probe.stderr.strip() == "busy", probe
            assert tmp.exists()
        assert files.temporaries(guarded) == []


@pytest.fixture()
def tiny_run(tmp_path):
    config = ALGORITHMS["vip"].make_config({"critic_hidden": (8,), "actor_hidden": (8,),
                                            "model_hidden": (8,), "batch_size": 8})
    run_config = RunConfig(train=TrainConfig(n_envs=4, log_every=3, checkpoint_every=3,
                                             probe_states=16), algo=config)
    task = tasks.make("oscillator", episode_steps=6)
    out = tmp_path / "run.pt"
    train(task, "vip", run_config, seed=1, steps=6, out=out, progress=False)
    return task, run_config, out


def test_a_resumed_training_removes_the_killed_checkpoints_temporaries(tiny_run):
    task, config, out = tiny_run
    csv = out.with_suffix(".csv")
    neighbour = out.with_name("run2.pt")
    _killed_write(out, csv, neighbour)
    train(task, "vip", config, seed=1, steps=9, out=out, resume=True, progress=False)
    assert files.temporaries(out) == [] and files.temporaries(csv) == []
    assert len(files.temporaries(neighbour)) == 1  # another run's: its own lock's business
    assert load_run(out).steps == 9


def test_a_study_removes_the_killed_results_temporaries(tmp_path):
    out = tmp_path / "study"
    out.mkdir()
    results = [out / f"results.{ext}" for ext in ("csv", "json", "md")]
    _killed_write(*results)
    with hstudy.study_lock(out):
        assert [t for p in results for t in files.temporaries(p)] == []
    # the lock is the study's: a second holder is refused
    with pytest.raises(UserError), hstudy.study_lock(out), hstudy.study_lock(out):
        pass


def test_a_guarded_directory_covers_every_file_in_it(tmp_path):
    audit_dir = tmp_path / "run-audit"
    inside = [audit_dir / "audit.json", audit_dir / "residual_map.png"]
    left = _killed_write(*inside, tmp_path / "run.pt")
    assert files.temporaries(audit_dir) == sorted(left[:2])
    with locks.exclusive_lock(tmp_path / ".run-audit.lock", "busy", guards=[audit_dir]):
        assert files.temporaries(audit_dir) == []
        assert files.temporaries(tmp_path / "run.pt") == [left[2]]
