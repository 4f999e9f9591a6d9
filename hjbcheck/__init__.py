"""hjbcheck: train continuous-time multi-agent critics (VIP) and audit them against ground truth."""

from hjbcheck.audit.core import audit_critic

__all__ = ["audit_critic"]
