"""paper_figs/: every script turns tiny runs into a non-empty PNG (and a PDF); bad input and runs
of another method than the option names exit with status 2."""

import copy
import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from analytic import lqr
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.figures import run as run_figures
from hjbcheck.tasks import Simulator, make
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

FIGS = Path(__file__).resolve().parents[1] / "paper_figs"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scripts():
    sys.path.insert(0, str(FIGS))
    try:
        yield {name: importlib.import_module(name) for name in
               ("_common", "fig_value_contours", "fig_gradient_surface", "fig_dt_sensitivity")}
    finally:
        sys.path.remove(str(FIGS))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Runs of a few environment steps of each algorithm on the paper's oscillator."""
    root = tmp_path_factory.mktemp("runs")
    task = make("oscillator")
    paths = {}
    for algo in ("vip", "vip-novgi", "maddpg"):
        paths[algo] = root / f"{algo}.pt"
        train(task, algo, tiny_config(algo), seed=0, steps=3, out=paths[algo], progress=False)
    return paths


def tiny_config(algo):
    """The defaults with a small LQR probe (the probe's matrix exponentials dominate tiny runs)."""
    return RunConfig(train=TrainConfig(probe_states=4), algo=get_algorithm(algo).make_config())


def assert_png(path):
    data = Path(path).read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 1000
    assert Path(path).with_suffix(".pdf").read_bytes().startswith(b"%PDF")


def test_value_contours(scripts, runs, tmp_path, capsys):
    out = tmp_path / "figs" / "contours.png"
    argv = ["--vip", str(runs["vip"]), "--novgi", str(runs["vip-novgi"]), "--out", str(out),
            "--resolution", "9"]
    assert scripts["_common"].run_main(scripts["fig_value_contours"].main, argv) == 0
    assert_png(out)
    printed = capsys.readouterr().out
    assert "VIP w/ VGI: V rel. L2 error" in printed and "valid slice states" in printed


def test_value_contours_with_trajectory_optimisation_where_the_bound_is_active(scripts, runs,
                                                                               tmp_path, capsys):
    out = tmp_path / "contours.png"
    argv = ["--vip", str(runs["vip"]), "--novgi", str(runs["vip-novgi"]), "--out", str(out),
            "--resolution", "5", "--ground-truth", "auto"]
    assert scripts["_common"].run_main(scripts["fig_value_contours"].main, argv) == 0
    assert_png(out)
    assert "over 25 valid slice states" in capsys.readouterr().out  # LQR alone: fewer


def test_slice_is_the_d1_d2_frame_and_lqr_is_blank_where_the_bound_is_active():
    task = make("oscillator")
    axes, X = run_figures.slice_states(task, task.position_dims[:2], 5)
    assert task.position_dims[:2] == (0, 2)
    np.testing.assert_array_equal(X[:, [1, 3]], 0.0)
    np.testing.assert_array_equal(X[1 * 5 + 3, [0, 2]], [axes[0][1], axes[1][3]])
    value, grad, _, valid = run_figures.truth_at(task, X, "lqr")
    assert 0 < valid.mean() < 1  # u_max = 10 is active on part of [-1, 1]^2
    assert np.all(np.isnan(value[~valid])) and np.all(np.isfinite(grad[valid]))
    sol = lqr.solve_problem(task)
    np.testing.assert_allclose(value[valid], sol.value(X[valid]), rtol=1e-12)


def test_gradient_surface(scripts, runs, tmp_path, capsys):
    out = tmp_path / "surface.png"
    argv = ["--vip", str(runs["vip"]), "--novgi", str(runs["vip-novgi"]), "--out", str(out),
            "--steps", "6"]
    assert scripts["_common"].run_main(scripts["fig_gradient_surface"].main, argv) == 0
    assert_png(out)
    assert "max |grad V - grad V*|" in capsys.readouterr().out


def test_optimal_trajectory_follows_the_lqr_closed_loop():
    task = make("oscillator")
    X, grad = run_figures.optimal_trajectory(task, seed=3, steps=5, ground_truth="lqr")
    assert X.shape == grad.shape == (5, 4)
    np.testing.assert_allclose(grad, lqr.solve_problem(task).grad(X), rtol=1e-12)
    assert np.all((X[0, 0::2] >= 0.9) & (X[0, 0::2] <= 1.1)) and np.all(X[0, 1::2] == 0)
    # Each step holds u = -K x_k over the dt the seeded simulator draws: x_{k+1} = Phi x_k + Gamma u.
    sim = Simulator(task, seed=3)
    sim.reset(1)
    K = lqr.solve_problem(task).K
    F = np.zeros((6, 6))
    F[:4, :4], F[:4, 4:] = task.A, task.B
    for k in range(4):
        E = scipy.linalg.expm(F * sim.draw_dt(1)[0])
        np.testing.assert_allclose(X[k + 1], E[:4, :4] @ X[k] - E[:4, 4:] @ K @ X[k], rtol=1e-10)


