"""The audit of environment tasks: no analytic truth, so Monte-Carlo references and the simulator.

A run of a task without a closed form, LQR or trajectory optimisation (the MPE and MuJoCo tasks;
an analytic task through its environment adapter) is audited against its own simulator:

- monte_carlo.py         the value of the run's deterministic policy by rollouts: under the
                         task's own law (the primary reference) and its continuous-time
                         limit, each with its uncertainty
- return_differences.py  its gradient by central differences of those returns with common
                         random numbers, or skipped where it cannot judge
- references.py          which references apply to a run, and the critic against them
                         (`audit_run`)
- finite_differences.py  the simulator's drift and one-step Jacobian by differences, with the
                         error of each from halving its step
- pathwise.py            the gradient of the policy's return by forward sensitivities along
                         recorded rollouts (no differences of returns), with its uncertainty
                         and its agreement with the finite differences
- repeats.py             how many rollouts per state the two gradient references take: a
                         fixed count, or auto until the stated uncertainty reaches a target
- model_sections.py      the HJB residual, learned-model accuracy, VGI contraction and dt sweep
                         at the same states (`audit_environment`: every section)
- baselines.py           the trivial baselines beside every number: the best constant
                         critic and the skill over it, the zero action's and the task's
                         scripted policy's returns on the same rollouts, paired
- sections.py            audit.json as typed sections (schema MONTE_CARLO_SCHEMA), on the
                         analytic audit's record engine
- report.py              report.md, the terminal summary and the figures
- writer.py              `write_audit`: check, measure, render, then write audit.json, report.md
                         and the figures

`write_audit` is the entry point of `hjbcheck audit RUN.pt` and of a study's environment runs.
"""

from hjbcheck.audit.environment.model_sections import audit_environment
from hjbcheck.audit.environment.sections import MONTE_CARLO_SCHEMA, MonteCarloAudit
from hjbcheck.audit.environment.writer import (
    DEFAULT_DT,
    DEFAULT_REPEATS,
    DEFAULT_STATES,
    write_audit,
)

__all__ = ["DEFAULT_DT", "DEFAULT_REPEATS", "DEFAULT_STATES", "MONTE_CARLO_SCHEMA",
           "MonteCarloAudit", "audit_environment", "write_audit"]
