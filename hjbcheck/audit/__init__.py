"""The audit: a critic (and its policy and models) against ground truth.

One concept per module; each section of audit.json is built beside its maths:

- core.py          audit_critic: checks the settings (AuditOptions) and runs the parts below
- callables.py     user critics, policies and models on numpy or torch, autograd or central
                   differences, called in chunks (Audited: everything an audit evaluates)
- trajectories.py  optimal trajectories (LQR closed loop, trajectory optimisation, closed form)
- reference.py     the state distributions ("trajectory", "box", the 2-D slice, the fixed-point
                   paths), the ground truth on them (hjbcheck.groundtruth), the ground_truth
                   section
- cache.py         the ground-truth cache, keyed by task, states and method settings
- metrics.py       relative L2, cosine and max errors
- accuracy.py      the value, gradient, policy and model sections: learned against true
- residual_map.py  the HJB residual of the critic (true and learned model), slice maps, the
                   ground truth's self-check; the hjb_residual section
- contraction.py   the VGI contraction modulus, the paper's bound, the log-norm condition and
                   the VGI fixed point along trajectories; the vgi_contraction section
- dt_sweep.py      returns of policies against the optimal return, per dt; the dt_sweep section
- verdict.py       thresholds (defaults documented there) and the verdict
- records.py       typed JSON records (Record, Skipped, Sampled, PerDistribution, Document):
                   how a section is written to and read from JSON
- sections.py      the audit result as typed sections (one record per audit.json section,
                   the primary distribution, AuditSettings), read_audit
- result.py        AuditResult: the typed audit, its slice maps, summary, files
- report.py        the summary table and report.md
- environment/     the audit of environment tasks (no analytic truth): Monte-Carlo value and
                   gradient, model-based sections, typed audit.json, report, write_audit

The Python entry point is `hjbcheck.audit_critic` (hjbcheck.audit.core.audit_critic); the command
`hjbcheck audit RUN.pt` is hjbcheck.commands.audit.
"""

from hjbcheck.audit.core import audit_critic
from hjbcheck.audit.result import SCHEMA, AuditResult
from hjbcheck.audit.sections import Audit, AuditSettings, read_audit
from hjbcheck.audit.verdict import CHECKS, DEFAULT_THRESHOLDS

__all__ = ["CHECKS", "DEFAULT_THRESHOLDS", "SCHEMA", "Audit", "AuditResult", "AuditSettings",
           "audit_critic", "read_audit"]
