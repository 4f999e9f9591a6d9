"""A user's own problem through the audit: the README example, problems without params(), the
cache key of problems that share params(), ground-truth options, and errors in a user's
definition."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import hjbcheck
from analytic import lqr
from analytic.problem import LinearQuadraticProblem, Problem
from hjbcheck import groundtruth
from hjbcheck.cli import main
from hjbcheck.support.errors import UserError

README = Path(__file__).resolve().parent.parent / "README.md"
SMALL = {"states": 16, "slice_resolution": 3, "dt_grid": (0.05,)}


def readme_example() -> str:
    """The python code block of the README section "Audit your own problem"."""
    text = README.read_text()
    section = text.split("## Audit your own problem", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 1, "the section shows one python example"
    return blocks[0]


def test_readme_custom_problem_example_passes_with_valid_ground_truth_everywhere(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HJBCHECK_CACHE", str(tmp_path / "cache"))
    code = readme_example()
    assert "def params" not in code and "closed_form =" not in code
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 - the README code is the test
    result = namespace["result"]
    printed = capsys.readouterr().out
    assert "verdict: PASS" in printed
    assert result.passed
    gt = result.to_dict()["ground_truth"]
    assert gt["cache"]["status"] == "miss" and "no params()" in gt["cache"]["keyed_by"]
    assert set(gt["methods"]) == {"trajopt"}
    for name, dist in gt["by_distribution"].items():
        assert dist["valid_fraction"] == 1.0, name
    # The README's printout is the one this code gives (every check's row and the verdict).
    shown = README.read_text().split("## Audit your own problem", 1)[1].split("\n## ", 1)[0]
    for line in shown[shown.index("```text"):].splitlines()[1:]:
        if line.startswith("```"):
            break
        name = line.split()[0] if line.strip() else ""
        if name.endswith(("rel_l2", "fraction", "rel", "abs", "gap")):
            assert any(row.split()[:1] == [name] and row.split()[-1] == line.split()[-1]
                       for row in printed.splitlines()), line


class Planted(LinearQuadraticProblem):
    """An LQ problem whose params() hide its A: two of them have equal params()."""

    def params(self):
        return {"kind": "planted"}


def planted(a: float) -> Planted:
    return Planted([[0.0, 1.0], [-1.0, -a]], [[0.0], [1.0]], np.eye(2), np.eye(1), rho=0.5)


def lqr_critic(problem):
    sol = lqr.solve_problem(problem)
    return lambda x: sol.value(x)


def test_problems_with_equal_params_never_share_a_cache_entry(tmp_path):
    first, second = planted(0.2), planted(2.0)
    assert first.params() == second.params()
    one = hjbcheck.audit_critic(lqr_critic(first), first, cache_dir=tmp_path, **SMALL).to_dict()
    two = hjbcheck.audit_critic(lqr_critic(second), second, cache_dir=tmp_path, **SMALL).to_dict()
    assert one["ground_truth"]["cache"]["status"] == "miss"
    assert two["ground_truth"]["cache"]["status"] == "miss"
    assert one["ground_truth"]["cache"]["key"] != two["ground_truth"]["cache"]["key"]
    # Had the second audit reused the first's values, its exact critic would be far off.
    assert two["gradient"]["rel_l2"] < 1e-6 and two["value"]["rel_l2"] < 1e-6
    again = hjbcheck.audit_critic(lqr_critic(first), first, cache_dir=tmp_path, **SMALL).to_dict()
    assert again["ground_truth"]["cache"]["status"] == "hit"
    assert again["ground_truth"]["cache"]["key"] == one["ground_truth"]["cache"]["key"]


class NoParams(LinearQuadraticProblem):
    """A linear-quadratic problem as a user would write it: no params()."""

    def __init__(self, damping=0.5):
        super().__init__([[0.0, 1.0], [-1.0, -damping]], [[0.0], [1.0]], np.eye(2), np.eye(1),
                         rho=0.5, name="no_params")

    def params(self):
        return Problem.params(self)  # the base class's: NotImplementedError


def test_a_problem_without_params_is_audited_and_cached_by_its_fingerprint(tmp_path):
    task = NoParams()
    with pytest.raises(NotImplementedError):
        task.params()
    one = hjbcheck.audit_critic(lqr_critic(task), task, cache_dir=tmp_path, **SMALL).to_dict()
    assert one["task"]["params"] is None
    cache = one["ground_truth"]["cache"]
    assert cache["status"] == "miss" and "no params()" in cache["keyed_by"]
    assert cache["task_class"].endswith("test_custom_problem.NoParams")
    assert one["gradient"]["rel_l2"] < 1e-6
    two = hjbcheck.audit_critic(lqr_critic(task), NoParams(), cache_dir=tmp_path, **SMALL)
    assert two.to_dict()["ground_truth"]["cache"]["status"] == "hit"
    other = hjbcheck.audit_critic(lqr_critic(NoParams(0.7)), NoParams(0.7), cache_dir=tmp_path,
                                  **SMALL).to_dict()
    assert other["ground_truth"]["cache"]["status"] == "miss"
    off = hjbcheck.audit_critic(lqr_critic(task), task, cache=False, **SMALL)
    assert off.to_dict()["ground_truth"]["cache"]["status"] == "off"
    written = off.write(tmp_path / "audit")  # audit.json, report.md and figures, params or not
    assert written["audit"].is_file() and written["report"].is_file()


def test_the_fingerprint_sees_the_definition_and_the_settings():
    base = groundtruth.fingerprint(NoParams())
    assert base == groundtruth.fingerprint(NoParams())
    assert base["definition_sha256"] != groundtruth.fingerprint(NoParams(0.51))["definition_sha256"]
    wider = NoParams()
    wider.box_low = wider.box_low * 2
    assert base["definition_sha256"] != groundtruth.fingerprint(wider)["definition_sha256"]
    assert base["class"] != groundtruth.fingerprint(planted(0.5))["class"]


def test_ground_truth_options_reach_trajopt_and_the_cache_key(tmp_path):
    task = NoParams()
    plain = hjbcheck.audit_critic(lqr_critic(task), task, cache_dir=tmp_path, **SMALL).to_dict()
    tuned = hjbcheck.audit_critic(lqr_critic(task), task, cache_dir=tmp_path,
                                  ground_truth_options={"intervals": 20, "tol": 1e-9},
                                  **SMALL).to_dict()
    assert tuned["ground_truth"]["cache"]["key"] != plain["ground_truth"]["cache"]["key"]
    assert tuned["ground_truth"]["cache"]["ground_truth_options"] == {"intervals": 20, "tol": 1e-9}
    with pytest.raises(UserError, match="unknown ground-truth option 'colour'; valid: degree"):
        hjbcheck.audit_critic(lqr_critic(task), task, ground_truth_options={"colour": 1}, **SMALL)
    with pytest.raises(UserError, match="intervals must be a positive integer"):
        hjbcheck.audit_critic(lqr_critic(task), task, ground_truth_options={"intervals": 0},
                              **SMALL)


def test_trajopt_options_change_the_trajopt_ground_truth():
    task = NoParams()
    X = np.array([[0.5, -0.3], [1.0, 0.2]])
    coarse = groundtruth.compute(task, X, method="trajopt", trajopt_options={"intervals": 4})
    fine = groundtruth.compute(task, X, method="trajopt", trajopt_options={"intervals": 60})
    exact = lqr.solve_problem(task).value(X)
    assert coarse.info["trajopt"]["intervals"] == 4 and fine.info["trajopt"]["intervals"] == 60
    assert np.max(np.abs(fine.value - exact)) < np.max(np.abs(coarse.value - exact))


def test_cli_gt_set_bad_key_is_one_line_exit_2(tmp_path, capsys):
    code = main(["audit", str(tmp_path / "missing.pt"), "--gt-set", "colour=1"])
    err = capsys.readouterr().err
    assert code == 2 and "unknown ground-truth option 'colour'" in err and len(err.splitlines()) == 1
    code = main(["audit", str(tmp_path / "missing.pt"), "--gt-set", "horizon"])
    assert code == 2 and "expected KEY=VALUE" in capsys.readouterr().err


class BrokenReward(Problem):
    """Dynamics fine, a reward that fails (a bug in the user's code)."""

    def __init__(self):
        super().__init__(2, 1, 0.5)

    def _dynamics(self, x, u, ops):
        return ops.stack([ops.col(x, 1), -ops.col(x, 0) + ops.col(u, 0)])

    def _reward(self, x, u, ops):
        return -ops.col(x, 2) ** 2  # there is no column 2


class NumpyOnly(BrokenReward):
    """Written with numpy functions instead of ops: fails on CasADi symbols."""

    def _reward(self, x, u, ops):
        return -np.square(np.asarray(x)).sum(axis=1) - np.asarray(u)[:, 0] ** 2


class WrongShape(BrokenReward):
    def _reward(self, x, u, ops):
        return -(x * x)  # (M, n), not (M,)


@pytest.mark.parametrize("problem, message", [
    (BrokenReward(), "BrokenReward: its reward failed: IndexError"),
    (NumpyOnly(), "NumpyOnly: its dynamics or reward on CasADi symbols"),
    (WrongShape(), r"WrongShape: its reward returns shape \(8, 2\)"),
])
def test_errors_in_a_users_definition_are_one_line_user_errors(problem, message):
    with pytest.raises(UserError, match=message) as info:
        hjbcheck.audit_critic(lambda x: -np.sum(x * x, axis=1), problem, cache=False, **SMALL)
    assert len(str(info.value).splitlines()) == 1
    with pytest.raises(UserError, match=message):
        groundtruth.compute(problem, np.zeros((1, 2)), method="trajopt")
