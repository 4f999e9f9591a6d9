"""`hjbcheck study --executor dask` under faults, and a study killed again and again.

The same tiny study as tests/test_study_reliability.py, whose uninterrupted run in this process
is the reference:

- the study process (the Dask client, with its LocalCluster's nannies and workers) SIGKILLed
  mid-study: every process of it ends, results.json is readable at every moment, and a rerun
  ends with the reference's numbers;
- one Dask worker SIGKILLed while it trains a run: the nanny starts another, the scheduler gives
  it the job again, the job resumes the run from its checkpoint, and the study ends by itself
  with the reference's numbers;
- two Dask studies on one directory: the second refuses in one line (exit 2) before it starts a
  cluster;
- (slow) one study killed at random points several times, on either executor, and rerun after
  each kill: no file it wrote is ever unreadable, and the last rerun ends with the reference's
  numbers.

Every study runs in its own session (process group): a test kills only the processes it
started.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import run_serial
from test_study_reliability import (  # the study, its reference and the helpers
    STUDY,
    _argv,
    _env,
    _gone,
    _numbers,
    _Reader,
    reference,
)

from hjbcheck.training.runfile import read_run_file

__all__ = ["reference"]  # a fixture, imported for this module's tests

pytest.importorskip("dask.distributed")
psutil = pytest.importorskip("psutil")


def _dask(path: Path, out: Path) -> list[str]:
    return [*_argv(path, out), "--executor", "dask"]


def _start(argv: list[str], tmp_path: Path, cache: Path, name: str) -> subprocess.Popen:
    # stderr to a file: a pipe would stay open as long as any process of the study lives.
    with open(tmp_path / name, "w") as err:
        return subprocess.Popen(argv, cwd=tmp_path, env=_env(tmp_path, cache),
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)


def _kill_group(proc: subprocess.Popen) -> None:
    """What is left of a study's process group (its own session) after a failure."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _trainer(proc: subprocess.Popen, patience: float = 120.0):
    """A process of the study's tree that holds a run file's lock (a worker training), or None
    if the study ends first (a hang guard, not a speed limit)."""
    end = time.monotonic() + patience
    while time.monotonic() < end and proc.poll() is None:
        try:
            tree = psutil.Process(proc.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            return None
        for child in tree:
            try:
                if any(f.path.endswith(".run.pt.lock") for f in child.open_files()):
                    return child
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
        time.sleep(0.02)
    return None


def _every_file_reads(out: Path) -> None:
    """results.json, every run file and every audit.json of the study directory read."""
    json.loads((out / "results.json").read_text())
    for run in out.rglob("run.pt"):
        read_run_file(run)
    for audit in out.rglob("audit.json"):
        json.loads(audit.read_text())


def _rerun(path: Path, out: Path, cache: Path, monkeypatch) -> list[dict]:
    monkeypatch.setenv("HJBCHECK_CACHE", str(cache))
    return run_serial(path, out)


@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in (1, 2))])
def test_a_killed_dask_study_reruns_to_the_same_results(tmp_path, study_cache, reference,
                                                        monkeypatch, seed):
    rng = random.Random(seed)
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    reader = _Reader(out / "results.json")
    reader.start()
    proc = _start(_dask(path, out), tmp_path, study_cache, "stderr")
    try:
        target = rng.randint(1, 2)
        while reader.ok < target and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.send_signal(signal.SIGKILL)
        assert proc.wait() == -signal.SIGKILL, (tmp_path / "stderr").read_text()
        # the LocalCluster's nannies and workers end with their client
        assert _gone(proc.pid), "a process of the killed Dask study is still running"
        _every_file_reads(out)
        killed = json.loads((out / "results.json").read_text())
        assert 1 <= sum(r["status"] == "ok" for r in killed["runs"]) < 4, killed["runs"]
        records = _rerun(path, out, study_cache, monkeypatch)
    finally:
        reader.stop.set()
        reader.join()
        _kill_group(proc)
    assert reader.failures == [] and reader.reads > 0
    assert {r["state"] for r in records} >= {"done"}, records
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))


@pytest.mark.slow
def test_a_killed_dask_worker_is_replaced_and_its_run_resumed(tmp_path, study_cache, reference):
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    proc = _start(_dask(path, out), tmp_path, study_cache, "stderr")
    try:
        worker = _trainer(proc)
        assert worker is not None, (tmp_path / "stderr").read_text()
        time.sleep(0.3)  # into the training (or its audit)
        worker.send_signal(signal.SIGKILL)
        code = proc.wait(timeout=600)  # a hang guard, not a speed limit
    finally:
        _kill_group(proc)
    assert code == 0, (tmp_path / "stderr").read_text()
    assert _gone(proc.pid)
    results = json.loads((out / "results.json").read_text())
    assert _numbers(results) == _numbers(reference)
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))


@pytest.mark.slow
def test_two_dask_studies_into_one_directory(tmp_path, study_cache, reference):
    """The second refuses (exit 2, one line) while the first runs; the first's results are
    the reference's."""
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    first = _start(_dask(path, out), tmp_path, study_cache, "first")
    try:
        while not (out / ".study.lock").exists() and first.poll() is None:
            time.sleep(0.01)
        second = subprocess.run(_dask(path, out), cwd=tmp_path, env=_env(tmp_path, study_cache),
                                capture_output=True, text=True, check=False)
        code = first.wait(timeout=600)  # a hang guard, not a speed limit
    finally:
        _kill_group(first)
    assert second.returncode == 2, second
    assert second.stderr.count("\n") == 1, second.stderr
    assert "another hjbcheck study is running in" in second.stderr, second.stderr
    assert code == 0, (tmp_path / "first").read_text()
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_a_study_killed_again_and_again_ends_with_the_same_results(tmp_path, study_cache,
                                                                   reference, seed):
    """Four SIGKILLs at drawn points (a drawn delay after a start, so in a training, an audit or
    a results write), each followed by a rerun on a drawn executor; after every kill every file
    reads, and the results file reads at every moment."""
    rng = random.Random(100 + seed)
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    reader = _Reader(out / "results.json")
    reader.start()
    kills = 0
    try:
        for attempt in range(6):
            argv = _dask(path, out) if rng.random() < 0.5 else _argv(path, out)
            proc = _start(argv, tmp_path, study_cache, f"stderr{attempt}")
            if kills < 4:
                time.sleep(rng.uniform(1.0, 12.0))
                if proc.poll() is None:
                    proc.send_signal(signal.SIGKILL)
                    kills += 1
            code = proc.wait(timeout=600)  # a hang guard, not a speed limit
            assert _gone(proc.pid), f"a process of study {attempt} is still running"
            _kill_group(proc)
            if (out / "results.json").exists():
                _every_file_reads(out)
            if code == 0:
                break
            assert code == -signal.SIGKILL, (tmp_path / f"stderr{attempt}").read_text()
    finally:
        reader.stop.set()
        reader.join()
    assert code == 0 and kills >= 1, (code, kills)
    assert reader.failures == []
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))
