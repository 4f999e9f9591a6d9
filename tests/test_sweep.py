"""hjbcheck.executors: local processes and Dask give the same study, run for run."""

from __future__ import annotations

import json
import math
import os

import pytest
from test_study import TINY, _numbers

from hjbcheck import cli, executors
from hjbcheck.support.errors import UserError


def _outcomes(executor, fn, items):
    try:
        return {item: outcome for item, outcome in executor.map_unordered(fn, items)}
    finally:
        executor.close()


def test_local_processes_run_every_job_in_one_thread(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    got = _outcomes(executors.LocalExecutor(workers=2), os.getenv,
                    ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "HJBCHECK_NO_SUCH_VARIABLE"])
    assert got == {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                   "HJBCHECK_NO_SUCH_VARIABLE": None}
    # An exception comes back as the job's outcome; the other jobs still finish.
    got = _outcomes(executors.LocalExecutor(workers=2), math.sqrt, [4.0, -1.0, 9.0])
    assert got[4.0] == 2.0 and got[9.0] == 3.0 and isinstance(got[-1.0], ValueError)


def test_executor_options_are_checked():
    with pytest.raises(UserError, match="--scheduler needs --executor dask"):
        executors.make_executor("local", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(UserError, match="--workers must be a positive integer"):
        executors.make_executor("local", workers=0)
    with pytest.raises(UserError, match="unknown executor"):
        executors.make_executor("ray")


@pytest.mark.dist
def test_dask_gives_the_local_executors_results_run_for_run(tmp_path, monkeypatch, capsys):
    distributed = pytest.importorskip("dask.distributed")
    # Before any worker starts: the workers inherit the ground-truth cache.
    monkeypatch.setenv("HJBCHECK_CACHE", str(tmp_path / "cache"))
    study = tmp_path / "tiny.toml"
    study.write_text(TINY)
    assert cli.main(["study", str(study), "--out", str(tmp_path / "local"), "--workers", "2",
                     "--quiet"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cli.main(["study", str(study), "--out", str(tmp_path / "dask"), "--executor",
                         "dask", "--scheduler", cluster.scheduler_address, "--quiet"]) == 0
        with pytest.raises(UserError, match="leave --workers out"):
            executors.make_executor("dask", workers=2, scheduler=cluster.scheduler_address)
    capsys.readouterr()
    local = json.loads((tmp_path / "local" / "results.json").read_text())["runs"]
    dask = json.loads((tmp_path / "dask" / "results.json").read_text())["runs"]
    assert len(local) == 4 and all(r["status"] == "ok" for r in local + dask), (local, dask)
    assert _numbers(dask) == _numbers(local)
    assert all((tmp_path / "dask" / "runs" / r["variant"] / f"seed-{r['seed']}" / "run.pt")
               .is_file() for r in dask)


@pytest.mark.dist
def test_dask_local_cluster_of_the_executor():
    pytest.importorskip("dask.distributed")
    got = _outcomes(executors.make_executor("dask", workers=1), math.sqrt, [4.0, -1.0])
    assert got[4.0] == 2.0 and isinstance(got[-1.0], ValueError)
    got = _outcomes(executors.make_executor("dask", workers=1), os.getenv, ["OMP_NUM_THREADS"])
    assert got == {"OMP_NUM_THREADS": "1"}
