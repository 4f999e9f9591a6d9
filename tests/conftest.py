"""Test-session settings shared by every test module."""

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
