"""Test-session settings shared by every test module."""

import contextlib
import io
import os

# Threaded BLAS makes the many small matrix operations of these tests orders of magnitude slower
# on a loaded 2-core machine; one thread each keeps the suite's time predictable.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest
import torch
from hypothesis import settings

torch.set_num_threads(1)

# The same examples on every run, so that CI on a clean clone is reproducible (and a failure is
# one that can be rerun); HYPOTHESIS_PROFILE=explore draws fresh examples each run.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session", autouse=True)
def ground_truth_cache(tmp_path_factory):
    """$HJBCHECK_CACHE for the whole run: one directory per test session, shared by its xdist
    workers, never ~/.cache/hjbcheck.

    A user's cache would make a result depend on what earlier runs (or other sessions of this
    suite) left there; one per worker would compute each shared reference once per worker. The
    cache's entries are written atomically under a lock, so workers share them safely. Tests
    that check the cache's own behaviour (miss, hit, damage) pass a directory of their own."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's directory above its workers' popen-gwN
    path = root / "ground-truth-cache"
    path.mkdir(exist_ok=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HJBCHECK_CACHE", str(path))
        yield path


# -- a real run file and its audit.json: the fuzz tests' raw material ---------------------------
# Session-scoped: tests/test_fuzz_runfile.py and tests/test_fuzz_figures.py damage the same bytes.


@pytest.fixture(scope="session")
def real_run(tmp_path_factory) -> bytes:
    """The bytes of a real run.pt with training state (12 steps, tiny networks)."""
    from hjbcheck import tasks
    from hjbcheck.algorithms.registry import get_algorithm
    from hjbcheck.training.config import RunConfig, TrainConfig
    from hjbcheck.training.loop import train

    out = tmp_path_factory.mktemp("real") / "run.pt"
    algo = get_algorithm("vip").make_config({"batch_size": 8, "replay_size": 128,
                                             "critic_hidden": [8], "model_hidden": [8],
                                             "actor_hidden": [8]})
    config = RunConfig(train=TrainConfig(probe_states=4, log_every=4, checkpoint_every=6,
                                         n_envs=2), algo=algo)
    train(tasks.make("oscillator"), "vip", config, seed=1, steps=12, out=out, progress=False)
    return out.read_bytes()


@pytest.fixture(scope="session")
def real_audit(real_run, tmp_path_factory) -> bytes:
    """The bytes of the audit.json of the tiny run (small audit settings, own cache)."""
    from hjbcheck import cli

    root = tmp_path_factory.mktemp("audit")
    (root / "run.pt").write_bytes(real_run)
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        status = cli.main(["audit", str(root / "run.pt"), "--states", "16",
                           "--slice-resolution", "5", "--dt-grid", "0.05,0.1", "--out",
                           str(root / "out"), "--cache-dir", str(root / "cache")])
    assert status == 0, err.getvalue()
    return (root / "out" / "audit.json").read_bytes()

# -- Studies (hjbcheck.study): the tiny study file, a serial run, the ground-truth cache ------

# The lines every tiny oscillator study shares: tiny networks and a small audit, so that a run
# trains in about a second and audits in a few. `every` is the log and checkpoint interval.
TINY_SETTINGS = """\
[task_params]
episode_steps = 10
[set]
"algo.critic_hidden" = [16, 16]
"algo.model_hidden" = [16]
"algo.actor_hidden" = [8]
"algo.batch_size" = 32
"train.log_every" = {every}
"train.checkpoint_every" = {every}
"train.probe_states" = {probe_states}
[audit]
states = {states}
dt_grid = [0.05, 0.2]
slice_resolution = 5
"""


def tiny_study(head: str, variants: str, every: int = 10, probe_states: int = 16,
               states: int = 64) -> str:
    """A tiny oscillator study file: `head` (task, steps, seeds...), TINY_SETTINGS, then the
    `variants` tables."""
    settings = TINY_SETTINGS.format(every=every, probe_states=probe_states, states=states)
    return head + settings + variants


def run_serial(path, out, **expand):
    """The study file at `path` run into `out` in this process (hjbcheck.executors'
    SerialExecutor); its records. `expand`: budget, steps, seeds (hjbcheck.study.expand)."""
    from hjbcheck import study as hstudy
    from hjbcheck.executors import SerialExecutor

    study = hstudy.load_study(path)
    return hstudy.run_study(study, out, SerialExecutor(), hstudy.expand(study, out, **expand),
                            progress=False)


@pytest.fixture(scope="module")
def study_cache(tmp_path_factory):
    """A ground-truth cache directory for the module's studies, HJBCHECK_CACHE while the module
    runs (and what it was before, after)."""
    with pytest.MonkeyPatch.context() as mp:
        d = tmp_path_factory.mktemp("study-cache")
        mp.setenv("HJBCHECK_CACHE", str(d))
        yield d
