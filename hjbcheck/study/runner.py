"""The study runner: the jobs not yet finished go to an executor, each outcome is recorded and
the results files rewritten, under the study directory's lock; signals stop the study.

The runs go to an executor (hjbcheck.executors: local processes or Dask); each returns its
record, and only this process writes DIR/results.csv, results.json and results.md (after every
finished run, atomically). A second study into a DIR while one runs there refuses (the first
holds DIR/.study.lock).

Interrupting: Ctrl-C (SIGINT, to the whole process group in a terminal), or SIGINT or SIGTERM to
the study process alone, stops the study: no run starts after it, the trainings in progress
finish their step, checkpoint it and end (on local workers; on Dask the runs in progress are
cut, see hjbcheck.executors), and the runs stopped part way are recorded as "interrupted" with the
steps their run file holds (a run not begun stays "pending"). The results files are written
once more, one line says what stopped and the command that resumes (the same command), and the
exit status is 130 (SIGINT) or 143 (SIGTERM). An interrupted run is no failure: the aggregate
leaves it out as it does a pending one, and running the study again resumes it from its
checkpoint, to the numbers of an uninterrupted study. A second signal stops the study at once
(the runs in progress keep their last checkpoint). A training that a signal to its worker alone
interrupts (a local worker, or a Dask LocalCluster's) stops the study likewise.

A killed study (SIGKILL, no handler runs): its local workers and its own LocalCluster end with
it; on a cluster given by --scheduler the scheduler drops the dead client's jobs, and the
trainings in progress stop after their step as on a signal (hjbcheck.executors), their run
files at that checkpoint. Running elsewhere: a rerun started while such a job still holds a run
file's lock (or a user's own `hjbcheck train` into it) records that run "interrupted" with no
signal and the steps its run file holds, never "failed": another process is doing it, and a
rerun once it stops resumes it. The study goes on with the other runs (nothing else waits on
that one), and the command exits 1, saying how many ran elsewhere.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterable
from pathlib import Path

from hjbcheck.study.execute import (
    execute,
    finished_metrics,
    job_state,
    one_line,
    reuse_finished,
    run_record,
)
from hjbcheck.study.jobs import Job
from hjbcheck.study.results import results_header, write_results
from hjbcheck.study.spec import Study
from hjbcheck.support.errors import UserError
from hjbcheck.support.locks import exclusive_lock
from hjbcheck.support.progress import duration
from hjbcheck.support.signals import SignalScope

__all__ = ["RunProgress", "StudyInterrupted", "run_jobs", "run_study", "study_lock"]


class RunProgress:
    """One line on stderr per finished run: runs done of all, skipped, failed, elapsed, ETA;
    and one per interrupted run (not counted as done)."""

    def __init__(self, total: int, skipped: int, enabled: bool):
        self.total, self.done, self.skipped, self.failed = total, skipped, skipped, 0
        self.enabled = enabled
        self.t0 = time.monotonic()
        self.ran = 0

    def update(self, record: dict) -> None:
        if record["status"] == "interrupted":
            if self.enabled:
                why = record["signal"] or "running elsewhere"
                sys.stderr.write(f"study: {record['variant']} seed {record['seed']} "
                                 f"interrupted ({why}) at step {record['step']}\n")
                sys.stderr.flush()
            return
        self.done += 1
        self.ran += 1
        self.failed += record["status"] == "failed"
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = duration(elapsed / self.ran * left) if left else "0m00s"
        what = "ok" if record["status"] == "ok" else f"FAILED: {record['error']}"
        sys.stderr.write(f"study: {self.done}/{self.total} runs ({self.skipped} skipped, "
                         f"{self.failed} failed), {duration(elapsed)} elapsed, ETA {eta}  "
                         f"[{record['variant']} seed {record['seed']}: {what}]\n")
        sys.stderr.flush()




def run_study(study: Study, out, executor, jobs: list[Job], budget: str = "laptop",
              progress: bool = True) -> list[dict]:
    """Run the jobs that are not finished on `executor` and write the results after each.

    Returns the records in job order. Raises StudyInterrupted (its records written) when SIGINT
    or SIGTERM stopped the study, or stopped a training on its worker (the module docstring).
    """
    out = Path(out)
    with study_lock(out):
        return run_jobs(study, out, executor, jobs, budget, progress)


def study_lock(out: Path):
    """An advisory lock on the study directory (DIR/.study.lock) while running, so that a second
    study into it refuses instead of training the same runs and overwriting the results files
    with its own view of them."""
    lock = out / ".study.lock"
    return exclusive_lock(lock, f"another hjbcheck study is running in {out} (it holds "
                                    f"{lock}); wait for it to end or choose another --out",
                              guards=[out])  # the results files, which only it writes


def run_jobs(study: Study, out: Path, executor, jobs: list[Job], budget: str,
               progress: bool, reuse: Iterable[Path] = ()) -> list[dict]:
    header = results_header(study, jobs, budget)
    records: dict[int, dict] = {}
    todo = []
    seen: dict = {}
    reused = 0
    for i, job in enumerate(jobs):
        try:
            state = job_state(job)
            copied = state == "new" and reuse and reuse_finished(job, reuse, seen) is not None
            if copied:
                reused += 1
                state = job_state(job)
            if state == "done":
                records[i] = run_record(job, "ok", "reused" if copied else "done",
                                     finished_metrics(job))
                continue
        except UserError as exc:
            records[i] = run_record(job, "failed", error=str(exc))
            continue
        except (OSError, ValueError, KeyError) as exc:
            records[i] = run_record(job, "failed", error=one_line(exc))
            continue
        todo.append(i)

    def ordered() -> list[dict]:
        return [records.get(i) or run_record(job, "pending") for i, job in enumerate(jobs)]

    write_results(out, header, ordered())
    if progress and reused:
        sys.stderr.write(f"study: {reused} runs copied from --reuse directories (the same "
                         "settings, seed and steps)\n")
    bar = RunProgress(len(jobs), len(jobs) - len(todo), progress)
    if progress and len(todo) < len(jobs):
        sys.stderr.write(f"study: {len(jobs) - len(todo)} of {len(jobs)} runs finished or "
                         "refused before this start; running the other "
                         f"{len(todo)} on {min(executor.workers, len(todo))} workers\n")
    index = {id(jobs[i]): i for i in todo}
    with _StopStudy(executor) as stop:
        for job, outcome in executor.map_unordered(execute, [jobs[i] for i in todo]):
            i = index[id(job)]
            if isinstance(outcome, BaseException):  # the engine lost the job (a dead worker)
                outcome = (_stopped_record(job, stop.name) if stop.signum is not None
                           else run_record(job, "failed", error=one_line(outcome)))
            if outcome["status"] == "interrupted" and outcome["signal"] is not None:
                if stop.signum is None:  # a signal to its worker alone
                    stop.stop(signal.Signals[outcome["signal"]])
                else:  # the study's (its worker may have had the forwarded SIGINT last)
                    outcome = {**outcome, "signal": stop.name}
            records[i] = outcome
            bar.update(outcome)
            write_results(out, header, ordered())
        if stop.signum is None:
            return ordered()
        for i in todo:
            if i not in records:  # not begun, or cut (Dask)
                records[i] = _stopped_record(jobs[i], stop.name)
        write_results(out, header, ordered())
    raise StudyInterrupted(stop.signum, ordered())




class StudyInterrupted(Exception):
    """SIGINT or SIGTERM stopped the study (the module docstring); the results are written.

    Attributes
    ----------
    signum : int
    records : list of dict
        Every run's record, in job order.
    """

    def __init__(self, signum: int, records: list[dict]):
        self.signum, self.records = signum, records
        super().__init__(f"{signal.Signals(signum).name}: study stopped")


class _StopStudy(SignalScope):
    """Within the block (in the main thread), the first SIGINT or SIGTERM stops the study: it
    sets `signum` and interrupts the executor (which starts no more jobs and asks the running
    ones to stop), and the loop records what ends. A second one ends the process at once."""

    def __init__(self, executor) -> None:
        super().__init__()
        self._executor = executor

    def stop(self, signum: int) -> None:
        self.signum = signum
        self._executor.interrupt()

    def _handle(self, signum: int, frame) -> None:
        if self.signum is None:
            self.stop(signum)
            return
        sys.stderr.write(f"hjbcheck study: {signal.Signals(signum).name} again: stopped at "
                         "once; the runs in progress resume from their last checkpoint when "
                         "the same command is run again\n")
        sys.stderr.flush()
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)


def _stopped_record(job: Job, signame: str | None) -> dict:
    """The record of a job that a stop left unfinished, from its files: ok when it finished
    after all, interrupted (the steps of its run file) when it began, else pending."""
    from hjbcheck.training.runfile import read_run_file

    try:
        state = job_state(job)
        if state == "done":
            return run_record(job, "ok", "done", finished_metrics(job))
        if state == "new":
            return run_record(job, "pending")
        return run_record(job, "interrupted", state, step=int(read_run_file(job.run)["steps"]),
                       signame=signame)
    except UserError as exc:
        return run_record(job, "failed", error=str(exc))
    except (OSError, ValueError, KeyError) as exc:
        return run_record(job, "failed", error=one_line(exc))
