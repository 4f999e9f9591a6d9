"""hjbcheck: train continuous-time multi-agent critics (VIP) and audit them against ground truth.

The layout (docs/architecture.md, "Layout"): commands/ over figures/, study/, audit/ and
training/, over algorithms/, groundtruth, tasks/ and support/; analytic/ beside the package
holds the ground truth that needs no torch. The Python entry point is `audit_critic`.
"""

__all__ = ["audit_critic"]


def __getattr__(name: str):
    # Imported on first use, so that `import hjbcheck` (and the command line's --help) does not
    # load torch.
    if name == "audit_critic":
        from hjbcheck.audit.core import audit_critic

        return audit_critic
    raise AttributeError(f"module 'hjbcheck' has no attribute {name!r}")
