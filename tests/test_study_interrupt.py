"""Ctrl-C and SIGTERM during `hjbcheck study`: the study stops, and a rerun resumes it.

Real `python -m hjbcheck.cli study` processes (one local worker each, in their own session)
train a study of one variant and two seeds. Once the first run has checkpointed, the test
freezes the study's process group (SIGSTOP), checks that the run is still far from its last
step (so the signal cannot land after its training ended), sends the signal to the study
process alone, to the whole group (a terminal's Ctrl-C) or to its workers alone, and lets the
group go on (SIGCONT).
Each study must then end with 130 (SIGINT) or 143 (SIGTERM), one line that names the command
that resumes it, the first run recorded as interrupted at the step its run file holds, the
second not started, no temporary or lock file left and no process of it left; the rerun of the
same command ends with the numbers of an uninterrupted study.

Beside them: a run whose run file another process holds (running elsewhere) is interrupted, not
failed; and a study on a Dask cluster given by its scheduler address, SIGKILLed, leaves no
training running there.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import run_serial, tiny_study
from test_study_reliability import _env, _gone, _numbers

from hjbcheck import cli
from hjbcheck.training.runfile import read_run_file

psutil = pytest.importorskip("psutil")

STEPS = 100
# One variant, a checkpoint every 5 (conftest.tiny_study).
STUDY = tiny_study(f"""
task = "oscillator"
steps = {STEPS}
seeds = [1, 2]
""", """\
[variants.vip]
algo = "vip"
""", every=5)
# (signal, to whom, executor) of each interrupted study: the study process alone ("study"),
# its whole process group ("group", a terminal's Ctrl-C), or its workers alone ("workers").
CASES = {"sigint": (signal.SIGINT, "study", "local"), "ctrl-c": (signal.SIGINT, "group", "local"),
         "sigterm-group": (signal.SIGTERM, "group", "local"),
         "sigint-workers": (signal.SIGINT, "workers", "local")}
SLOW_CASES = {"sigterm": (signal.SIGTERM, "study", "local"),
              "dask-sigint-workers": (signal.SIGINT, "workers", "dask"),
              "dask-ctrl-c": (signal.SIGINT, "group", "dask")}


def _argv(path: Path, out: Path, executor: str) -> list[str]:
    return [sys.executable, "-m", "hjbcheck.cli", "study", str(path), "--out", str(out),
            "--workers", "1", "--executor", executor, "--quiet"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, study_cache):
    """The uninterrupted study's results.json, run in this process."""
    d = tmp_path_factory.mktemp("reference")
    (d / "s.toml").write_text(STUDY)
    run_serial(d / "s.toml", d / "out")
    results = json.loads((d / "out" / "results.json").read_text())
    assert [r["status"] for r in results["runs"]] == ["ok", "ok"]
    return results


def _last_step(csv: Path) -> int:
    """The step of the last row of a run's curves (-1 before the first)."""
    try:
        rows = csv.read_text().splitlines()[1:]
    except FileNotFoundError:
        return -1
    return int(rows[-1].split(",")[0]) if rows else -1


# A process in uninterruptible sleep stops on its way back to user code: a worker that spawns
# a process (git, for the run file's provenance) waits so for the child's exec, and the child
# stops before it.
_FROZEN = (psutil.STATUS_STOPPED, psutil.STATUS_ZOMBIE, psutil.STATUS_DISK_SLEEP,
           psutil.STATUS_DEAD)


def _freeze(proc: subprocess.Popen) -> None:
    """SIGSTOP to the study's process group, and wait until none of its processes runs."""
    os.killpg(proc.pid, signal.SIGSTOP)
    while True:
        try:
            group = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(True)]
            if all(p.status() in _FROZEN for p in group):
                return
        except psutil.NoSuchProcess:
            pass
        time.sleep(0.01)


def _send(proc: subprocess.Popen, signum: int, to: str) -> None:
    """`signum` to the study process, its process group, or every process it started."""
    if to == "group":
        os.killpg(proc.pid, signum)
        return
    if to == "study":
        os.kill(proc.pid, signum)
        return
    for child in psutil.Process(proc.pid).children(recursive=True):
        try:
            child.send_signal(signum)
        except psutil.NoSuchProcess:  # a git of the run file's provenance, ended
            pass


