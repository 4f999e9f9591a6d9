"""Reliability of the audit on many states and on states without ground truth.

- Memory: the audit calls critics, policies and models (and the true model) on chunks of
  hjbcheck.audit.callables.CHUNK_STATES rows, so that autograd graphs stay the size of a chunk; a
  chunk of 7 rows gives the numbers of one call on all states.
- Counts: each metric's `method` counts are of the valid states it is measured on, its
  `excluded` the states left out; audit.json files written before these keys still read.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from analytic import lqr
from hjbcheck import audit_critic, groundtruth, tasks
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.audit import callables, report, trajectories
from hjbcheck.audit.records import Skipped
from hjbcheck.audit.sections import read_audit
from hjbcheck.audit.trajectories import optimal_trajectories
from hjbcheck.tasks.oscillator import Oscillator
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

torch.set_num_threads(1)

FIXTURES = Path(__file__).parent / "fixtures"
SMALL = {"states": 48, "slice_resolution": 5, "dt_grid": (0.05, 0.2), "timings": False}


@pytest.fixture(scope="module")
def vip_run(tmp_path_factory):
    """A tiny VIP run: network critic, policy and learned models, all through autograd."""
    config = ALGORITHMS["vip"].make_config({"critic_hidden": (8,), "actor_hidden": (8,),
                                            "model_hidden": (8,), "batch_size": 8})
    run_config = RunConfig(train=TrainConfig(n_envs=4, log_every=6, checkpoint_every=6,
                                             probe_states=16), algo=config)
    task = tasks.make("oscillator", episode_steps=6)
    out = tmp_path_factory.mktemp("vip") / "run.pt"
    return train(task, "vip", run_config, seed=2, steps=12, out=out, progress=False)


def _close(a, b, rtol, where="audit"):
    """The same JSON document up to float rounding (rtol relative)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _close(a[k], b[k], rtol, f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, rtol, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=rtol, abs_tol=rtol * 1e-3), (where, a, b)
    else:
        assert a == b, (where, a, b)


def test_an_audit_in_chunks_gives_the_numbers_of_one_call(vip_run, tmp_path, monkeypatch):
    run = vip_run
    sol = lqr.solve_problem(run.task)

    def audits():
        networks = audit_critic(run.critic, run.task, run.algo.policy, run.algo.models,
                                cache_dir=tmp_path, **SMALL)
        # a numpy critic: its gradient by central differences, also in chunks
        plain = audit_critic(lambda x: sol.value(np.asarray(x)), run.task,
                             cache_dir=tmp_path, **SMALL)
        return networks, plain

    whole = audits()
    assert callables.CHUNK_STATES >= 2 * SMALL["states"]  # one call on all states above
    monkeypatch.setattr(callables, "CHUNK_STATES", 7)
    calls = []
    original = callables.in_chunks

    def counted(fn, args):
        calls.append(np.shape(args[0])[0])
        return original(fn, args)

    monkeypatch.setattr(callables, "in_chunks", counted)
    chunked = audits()
    assert max(calls) > 7  # batches larger than a chunk were split
    # float32 networks: torch's kernels round differently at other batch sizes (a few ulps);
    # the numpy critic in float64 the same to 1e-12
    for one, other, rtol in zip(whole, chunked, (1e-6, 1e-12)):
        a, b = one.to_dict(), other.to_dict()
        for d in (a, b):  # the first audit computed the ground truth, the others read it
            for k in ("cache", "uncached_cost_s"):
                d["ground_truth"].pop(k)
        _close(a, b, rtol)
        for name in ("residual_true", "gradient_error", "value_error"):
            np.testing.assert_allclose(getattr(one.maps, name), getattr(other.maps, name),
                                       rtol=rtol, atol=rtol * 1e-3)


