"""The probes' shared cache: where they keep their references (`$PROBE_OUT`, default
runs/probes), how a reference file is named, pickled in and out, and which of a pathwise
reference's states are trusted (not terminated, stated uncertainty below their norm)."""
import os
import pickle

import numpy as np

OUT = os.environ.get("PROBE_OUT", "runs/probes")


def reference_path(tag: str, kind: str = "ref") -> str:
    """A probe tag's cache file: kind "ref", the references (states, Monte-Carlo value,
    pathwise gradient); "regression", the value regression's training targets."""
    os.makedirs(OUT, exist_ok=True)
    return os.path.join(OUT, f"{kind}_{tag}.pkl")


def run_tag(run_path: str) -> str:
    """The probe's tag of a fixed policy taken from a run file, default task parameters."""
    return "default_" + run_path.replace("/", "_")


def load(path: str):
    with open(path, "rb") as fh:
        return pickle.load(fh)


def dump(obj, path: str) -> None:
    with open(path, "wb") as fh:
        pickle.dump(obj, fh)


def trusted(pw) -> np.ndarray:
    """States of a PathwiseGradient that a comparison can use: not terminated, and a stated
    uncertainty below the state's gradient norm (on default.pt one state fails it: the
    closed loop expands there, 264 +- 3200)."""
    norm = np.linalg.norm(pw.grad, axis=1)
    return ~pw.terminated & (np.linalg.norm(pw.uncertainty, axis=1) < norm)