def _interrupt(cases: dict, tmp_path_factory, study_cache) -> dict:
    """{case: (argv, out, exit status, stderr, the step the first run was frozen at)}: one
    study per case, started together (their imports overlap), each signalled once its first
    run has checkpointed a few steps."""
    started = {}
    for name, (signum, to, executor) in cases.items():
        d = tmp_path_factory.mktemp(name)
        (d / "s.toml").write_text(STUDY)
        argv = _argv(d / "s.toml", d / "out", executor)
        # stderr to a file: a pipe would stay open as long as any process of the study lives.
        with open(d / "stderr", "w") as err:
            proc = subprocess.Popen(argv, cwd=d, env=_env(d, study_cache), stdout=subprocess.DEVNULL,
                                    stderr=err, start_new_session=True)
        started[name] = (d, argv, proc)
    frozen: dict[str, int] = {}
    try:
        while len(frozen) < len(started):
            for name, (d, _, proc) in started.items():
                csv = d / "out/runs/vip/seed-1/run.csv"
                if name in frozen or (_last_step(csv) < 5 and proc.poll() is None):
                    continue
                assert proc.poll() is None, (d / "stderr").read_text()
                signum, to, _ = cases[name]
                _freeze(proc)
                try:
                    frozen[name] = _last_step(csv)
                    # The stop reaches the training within a few steps (SIGCONT to the study
                    # process, its poll, the worker's): far more than that are left.
                    assert frozen[name] <= STEPS // 2, f"{name}: the run was too far on"
                    _send(proc, signum, to)
                finally:
                    os.killpg(proc.pid, signal.SIGCONT)
            time.sleep(0.02)
        done = {}
        for name, (d, argv, proc) in started.items():
            code = proc.wait()
            assert _gone(proc.pid), f"{name}: a process of the interrupted study is left"
            done[name] = (argv, d / "out", code, (d / "stderr").read_text(), frozen[name])
        return done
    finally:
        for _, _, proc in started.values():  # what is left after a failure
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory, study_cache):
    return _interrupt(CASES, tmp_path_factory, study_cache)


def _check_stopped(case: tuple, signum: int, local: bool = True) -> dict:
    """The checks every interrupted study passes; its results.json.

    With `local` False (Ctrl-C to a Dask study) the record may also be ok: the training, which
    the study stops through the scheduler, may have ended (and its audit) in that time.
    """
    argv, out, code, err, frozen = case
    name = signal.Signals(signum).name
    assert code == 128 + signum, err
    # One line, no traceback: what stopped, and the command that resumes (the same one).
    assert err.count("\n") == 1 and err.startswith(f"hjbcheck study: {name}: stopped, "), err
    assert err.rstrip("\n").endswith(f"; resume with: {shlex.join(argv)}"), err
    results = json.loads((out / "results.json").read_text())
    first, second = results["runs"]
    # The second run was not started after the signal; nothing counts the first as failed.
    assert second["status"] == "pending" and not Path(second["run"]).exists(), second
    md = (out / "results.md").read_text()
    if not local and first["status"] == "ok":
        assert first["state"] == "done" and "1 ok, 0 failed, 1 not run yet" in md
        return results
    assert first["status"] == "interrupted" and first["signal"] == name, first
    assert first["error"] is None and first["metrics"] == {}
    assert read_run_file(first["run"])["steps"] == first["step"]
    assert results["per_variant"]["vip"]["value_rel_l2"]["n"] == 0
    assert "0 ok, 0 failed, 1 interrupted (a rerun resumes them), 1 not run yet" in md
    assert "| interrupted |" in md and f"{name} at step {first['step']} of {STEPS}" in md
    if local:  # the training stopped itself, at a step after the one the test froze it at
        assert frozen <= first["step"] < STEPS, (frozen, first)
        assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))
    return results


def test_sigint_to_the_study_process_stops_it_and_the_rerun_resumes(interrupted, reference,
                                                                     study_cache, monkeypatch,
                                                                     capsys):
    """SIGINT to the study process alone: it stops its worker's training (which checkpoints
    the step it is in); the same command run again resumes that run from its checkpoint and
    ends with the uninterrupted study's numbers (exit 0)."""
    argv, out, *_ = case = interrupted["sigint"]
    _check_stopped(case, signal.SIGINT)
    monkeypatch.setenv("HJBCHECK_CACHE", str(study_cache))
    monkeypatch.chdir(out.parent)
    assert cli.main(argv[3:]) == 0
    assert "2 runs, 2 ok, 0 failed" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert [r["state"] for r in results["runs"]] == ["resume", "new"]
    assert _numbers(results) == _numbers(reference)
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))


def test_ctrl_c_to_the_process_group_stops_the_study(interrupted):
    """SIGINT to every process of the study (a terminal's Ctrl-C): the worker leaves the stop
    to the study process, which ends as with SIGINT to it alone."""
    _check_stopped(interrupted["ctrl-c"], signal.SIGINT)


def test_sigint_to_the_workers_alone_stops_the_study(interrupted):
    """SIGINT to the study's workers and no other process: the training stops itself
    (checkpointed), its run is interrupted, not failed, and the study starts no other run: it
    ends as with SIGINT to the study process."""
    _check_stopped(interrupted["sigint-workers"], signal.SIGINT)


def test_sigterm_to_the_process_group_stops_the_study(interrupted, reference, monkeypatch):
    """SIGTERM to every process of the study: exit 143, the same records; the local pool's
    forkserver outlives it (else the pool takes its workers for dead). The rerun resumes."""
    case = interrupted["sigterm-group"]
    _check_stopped(case, signal.SIGTERM)
    out = case[1]
    records = run_serial(out.parent / "s.toml", out)
    assert [r["state"] for r in records] == ["resume", "new"]
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)


