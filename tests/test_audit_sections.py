"""The typed audit result: audit.json written and read by one set of sections, /1 files still read.

tests/fixtures/audit_v1_*.json were written by main before the sections were typed
(tests/fixtures/make_audit_v1.py says how): reading them back and writing them again must give
the same dictionary, and the verdict's check table must find the same numbers in them.
"""

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import hjbcheck
from analytic import lqr
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.audit import report
from hjbcheck.audit.contraction import log_norm_meaning
from hjbcheck.audit.records import Skipped
from hjbcheck.audit.sections import (
    AUDITED,
    PRIMARY,
    Audit,
    DtSweepSection,
    PolicySection,
    RunSource,
    coordinate_names,
    read_audit,
)
from hjbcheck.audit.verdict import CHECKS, evaluate
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import make

FIXTURES = Path(__file__).parent / "fixtures"
V1 = {name: FIXTURES / f"audit_v1_{name}.json" for name in ("full", "critic_only")}


def _load(name) -> dict:
    return json.loads(V1[name].read_text())


def _paths(d, prefix=()) -> set:
    """Every key path of a JSON value (list items collapsed to one '[]' step)."""
    out = {prefix}
    if isinstance(d, dict):
        for k, v in d.items():
            out |= _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for v in d:
            out |= _paths(v, (*prefix, "[]"))
    return out


@pytest.mark.parametrize("name", sorted(V1))
def test_a_v1_file_reads_back_to_the_same_dictionary(name):
    d = _load(name)
    audit = Audit.from_json(copy.deepcopy(d))
    assert audit.to_json() == d


def test_an_integer_beyond_any_float_is_a_one_line_error():
    d = _load("full")
    distribution = next(iter(d["value"]["by_distribution"]))
    d["value"]["by_distribution"][distribution]["rel_l2"] = 10**400
    with pytest.raises(UserError, match=r"rel_l2 is out of range"):
        Audit.from_json(d)


def test_the_sections_are_typed_with_an_explicit_primary_distribution():
    d = _load("full")
    a = read_audit(V1["full"])
    assert a.value.primary == PRIMARY == d["value"]["distribution"]
    assert a.value.primary_metrics.rel_l2 == d["value"]["rel_l2"]
    assert a.gradient.by_distribution["box"].cosine_mean == \
        d["gradient"]["by_distribution"]["box"]["cosine_mean"]
    assert isinstance(a.policy, PolicySection) and a.policy.return_ == d["policy"]["return"]
    assert a.settings.dt_grid == (0.05, 0.15) and a.settings.slice_dims == (0, 2)
    assert isinstance(a.dt_sweep, DtSweepSection)
    assert a.dt_sweep.mean_return == a.dt_sweep.policies[AUDITED].mean_return
    assert a.vgi_contraction.fixed_point.by_dt[0].dt == 0.05
    bare = read_audit(V1["critic_only"])
    assert bare.policy == Skipped("no policy given") and isinstance(bare.model, Skipped)
    assert isinstance(bare.vgi_contraction.learned_max_in_dt_range, Skipped)
    assert isinstance(bare.timings, Skipped)


def test_primary_metrics_follow_the_primary_field():
    a = read_audit(V1["full"])
    a.value.primary = "box"
    d = a.to_json()
    assert d["value"]["distribution"] == "box"
    assert d["value"]["rel_l2"] == d["value"]["by_distribution"]["box"]["rel_l2"]


@pytest.mark.parametrize("name", sorted(V1))
def test_the_check_table_finds_the_numbers_the_v1_verdict_holds(name):
    d = _load(name)
    verdict = evaluate(Audit.from_json(d), d["verdict"]["thresholds"])
    assert verdict.to_json() == d["verdict"]


def test_every_check_reads_a_number_or_a_skip():
    thresholds = {k: 1.0 for k in CHECKS}
    full = evaluate(read_audit(V1["full"]), thresholds)
    assert {c.status for c in full.checks} <= {"pass", "fail"}  # every section was measured
    assert all(isinstance(c.value, float) for c in full.checks)
    bare = {c.name: c.status for c in evaluate(read_audit(V1["critic_only"]), thresholds).checks}
    for key in ("policy.rel_l2", "policy.return_gap", "model.reward_rel_l2",
                "vgi_contraction.learned_max", "vgi_contraction.fixed_point_learned_rel_l2",
                "hjb_residual.learned_rel_mean_abs", "box.policy.rel_l2"):
        assert bare[key] == "skipped", key
    assert bare["value.rel_l2"] == "pass"


def test_a_non_finite_number_fails_and_a_missing_distribution_is_skipped():
    a = read_audit(V1["full"])
    a.gradient.primary_metrics.rel_l2 = None
    del a.value.by_distribution["box"]
    v = evaluate(a, {"gradient.rel_l2": 0.1, "box.value.rel_l2": 0.1})
    assert v.failed == ["gradient.rel_l2"] and not v.passed
    assert [c.status for c in v.checks] == ["skipped", "fail"]


def test_summary_and_report_render_from_a_file_read_back():
    a = read_audit(V1["full"])
    text = report.summary_table(a)
    assert text.startswith("hjbcheck audit of tests/fixtures") and "verdict: PASS" in text
    assert "half gain" in text
    md = report.report_markdown(read_audit(V1["critic_only"]))
    assert "Policy: skipped (no policy given)" in md and "## VGI contraction" in md


