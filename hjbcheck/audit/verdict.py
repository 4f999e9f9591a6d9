"""Thresholds and the verdict: which audited numbers must be within which bounds.

Every check reads one number of the typed audit (hjbcheck.audit.sections.Audit; the path of
attributes and keys in the table below) and compares it with a threshold. Defaults exist for
the checks that every sound run must pass on the primary distribution ("trajectory", the states
the task's episodes visit); the others, and the "box" distribution, are reported and can be
given thresholds with `key=value` (command line: --threshold).

A check whose section was skipped (no policy, no models) is reported as skipped, not failed; a
check whose number is not finite (a diverging policy) fails.

Defaults and why:

- ground_truth.valid_fraction >= 0.95: the comparison must rest on (nearly) all of its states.
- ground_truth.hjb_residual_rel <= 1e-3: the ground truth must solve the task's own HJB equation
  (mean |R*| / mean |r| with the task's f, r and rho, on the worst of the trajectory, box and
  slice states). This is what catches a ground truth from a CARE solved without the discount
  shift or on another reward scale. LQR reaches ~1e-14; trajectory optimisation ~3e-5 on the
  oscillator's box (the control at t = 0 is extrapolated from the collocation points).
- value.rel_l2 <= 0.10, gradient.rel_l2 <= 0.10: the critic's value and gradient within 10 %.
  A 128x128 network fitted to the exact V and grad V reaches 1 to 5 % in seconds
  (benchmarks/results/vip-time-to-accuracy.md),
  so 10 % leaves room for training from data while failing a wrong gradient direction or scale.
- policy.rel_l2 <= 0.20: the greedy joint action within 20 % of u*.
- policy.return_gap <= 0.05: the policy's mean return under the task's random dt within 5 % of
  the optimal mean return (the exact LQR feedback itself loses < 1 % at the oscillator's dt).
- hjb_residual.rel_mean_abs <= 0.10: the critic's own residual along its policy (true model).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hjbcheck.audit.records import Skipped
from hjbcheck.audit.sections import PRIMARY, Audit, CheckOutcome, Verdict
from hjbcheck.support.errors import UserError

__all__ = [
    "CHECKS",
    "DEFAULT_THRESHOLDS",
    "Check",
    "evaluate",
    "parse_thresholds",
    "resolve_thresholds",
]


@dataclass(frozen=True)
class Check:
    """One threshold check: the number that `reads` names in the Audit, compared by `op`.

    `reads` walks attributes of the typed sections and keys of their dicts, e.g.
    ("value", "by_distribution", PRIMARY, "rel_l2") is audit.value.by_distribution[PRIMARY].
    """

    key: str
    reads: tuple[str, ...]
    op: str  # "<=" or ">="
    default: float | None
    doc: str


def _on(section: str, metric: str, dist: str = PRIMARY) -> tuple[str, ...]:
    return (section, "by_distribution", dist, metric)


CHECKS = {c.key: c for c in [
    Check("ground_truth.valid_fraction", _on("ground_truth", "valid_fraction"), ">=", 0.95,
          "share of trajectory states with valid ground truth"),
    Check("ground_truth.hjb_residual_rel",
          ("ground_truth", "self_check", "hjb_residual", "rel_mean_abs"), "<=", 1e-3,
          "mean |HJB residual| of the ground truth / mean |r| (task's f, r, rho), worst states"),
    Check("value.rel_l2", _on("value", "rel_l2"), "<=", 0.10, "relative L2 error of V"),
    Check("value.max_abs", _on("value", "max_abs"), "<=", None, "largest |V - V*|"),
    Check("gradient.rel_l2", _on("gradient", "rel_l2"), "<=", 0.10,
          "relative L2 error of grad V"),
    Check("gradient.cosine_mean", _on("gradient", "cosine_mean"), ">=", None,
          "mean cosine of grad V and grad V*"),
    Check("gradient.max_abs", _on("gradient", "max_abs"), "<=", None,
          "largest |grad V - grad V*|"),
    Check("policy.rel_l2", _on("policy", "rel_l2"), "<=", 0.20,
          "relative L2 error of u against u*"),
    Check("policy.return_gap", ("policy", "return_gap"), "<=", 0.05,
          "relative shortfall of the mean return (task's random dt) from the optimum"),
    Check("hjb_residual.rel_mean_abs", _on("hjb_residual", "rel_mean_abs"), "<=", 0.10,
          "mean |HJB residual| of the critic (true model) / mean |r|"),
    Check("hjb_residual.learned_rel_mean_abs",
          ("hjb_residual", "learned_model", "by_distribution", PRIMARY, "rel_mean_abs"), "<=",
          None, "mean |HJB residual| of the critic with the learned model / mean |r|"),
    Check("model.dynamics_rel_l2", _on("model", "dynamics_rel_l2"), "<=", None,
          "next-state error relative to the true displacement x' - x"),
    Check("model.jacobian_rel_l2", _on("model", "jacobian_rel_l2"), "<=", None,
          "one-step Jacobian error relative to its non-identity part"),
    Check("model.reward_rel_l2", _on("model", "reward_rel_l2"), "<=", None,
          "relative L2 error of the learned reward"),
    Check("model.reward_grad_rel_l2", _on("model", "reward_grad_rel_l2"), "<=", None,
          "relative L2 error of the learned reward's state gradient (VGI's reward term)"),
    Check("vgi_contraction.learned_max", ("vgi_contraction", "learned_max_in_dt_range"), "<=",
          None, "largest learned-model modulus at grid dt inside the task's dt range"),
    Check("vgi_contraction.fixed_point_learned_rel_l2",
          ("vgi_contraction", "fixed_point", "learned_rel_l2_at_task_dt"), "<=", None,
          "VGI fixed point with the learned model against grad V*, at the task's mean dt"),
    *[Check(f"box.{s}.{m}", _on(s, m, "box"), op, None, f"{s} {m} on the box states")
      for s, m, op in [("value", "rel_l2", "<="), ("gradient", "rel_l2", "<="),
                       ("gradient", "cosine_mean", ">="), ("policy", "rel_l2", "<=")]],
]}

DEFAULT_THRESHOLDS = {k: c.default for k, c in CHECKS.items() if c.default is not None}


def parse_thresholds(items) -> dict:
    """`key=value` strings to {key: float}; UserError on an unknown key or a bad number."""
    out = {}
    for item in items or ():
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep:
            raise UserError(f"threshold {item!r} is not key=value (e.g. gradient.rel_l2=0.05)")
        if key not in CHECKS:
            raise UserError(f"unknown threshold {key!r}; known: {', '.join(sorted(CHECKS))}")
        try:
            value = float(text)
        except ValueError:
            raise UserError(f"threshold {key} = {text!r} is not a number") from None
        if not np.isfinite(value):
            raise UserError(f"threshold {key} = {text!r} must be finite")
        out[key] = value
    return out


def resolve_thresholds(thresholds: dict | None) -> dict:
    """The defaults updated by the caller's thresholds (checked like parse_thresholds)."""
    merged = dict(DEFAULT_THRESHOLDS)
    for key, value in (thresholds or {}).items():
        if key not in CHECKS:
            raise UserError(f"unknown threshold {key!r}; known: {', '.join(sorted(CHECKS))}")
        merged[key] = float(value)
    return merged


def _lookup(audit: Audit, path: tuple[str, ...]) -> tuple[bool, Any]:
    """(measured, value); measured is False where a section on the path was skipped."""
    node: Any = audit
    for part in path:
        if isinstance(node, Skipped):
            return False, None
        if isinstance(node, dict):
            if part not in node:  # a distribution this audit did not draw
                return False, None
            node = node[part]
        else:
            node = getattr(node, part)
    return not isinstance(node, Skipped), node


def evaluate(audit: Audit, thresholds: dict) -> Verdict:
    """The verdict: every check with its number, threshold and outcome; pass; failed names."""
    checks = []
    for key in sorted(thresholds):
        check = CHECKS[key]
        limit = thresholds[key]
        measured, value = _lookup(audit, check.reads)
        if not measured:
            status, value = "skipped", None
        elif value is None:
            status = "fail"  # not finite
        else:
            ok = value <= limit if check.op == "<=" else value >= limit
            status = "pass" if ok else "fail"
        checks.append(CheckOutcome(name=key, op=check.op, threshold=limit, value=value,
                                   doc=check.doc, status=status))
    failed = [c.name for c in checks if c.status == "fail"]
    return Verdict(passed=not failed, failed=failed, checks=checks, thresholds=dict(thresholds))
