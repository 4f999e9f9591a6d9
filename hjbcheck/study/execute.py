"""One run of a study: what its files say (`job_state`), its training (or resume) and audit
(`execute`, on a worker), the copy of a finished run of another study (`reuse_finished`), and
the record that the study keeps of it.

Each run is its own directory DIR/runs/<variant>/seed-<seed>/ with run.pt
(hjbcheck.training.loop) and run-audit/ (the files of `hjbcheck audit`: for a task with analytic
truth hjbcheck.audit.core.audit_critic's; for an environment task its Monte-Carlo audit with
policy-return.json beside it, hjbcheck.study.environment).

Resuming: a run whose run file has every step, the study's settings and a readable audit.json
of the study's audit settings is not run again; a run file with fewer steps is resumed from its
last checkpoint (``hjbcheck train --resume``); a run file with other settings is an error of
that run. A failed run is recorded with its error (one line) and the others go on.

Reusing (``--reuse OTHER_DIR``): a run not yet started takes, instead of training, the finished
run of another study directory whose run file has exactly its settings (the same check as
resuming: algorithm, seed, task, train and algorithm config) and its steps, copied with its
audit when that audit is of this study's audit settings (else only audited here). Studies share
arms (our VIP, its ablation, the random-dt arm); the copy is the run that training would give,
since the same seed gives the same run on the same machine.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

from hjbcheck.study.environment import POLICY_RETURN, POLICY_RETURN_SCHEMA, audit_environment_run
from hjbcheck.study.jobs import Job
from hjbcheck.study.results import read_metrics
from hjbcheck.support import config as hconfig
from hjbcheck.support import files
from hjbcheck.support.config import first_difference
from hjbcheck.support.errors import UserError
from hjbcheck.support.locks import Busy, exclusive_lock
from hjbcheck.training.config import RunConfig, TrainConfig

__all__ = ["execute", "finished_metrics", "job_state", "one_line", "reuse_finished", "run_record"]

REUSED = "reused.json"  # beside a run file copied by --reuse: {"from": the source run file}


def _run_file_mismatch(job: Job, data: dict) -> str | None:
    """What in a run file differs from the job's settings (None when it is this job's run)."""
    if data["algo"] != job.algo:
        return f"algo ({data['algo']!r} in the run file, {job.algo!r} in the study)"
    if data["seed"] != job.seed:
        return f"seed ({data['seed']} in the run file, {job.seed} in the study)"
    return first_difference(job.task_params, data["task"], "task.", "in the study") or \
        first_difference({"train": job.train, "algo": job.algo_config},
                         {k: data["config"].get(k, {}) for k in ("train", "algo")}, "",
                         "in the study")


def _audit_current(job: Job) -> bool:
    """audit.json is there, readable, and of the job's audit settings (for the Monte-Carlo
    audit, its policy-return.json too)."""
    from hjbcheck.audit.environment import MONTE_CARLO_SCHEMA

    try:
        with open(Path(job.audit_dir) / "audit.json", encoding="utf-8") as fh:
            d = json.load(fh)
        s = d["settings"]
        if job.audit.get("method") == "monte_carlo":
            with open(Path(job.audit_dir) / POLICY_RETURN, encoding="utf-8") as fh:
                r = json.load(fh)
            mine = {k: job.audit[k] for k in ("states", "dt", "repeats", "seed")}
            # an audit written before --gradient-repeats has none: redone
            return (d["schema"] == MONTE_CARLO_SCHEMA and r["schema"] == POLICY_RETURN_SCHEMA
                    and {k: s[k] for k in mine} == mine
                    and s.get("gradient_repeats") == job.audit.get("gradient_repeats")
                    and r["settings"] == {**mine, "episodes": job.audit["episodes"]})
        return (str(d["schema"]).startswith("hjbcheck.audit/")
                and s["states"] == job.audit["states"] and s["seed"] == job.audit["seed"]
                and list(s["dt_grid"]) == job.audit["dt_grid"]
                and s["slice_resolution"] == job.audit["slice_resolution"]
                and all(d["verdict"]["thresholds"].get(k) == v
                        for k, v in job.audit["thresholds"].items()))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def job_state(job: Job) -> str:
    """"new" (no run file), "resume" (fewer steps than the job's), "audit" (trained, no
    current audit) or "done". UserError when the run file is another run's."""
    from hjbcheck.training.runfile import read_run_file

    path = Path(job.run)
    if not path.exists():
        return "new"
    data = read_run_file(path)
    mismatch = _run_file_mismatch(job, data)
    if mismatch:
        raise UserError(f"{path} was trained with other settings: {mismatch}; delete it or "
                        "use another --out")
    if data["steps"] > job.steps:
        raise UserError(f"{path} has {data['steps']} steps, more than the {job.steps} asked "
                        "for; use another --out for another budget")
    if data["steps"] < job.steps:
        return "resume"
    return "done" if _audit_current(job) else "audit"


