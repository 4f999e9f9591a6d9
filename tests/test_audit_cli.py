"""`hjbcheck audit RUN.pt`: files written, exit status 0/1/2, bad input refused without a trace."""

from __future__ import annotations

import json
import pathlib

import pytest
import torch

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.algorithms.vip import VIPConfig
from hjbcheck.audit.result import FIGURES
from hjbcheck.audit.sections import read_audit
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.runfile import save_run

torch.set_num_threads(1)

# A small audit: every part runs on few states.
FAST = ["--states", "16", "--dt-grid", "0.05,0.2", "--slice-resolution", "5"]


def _save(path, algo_name="vip", task=None, seed=0):
    """An untrained run file (its critic is a random network: the audit must fail it)."""
    task = task or tasks.make("oscillator")
    spec = ALGORITHMS[algo_name]
    if algo_name == "maddpg":
        config = spec.make_config({"critic_hidden": [16], "actor_hidden": [8]})
    else:
        small = VIPConfig(critic_hidden=(16, 16), model_hidden=(16,), actor_hidden=(8,))
        config = spec.make_config({k: v for k, v in vars(small).items() if k != "variant"})
    algo = spec.build(task, config, seed=seed)
    save_run(path, task=task, algo_name=algo_name, algo=algo,
             config=RunConfig(train=TrainConfig(), algo=config), seed=seed, steps=0,
             curves={"step": [0.0]})
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return {"vip": _save(d / "vip.pt"), "maddpg": _save(d / "maddpg.pt", "maddpg")}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _audit(capsys, *args):
    code = cli.main(["audit", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_audit_writes_report_and_exits_0(runs, cache, tmp_path, capsys):
    out = tmp_path / "audit"
    code, stdout, stderr = _audit(capsys, runs["vip"], "--out", out, "--cache-dir", cache, *FAST,
                                  "--compare", runs["maddpg"])
    assert code == 0, stderr
    names = {p.name for p in out.iterdir()}
    assert names == {"audit.json", "report.md", *FIGURES.values()}
    d = json.loads((out / "audit.json").read_text())
    assert d["schema"] == "hjbcheck.audit/1" and d["task"]["name"] == "oscillator"
    assert set(d["dt_sweep"]["policies"]) == {"audited", "maddpg (maddpg.pt)"}
    assert "skipped" not in d["model"]  # VIP's learned models are audited
    assert d["verdict"]["pass"] is False  # an untrained critic
    # the run file's algorithm, seed and steps as keys of their own, and in the source line
    assert d["critic"] == {"source": f"{runs['vip']} (vip, seed 0, 0 steps)",
                           "differentiation": "autograd", "input": "torch",
                           "run": str(runs["vip"]), "algorithm": "vip", "seed": 0, "steps": 0}
    assert read_audit(out / "audit.json").critic.algorithm == "vip"
    assert f"Critic: `{runs['vip']} (vip, seed 0, 0 steps)` (trained by vip; gradients by " \
        "autograd" in (out / "report.md").read_text()
    assert "verdict: FAIL" in stdout and "checks" in stdout
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_strict_exits_1_on_a_failing_run(runs, cache, tmp_path, capsys):
    code, _, stderr = _audit(capsys, runs["vip"], "--out", tmp_path / "a", "--cache-dir", cache,
                             *FAST, "--strict")
    assert code == 1
    assert "gradient.rel_l2" in stderr
    # thresholds loose enough for anything: --strict passes
    loose = [f"--threshold={k}=1e9" for k in ("value.rel_l2", "gradient.rel_l2",
                                               "policy.rel_l2", "policy.return_gap",
                                               "hjb_residual.rel_mean_abs")]
    code, _, stderr = _audit(capsys, runs["vip"], "--out", tmp_path / "b", "--cache-dir", cache,
                             *FAST, "--strict", *loose)
    assert code == 0, stderr


def test_default_out_dir_is_next_to_the_run(tmp_path, cache, capsys):
    run = _save(tmp_path / "r.pt")
    code, _, _ = _audit(capsys, run, "--cache-dir", cache, *FAST)
    assert code == 0
    assert (tmp_path / "r-audit" / "audit.json").is_file()


class _Marker:
    """Unpickling this calls Path.touch on the marker: code from the file would have run."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.path),))


def _bad_files(tmp_path, good):
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    raw = torch.load(good, weights_only=True)
    raw["task"] = {"kind": "no_such_task"}
    torch.save(raw, tmp_path / "unknown_task.pt")
    marker = tmp_path / "MARKER"
    torch.save({"format": "hjbcheck.run/1", "payload": _Marker(marker)}, tmp_path / "evil.pt")
    return marker


@pytest.mark.parametrize("name", ["missing.pt", "truncated.pt", "foreign.pt", "unknown_task.pt",
                                  "evil.pt"])
def test_bad_run_files_exit_2_with_one_line_and_write_nothing(runs, tmp_path, capsys, name):
    marker = _bad_files(tmp_path, runs["vip"])
    out, cache = tmp_path / "out", tmp_path / "cache"
    code, stdout, stderr = _audit(capsys, tmp_path / name, "--out", out, "--cache-dir", cache)
    assert code == 2
    assert stderr.startswith("hjbcheck audit: error:") and stderr.count("\n") == 1, stderr
    assert "Traceback" not in stderr and stdout == ""
    assert not out.exists() and not cache.exists()
    assert not marker.exists()  # the pickle's code did not run
    if name == "evil.pt":  # ... which it would have, loaded unsafely
        torch.load(tmp_path / name, weights_only=False)
        assert marker.exists()


@pytest.mark.parametrize("args", [
    ["--dt-grid", "0.1,fast"], ["--dt-grid", "0.1,-0.2"], ["--slice", "1"], ["--slice", "0,9"],
    ["--threshold", "gradient.rel_l3=0.1"], ["--threshold", "gradient.rel_l2=small"],
    ["--states", "3"], ["--device", "nonsense"],
])
def test_bad_options_exit_2_and_write_nothing(runs, tmp_path, capsys, args):
    out, cache = tmp_path / "out", tmp_path / "cache"
    code, _, stderr = _audit(capsys, runs["vip"], "--out", out, "--cache-dir", cache, *args)
    assert code == 2
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert not out.exists() and not cache.exists()


def test_compare_refuses_another_task(runs, tmp_path, cache, capsys):
    other = _save(tmp_path / "other.pt", task=tasks.make("oscillator", rho=0.5))
    code, _, stderr = _audit(capsys, runs["vip"], "--out", tmp_path / "o", "--cache-dir", cache,
                             "--compare", other)
    assert code == 2 and "another task" in stderr
    assert not (tmp_path / "o").exists()


def test_compare_audits_the_other_critics_too(runs, cache, tmp_path, capsys):
    out = tmp_path / "audit"
    code, stdout, stderr = _audit(capsys, runs["vip"], "--out", out, "--cache-dir", cache, *FAST,
                                  "--compare", runs["maddpg"])
    assert code == 0, stderr
    d = json.loads((out / "audit.json").read_text())
    row = d["compared"]["maddpg (maddpg.pt)"]
    alone = tmp_path / "alone"
    code, _, stderr = _audit(capsys, runs["maddpg"], "--out", alone, "--cache-dir", cache, *FAST)
    assert code == 0, stderr
    m = json.loads((alone / "audit.json").read_text())
    # the compared row is the other run's own audit (same states, same ground truth)
    assert row["value_rel_l2"] == m["value"]["rel_l2"]
    assert row["gradient_rel_l2"] == m["gradient"]["rel_l2"]
    assert row["policy_rel_l2"] == m["policy"]["rel_l2"]
    assert row["return_gap"] == m["policy"]["return_gap"]
    assert row["pass"] == m["verdict"]["pass"] and row["failed"] == m["verdict"]["failed"]
    assert row["value_rel_l2"] != d["value"]["rel_l2"]  # another critic
    assert "compared runs" in stdout and "maddpg (maddpg.pt)" in stdout
    assert "## Compared runs" in (out / "report.md").read_text()
    assert "compared" not in m  # nothing compared, no section
    typed = read_audit(out / "audit.json")
    assert typed.compared["maddpg (maddpg.pt)"].gradient_rel_l2 == row["gradient_rel_l2"]
    assert typed.to_json() == d
