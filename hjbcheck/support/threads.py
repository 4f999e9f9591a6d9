"""The CPU thread count of a command: torch, BLAS/OpenMP, and the processes a command starts.

One thread is the default of `hjbcheck train`, `audit` and `groundtruth`: their matrices are
small (n + m up to a few dozen) and their networks narrow, so extra threads mostly add
synchronisation, which on a machine shared with another CPU-bound job costs far more than it
gains (the measurement is in docs/architecture.md, "Training, checkpoints and
resume"). `--threads N` asks for more.
"""

from __future__ import annotations

import argparse
import os
import sys

from hjbcheck.support.errors import UserError

__all__ = ["ENV_VARS", "add_argument", "set_threads"]

# Read when a BLAS or OpenMP runtime loads: in this process (libraries loaded later, such as
# scipy's own OpenBLAS) and in child processes (trajectory-optimisation workers).
ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def add_argument(p: argparse.ArgumentParser, note: str = "") -> None:
    """The `--threads N` option (default 1); `note` is appended to its help."""
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help=f"CPU threads of torch and BLAS (default 1){note}")


def set_threads(count: int, torch_too: bool = True) -> int:
    """Use `count` CPU threads in torch, the loaded BLAS/OpenMP libraries and child processes.

    Parameters
    ----------
    count : int
        Threads, >= 1 (UserError otherwise).
    torch_too : bool
        Also import torch to set its intra-op threads; a command that never runs torch
        (groundtruth) passes False, and torch is then set only if something imported it.

    Returns
    -------
    int
        The count.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise UserError(f"--threads must be >= 1, got {count}")
    for var in ENV_VARS:
        os.environ[var] = str(count)
    from threadpoolctl import threadpool_limits

    # Without `with`, the limit holds for the rest of the process.
    threadpool_limits(limits=count)
    if torch_too or "torch" in sys.modules:
        import torch

        torch.set_num_threads(count)
    return count