def test_foreign_or_broken_files_are_one_line_errors(tmp_path):
    d = _load("critic_only")
    cases = {
        "schema": {**d, "schema": "hjbcheck.audit/9"},
        "section": {k: v for k, v in d.items() if k != "gradient"},
        "shape": {**d, "value": [1, 2]},
    }
    messages = {"schema": "schema 'hjbcheck.audit/9'", "section": "no 'gradient'",
                "shape": "value should be a mapping"}
    for case, content in cases.items():
        path = tmp_path / f"{case}.json"
        path.write_text(json.dumps(content))
        with pytest.raises(UserError, match=messages[case]) as err:
            read_audit(path)
        assert "\n" not in str(err.value)
    (tmp_path / "cut.json").write_text(V1["full"].read_text()[:100])
    with pytest.raises(UserError, match="not a readable audit.json"):
        read_audit(tmp_path / "cut.json")


class _Quadratic(torch.nn.Module):
    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(np.asarray(P)))

    def forward(self, x):
        return -torch.einsum("mi,ij,mj->m", x, self.P.to(x.dtype), x)


def test_a_new_audit_writes_every_key_path_of_the_v1_layout(tmp_path):
    task = make("oscillator")
    sol = lqr.solve_problem(task)
    K = torch.as_tensor(sol.K)
    result = hjbcheck.audit_critic(
        _Quadratic(sol.P), task, lambda x, dt: -x @ K.to(x.dtype).T, TrueModel(task),
        states=16, slice_resolution=3, dt_grid=(0.05, 0.15), cache_dir=tmp_path,
        compare={"half gain": lambda x, dt: -0.5 * x @ K.to(x.dtype).T})
    result.write(tmp_path / "out")
    written = json.loads((tmp_path / "out" / "audit.json").read_text())
    missing = _paths(_load("full")) - _paths(written)
    assert not missing, sorted(missing)[:10]
    # the same numbers as main wrote (rollouts of the exact simulator from LQR trajectories)
    old = _load("full")
    for label, curve in old["dt_sweep"]["policies"].items():
        assert written["dt_sweep"]["policies"][label]["mean_return"] == \
            pytest.approx(curve["mean_return"], rel=1e-9)
    assert written["policy"]["return"] == pytest.approx(old["policy"]["return"], rel=1e-9)
    ln = written["vgi_contraction"]["log_norm"]
    assert ln["meaning"] == log_norm_meaning(ln["condition_holds"])
    assert [(c["name"], c["status"]) for c in written["verdict"]["checks"]] == \
        [(c["name"], c["status"]) for c in old["verdict"]["checks"]]


def test_the_tables_say_which_rows_are_checked_and_where_the_grid_ended():
    a = read_audit(V1["full"])
    lines = report.summary_table(a).splitlines()
    row = {ln.split()[0]: ln for ln in lines if ln.split()[:1] in (["trajectory"], ["box"])}
    assert row["trajectory"].endswith("yes") and row["box"].endswith("no (reported)")
    # every grid dt contracts: the limit is the grid's end, not the map's
    assert any(ln.startswith("true map") and ln.endswith(">= 0.15 (grid end)") for ln in lines)
    a.vgi_contraction.true.largest_contracting_dt = 0.05
    a.vgi_contraction.first_order.largest_contracting_dt = None
    lines = report.summary_table(a).splitlines()
    assert any(ln.startswith("true map") and ln.endswith(" 0.05") for ln in lines)
    assert any(ln.startswith("first-order") and ln.endswith("none (not at dt 0.05)")
               for ln in lines)
    # a box threshold makes the box row a checked one
    a.verdict = evaluate(a, {"box.value.rel_l2": 0.1})
    box = next(ln for ln in report.summary_table(a).splitlines() if ln.startswith("box "))
    assert box.endswith("yes")


@pytest.mark.parametrize("holds", [True, False])
def test_the_log_norm_explanation_follows_its_outcome(holds):
    a = read_audit(V1["full"])
    a.vgi_contraction.log_norm.condition_holds = holds
    line = next(ln for ln in report.summary_table(a).splitlines() if "log-norm" in ln)
    md = report.report_markdown(a)
    if holds:
        assert "holds; the exact map contracts at every dt" in line
    else:
        assert "fails; a sufficient test only, so no conclusion" in line
        assert "contracts at every dt" not in line and "contracts at every dt" not in md


def test_coordinate_names_are_one_based_and_read_from_v1_files_too():
    assert coordinate_names(4, 2) == ["x1", "v1", "x2", "v2"]
    assert coordinate_names(3, 1) == ["s1", "s2", "s3"]
    old = read_audit(V1["full"])  # main wrote no names: they follow from the layout
    assert isinstance(old.task.coordinates, Skipped) and old.task.names()[2] == "x2"
    assert "coordinates" not in old.to_json()["task"]


def test_the_critic_names_its_run_by_keys_and_v1_files_read_without_them():
    old = read_audit(V1["full"])  # a user's critic, and written before the run's keys
    assert (old.critic.run, old.critic.algorithm, old.critic.seed, old.critic.steps) == \
        (None,) * 4
    assert set(old.to_json()["critic"]) == {"source", "differentiation", "input"}
    source = RunSource(run="r.pt", algorithm="maddpg", seed=3, steps=40,
                       critic="V(x) = Q(x, pi(x))")
    assert source.line == "r.pt (maddpg, seed 3, 40 steps); critic V(x) = Q(x, pi(x))"
    d = _load("full")
    d["critic"] = {**d["critic"], "source": source.line, **source.keys()}
    a = Audit.from_json(d)
    assert (a.critic.run, a.critic.algorithm, a.critic.seed, a.critic.steps) == \
        ("r.pt", "maddpg", 3, 40)
    assert a.to_json() == d
    assert "(trained by maddpg; gradients by autograd" in report.report_markdown(a)