def test_dt_sensitivity_from_runs(scripts, runs, tmp_path, capsys):
    out = tmp_path / "dt.png"
    argv = ["--vip", str(runs["vip"]), "--maddpg", str(runs["maddpg"]), "--out", str(out),
            "--dt", "0.05", "0.2", "--states", "4"]
    assert scripts["_common"].run_main(scripts["fig_dt_sensitivity"].main, argv) == 0
    assert_png(out)
    printed = capsys.readouterr().out
    assert "VIP: mean return dt 0.05:" in printed and "MADDPG: mean return" in printed
    # the LQR law under the same hold: near the optimum at a small dt, lower at a large one
    loaded = scripts["_common"].load_runs({"VIP": runs["vip"]})
    sweep = run_figures.dt_sweep_from_runs(loaded, [0.01, 0.3], 4, 0)
    (law,) = sweep.reference.values()
    assert abs(law[0] - sweep.optimal) < 0.005 * abs(sweep.optimal)
    assert law[1] < law[0]


def test_dt_sensitivity_from_audit_json(scripts, tmp_path):
    # audit.json as main wrote it (schema /1), with the audited policy's returns replaced
    fixture = json.loads((Path(__file__).parent / "fixtures" / "audit_v1_full.json").read_text())

    def audit(returns):
        d = copy.deepcopy(fixture)
        d["dt_sweep"].update(dt_grid=[0.05, 0.2], mean_optimal_return=-0.07, mean_return=returns)
        curve = d["dt_sweep"]["policies"]["audited"]
        curve["mean_return"], curve["random_dt"]["mean_return"] = returns, returns[0]
        return json.dumps(d)

    (tmp_path / "vip.json").write_text(audit([-0.08, -0.09]))
    (tmp_path / "maddpg.json").write_text(audit([-0.1, None]))  # None: a diverged rollout
    out = tmp_path / "dt.png"
    argv = ["--vip", str(tmp_path / "vip.json"), "--maddpg", str(tmp_path / "maddpg.json"),
            "--out", str(out)]
    assert scripts["_common"].run_main(scripts["fig_dt_sensitivity"].main, argv) == 0
    assert_png(out)
    paths = {"a": tmp_path / "vip.json"}
    sweep = run_figures.dt_sweep_from_audits(scripts["_common"].load_audits(paths), paths)
    assert sweep.returns == {"a": [-0.08, -0.09]} and sweep.optimal == -0.07
    assert sweep.random_dt == {"a": -0.08} and sweep.dt_range == (0.01, 0.1)
    assert sweep.reference is None  # a /1 file of main has no LQR law curve


def test_bad_input_is_one_line_and_exit_status_2(runs, tmp_path):
    def run(script, *args):
        return subprocess.run([sys.executable, str(FIGS / script), *map(str, args)],
                              check=False, capture_output=True, text=True)

    missing = run("fig_value_contours.py", "--vip", tmp_path / "nope.pt", "--novgi",
                  runs["vip-novgi"], "--out", tmp_path / "x.png")
    assert missing.returncode == 2 and "no such run file" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.png").exists()
    mixed = run("fig_dt_sensitivity.py", "--vip", runs["vip"], "--maddpg", tmp_path / "a.json",
                "--out", tmp_path / "y.png")
    assert mixed.returncode == 2 and "both as run files or both as audit.json" in mixed.stderr


def test_a_run_of_another_method_than_its_option_is_refused(scripts, runs, tmp_path):
    out = tmp_path / "x.png"
    swapped = ["--vip", str(runs["vip-novgi"]), "--novgi", str(runs["vip"]), "--out", str(out)]
    with pytest.raises(Exception, match="says vip, but the file is a run of vip-novgi"):
        scripts["fig_value_contours"].main(swapped)
    maddpg = ["--vip", str(runs["vip"]), "--maddpg", str(runs["vip"]), "--out", str(out)]
    assert scripts["_common"].run_main(scripts["fig_dt_sensitivity"].main, maddpg) == 2
    assert not out.exists()


def test_runs_of_different_tasks_are_refused(scripts, runs, tmp_path):
    other = tmp_path / "other.pt"
    train(make("oscillator", rho=0.5), "vip-novgi", tiny_config("vip-novgi"), seed=0, steps=2,
          out=other, progress=False)
    with pytest.raises(Exception, match="another task"):
        scripts["_common"].load_runs({"a": runs["vip"], "b": other})