def _copy_file(src: Path, dst: Path) -> None:
    files.write_bytes(dst, src.read_bytes())


def reuse_finished(job: Job, sources: Iterable[Path], seen: dict | None = None) -> Path | None:
    """Copy into the job's place a finished run of another study directory with the job's
    settings and steps (`_run_file_mismatch`), with its audit when that is current for the job;
    the source run file, or None when no directory has one.

    `seen` caches the read run files' headers between calls. The audit (audit.json last) and
    run.csv are copied before run.pt, so a copy killed half way leaves a "new" job.
    """
    from hjbcheck.training.runfile import read_run_file

    seen = {} if seen is None else seen
    for source in sources:
        for path in sorted(Path(source).glob(f"runs/*/seed-{job.seed}/run.pt")):
            if path.resolve() == Path(job.run).resolve():
                continue
            if path not in seen:
                try:
                    data = read_run_file(path)
                    seen[path] = {k: data[k] for k in ("algo", "seed", "task", "config", "steps")}
                except UserError:
                    seen[path] = None
            data = seen[path]
            if data is None or data["steps"] != job.steps or _run_file_mismatch(job, data):
                continue
            dst = Path(job.run)
            audit_src = path.parent / Path(job.audit_dir).name
            if _audit_current(replace(job, audit_dir=str(audit_src))):
                audit_dir = Path(job.audit_dir)
                lock = audit_dir.with_name(f".{audit_dir.name}.lock")
                with exclusive_lock(lock, f"another process is writing the audit "
                                              f"{audit_dir} (it holds {lock})",
                                        guards=[audit_dir]):
                    audit_files = sorted(f for f in audit_src.iterdir() if f.is_file())
                    for f in sorted(audit_files, key=lambda f: f.name == "audit.json"):
                        _copy_file(f, audit_dir / f.name)
            if (path.parent / "run.csv").is_file():
                _copy_file(path.parent / "run.csv", dst.parent / "run.csv")
            files.write_json(dst.parent / REUSED, {"from": str(path)})
            _copy_file(path, dst)
            return path
    return None


def finished_metrics(job: Job) -> dict:
    """The metrics of a finished run, from its run file's curves and its audit.json."""
    from hjbcheck.training.runfile import read_run_file

    with open(Path(job.audit_dir) / "audit.json", encoding="utf-8") as fh:
        audit = json.load(fh)
    policy_return = None
    if job.audit.get("method") == "monte_carlo":
        with open(Path(job.audit_dir) / POLICY_RETURN, encoding="utf-8") as fh:
            policy_return = json.load(fh)
    return read_metrics(audit, read_run_file(job.run)["curves"], policy_return)


def one_line(exc: BaseException) -> str:
    """An error as the one line a record keeps: a UserError's message, else the type too."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, UserError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _reused_from(job: Job) -> str | None:
    """The run file this job's run was copied from (study --reuse), or None."""
    try:
        with open(Path(job.run).parent / REUSED, encoding="utf-8") as fh:
            source = json.load(fh)["from"]
        return source if isinstance(source, str) and Path(job.run).exists() else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_record(job: Job, status: str, state: str = "", metrics: dict | None = None,
               error: str | None = None, seconds: float | None = None,
               step: int | None = None, signame: str | None = None) -> dict:
    """A run's record (its keys: `execute`)."""
    return {"variant": job.variant, "seed": job.seed, "status": status, "state": state,
            "device": job.device,
            "error": error, "metrics": metrics or {}, "run": job.run, "audit": job.audit_dir,
            "seconds": seconds, "reused_from": _reused_from(job), "step": step,
            "signal": signame}