def test_metric_counts_are_of_the_valid_states(tmp_path):
    """An unstable oscillator whose input bound cannot hold the far box states (as in
    tests/test_infeasible_bounds.py): each metric counts only the states it measures."""
    task = Oscillator(k=-4.0, u_max=1.0, initial_position=(0.0, 0.3), box=(-0.5, 0.5))
    sol = lqr.solve_problem(task)
    result = audit_critic(lambda x: sol.value(np.asarray(x)), task,
                          lambda x, dt: task.clip_action(sol.control(np.asarray(x))),
                          states=16, dt_grid=[0.1], slice_resolution=3, cache=False,
                          timings=False)
    result.write(tmp_path)
    audit = json.loads((tmp_path / "audit.json").read_text())
    coverage = audit["ground_truth"]["by_distribution"]
    box = coverage["box"]
    valid = sum(box["valid_by_method"].values())
    assert 0 < valid < box["n_states"]  # some box states have no valid ground truth
    assert sum(box["method"].values()) == box["n_states"]
    for d, c in coverage.items():
        assert sum(c["valid_by_method"].values()) == round(c["n_states"] * c["valid_fraction"])
        for k, n in c["valid_by_method"].items():
            assert 0 < n <= c["method"][k], (d, c)
    for section in ("value", "gradient", "policy"):
        for d, m in audit[section]["by_distribution"].items():
            assert m["method"] == coverage[d]["valid_by_method"], (section, d, m)
            assert m["count"] == sum(m["method"].values()), (section, d, m)
            assert m["excluded"] == coverage[d]["n_states"] - m["count"], (section, d, m)
    assert audit["value"]["excluded"] == audit["value"]["by_distribution"]["trajectory"][
        "excluded"]  # the primary distribution's copy at the section's top level
    # the written file reads back to the same document
    assert read_audit(tmp_path / "audit.json").to_json() == audit
    # report.md's ground-truth lines (on the primary distribution; here the box's, which has
    # invalid states)
    line = report._methods(read_audit(tmp_path / "audit.json").ground_truth.by_distribution["box"])
    excluded = box["n_states"] - valid
    assert line.endswith(f"; {excluded} excluded from every metric)"), line
    assert "(valid: " + ", ".join(f"{k} {n}" for k, n in box["valid_by_method"].items()) in line
    assert "per state on the trajectory distribution: " in (tmp_path / "report.md").read_text()


@pytest.mark.parametrize("name", ["audit_v1_full.json", "audit_v1_critic_only.json"])
def test_files_without_the_valid_counts_still_read(name):
    audit = read_audit(FIXTURES / name)
    coverage = audit.ground_truth.by_distribution["trajectory"]
    assert isinstance(coverage.valid_by_method, Skipped)
    assert audit.value.by_distribution["trajectory"].excluded is None
    text = report.report_markdown(audit)
    assert "per state on the trajectory distribution: " in text
    assert "excluded" not in text
    # written again: no key the file did not have
    again = audit.ground_truth.to_json()["by_distribution"]["trajectory"]
    assert "valid_by_method" not in again
    assert "excluded" not in audit.value.to_json()


def test_optimal_trajectories_in_chunks_give_the_same_states(monkeypatch):
    task = Oscillator(u_max=None)
    rng = np.random.default_rng(0)
    trajs = optimal_trajectories(task, task.sample_initial(rng, 40), 3.0)
    times = rng.uniform(0.0, 3.0, size=(40, 5))
    whole = trajs.at(times)
    monkeypatch.setattr(trajectories, "CHUNK_ROWS", 3)
    chunked = trajs.at(times)
    for one, other in zip(whole, chunked):
        np.testing.assert_allclose(one, other, rtol=1e-12, atol=1e-15)


def test_trajectory_optimisation_in_chunks_gives_the_same_ground_truth(monkeypatch):
    """Chunks of 2 states (each its own warm-start chain) against one solve of all: the same
    validity and status, the numbers to far below the audit's thresholds (IPOPT tol 1e-10)."""
    task = Oscillator()  # u_max = 1: trajectory optimisation where the bound is active
    X = task.sample_box(np.random.default_rng(3), 5)
    whole = groundtruth.compute(task, X, method="trajopt")
    monkeypatch.setattr(groundtruth, "TRAJOPT_CHUNK", 2)
    chunked = groundtruth.compute(task, X, method="trajopt")
    assert whole.valid.any()
    np.testing.assert_array_equal(whole.valid, chunked.valid)
    np.testing.assert_array_equal(whole.status, chunked.status)
    for name in ("value", "grad", "control"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), rtol=1e-6,
                                   atol=1e-8, err_msg=name)
    assert chunked.info["trajopt"]["horizon_factors"] == whole.info["trajopt"]["horizon_factors"]


def test_optimal_trajectories_by_trajectory_optimisation_in_chunks(monkeypatch):
    """The audit's trajopt trajectories solved 2 initial states at a time against all at once:
    the same kept states and the states along them to IPOPT's tolerance."""
    task = Oscillator()  # u_max = 1: the bound is active, so the trajectories are trajopt's
    X0 = task.sample_box(np.random.default_rng(5), 5)
    whole = optimal_trajectories(task, X0, 3.0)
    monkeypatch.setattr(groundtruth, "TRAJOPT_CHUNK", 2)
    solve, sizes = trajectories.trajopt.solve, []

    def counted(problem, x0, **kwargs):
        sizes.append(len(x0))
        return solve(problem, x0, **kwargs)

    monkeypatch.setattr(trajectories.trajopt, "solve", counted)
    chunked = optimal_trajectories(task, X0, 3.0)
    assert (whole.method == "trajopt").any()
    assert max(sizes) <= 2 and sum(sizes) == (whole.method == "trajopt").sum() + whole.dropped
    np.testing.assert_array_equal(whole.x0, chunked.x0)
    times = np.random.default_rng(6).uniform(0.0, 3.0, size=(len(whole.x0), 4))
    for one, other in zip(whole.at(times), chunked.at(times)):
        np.testing.assert_allclose(one, other, rtol=1e-5, atol=1e-6)
