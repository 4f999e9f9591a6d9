"""Ground-truth selection (hjbcheck.groundtruth): per-state methods, validity, the file, the command."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from analytic import lqr
from analytic.closed_form import CoupledDuffing
from hjbcheck import groundtruth
from hjbcheck.cli import main
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import make


class OpaqueDuffing(CoupledDuffing):
    """The same nonlinear problem, with its closed form hidden from the selection."""

    closed_form = False


@pytest.fixture(scope="module")
def oscillator():
    return make("oscillator")


@pytest.fixture(scope="module")
def box_states(oscillator):
    # Seed 0: three of these six box states drive u* = -Kx beyond u_max = 10.
    return oscillator.sample_box(np.random.default_rng(0), 6)


@pytest.fixture(scope="module")
def auto_truth(oscillator, box_states):
    return groundtruth.compute(oscillator, box_states)


def test_auto_uses_lqr_exactly_where_the_bound_stays_inactive(oscillator, box_states, auto_truth):
    sol = lqr.solve_problem(oscillator)
    inside = lqr.bound_validity(sol, box_states, oscillator.u_max).valid
    assert inside.any() and (~inside).any()
    gt = auto_truth
    assert list(gt.method) == ["lqr" if v else "trajopt" for v in inside]
    assert gt.valid.all()
    assert np.all(gt.status[inside] == groundtruth.STATUS_LQR_VALID)
    assert all(s.startswith("trajopt: ") for s in gt.status[~inside])
    np.testing.assert_array_equal(gt.value[inside], sol.value(box_states[inside]))
    np.testing.assert_array_equal(gt.grad[inside], sol.grad(box_states[inside]))
    np.testing.assert_array_equal(gt.control[inside], sol.control(box_states[inside]))
    # Where the bound is active the constrained value is below the unconstrained LQR value,
    # and the optimal control saturates.
    rest = ~inside
    assert np.all(gt.value[rest] < sol.value(box_states[rest]))
    assert np.all(np.abs(gt.control[rest]) <= oscillator.u_max * (1 + 1e-6))
    assert np.any(np.isclose(np.abs(gt.control[rest]), oscillator.u_max, rtol=1e-5), axis=1).all()
    s = gt.summary()
    assert s["methods"] == {"lqr": int(inside.sum()), "trajopt": int(rest.sum())}
    assert s["valid_fraction"] == 1.0
    assert gt.info["task"] == oscillator.params()
    assert "Lyapunov" in gt.info["lqr"]["bound_check"]


def test_explicit_lqr_never_returns_lqr_where_the_bound_is_active(oscillator, box_states, auto_truth):
    gt = groundtruth.compute(oscillator, box_states, method="lqr")
    inside = auto_truth.method == "lqr"
    assert np.all(gt.method == "lqr")
    np.testing.assert_array_equal(gt.valid, inside)
    assert np.all(gt.status[~inside] == "lqr: input bound active along the optimal trajectory")
    assert np.isnan(gt.value[~inside]).all() and np.isnan(gt.grad[~inside]).all()
    assert np.isnan(gt.control[~inside]).all()
    np.testing.assert_array_equal(gt.value[inside], auto_truth.value[inside])
    assert gt.summary()["valid_by_method"] == {"lqr": int(inside.sum())}


def test_trajopt_agrees_with_lqr_where_lqr_is_valid(oscillator, box_states, auto_truth):
    inside = auto_truth.method == "lqr"
    gt = groundtruth.compute(oscillator, box_states[inside], method="trajopt")
    assert np.all(gt.method == "trajopt") and gt.valid.all()
    np.testing.assert_allclose(gt.value, auto_truth.value[inside], rtol=1e-6)
    np.testing.assert_allclose(gt.grad, auto_truth.grad[inside], rtol=1e-5, atol=1e-7)


def test_unbounded_lq_problem_is_lqr_everywhere():
    task = make("oscillator", u_max=None)
    X = task.sample_box(np.random.default_rng(1), 50)
    gt = groundtruth.compute(task, X)
    assert np.all(gt.method == "lqr") and gt.valid.all()
    assert np.all(gt.status == groundtruth.STATUS_LQR_UNBOUNDED)
    np.testing.assert_allclose(gt.value, lqr.solve_problem(task).value(X))


def test_closed_form_is_preferred_and_trajopt_recovers_it():
    task = CoupledDuffing()
    X = task.sample_initial(np.random.default_rng(2), 3)
    gt = groundtruth.compute(task, X)
    assert np.all(gt.method == "closed_form") and gt.valid.all()
    np.testing.assert_array_equal(gt.value, task.value(X))
    np.testing.assert_array_equal(gt.grad, task.grad(X))
    # Without the closed_form flag the selection falls back to trajectory optimisation.
    opaque = groundtruth.compute(OpaqueDuffing(), X)
    assert np.all(opaque.method == "trajopt") and opaque.valid.all()
    np.testing.assert_allclose(opaque.value, gt.value, rtol=1e-5)
    np.testing.assert_allclose(opaque.grad, gt.grad, rtol=1e-4, atol=1e-6)


def test_unconverged_trajopt_is_reported_never_used(oscillator, box_states):
    # States 0 and 4 drive u* = -Kx beyond u_max: one IPOPT iteration from the LQR guess
    # cannot solve them (elsewhere one Newton step can).
    gt = groundtruth.compute(oscillator, box_states[[0, 4]], method="trajopt",
                             trajopt_options={"max_iter": 1})
    assert not gt.valid.any()
    assert np.isnan(gt.value).all() and np.isnan(gt.grad).all() and np.isnan(gt.control).all()
    assert all(s.startswith("trajopt: ") and "Succeeded" not in s for s in gt.status)
    assert gt.info["trajopt_options"] == {"max_iter": 1}


@pytest.mark.parametrize(
    "task, kwargs, message",
    [
        ("oscillator", {"method": "exact"}, "unknown ground-truth method"),
        ("duffing", {"method": "lqr"}, "needs a linear-quadratic problem"),
        ("oscillator", {"method": "closed_form"}, "no closed-form value"),
        ("oscillator", {"processes": 0}, "processes"),
        ("oscillator", {"X": np.zeros((3, 5))}, "shape"),
        ("oscillator", {"X": np.full((1, 4), np.nan)}, "finite"),
        ("oscillator", {"method": "trajopt", "trajopt_options": {"colour": 1}},
         "unknown ground-truth option .colour.; valid: degree, horizon"),
        ("oscillator", {"trajopt_options": {"horizon": -1}}, "horizon must be a positive number"),
        ("oscillator", {"trajopt_options": {"intervals": 2.5}}, "intervals must be a positive integer"),
    ],
)
def test_bad_input(task, kwargs, message):
    problem = CoupledDuffing() if task == "duffing" else make(task)
    X = kwargs.pop("X", np.zeros((1, problem.state_dim)))
    with pytest.raises(UserError, match=message):
        groundtruth.compute(problem, X, **kwargs)


def test_npz_round_trip_is_atomic(tmp_path, auto_truth):
    path = tmp_path / "gt.npz"
    auto_truth.to_npz(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.npz"]
    back = groundtruth.load(path)
    for name in ("states", "value", "grad", "control", "method", "valid", "status"):
        np.testing.assert_array_equal(getattr(back, name), getattr(auto_truth, name))
    assert back.info == json.loads(json.dumps(auto_truth.info))
    (tmp_path / "other.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="not a readable ground-truth file"):
        groundtruth.load(tmp_path / "other.npz")


# -- the command ----------------------------------------------------------------------------


def test_command_end_to_end(tmp_path, capsys):
    out = tmp_path / "sub" / "gt.npz"
    rc = main(["groundtruth", "oscillator", "--states", "20", "--out", str(out), "--seed", "3",
               "--set", "rho=0.5", "--set", "n_agents=3"])
    assert rc == 0
    printed = capsys.readouterr().out
    gt = groundtruth.load(out)
    task = make("oscillator", rho=0.5, n_agents=3)
    np.testing.assert_array_equal(gt.states, task.sample_initial(np.random.default_rng(3), 20))
    sol = lqr.solve_problem(task)
    inside = lqr.bound_validity(sol, gt.states, task.u_max).valid
    # With three agents one of these initial states saturates the middle agent's input.
    assert (~inside).sum() == 1
    np.testing.assert_array_equal(gt.method, np.where(inside, "lqr", "trajopt"))
    assert gt.valid.all()
    np.testing.assert_allclose(gt.value[inside], sol.value(gt.states[inside]))
    assert "20 states" in printed and "lqr 19 (19 valid), trajopt 1 (1 valid)" in printed
    assert "valid: 100.0%" in printed
    assert re.search(r"trajopt horizon T = [0-9.]+: 1 at 1x", printed)
    assert gt.info["trajopt"]["horizon_factors"] == {"1": 1}
    assert gt.info["task"] == task.params()
    assert gt.info["states"] == {"count": 20, "dist": "initial", "seed": 3}
    assert gt.info["overrides"] == {"rho": 0.5, "n_agents": 3}
    assert gt.info["method"] == "auto"


def test_command_box_with_explicit_lqr(tmp_path, capsys):
    out = tmp_path / "gt.npz"
    assert main(["groundtruth", "oscillator", "--states", "200", "--out", str(out),
                 "--dist", "box", "--method", "lqr"]) == 0
    gt = groundtruth.load(out)
    assert np.all(gt.method == "lqr")
    assert 0.5 < gt.valid.mean() < 2 / 3  # about 38% of the box violates the bound
    assert "valid: " in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["nosuchtask", "--states", "5"], "unknown task"),
        (["oscillator", "--states", "0"], "--states"),
        (["oscillator", "--states", "5", "--processes", "0"], "--processes"),
        (["oscillator", "--states", "5", "--set", "rho"], "KEY=VALUE"),
        (["oscillator", "--states", "5", "--set", "=3"], "KEY=VALUE"),
        (["oscillator", "--states", "5", "--set", "rho=1", "--set", "rho=2"], "twice"),
        (["oscillator", "--states", "5", "--set", "colour=3"], "bad parameters"),
        (["oscillator", "--states", "5", "--set", "rho=fast"], "rho"),
        (["oscillator", "--states", "5", "--set", "n_agents=1"], "n_agents"),
    ],
)
def test_command_bad_input_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "gt.npz"
    assert main(["groundtruth", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_command_unwritable_out_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (blocker / "gt.npz", tmp_path):
        assert main(["groundtruth", "oscillator", "--states", "5", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "--out" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_command_bad_option_values_exit_2(tmp_path, capsys):
    for extra in (["--method", "exact"], ["--dist", "sphere"], ["--states", "many"]):
        with pytest.raises(SystemExit) as exc:
            main(["groundtruth", "oscillator", "--out", str(tmp_path / "gt.npz"),
                  *(["--states", "5"] if "--states" not in extra else []), *extra])
        assert exc.value.code == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_the_record_slices_and_round_trips_through_its_arrays(auto_truth):
    rows = np.array([4, 0, 2])
    part = auto_truth.take(rows)
    assert len(part) == 3 and part.info == auto_truth.info
    for name in ("states", "value", "grad", "control", "method", "valid", "status"):
        np.testing.assert_array_equal(getattr(part, name), getattr(auto_truth, name)[rows])
    back = groundtruth.GroundTruth.from_arrays(part.arrays("box"), "box")
    assert set(part.arrays("box")) == {f"box.{k}" for k in
                                       ("states", "value", "grad", "control", "method", "valid",
                                        "status")}
    for name in ("states", "value", "grad", "control", "method", "valid", "status"):
        np.testing.assert_array_equal(getattr(back, name), getattr(part, name))
    assert part.method_counts() == {k: int(np.sum(part.method == k)) for k in set(part.method)}


def test_plan_is_the_choice_compute_makes(oscillator, box_states, auto_truth):
    chosen = groundtruth.plan(oscillator, box_states)
    np.testing.assert_array_equal(chosen.method, auto_truth.method)
    explicit = groundtruth.plan(oscillator, box_states, "lqr")
    assert np.all(explicit.method == "lqr")
    np.testing.assert_array_equal(explicit.lqr_valid, auto_truth.method == "lqr")
    assert np.all(groundtruth.plan(CoupledDuffing(), np.zeros((2, 4))).method == "closed_form")
    assert np.all(groundtruth.plan(OpaqueDuffing(), np.zeros((2, 4))).method == "trajopt")


def test_a_solution_becomes_a_record_and_a_bad_one_is_refused(oscillator, box_states):
    sol = lqr.solve_problem(oscillator)
    gt = groundtruth.from_solution(sol, box_states, "override", "given")
    assert gt.valid.all() and np.all(gt.method == "override")
    np.testing.assert_array_equal(gt.grad, sol.grad(box_states))
    with pytest.raises(UserError, match="object has no value"):
        groundtruth.from_solution(object(), box_states, "override", "given")


def test_a_solution_that_is_not_finite_somewhere_marks_those_rows_invalid(oscillator, box_states):
    sol = lqr.solve_problem(oscillator)

    class Holes:
        """The LQR solution with a NaN gradient at the first state and an infinite value at the
        third: those rows must never be compared with."""

        def value(self, X):
            v = sol.value(X)
            v[2] = np.inf
            return v

        def grad(self, X):
            g = sol.grad(X)
            g[0, 1] = np.nan
            return g

        def control(self, X):
            return sol.control(X)

    gt = groundtruth.from_solution(Holes(), box_states, "override", "given")
    assert not gt.valid[0] and not gt.valid[2] and gt.valid[[1, 3]].all()
    assert np.isnan(gt.value[[0, 2]]).all() and "not finite" in gt.status[0]
    np.testing.assert_array_equal(gt.grad[1], sol.grad(box_states)[1])
