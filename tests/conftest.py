"""Test-session settings shared by every test module."""

import os

# Threaded BLAS makes the many small matrix operations of these tests orders of magnitude slower
# on a loaded 2-core machine; one thread each keeps the suite's time predictable.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch

torch.set_num_threads(1)
