"""The run file (run.pt): what a training run leaves behind, saved atomically and loaded safely.

A run file is a torch file of tensors and plain python only (format "hjbcheck.run/1"):

    format       "hjbcheck.run/1"
    algo         the algorithm's name in hjbcheck.algorithms.registry.ALGORITHMS
    seed         int
    steps        environment steps done (see hjbcheck.training.loop: one step advances every episode)
    task         task.params(); hjbcheck.tasks.from_params rebuilds the task
    config       {"train": TrainConfig (hjbcheck.training.config) as a dict, "algo": the algorithm config as a dict,
                 "preset": the preset's name or None (files before presets lack it)}
    state_dict   algo.state_dict(): networks, target networks, optimisers, counters, RNG state
    curves       {column: [float, ...]}: the training curves, one entry per log row
    versions     {"hjbcheck", "hjbcheck_source" (git commit), "torch", "numpy", "python",
                 "torch_threads", "blas_threads"}
    created      ISO 8601 UTC time of the save
    resume       the trainer's state for --resume (replay buffer, simulator RNG, episodes in
                 flight, accumulators), or None

It is read with torch.load(weights_only=True) only, so a file that would run code when
unpickled is refused, never executed. Every way a file can be wrong (missing, truncated, not a
run, another format version, a task or algorithm this version does not know, weights that do
not fit) raises UserError with one line.
"""

from __future__ import annotations

import datetime
import io
import pickle
import platform
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from analytic.problem import ProblemError
from hjbcheck import tasks
from hjbcheck.algorithms.protocol import Algorithm
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.support import files
from hjbcheck.support.config import from_dict, to_dict
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import Task
from hjbcheck.training.config import RunConfig, TrainConfig

__all__ = [
    "FORMAT",
    "Critic",
    "Run",
    "load_run",
    "read_run_file",
    "save_run",
    "versions",
]

FORMAT = "hjbcheck.run/1"


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


class Critic:
    """The learned value as a function of a state batch: (M, n) -> (M,).

    A numpy batch gives a numpy array (no autograd); a tensor gives a tensor that autograd can
    differentiate, on the algorithm's device.

    Parameters
    ----------
    algo : Algorithm
        The trained algorithm; its `value` is the critic.
    device : str or torch.device
        Where `algo`'s networks are.
    """

    def __init__(self, algo, device):
        self.algo = algo
        self.device = torch.device(device)

    def __call__(self, x):
        if isinstance(x, torch.Tensor):
            return self.algo.value(x.to(self.device))
        with torch.no_grad():
            xt = torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.get_default_dtype(),
                                 device=self.device)
            return self.algo.value(xt).cpu().double().numpy()


@dataclass
class Run:
    """A loaded (or just trained) run.

    Parameters
    ----------
    task : Task
        The task, rebuilt from its params().
    algo_name : str
        The algorithm's name in hjbcheck.algorithms.registry.ALGORITHMS.
    algo : Algorithm
        The algorithm with its weights loaded (.value, .value_grad, .policy, .act, .models).
    config : RunConfig
        ``config.train`` (TrainConfig) and ``config.algo`` (the algorithm's config).
    seed : int
        The training seed.
    steps : int
        The environment steps done.
    curves : dict of str -> list of float
        Training curves, one entry per log row (hjbcheck.training.curves).
    versions : dict of str -> str
        Library versions and torch's thread count at save time (`versions`).
    created : str
        ISO 8601 UTC time of the save.
    resume : dict or None
        The trainer's state for --resume.
    path : Path or None
        The run file it was loaded from or trained into; None for a run built in memory.
    device : str
        Where the algorithm's networks are.

    Attributes
    ----------
    critic : Critic
        The learned value V(x) of `algo` as a function of a state batch.
    """

    task: Task
    algo_name: str
    algo: Algorithm
    config: RunConfig
    seed: int
    steps: int
    curves: dict
    versions: dict
    created: str
    resume: dict | None = None
    path: Path | None = None
    device: str = "cpu"
    critic: Critic = field(init=False, repr=False)

    def __post_init__(self):
        self.critic = Critic(self.algo, self.device)


