"""The command line as a user meets it: cheap --help, --version and provenance, one thread by
default, task parameters checked with the reason, the progress line, the curves figure, and what
a second `make demo` and `make clean` say."""

import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from threadpoolctl import threadpool_info

import hjbcheck
from hjbcheck import cli, groundtruth, tasks
from hjbcheck.support import progress, provenance, threads
from hjbcheck.support.errors import UserError
from hjbcheck.support.progress import StepProgress
from hjbcheck.tasks import options as task_options
from hjbcheck.training.runfile import load_run

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _python(code: str, *args: str, cwd=None, pythonpath=ROOT) -> subprocess.CompletedProcess:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(pythonpath)}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=env, cwd=cwd or ROOT, check=False)


# -- cheap help, version, provenance ---------------------------------------------------------


@pytest.mark.parametrize("argv", [["--help"], ["groundtruth", "--help"], ["--version"]])
def test_help_and_version_do_not_import_torch(argv):
    code = ("import sys\nfrom hjbcheck import cli\ntry:\n    cli.main(sys.argv[1:])\n"
            "except SystemExit:\n    pass\nprint('torch loaded:', 'torch' in sys.modules)")
    done = _python(code, *argv)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "torch loaded: False"
    assert "usage: hjbcheck" in done.stdout or "hjbcheck " in done.stdout


def test_audit_critic_stays_a_lazy_attribute():
    done = _python("import sys, hjbcheck\nassert 'torch' not in sys.modules\n"
                   "from hjbcheck.audit.core import audit_critic\n"
                   "print(hjbcheck.audit_critic is audit_critic)")
    assert done.stdout.strip() == "True", done.stderr
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        hjbcheck.nonsense  # noqa: B018


def test_version_names_the_git_commit(capsys):
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True, check=False)
    if head.returncode != 0:
        pytest.skip("the sources are not a git checkout")
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"hjbcheck {provenance.version()} (commit {head.stdout.strip()}")


def test_source_outside_a_checkout_says_so(tmp_path):
    package = tmp_path / "hjbcheck"
    (package / "support").mkdir(parents=True)
    shutil.copy(ROOT / "hjbcheck" / "__init__.py", package)
    shutil.copy(ROOT / "hjbcheck" / "support" / "__init__.py", package / "support")
    shutil.copy(ROOT / "hjbcheck" / "support" / "provenance.py", package / "support")
    done = _python("from hjbcheck.support import provenance\nprint(provenance.source_commit())",
                   cwd=tmp_path, pythonpath=tmp_path)
    assert done.stdout.strip() == provenance.NOT_A_CHECKOUT, done.stderr


def test_audit_json_records_the_source_commit():
    from analytic import lqr
    from hjbcheck import tasks

    task = tasks.make("oscillator", u_max=None)
    result = hjbcheck.audit_critic(lqr.solve_problem(task).value, task, states=16,
                                   slice_resolution=5, dt_grid=[0.05], cache=False)
    d = result.to_dict()
    assert d["hjbcheck_source"] == provenance.source_commit()
    assert d["hjbcheck_version"] == provenance.version()


# -- threads --------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["train", "oscillator", "--algo", "vip", "--out", "r.pt"],
                                  ["audit", "r.pt"],
                                  ["groundtruth", "oscillator", "--states", "3", "--out", "g"]])
def test_every_command_defaults_to_one_thread(argv):
    assert cli.build_parser(argv[0]).parse_args(argv).threads == 1


def test_set_threads_covers_torch_blas_and_child_processes(monkeypatch):
    for var in threads.ENV_VARS:
        monkeypatch.setenv(var, "1")  # restored afterwards
    try:
        assert threads.set_threads(2) == 2
        assert torch.get_num_threads() == 2
        assert {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"} \
            == {2}
        assert all(os.environ[var] == "2" for var in threads.ENV_VARS)
    finally:
        threads.set_threads(1)
    assert torch.get_num_threads() == 1


def _train(tmp_path, *extra):
    return cli.main(["train", "oscillator", "--algo", "maddpg", "--steps", "3", "--quiet",
                     "--out", str(tmp_path / "run.pt"), "--set", "algo.batch_size=4",
                     "--set", "train.probe_states=4", "--task-set", "episode_steps=2", *extra])


def test_train_runs_on_one_thread_by_default_and_records_it(tmp_path, capsys):
    torch.set_num_threads(2)  # torch's own default would be one per core
    try:
        assert _train(tmp_path) == 0
    finally:
        torch.set_num_threads(1)
    versions = load_run(tmp_path / "run.pt").versions
    assert versions["torch_threads"] == "1" and versions["blas_threads"] == "1"
    assert versions["hjbcheck_source"] == provenance.source_commit()
    assert (tmp_path / "run.png").read_bytes().startswith(PNG_SIGNATURE)
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'run.pt'} (3 steps)" in out and "run.png" in out
    # The probe the trainer's numbers come from is named where they are printed.
    assert "on the training probe (4 states on exact LQR trajectories" in out


