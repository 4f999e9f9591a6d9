"""AuditResult: the audit's numbers (the audit.json dictionary), its verdict and its files."""

from __future__ import annotations

import copy
import time
from pathlib import Path

from hjbcheck import io as hio

__all__ = ["FIGURES", "SCHEMA", "AuditResult"]

SCHEMA = "hjbcheck.audit/1"

# figure name -> file written by AuditResult.write
FIGURES = {
    "residual_map": "residual_map.png",
    "gradient_error_map": "gradient_error_map.png",
    "contraction": "contraction.png",
    "dt_sweep": "dt_sweep.png",
}


class AuditResult:
    """What `audit_critic` found.

    Attributes
    ----------
    data : dict
        The audit.json dictionary (schema "hjbcheck.audit/1").
    arrays : dict
        The slice maps behind the figures (not part of audit.json).
    """

    def __init__(self, data: dict, arrays: dict):
        self.data = data
        self.arrays = arrays

    def to_dict(self) -> dict:
        """A deep copy of the audit.json dictionary."""
        return copy.deepcopy(self.data)

    @property
    def passed(self) -> bool:
        return bool(self.data["verdict"]["pass"])

    @property
    def failed_checks(self) -> list:
        return list(self.data["verdict"]["failed"])

    def summary_table(self) -> str:
        """The terminal summary (text)."""
        from hjbcheck.audit.report import summary_table

        return summary_table(self.data)

    def figures(self) -> dict:
        """{name: matplotlib Figure} of the figures this audit has data for."""
        from hjbcheck import figures as figs

        d, a = self.data, self.arrays
        out = {}
        if "residual_true" in a:
            out["residual_map"] = figs.residual_map_figure(
                a["slice_axes"], a["slice_dims"], a["residual_true"], a.get("residual_learned"))
            out["gradient_error_map"] = figs.gradient_error_figure(
                a["slice_axes"], a["slice_dims"], a["gradient_error"])
        c = d["vgi_contraction"]
        curves = {"true map": (c["true"]["max"], c["true"]["p95"]),
                  "first-order map": (c["first_order"]["max"], c["first_order"]["p95"])}
        if "skipped" not in c["learned"]:
            curves["learned model"] = (c["learned"]["max"], c["learned"]["p95"])
        out["contraction"] = figs.contraction_figure(c["dt_grid"], curves, c["paper_bound"],
                                                     d["task"]["dt_range"])
        s = d["dt_sweep"]
        if "skipped" not in s:
            out["dt_sweep"] = figs.dt_sweep_figure(
                s["dt_grid"], {k: v["mean_return"] for k, v in s["policies"].items()},
                s["mean_optimal_return"],
                {k: v["random_dt"]["mean_return"] for k, v in s["policies"].items()},
                d["task"]["dt_range"])
        return out

    def write(self, out_dir) -> dict:
        """Write audit.json, report.md and the PNG figures into out_dir, each atomically.

        Returns {name: path} of the files written. The time the figures and the report took
        is added to the timings (when the audit records timings) before audit.json is written.
        """
        from hjbcheck.audit.report import report_markdown
        from hjbcheck.figures import save_png

        out_dir = Path(out_dir)
        t0 = time.perf_counter()
        written = {}
        pngs = {}
        for name, fig in self.figures().items():
            path = out_dir / FIGURES[name]
            save_png(fig, path)
            written[name] = path
            pngs[name] = FIGURES[name]
        if "timings" in self.data:
            self.data["timings"]["figures"] = round(time.perf_counter() - t0, 4)
        self.data["figures"] = pngs
        report = report_markdown(self.data)
        written["report"] = out_dir / "report.md"
        written["audit"] = out_dir / "audit.json"
        hio.write_text(written["report"], report)
        hio.write_json(written["audit"], self.data)
        return written
