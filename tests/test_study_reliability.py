"""`hjbcheck study` under faults: killed with SIGKILL mid-study, a variant that diverges, and two
studies into one directory at once.

A tiny study (2 variants x 2 seeds, 20 steps, tiny networks, an audit of 64 states) is run once
in this process as the reference; the faulted studies must end with the same audited numbers.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import run_serial, tiny_study

from hjbcheck import cli

ROOT = Path(__file__).resolve().parents[1]

# Two variants, 20 steps, a checkpoint every 5 (conftest.tiny_study).
STUDY = tiny_study("""
task = "oscillator"
steps = 20
seeds = [1, 2]
""", """\
[variants.vip]
algo = "vip"
[variants.relu]
algo = "vip"
set = { algo = { activation = "relu" } }
""", every=5)


def _numbers(results: dict) -> dict:
    """(variant, seed) -> status and audited numbers of results.json (no timings)."""
    return {(r["variant"], r["seed"]): (r["status"], {k: v for k, v in r["metrics"].items()
                                                      if k != "train_time_s"})
            for r in results["runs"]}


def _env(tmp: Path, cache: Path) -> dict:
    return {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(tmp),
            "HJBCHECK_CACHE": str(cache), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _argv(path: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "hjbcheck.cli", "study", str(path), "--out", str(out),
            "--workers", "1", "--quiet"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, study_cache):
    """The uninterrupted study's results.json, run in this process."""
    d = tmp_path_factory.mktemp("reference")
    (d / "s.toml").write_text(STUDY)
    run_serial(d / "s.toml", d / "out")
    results = json.loads((d / "out" / "results.json").read_text())
    assert [r["status"] for r in results["runs"]] == ["ok"] * 4
    return results


class _Reader(threading.Thread):
    """Reads results.json over and over; counts the finished runs seen, records failures."""

    def __init__(self, path: Path):
        super().__init__(daemon=True)
        self.path, self.reads, self.ok, self.failures = path, 0, 0, []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                text = self.path.read_text()
            except FileNotFoundError:
                time.sleep(0.005)
                continue
            try:
                data = json.loads(text)
                self.ok = max(self.ok, sum(r["status"] == "ok" for r in data["runs"]))
                self.reads += 1
            except (ValueError, KeyError, TypeError) as exc:
                self.failures.append(repr(exc))
            time.sleep(0.005)


def _gone(pgid: int, patience: float = 60.0) -> bool:
    """Whether every process of the group has ended (a hang guard, not a speed limit)."""
    end = time.monotonic() + patience
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


# Seed 0 in the default suite; three more kill points in the slow one.
@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3))])
def test_a_killed_study_reruns_to_the_same_results(tmp_path, study_cache, reference, monkeypatch, seed):
    """SIGKILL to the study process (no handler runs) after a drawn number of finished runs
    plus a drawn delay (so often inside a training or an audit): its worker ends too, the
    results file is readable at every moment, and a rerun ends with the reference's numbers."""
    rng = random.Random(seed)
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    reader = _Reader(out / "results.json")
    reader.start()
    # stderr to a file: a pipe would stay open as long as any process of the study lives.
    with open(tmp_path / "stderr", "w") as err:
        proc = subprocess.Popen(_argv(path, out), cwd=tmp_path, env=_env(tmp_path, study_cache),
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        target = rng.randint(1, 2)
        while reader.ok < target and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.send_signal(signal.SIGKILL)
        assert proc.wait() == -signal.SIGKILL, (tmp_path / "stderr").read_text()
        # The worker (and the forkserver it holds open) exit with the study, not later.
        assert _gone(proc.pid), "a worker of the killed study is still running"
        killed = json.loads((out / "results.json").read_text())
        assert 1 <= sum(r["status"] == "ok" for r in killed["runs"]) < 4, killed["runs"]

        monkeypatch.setenv("HJBCHECK_CACHE", str(study_cache))
        records = run_serial(path, out)
    finally:
        reader.stop.set()
        reader.join()
        try:  # what is left of the group after a failure
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert reader.failures == [] and reader.reads > 0
    assert {r["state"] for r in records} >= {"done"}, records
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)


def test_a_diverged_variant_is_recorded_and_the_others_go_on(tmp_path, study_cache, reference,
                                                             monkeypatch, capsys):
    """A variant whose critic learning rate blows up (TrainingDiverged in hjbcheck.training.loop) is a
    failed run with the one-line divergence message in results.json and results.md; the other
    variant's run ends with the reference's numbers; the study exits 1."""
    path = tmp_path / "s.toml"
    path.write_text(STUDY.split("[variants.relu]")[0]
                    + '[variants.hot]\nalgo = "vip"\nset = { "algo.lr_critic" = 1e30 }\n')
    out = tmp_path / "out"
    monkeypatch.setenv("HJBCHECK_CACHE", str(study_cache))
    code = cli.main(["study", str(path), "--out", str(out), "--seeds", "1", "--workers", "1",
                     "--quiet"])
    assert code == 1 and "2 runs, 1 ok, 1 failed" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    hot = results["runs"][1]
    assert hot["variant"] == "hot" and hot["status"] == "failed", hot
    assert hot["error"].startswith("TrainingDiverged: training diverged at step "), hot["error"]
    assert "lower the learning rates" in hot["error"] and "\n" not in hot["error"]
    assert hot["error"].replace("|", "\\|") in (out / "results.md").read_text()
    assert results["per_variant"]["hot"]["value_rel_l2"]["n"] == 0
    assert results["paired"]["hot"]["value_rel_l2"]["n"] == 0
    assert _numbers(results)[("vip", 1)] == _numbers(reference)[("vip", 1)]


def test_two_studies_into_one_directory(tmp_path, study_cache, reference):
    """Two `hjbcheck study` at once on one --out: one runs the study, the other refuses in one
    line (exit 2) before writing anything; the results are the reference's, no run lost."""
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    procs = [subprocess.Popen(_argv(path, out), cwd=tmp_path, env=_env(tmp_path, study_cache),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    done = [(p.wait(), p.stderr.read()) for p in procs]
    assert sorted(code for code, _ in done) == [0, 2], done
    err = next(e for code, e in done if code == 2)
    assert err.count("\n") == 1 and "another hjbcheck study is running in" in err, err
    results = json.loads((out / "results.json").read_text())
    assert _numbers(results) == _numbers(reference)
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))