def test_a_second_run_says_resumed_or_already_complete(tmp_path, capsys):
    assert _train(tmp_path) == 0
    capsys.readouterr()
    assert _train(tmp_path, "--steps", "5", "--resume") == 0
    assert f"resumed {tmp_path / 'run.pt'} at step 3, trained to 5 steps" in \
        capsys.readouterr().out
    assert _train(tmp_path, "--steps", "5", "--resume") == 0
    assert f"{tmp_path / 'run.pt'} was already complete (5 steps): nothing to train" in \
        capsys.readouterr().out


# -- task parameters ------------------------------------------------------------------------


@pytest.mark.parametrize("argv, words", [
    (["train", "oscillator", "--algo", "vip", "--task-set", "colour=3"],
     "unknown parameter 'colour'; valid: n_agents, k, b, lambda_c, beta, u_max"),
    (["train", "linear_quadratic", "--algo", "vip"],
     "needs the parameters A, B, Q, R"),
    (["train", "linear_quadratic", "--algo", "vip"], "--task-set 'A=[[0, 1], [-1, 0]]'"),
    (["groundtruth", "oscillator", "--states", "3", "--set", "rho=abc"],
     "rho must be a number, got 'abc'"),
    (["groundtruth", "oscillator", "--states", "3", "--task-set", "rho=abc"],
     "rho must be a number, got 'abc'"),
    (["groundtruth", "oscillator", "--states", "3", "--set", "task.n_agents=2.5"],
     "n_agents must be an integer"),
    (["groundtruth", "oscillator", "--states", "3", "--task-set", "dt_range=[0.1]"],
     "dt_range must be a list of 2 numbers such as [0.01, 0.1]"),
    (["groundtruth", "oscillator", "--states", "3", "--set", "algo.lambda_g=3"],
     "only task parameters"),
    (["groundtruth", "oscillator", "--states", "3", "--set", "rho=1", "--task-set", "rho=2"],
     "given twice"),
])
def test_task_parameters_are_checked_with_the_reason(tmp_path, capsys, argv, words):
    assert cli.main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []


def test_one_syntax_for_task_parameters(tmp_path, capsys):
    # The README's example: matrices as TOML arrays of rows; --task-set as in hjbcheck train.
    out = tmp_path / "gt.npz"
    assert cli.main(["groundtruth", "linear_quadratic", "--states", "3", "--out", str(out),
                     "--task-set", "A=[[0, 1], [-1, 0]]", "--task-set", "B=[[0], [1]]",
                     "--task-set", "Q=[[1, 0], [0, 1]]", "--task-set", "R=[[1]]",
                     "--set", "task.rho=0.5", "--task-set", "u_max=none"]) == 0
    info = groundtruth.load(out).info
    assert info["task"]["rho"] == 0.5 and info["task"]["u_max"] is None
    assert info["task"]["A"] == [[0.0, 1.0], [-1.0, 0.0]] and info["threads"] == 1


# -- progress -------------------------------------------------------------------------------


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class _Terminal(io.StringIO):
    def isatty(self):
        return True


INFO = {"return": -0.21, "probe grad err": 0.037, **{f"loss_{i}": 0.001 * i for i in range(30)}}


def test_progress_line_fits_the_terminal_with_elapsed_time_and_eta(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(progress.time, "monotonic", clock)
    monkeypatch.setattr(progress.shutil, "get_terminal_size", lambda: os.terminal_size((100, 20)))
    stream = _Terminal()
    bar = StepProgress("train vip oscillator", 1000, 5000, True, stream=stream)
    clock.now += 80.0  # 1000 steps of this session in 80 s: 3000 more take 240 s
    bar.show(2000, INFO)
    line = stream.getvalue()
    assert line.startswith("\r") and "\n" not in line and len(line) - 1 <= 99
    assert line[1:] == "train vip oscillator 2000/5000 steps (40%)  1:20 elapsed, ETA 4:00  " \
                       "return -0.21"  # the next number would not fit: left out, whole
    bar.close()
    assert stream.getvalue().endswith("\n")


def test_progress_without_a_terminal_is_one_line_per_log_row(monkeypatch):
    monkeypatch.setattr(progress.time, "monotonic", _Clock())
    stream = io.StringIO()
    bar = StepProgress("train vip oscillator", 0, 200, True, stream=stream)
    for step in range(1, 201):
        bar.show(step, INFO, log_row=step % 100 == 0)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[1].startswith("train vip oscillator 200/200 steps (100%)")
    assert "loss_29 0.029" in lines[1]  # nothing cut off in a log file


# -- make clean -----------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_clean_says_where_the_ground_truth_cache_is(tmp_path):
    cache = tmp_path / "gt-cache"
    done = subprocess.run(["make", "-s", "-f", str(ROOT / "Makefile"), "clean"], cwd=tmp_path,
                          capture_output=True, text=True, check=False,
                          env={**os.environ, "HJBCHECK_CACHE": str(cache)})
    assert done.returncode == 0, done.stderr
    assert f"kept the ground-truth cache {cache}" in done.stdout
    assert f"clear it with: rm -rf {cache}" in done.stdout


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_every_registered_task_lists_its_parameters(name):
    # --task-set checks keys against these; a factory whose parameters cannot be read (e.g. a
    # wrapper taking **params) would make every --task-set on that task fail.
    accepted = task_options.parameters(name)
    assert "rho" in accepted
    with pytest.raises(UserError, match="unknown parameter 'colour'; valid: .*rho"):
        task_options.make_task(name, {"colour": 1})
