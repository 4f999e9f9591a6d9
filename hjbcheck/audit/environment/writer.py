"""The Monte-Carlo audit of a run, written: audit.json, report.md and the figures.

`write_audit` is the one way an environment task's audit is made and written: `hjbcheck audit
RUN.pt` of a task without analytic truth calls it, and so does a study's run of such a task. It
checks its settings, measures every section (model_sections.audit_environment), renders the
report and the figures, and only then writes, each file atomically and audit.json last, so that
an audit.json on disk always has its report and figures beside it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

from hjbcheck.audit.environment.model_sections import MAX_SWEEP_STEPS, audit_environment
from hjbcheck.audit.environment.report import figures, report_markdown
from hjbcheck.audit.environment.sections import (
    MonteCarloAudit,
    MonteCarloCritic,
    MonteCarloSettings,
)
from hjbcheck.audit.sections import RunSource
from hjbcheck.support import files
from hjbcheck.support.errors import UserError

__all__ = ["DEFAULT_DT", "DEFAULT_GRADIENT_REPEATS", "DEFAULT_REPEATS", "DEFAULT_STATES",
           "FD_MAX_COORDINATES",
           "GRADIENT_CHOICES", "check_settings", "gradient_methods", "parse_repeats",
           "write_audit"]


# The Monte-Carlo audit's defaults (`hjbcheck audit`'s --mc-states, --mc-dt and --mc-repeats,
# a study's [audit] mc_states, mc_dt and mc_repeats). "auto": rollouts per state until the
# value's stated uncertainty is at most 2% (monte_carlo.TARGET_UNCERTAINTY).
DEFAULT_STATES = 32
DEFAULT_DT = 0.01
DEFAULT_REPEATS = "auto"
# `--gradient-repeats` (a study's [audit] gradient_repeats): rollouts per state of both
# gradient references; "auto" doubles them where needed until each one's stated uncertainty is
# at most 10% of ||grad V|| (hjbcheck.audit.environment.repeats).
DEFAULT_GRADIENT_REPEATS: int | str = 16

# ``--gradient``: which gradient references the audit takes. The finite differences cost 6 n
# rollouts per state over a horizon twice the value's: above 20 coordinates (the ant's 29) the
# default leaves them to the pathwise gradient, one rollout per state and repeat.
GRADIENT_CHOICES = ("auto", "both", "pathwise", "finite-differences", "none")
FD_MAX_COORDINATES = 20


def gradient_methods(choice: str, state_dim: int) -> tuple[bool, bool]:
    """(finite differences, pathwise) for a ``--gradient`` choice on a task of `state_dim`
    coordinates; UserError for an unknown choice.

    Parameters
    ----------
    choice : str
        One of GRADIENT_CHOICES.
    state_dim : int
        The task's state dimension n ("auto": finite differences only where n <= 20).
    """
    if choice not in GRADIENT_CHOICES:
        raise UserError(f"--gradient must be one of {', '.join(GRADIENT_CHOICES)}, got "
                        f"{choice!r}")
    if choice == "auto":
        return state_dim <= FD_MAX_COORDINATES, True
    return choice in ("both", "finite-differences"), choice in ("both", "pathwise")


def parse_repeats(value, option: str = "--mc-repeats") -> int | str:
    """A repeats setting: "auto", or an integer >= 1 (an int or its text); UserError (one
    line, naming `option`) otherwise.

    Parameters
    ----------
    value : int or str
    option : str
        How the error names the setting.
    """
    if isinstance(value, str) and value.strip() == "auto":
        return "auto"
    try:
        count = int(value) if not isinstance(value, (bool, float)) else None
    except ValueError:
        count = None
    if count is None or count < 1:
        raise UserError(f"{option} must be 'auto' or an integer >= 1, got {value!r}")
    return count


def check_settings(states: int, dt: float, repeats: int | str = DEFAULT_REPEATS,
                   gradient_repeats: int | str = DEFAULT_GRADIENT_REPEATS) -> None:
    """UserError (one line) unless there is at least one state, the continuous-time
    reference's dt is a positive number and both repeats are "auto" or a count (>= 1, the
    gradient's >= 2: the pathwise gradient's standard error needs two); the command line
    checks this before it loads the run.

    Parameters
    ----------
    states : int
        States of the Monte-Carlo audit (``--mc-states``).
    dt : float
        Decision interval of the continuous-time reference's rollouts (``--mc-dt``).
    repeats : int or "auto"
        Rollouts per state under the task's law (``--mc-repeats``).
    gradient_repeats : int or "auto"
        Rollouts per state of the gradient references (``--gradient-repeats``).
    """
    if states < 1 or not (math.isfinite(dt) and dt > 0):
        raise UserError(f"--mc-states must be >= 1 and --mc-dt positive, got {states} "
                        f"and {dt}")
    parse_repeats(repeats)
    if parse_repeats(gradient_repeats, "--gradient-repeats") == 1:
        raise UserError("--gradient-repeats must be 'auto' or an integer >= 2 (a standard "
                        "error needs two rollouts), got 1")


def _check_dts(task, dt: float, model_dts, sweep_dts) -> None:
    """UserError for a dt the audit would step for hours: longer than its horizon (a simulator
    steps a dt in frames; the return sees nothing past the horizon), or a continuous-time
    reference's dt whose rollouts exceed the sweep's step limit."""
    horizon = math.log(1e3) / task.rho  # audit_environment's (tail_tolerance 1e-3)
    for option, dts in (("--mc-dt", [dt]), ("--model-dts", model_dts or []),
                        ("--sweep-dt", sweep_dts or [])):
        if max(dts, default=0.0) > horizon:
            raise UserError(f"{option} {max(dts):g} is longer than the audit's horizon "
                            f"({horizon:.3g} s = ln(1000) / rho); give dt values below it")
    steps = horizon / dt  # the continuous-time reference's rollouts at the finer dt
    if steps > MAX_SWEEP_STEPS:
        raise UserError(f"--mc-dt {dt:g} takes {steps:.3g} steps per rollout over the "
                        f"continuous-time reference's {horizon:.3g} s horizon; the audit "
                        f"allows {MAX_SWEEP_STEPS:g} (--mc-dt >= {horizon / MAX_SWEEP_STEPS:.2g})")


def _source(run, source) -> RunSource:
    if isinstance(source, RunSource):
        return source
    if source is None:
        if run.path is None:
            raise ValueError("write_audit: the run has no path; give source")
        source = run.path
    return RunSource.of(source, run)


def write_audit(run, out_dir, *, states: int = DEFAULT_STATES, dt: float = DEFAULT_DT,
                repeats: int | str = DEFAULT_REPEATS, seed: int = 0, progress: bool = False,
                model_dts: Sequence[float] | None = None,
                sweep_dts: Sequence[float] | None = None, gradient: str = "auto",
                gradient_repeats: int | str = DEFAULT_GRADIENT_REPEATS,
                source: RunSource | str | os.PathLike | None = None) -> MonteCarloAudit:
    """Audit a run of a task without analytic truth and write audit.json, report.md and the
    figures (contraction.png, dt_sweep.png) into `out_dir`.

    The critic is compared with the Monte-Carlo value of the run's own deterministic policy
    under the task's law (the primary reference; the continuous-time limit beside it where it
    applies) and its finite-difference gradient, at `states` states along its trajectories
    (hjbcheck.audit.environment.references), and the
    model-based sections (HJB residual, learned-model accuracy, VGI contraction, dt sweep) are
    measured at the same states (hjbcheck.audit.environment.model_sections.audit_environment).
    Every setting is checked and every file rendered before anything is written; each file is
    written atomically, audit.json (schema MONTE_CARLO_SCHEMA) last.

    Parameters
    ----------
    run : hjbcheck.training.runfile.Run
        The loaded run (an analytic task is stepped through its environment adapter).
    out_dir : str or os.PathLike
        The audit directory (created with its parents where missing).
    states : int
        States of the audit, sampled along the run's policy (``--mc-states``), >= 1
        (default DEFAULT_STATES).
    dt : float
        Decision interval of the continuous-time reference's rollouts, checked at 2 dt
        (``--mc-dt``); positive, at most the audit's horizon ln(1000) / rho (default
        DEFAULT_DT).
    repeats : int or "auto"
        Rollouts per state under the task's law for the value (``--mc-repeats``; "auto": until
        its stated uncertainty is at most 2%, DEFAULT_REPEATS).
    seed : int
        Seeds the states, the rollouts and the simulator's differences (``--seed``), >= 0.
    progress : bool
        A progress line per section with an ETA on stderr.
    model_dts : sequence of float, optional
        dt grid of the learned-model accuracy and VGI contraction sections
        (``--model-dts``); default: dt_min / 2, dt_min, the middle, dt_max, 1.5 and 2 dt_max
        of the task's range (model_sections.default_dts).
    sweep_dts : sequence of float, optional
        Fixed dt of the return sweep (``--sweep-dt``); default as `model_dts`.
    gradient : str
        The gradient references (``--gradient``, `gradient_methods`): auto (default), both,
        pathwise, finite-differences or none.
    gradient_repeats : int or "auto"
        Rollouts per state of both gradient references (``--gradient-repeats``, >= 2; "auto":
        doubled where needed until each one's stated uncertainty is at most 10% of
        ||grad V||; default DEFAULT_GRADIENT_REPEATS).
    source : RunSource, str or os.PathLike, optional
        The run file as audit.json's source and critic sections name it: a RunSource, or the
        path the run was loaded from, as given; default the run's own path (``run.path``).

    Returns
    -------
    MonteCarloAudit
        The typed document; ``to_json()`` is what audit.json holds.

    Raises
    ------
    UserError
        For a setting out of range (one line; nothing written).
    """
    from hjbcheck.support.plotting import render  # matplotlib: only once there is something to draw

    check_settings(states, dt, repeats, gradient_repeats)
    repeats = parse_repeats(repeats)
    gradient_repeats = parse_repeats(gradient_repeats, "--gradient-repeats")
    if seed < 0:  # numpy's generators take non-negative seeds only
        raise UserError(f"--seed must be >= 0, got {seed}")
    _check_dts(run.task, dt, model_dts, sweep_dts)
    finite, pathwise = gradient_methods(gradient, run.task.state_dim)
    sections = audit_environment(run, count=states, dt=dt, seed=seed,
                                 repeats=None if repeats == "auto" else int(repeats),
                                 model_dts=model_dts, sweep_dts=sweep_dts, gradient=finite,
                                 pathwise=pathwise, progress=progress,
                                 gradient_repeats=None if gradient_repeats == "auto"
                                 else int(gradient_repeats))
    named = _source(run, source)
    audit = MonteCarloAudit(
        # "source" as the /1 layout had it; "critic" as the analytic audit.json's critic section
        task=run.task.params(), source=named.line,
        critic=MonteCarloCritic(source=named.line, **named.keys()),
        settings=MonteCarloSettings(states=states, repeats=repeats, dt=dt, seed=seed,
                                    gradient_repeats=gradient_repeats,
                                    model_dts=sections.vgi_contraction.dt_grid,
                                    sweep_dts=sections.dt_sweep.dt_grid),
        sections=sections)
    report = report_markdown(audit, run.task.name)
    pngs = {name: render(fig, ("png",))["png"]
            for name, fig in figures(audit, run.task.name).items()}
    doc = audit.to_json()
    out_dir = Path(out_dir)
    for name, data in pngs.items():
        files.write_bytes(out_dir / f"{name}.png", data)
    files.write_text(out_dir / "report.md", report)
    files.write_json(out_dir / "audit.json", doc)
    return audit