@pytest.mark.slow
def test_sigterm_to_the_study_process_and_ctrl_c_to_a_dask_study(tmp_path_factory, study_cache,
                                                                 reference, monkeypatch):
    """SIGTERM to the study process alone (exit 143); Ctrl-C to a study on a Dask LocalCluster
    and SIGINT to its workers alone (their trainings stop after their step, and the study
    stops the others through the scheduler): exit 130. Both reruns end with the
    uninterrupted study's numbers and leave no temporary or lock file."""
    pytest.importorskip("dask.distributed")
    done = _interrupt(SLOW_CASES, tmp_path_factory, study_cache)
    _check_stopped(done["sigterm"], signal.SIGTERM)
    _check_stopped(done["dask-ctrl-c"], signal.SIGINT, local=False)
    # A LocalCluster's workers alone: their trainings stop after their step (a worker plugin)
    # as a local worker's do; before, the workers ignored it and the study ran on.
    _check_stopped(done["dask-sigint-workers"], signal.SIGINT)
    monkeypatch.setenv("HJBCHECK_CACHE", str(study_cache))
    for case in done.values():
        out = case[1]
        run_serial(out.parent / "s.toml", out)
        assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)
        assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.lock"))


HOLD_LOCK = """
import sys
from pathlib import Path
from hjbcheck.support.locks import exclusive_lock
with exclusive_lock(Path(sys.argv[1]), "busy"):
    print("held", flush=True)
    sys.stdin.read()
"""


def test_a_run_whose_file_another_process_holds_is_not_failed(tmp_path, study_cache, reference,
                                                              capsys):
    """Seed 2's run file locked by another process (a training of a killed study's job still
    running on a cluster, say): the study records that run interrupted with no signal at the
    steps its run file holds, not failed; it trains the other to the reference's numbers and
    exits 1 saying how many ran elsewhere. Once the lock is free a rerun trains it."""
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    lock = out / "runs" / "vip" / "seed-2" / ".run.pt.lock"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(lock)], env=_env(
        tmp_path, study_cache), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        code = cli.main(["study", str(path), "--out", str(out), "--workers", "1", "--quiet"])
    finally:
        holder.stdin.close()
        holder.wait()
    assert code == 1
    assert ("2 runs, 1 ok, 0 failed, 1 running elsewhere (run the study again once they "
            "stop, to resume them)") in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    first, second = results["runs"]
    assert first["status"] == "ok", first
    assert second["status"] == "interrupted" and second["signal"] is None, second
    assert second["error"] is None and second["step"] == 0 and second["metrics"] == {}
    assert "running elsewhere (another process holds its run file) at step 0 of 100" in (
        out / "results.md").read_text()
    assert _numbers(results)[("vip", 1)] == _numbers(reference)[("vip", 1)]
    assert cli.main(["study", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert _numbers(json.loads((out / "results.json").read_text())) == _numbers(reference)


@pytest.mark.slow
def test_a_killed_study_on_a_scheduler_leaves_no_training_running(tmp_path, study_cache,
                                                                  reference, monkeypatch,
                                                                  capsys):
    """`--executor dask --scheduler ADDRESS`: the study process SIGKILLed while both runs
    train on the cluster's two workers. The scheduler drops the dead client's jobs and each
    training stops after its step (checkpointed) instead of running on to its end; the rerun
    resumes them to the uninterrupted study's numbers."""
    distributed = pytest.importorskip("dask.distributed")
    path = tmp_path / "s.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    runs = [out / "runs" / "vip" / f"seed-{seed}" for seed in (1, 2)]
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0", env=env) as cluster:
        argv = [sys.executable, "-m", "hjbcheck.cli", "study", str(path), "--out", str(out),
                "--executor", "dask", "--scheduler", cluster.scheduler_address, "--quiet"]
        with open(tmp_path / "stderr", "w") as err:
            proc = subprocess.Popen(argv, cwd=tmp_path, env=_env(tmp_path, study_cache),
                                    stdout=subprocess.DEVNULL, stderr=err,
                                    start_new_session=True)
        try:
            while (min(_last_step(r / "run.csv") for r in runs) < 5
                   and proc.poll() is None):
                time.sleep(0.02)
            assert proc.poll() is None, (tmp_path / "stderr").read_text()
            proc.kill()
            proc.wait()
            # The trainings end within a step or so: their run files' locks go (a hang guard).
            end = time.monotonic() + 60
            while any((r / ".run.pt.lock").exists() for r in runs) and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(1.0)  # and nothing takes them again
            steps = [read_run_file(r / "run.pt")["steps"] for r in runs]
            assert not any((r / ".run.pt.lock").exists() for r in runs), steps
            assert max(steps) <= STEPS // 2, f"the trainings ran on: {steps}"
            monkeypatch.chdir(tmp_path)
            assert cli.main(argv[3:]) == 0
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    assert "2 runs, 2 ok, 0 failed" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert [r["state"] for r in results["runs"]] == ["resume", "resume"]
    assert _numbers(results) == _numbers(reference)