def versions() -> dict:
    """Versions of the libraries that produced a run, the git commit of the hjbcheck source
    (hjbcheck.support.provenance), and the thread counts (the same seed gives the same weights only at
    the same count: reductions are split by thread)."""
    from threadpoolctl import threadpool_info

    from hjbcheck.support import provenance

    blas = sorted({str(lib["num_threads"]) for lib in threadpool_info()
                   if lib.get("user_api") == "blas"})
    return {"hjbcheck": provenance.version(), "hjbcheck_source": provenance.source_commit(),
            "torch": str(torch.__version__), "numpy": str(np.__version__),
            "python": platform.python_version(), "torch_threads": str(torch.get_num_threads()),
            "blas_threads": ",".join(blas) or "none loaded"}


def save_run(path, *, task: Task, algo_name: str, algo: Algorithm, config: RunConfig, seed: int,
             steps: int, curves: dict, resume: dict | None = None) -> None:
    """Write a run file atomically (a reader sees the old file or the new one, never half).

    Parameters
    ----------
    path : str or Path
        The run file.
    task : Task
        The task trained on; stored as task.params().
    algo_name : str
        The algorithm's name in hjbcheck.algorithms.registry.ALGORITHMS.
    algo : Algorithm
        The algorithm; stored as algo.state_dict().
    config : RunConfig
        The run's [train] and [algo] settings.
    seed : int
        The training seed.
    steps : int
        The environment steps done.
    curves : dict of str -> list of float
        The training curves so far.
    resume : dict, optional
        The trainer's state for --resume; None for a run that cannot be resumed.
    """
    data = {
        "format": FORMAT,
        "algo": algo_name,
        "seed": int(seed),
        "steps": int(steps),
        "task": task.params(),
        "config": {"train": to_dict(config.train), "algo": to_dict(config.algo),
                   "preset": config.preset},
        "state_dict": algo.state_dict(),
        "curves": {k: [float(v) for v in vals] for k, vals in curves.items()},
        "versions": versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "resume": resume,
    }
    buf = io.BytesIO()
    torch.save(data, buf)
    files.write_bytes(path, buf.getvalue())


_FIELDS = {
    "algo": str, "seed": int, "steps": int, "task": dict, "config": dict, "state_dict": dict,
    "curves": dict, "versions": dict, "created": str,
}


def read_run_file(path, device="cpu") -> dict:
    """The raw dict of a run file, checked for format and fields; UserError otherwise.

    Nothing is rebuilt (no task, no networks): cheap where only the steps or the config are
    needed.

    Parameters
    ----------
    path : str or Path
        The run file.
    device : str or torch.device
        Where its tensors are loaded (torch.load's map_location).
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such run file")
    if not path.is_file():
        raise UserError(f"{path}: not a file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about foreign pickle protocols
            data = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" in str(exc).lower():
            raise UserError(
                f"{path}: refused: it holds python objects beyond tensors and plain data, and "
                "unpickling them could run code; hjbcheck reads run files with weights_only"
            ) from None
        raise UserError(f"{path}: not a readable run file (truncated or corrupt)") from None
    except Exception as exc:  # noqa: BLE001  torch raises RuntimeError, EOFError, KeyError... on bad bytes
        reason = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
        raise UserError(f"{path}: not a readable run file (truncated or corrupt: {reason})") from None
    if not isinstance(data, dict) or "format" not in data:
        raise UserError(f"{path}: a torch file, but not an hjbcheck run (no 'format' entry)")
    if not isinstance(data["format"], str):
        raise UserError(f"{path}: malformed run file: 'format' is not a string")
    if data["format"] != FORMAT:
        raise UserError(
            f"{path}: run format {data['format'][:80]!r}; this hjbcheck reads {FORMAT!r}"
        )
    for key, kind in _FIELDS.items():
        if not isinstance(data.get(key), kind) or (kind is int and isinstance(data[key], bool)):
            raise UserError(f"{path}: malformed run file: {key!r} missing or not a {kind.__name__}")
    for key in ("train", "algo"):
        if not isinstance(data["config"].get(key, {}), dict):
            raise UserError(f"{path}: malformed run file: 'config.{key}' is not a dict")
    if data.get("resume") is not None and not isinstance(data["resume"], dict):
        raise UserError(f"{path}: malformed run file: 'resume' is neither None nor a dict")
    _check_size(data, path)
    return data


# A pickle can hold one list many times over (a few bytes that nest it 60 deep with two
# references per level are 2^60 elements to anything that walks or prints them); real run
# files hold ~10^5 entries (curves, config, optimiser state) beside their tensors.
_MAX_ENTRIES = 10**8
_MAX_DEPTH = 64


def _check_size(data, path) -> None:
    """UserError unless the plain data (tensors aside), every reference counted, is at most
    _MAX_ENTRIES entries nested at most _MAX_DEPTH deep. Time linear in the distinct objects."""
    sizes: dict[int, int] = {}

    def size(obj, depth: int) -> int:
        if depth > _MAX_DEPTH:
            raise UserError(f"{path}: malformed run file: nested deeper than {_MAX_DEPTH}")
        if isinstance(obj, dict):
            children = [*obj.values(), *obj]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            children = list(obj)
        else:
            return 1
        if id(obj) not in sizes:
            sizes[id(obj)] = 1 + sum(size(c, depth + 1) for c in children)
            if sizes[id(obj)] > _MAX_ENTRIES:
                raise UserError(f"{path}: malformed run file: more than {_MAX_ENTRIES} entries "
                                "(references counted; no hjbcheck run has as many)")
        return sizes[id(obj)]

    size(data, 0)


def _reason(exc: BaseException) -> str:
    """An exception's message as one line (300 characters at most), or its type."""
    text = " ".join(str(exc).split())
    return text[:300] if text else type(exc).__name__


