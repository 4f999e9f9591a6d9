"""The inputs of `hjbcheck figures`, read for what they are rather than what a flag says.

An input is a run file (RUN.pt, with its audit directory <stem>-audit/ when there is one), an
audit directory (AUDIT_DIR/audit.json, with the run file beside it when there is one) or a study
directory (STUDY_DIR/results.json of `hjbcheck study`). The algorithm and the task come from the
files: a run file's "algo" and "task", an audit's task section and its critic section's
algorithm, seed and steps (`audit_run`), a study's variants. A label that names another
algorithm than its file's, or a run and an audit that disagree, is a UserError (one line).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hjbcheck.support.errors import UserError

__all__ = [
    "AUDIT_SOURCE",
    "RunInput",
    "StudyInput",
    "audit_algorithm",
    "audit_run",
    "check_label",
    "claimed_algorithm",
    "read",
    "run_labels",
]

# `hjbcheck audit` and `hjbcheck study` write the critic's source as "PATH (ALGO, seed S, N steps)",
# a baseline's followed by "; critic DESCRIPTION" (which critic is audited). The audit.json files
# written before the critic section had the algorithm, seed and steps as keys of their own
# have them only there.
AUDIT_SOURCE = re.compile(
    r"\((?P<algo>[A-Za-z0-9_-]+), seed (?P<seed>-?\d+), (?P<steps>\d+) steps\)(; critic .*)?$")

# The words by which a label names an algorithm, the more specific first ("VIP w/o VGI" names
# vip-novgi, not vip).
_CLAIMS = (
    ("vip-novgi", ("vip-novgi", "novgi", "no-vgi", "w/o vgi", "without vgi")),
    ("vip", ("vip",)),
    ("maddpg", ("maddpg",)),
    ("dpi", ("dpi",)),
    ("ipi", ("ipi",)),
    ("hjbppo", ("hjbppo", "hjb-ppo")),
    ("ctmbrl", ("ctmbrl", "ct-mbrl")),
)


def claimed_algorithm(label: str) -> str | None:
    """The registered algorithm a label names as a whole word (case-insensitive), or None."""
    text = label.lower()
    for name, words in _CLAIMS:
        for word in words:
            if re.search(rf"(?<![\w-]){re.escape(word)}(?![\w-])", text):
                return name
    return None


def check_label(label: str, algo: str | None, where) -> None:
    """UserError when `label` names another algorithm than the file's `algo`."""
    claimed = claimed_algorithm(label)
    if claimed is not None and algo is not None and claimed != algo:
        raise UserError(f"{where}: the label {label!r} says {claimed}, but the file is a run of "
                        f"{algo}; give the {claimed} run or another label")


@dataclass
class RunInput:
    """One run: its run file (loaded) and/or its audit.

    Attributes
    ----------
    where : str
        The path as given.
    algo : str or None
        The algorithm, from the run file or the audit's source (None: the audit names none).
    task_params : dict
    run : Run or None
    audit : Audit or None
        The analytic audit (None without one, or for a Monte-Carlo audit).
    audit_path : Path or None
        The audit.json read.
    label : str
    """

    where: str
    algo: str | None
    task_params: dict
    run: Any = None
    audit: Any = None
    audit_path: Path | None = None
    label: str = ""

    @property
    def files(self) -> list[str]:
        """The files this input was read from."""
        out = [str(self.run.path)] if self.run is not None else []
        return out + ([str(self.audit_path)] if self.audit_path is not None else [])


@dataclass
class StudyInput:
    """A study directory and its results.json (`hjbcheck study`).

    Attributes
    ----------
    path : Path
    results : dict
        results.json as written.
    name, task : str
    algos : dict
        {variant: algorithm}, in the study's order (the first is the baseline).
    audits : dict
        {(variant, seed): Audit} of the runs that finished, read from their audit.json (of an
        environment task: the Monte-Carlo audit.json's dict).
    """

    path: Path
    results: dict
    name: str
    task: str
    algos: dict
    audits: dict = field(default_factory=dict)

    def audit_path(self, variant: str, seed: int) -> Path:
        """A run's audit.json, by the study's layout (DIR/runs/<variant>/seed-<seed>/)."""
        return self.path / "runs" / variant / f"seed-{seed}" / "run-audit" / "audit.json"


# The keys of the critic section that name its run (hjbcheck.audit.sections.RunSource), their
# kinds and their groups in AUDIT_SOURCE.
_RUN_KEYS = {"algorithm": (str, "algo"), "seed": (int, "seed"), "steps": (int, "steps")}


