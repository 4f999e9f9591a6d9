"""Test-session settings shared by every test module."""

import os

# Threaded BLAS makes the many small matrix operations of these tests orders of magnitude slower
# on a loaded 2-core machine; one thread each keeps the suite's time predictable.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch
from hypothesis import settings

torch.set_num_threads(1)

# The same examples on every run, so that CI on a clean clone is reproducible (and a failure is
# one that can be rerun); HYPOTHESIS_PROFILE=explore draws fresh examples each run.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