def load_run(path, device="cpu") -> Run:
    """Load a run file and rebuild its task and algorithm with the trained weights.

    Parameters
    ----------
    path : str or Path
        The run file.
    device : str or torch.device
        Where the networks go.

    Raises
    ------
    UserError
        Missing, truncated, foreign, unsafe or other-version files; unknown task or algorithm;
        weights that do not fit the rebuilt networks.
    """
    path = Path(path)
    data = read_run_file(path, device)
    try:
        task = tasks.from_params(data["task"])
    except ProblemError as exc:
        raise UserError(f"{path}: cannot rebuild the run's task: {_reason(exc)}") from None
    except Exception as exc:  # noqa: BLE001  a task's constructor on values it never checked
        raise UserError(f"{path}: cannot rebuild the run's task: {_reason(exc)}") from None
    if data["algo"] not in ALGORITHMS:
        raise UserError(f"{path}: unknown algorithm {data['algo'][:80]!r}; known: "
                        f"{', '.join(ALGORITHMS)}")
    spec = ALGORITHMS[data["algo"]]
    cfg = data["config"]
    # Keys the file predates keep the behaviour it was trained with.
    try:
        config = RunConfig(train=from_dict(TrainConfig, cfg.get("train", {}), "train"),
                           algo=spec.make_config({**spec.run_file_fallbacks,
                                                  **cfg.get("algo", {})}),
                           preset=cfg.get("preset"))
    except UserError as exc:
        # One line, however the file's value prints (a tensor's repr has several).
        raise UserError(f"{path}: config does not fit this hjbcheck: "
                        f"{' '.join(str(exc).split())[:300]}") from None
    try:
        algo = spec.build(task, config.algo, seed=data["seed"], device=device)
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001  e.g. a seed torch cannot take
        raise UserError(f"{path}: cannot rebuild the {data['algo']} networks: "
                        f"{_reason(exc)}") from None
    try:
        algo.load_state_dict(data["state_dict"])
    except Exception as exc:  # noqa: BLE001  any failure here is a state dict that does not fit
        raise UserError(f"{path}: weights do not fit the {data['algo']} networks: "
                        f"{_reason(exc)}") from None
    return Run(task=task, algo_name=data["algo"], algo=algo, config=config, seed=data["seed"],
               steps=data["steps"], curves=data["curves"], versions=data["versions"],
               created=data["created"], resume=data.get("resume"), path=path,
               device=str(device))

