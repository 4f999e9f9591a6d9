"""Studies: train and audit every (variant, seed) run of a study file and aggregate their audits
per variant (`hjbcheck study FILE --out DIR`, hjbcheck.commands.study).

The pipeline, one module each:

- `spec`: the study file (its format, checks, seeds and budget) -> `Study`
- `jobs`: a study's expansion into one `Job` per (variant, seed), settings merged and checked
- `execute`: one run on a worker (train or resume, audit, its record), resuming and reusing
- `environment`: an environment task's audit (Monte-Carlo, and the policy's returns)
- `results`: each run's metrics, the aggregate per variant, the results files
- `runner`: the jobs on an executor, the study directory's lock, signals and interruption

Exit status of the command: 0 when every run succeeded, 1 when some failed (the results are
written either way), 2 bad input (nothing run), 130 or 143 interrupted.
"""

from hjbcheck.study.environment import POLICY_RETURN
from hjbcheck.study.execute import execute, finished_metrics, job_state, reuse_finished
from hjbcheck.study.jobs import Job, expand, variant_sections
from hjbcheck.study.results import METRICS, SCHEMA, aggregate, read_metrics, write_results
from hjbcheck.study.runner import RunProgress, StudyInterrupted, run_jobs, run_study, study_lock
from hjbcheck.study.spec import BUDGETS, Study, Variant, load_study, parse_seeds, study_steps

__all__ = [
    "BUDGETS",
    "METRICS",
    "POLICY_RETURN",
    "SCHEMA",
    "Job",
    "RunProgress",
    "Study",
    "StudyInterrupted",
    "Variant",
    "aggregate",
    "execute",
    "expand",
    "finished_metrics",
    "job_state",
    "load_study",
    "parse_seeds",
    "read_metrics",
    "reuse_finished",
    "run_jobs",
    "run_study",
    "study_lock",
    "study_steps",
    "variant_sections",
    "write_results",
]
