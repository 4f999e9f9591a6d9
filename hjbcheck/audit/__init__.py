"""The audit: a critic (and its policy and models) against ground truth.

One concept per module:

- callables.py     user critics, policies and models on numpy or torch; autograd or central
                   differences
- trajectories.py  optimal trajectories (LQR closed loop, trajectory optimisation, closed form)
- reference.py     the state distributions ("trajectory", "box", the 2-D slice, the fixed-point
                   paths) and the ground truth on them (hjbcheck.groundtruth)
- cache.py         the ground-truth cache, keyed by task, states and method settings
- metrics.py       relative L2, cosine and max errors
- residual_map.py  the HJB residual of the critic (true and learned model), slice maps
- contraction.py   the VGI contraction modulus, the paper's bound, the log-norm condition and
                   the VGI fixed point along trajectories
- dt_sweep.py      returns of policies against the optimal return, per dt
- verdict.py       thresholds (defaults documented there) and the verdict
- sections.py      the audit result as typed sections (one dataclass per audit.json section,
                   to_json/from_json, the primary distribution, AuditSettings), read_audit
- result.py        AuditResult: the typed audit, its slice maps, summary, files
- report.py        the summary table and report.md
- core.py          audit_critic, which runs all of it
- environment/     the audit of environment tasks (no analytic truth): Monte-Carlo value and
                   gradient, model-based sections, typed audit.json, report, write_audit
- command.py       `hjbcheck audit RUN.pt`

The Python entry point is `hjbcheck.audit_critic` (hjbcheck.audit.core.audit_critic).
"""

from hjbcheck.audit.core import audit_critic
from hjbcheck.audit.result import SCHEMA, AuditResult
from hjbcheck.audit.sections import Audit, AuditSettings, read_audit
from hjbcheck.audit.verdict import CHECKS, DEFAULT_THRESHOLDS

__all__ = ["CHECKS", "DEFAULT_THRESHOLDS", "SCHEMA", "Audit", "AuditResult", "AuditSettings",
           "audit_critic", "read_audit"]