def audit_run(critic: Any, where) -> dict:
    """The run an audit's critic section (its audit.json dict) names: {"algorithm", "seed",
    "steps"}, each None where it names none (a user's own critic).

    The section's keys of those names first; in a file without them (written before them),
    the critic's source line (AUDIT_SOURCE). UserError when a key is of the wrong kind or says
    another run than the source line.
    """
    if not isinstance(critic, dict):
        raise UserError(f"{where}: critic should be a mapping, not {str(critic)[:40]!r}")
    source = critic.get("source")
    match = AUDIT_SOURCE.search(source) if isinstance(source, str) else None
    out = {}
    for key, (kind, group) in _RUN_KEYS.items():
        said = None if match is None else kind(match[group])
        value = critic.get(key)
        if value is None:
            out[key] = said
            continue
        if type(value) is not kind:  # a bool is no seed, a float no step count
            raise UserError(f"{where}: critic.{key} should be "
                            f"{'a name' if kind is str else 'an integer'}, not "
                            f"{str(value)[:40]!r}; audit the run again (hjbcheck audit)")
        if said is not None and said != value:
            raise UserError(f"{where}: critic.{key} is {value!r} but critic.source says "
                            f"{said!r}; audit the run again (hjbcheck audit)")
        out[key] = value
    return out


def audit_algorithm(audit, where="audit.json") -> str | None:
    """The algorithm of the run an analytic Audit's critic names (`audit_run`), or None."""
    return audit_run(audit.critic.to_json(), where)["algorithm"]


def _check_audit_of(named: dict, run, run_path, audit_path) -> None:
    """UserError unless the run an audit names (`audit_run`) is the run file's."""
    if named["algorithm"] is not None and named["algorithm"] != run.algo_name:
        raise UserError(f"{audit_path} audits a {named['algorithm']} run, but {run_path} is a "
                        f"run of {run.algo_name}; audit the run again (hjbcheck audit)")
    said, have = (named["seed"], named["steps"]), (run.seed, run.steps)
    if None not in said and said != have:
        raise UserError(f"{audit_path} audits a run of seed {said[0]} at {said[1]} steps, but "
                        f"{run_path} is of seed {have[0]} at {have[1]} steps; audit the run "
                        "again (hjbcheck audit)")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not readable JSON ({exc})") from None


def _monte_carlo_critic(audit: dict) -> Any:
    """A Monte-Carlo audit.json's critic section (its top-level source in files from before
    it had one)."""
    return audit.get("critic", {"source": audit.get("source")})


def _audit(path: Path):
    """The analytic Audit of an audit.json, or None for a Monte-Carlo one."""
    from hjbcheck.audit.environment import MONTE_CARLO_SCHEMA
    from hjbcheck.audit.sections import read_audit

    d = _read_json(path)
    if isinstance(d, dict) and d.get("schema") == MONTE_CARLO_SCHEMA:
        return None
    try:
        return read_audit(path)
    except OverflowError:  # the reader's float() of a JSON integer beyond a float's range
        raise UserError(f"{path}: not a readable audit.json (a number beyond a float's "
                        "range)") from None


def _run_input(where: str, run_path: Path | None, audit_path: Path | None, device) -> RunInput:
    from hjbcheck.training.runfile import load_run

    run = load_run(run_path, device) if run_path is not None else None
    audit = _audit(audit_path) if audit_path is not None else None
    if run is None:
        if audit is None:
            raise UserError(f"{audit_path}: a Monte-Carlo audit without its run file; give "
                            "the run file")
        return RunInput(where=where, algo=audit_algorithm(audit, audit_path),
                        task_params=audit.task.params, audit=audit, audit_path=audit_path)
    algo, params = run.algo_name, run.task.params()
    if audit is not None:
        if audit.task.params != params:
            raise UserError(f"{audit_path} is the audit of another task than {run_path}; "
                            "audit the run again (hjbcheck audit)")
        _check_audit_of(audit_run(audit.critic.to_json(), audit_path), run, run_path, audit_path)
    elif audit_path is not None:  # a Monte-Carlo audit.json, read as its dict
        doc = _read_json(audit_path)
        _check_audit_of(audit_run(_monte_carlo_critic(doc), audit_path), run, run_path,
                        audit_path)
    return RunInput(where=where, algo=algo, task_params=params, run=run, audit=audit,
                    audit_path=audit_path)