def _elsewhere_record(job: Job, state: str, seconds: float | None = None) -> dict:
    """The record of a run that another process is training or auditing now (it holds the run
    file's or the audit's lock): on a cluster, the job of an earlier study whose process was
    killed, which stops after its step. Interrupted, not failed: no signal, the steps its run
    file holds; a rerun resumes it."""
    from hjbcheck.training.runfile import read_run_file

    try:
        step = int(read_run_file(job.run)["steps"])
    except (UserError, OSError, ValueError, KeyError):
        step = 0
    return run_record(job, "interrupted", state, seconds=seconds, step=step)


def _train_and_audit(job: Job, state: str) -> None:
    """Train (state "new") or resume the run as `state` says, then audit it."""
    from hjbcheck import tasks
    from hjbcheck.algorithms.registry import get_algorithm
    from hjbcheck.audit.core import audit_critic
    from hjbcheck.audit.sections import RunSource
    from hjbcheck.training.loop import train
    from hjbcheck.training.runfile import load_run

    if state == "new":  # a run trained here, not the copy a marker left behind may name
        (Path(job.run).parent / REUSED).unlink(missing_ok=True)
    if state in ("new", "resume"):
        spec = get_algorithm(job.algo)
        config = RunConfig(
            train=hconfig.from_dict(TrainConfig, job.train, "train"),
            algo=spec.make_config(job.algo_config))
        task = tasks.from_params(job.task_params)
        train(task, job.algo, config, seed=job.seed, steps=job.steps, out=job.run,
              resume=state == "resume", device=job.device, progress=False)
    if job.audit.get("method") == "monte_carlo":
        audit_environment_run(job.run, job.audit_dir, job.audit, device=job.device)
        return
    run = load_run(job.run, device=job.device)
    result = audit_critic(
        run.critic, run.task, run.algo.policy, run.algo.models,
        states=job.audit["states"], seed=job.audit["seed"], thresholds=job.audit["thresholds"],
        dt_grid=job.audit["dt_grid"], slice_resolution=job.audit["slice_resolution"],
        device=job.device, source=RunSource.of(job.run, run))
    # Under a lock on the audit directory, whose next holder removes what a killed write left.
    audit_dir = Path(job.audit_dir)
    lock = audit_dir.with_name(f".{audit_dir.name}.lock")
    with exclusive_lock(lock, f"another process is writing the audit {audit_dir} (it holds "
                                  f"{lock})", guards=[audit_dir]):
        result.write(audit_dir)


def execute(job: Job) -> dict:
    """Train (or resume) and audit one run, in one torch and BLAS thread; its record.

    The record: variant, seed, status ("ok", "failed" or "interrupted"), state (what was done:
    "new", "resume", "audit", "done"), error (one line, or None), metrics (read_metrics), run,
    audit, seconds, reused_from (the run file --reuse copied, or None), and for an interrupted
    training the step saved and the signal's name (step, signal; else None). A run that another
    process holds (its run file's or audit's lock) is interrupted with no signal: running
    elsewhere (`_elsewhere_record`). Any error of the run is caught and recorded: the study
    goes on.
    """
    import torch
    from threadpoolctl import threadpool_limits

    from hjbcheck.training.loop import TrainingInterrupted

    t0 = time.perf_counter()
    threads = torch.get_num_threads()
    state = ""
    try:
        torch.set_num_threads(1)
        with threadpool_limits(limits=1):
            state = job_state(job)
            if state != "done":
                _train_and_audit(job, state)
            metrics = finished_metrics(job)
        return run_record(job, "ok", state, metrics, seconds=time.perf_counter() - t0)
    except TrainingInterrupted as stop:  # checkpointed: a rerun resumes it
        return run_record(job, "interrupted", state, seconds=time.perf_counter() - t0,
                          step=stop.step, signame=signal.Signals(stop.signum).name)
    except Busy:  # running elsewhere: a job of an earlier study whose process was killed
        return _elsewhere_record(job, state, seconds=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001  a failed run is recorded; the others go on
        return run_record(job, "failed", state, error=one_line(exc),
                          seconds=time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)