def _study(path: Path) -> StudyInput:
    from hjbcheck.audit.sections import Audit
    from hjbcheck.study import SCHEMA

    results = _read_json(path / "results.json")
    if not isinstance(results, dict) or results.get("schema") != SCHEMA:
        raise UserError(f"{path / 'results.json'}: not the results of `hjbcheck study` (schema "
                        f"{SCHEMA})")
    try:
        header, records = results["study"], results["runs"]
        algos = dict(header["algos"])
        study = StudyInput(path=path, results=results, name=str(header["name"]),
                           task=str(header["task"]), algos=algos)
        finished = [(r["variant"], r["seed"]) for r in records if r["status"] == "ok"]
        # a seed names a directory (seed-<seed>): an integer, as `hjbcheck study` writes it
        if not all(isinstance(v, str) and type(s) is int and 0 <= s < 2**63 for v, s in finished):
            raise ValueError("a finished run's variant is not a name or its seed not a seed")
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path / 'results.json'}: malformed ({type(exc).__name__}: {exc})") \
            from None
    if not finished:
        raise UserError(f"{path}: no finished run in this study yet; nothing to draw")
    for variant, seed in finished:
        if variant not in algos:
            raise UserError(f"{path / 'results.json'}: run of an unknown variant {variant!r}")
        audit_path = study.audit_path(variant, seed)
        if not audit_path.is_file():
            raise UserError(f"{audit_path}: missing, though results.json lists the run as "
                            "finished; run the study again to audit it")
        audit = _audit(audit_path)
        task: str | None
        if isinstance(audit, Audit):
            task, named = audit.task.name, audit_run(audit.critic.to_json(), audit_path)
        else:  # an environment task's Monte-Carlo audit: its dict as written
            audit = _read_json(audit_path)
            params = audit.get("task")
            task = params.get("kind") if isinstance(params, dict) else None
            named = audit_run(_monte_carlo_critic(audit), audit_path)
        if task != study.task:
            raise UserError(f"{audit_path}: an audit of task {task!r}, but the "
                            f"study is of {study.task!r}")
        if named["algorithm"] is not None and named["algorithm"] != algos[variant]:
            raise UserError(f"{audit_path}: audits a {named['algorithm']} run, but variant "
                            f"{variant!r} of the study is {algos[variant]}")
        if named["seed"] is not None and named["seed"] != seed:
            raise UserError(f"{audit_path}: audits a run of seed {named['seed']}, but the "
                            f"study's run there is of seed {seed}")
        study.audits[(variant, seed)] = audit
    return study


def read(where: str, device="cpu") -> RunInput | StudyInput:
    """One input of `hjbcheck figures` (see the module docstring); UserError when it is none."""
    from hjbcheck.audit.result import default_out_dir

    path = Path(where)
    if not path.exists():
        raise UserError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "results.json").is_file():
            return _study(path)
        if (path / "audit.json").is_file():
            run = path.parent / f"{path.name.removesuffix('-audit')}.pt"
            has_run = path.name.endswith("-audit") and run.is_file()
            return _run_input(where, run if has_run else None, path / "audit.json", device)
        raise UserError(f"{path}: a directory with neither results.json (a study directory) "
                        "nor audit.json (an audit directory)")
    if path.name == "results.json":
        return _study(path.parent)
    if path.suffix == ".json":
        return _run_input(where, None, path, device)
    audit = default_out_dir(path) / "audit.json"
    return _run_input(where, path, audit if audit.is_file() else None, device)


def run_labels(inputs: list[RunInput], labels: list[str]) -> None:
    """Give each run input its label: `labels` in order (each checked against its file's
    algorithm), else the algorithm's name, with the seed or the path where two would clash."""
    if labels and len(labels) != len(inputs):
        raise UserError(f"--label was given {len(labels)} times for {len(inputs)} runs; give "
                        "one per run (study directories take none) or none")
    if labels:
        for item, label in zip(inputs, labels):
            check_label(label, item.algo, item.where)
            item.label = label
        if len(set(labels)) != len(labels):
            raise UserError("--label: two runs have the same label")
        return
    base = [item.algo or Path(item.where).stem for item in inputs]
    for item, name in zip(inputs, base):
        item.label = name
        if base.count(name) > 1:
            seed = item.run.seed if item.run is not None else None
            item.label = f"{name} seed {seed}" if seed is not None else f"{name} ({item.where})"
    labels_now = [item.label for item in inputs]
    for item in inputs:
        if labels_now.count(item.label) > 1:
            item.label = f"{item.label} ({item.where})"
