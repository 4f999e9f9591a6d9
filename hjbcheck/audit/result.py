"""AuditResult: the audit's typed sections (audit.json), its verdict, its slice maps and files."""

from __future__ import annotations

import time
from pathlib import Path

from hjbcheck.audit.residual_map import SliceMaps
from hjbcheck.audit.sections import SCHEMA, Audit, DtSweepSection, SweepCurve
from hjbcheck.support import files

__all__ = ["FIGURES", "SCHEMA", "AuditResult", "default_out_dir"]

# figure name -> file written by AuditResult.write (the names of schema /1: the gradient error
# map now has the value error map beside it)
FIGURES = {
    "residual_map": "residual_map.png",
    "gradient_error_map": "gradient_error_map.png",
    "contraction": "contraction.png",
    "dt_sweep": "dt_sweep.png",
}


def default_out_dir(run_path) -> Path:
    """RUN.pt's audit directory, next to it: <dir>/<stem>-audit."""
    run_path = Path(run_path)
    return run_path.parent / f"{run_path.stem}-audit"


class AuditResult:
    """What `audit_critic` found.

    Attributes
    ----------
    audit : Audit
        The typed sections (hjbcheck.audit.sections); audit.json is `audit.to_json()`.
    maps : SliceMaps
        The slice maps behind the figures (not part of audit.json).
    """

    def __init__(self, audit: Audit, maps: SliceMaps):
        self.audit = audit
        self.maps = maps

    def to_dict(self) -> dict:
        """The audit.json dictionary (a new one on every call)."""
        return self.audit.to_json()

    @property
    def passed(self) -> bool:
        return self.audit.verdict.passed

    @property
    def failed_checks(self) -> list:
        return list(self.audit.verdict.failed)

    def summary_table(self) -> str:
        """The terminal summary (text)."""
        from hjbcheck.audit.report import summary_table

        return summary_table(self.audit)

    def figures(self) -> dict:
        """{name: matplotlib Figure} of the figures this audit has data for."""
        from hjbcheck.audit import figures as audit_figures

        a, m = self.audit, self.maps
        title = f"{a.critic.source} · task {a.task.name}"
        names = a.task.names()
        slice_names = [names[d] for d in m.dims]
        others = [n for i, n in enumerate(names) if i not in m.dims]
        fixed = (" = ".join(others) + " = 0" if len(others) <= 6
                 else f"the other {len(others)} coordinates 0") if others else ""
        panels = {"fixed": fixed, "region": m.region, "title": title}
        out = {
            "residual_map": audit_figures.residual_map_figure(m.axes, slice_names, m.residual_true,
                                                     m.residual_learned, **panels),
            "gradient_error_map": audit_figures.error_map_figure(m.axes, slice_names, m.value_error,
                                               m.gradient_error, **panels),
        }
        c = a.vgi_contraction
        out["contraction"] = audit_figures.contraction_figure(
            c.dt_grid, {label: (k.max, k.p95) for label, k in c.curves().items()},
            c.paper_bound, a.task.dt_range, title=title)
        s = a.dt_sweep
        if isinstance(s, DtSweepSection):
            reference = ({"LQR law clip(-Kx), same hold": s.lqr_law.mean_return}
                         if isinstance(s.lqr_law, SweepCurve) else None)
            out["dt_sweep"] = audit_figures.dt_sweep_figure(
                s.dt_grid, {k: v.mean_return for k, v in s.policies.items()},
                s.mean_optimal_return,
                {k: v.random_dt.mean_return for k, v in s.policies.items()}, a.task.dt_range,
                reference=reference, title=title)
        return out

    def write(self, out_dir) -> dict:
        """Write audit.json, report.md and the PNG figures into out_dir, each atomically.

        Returns {name: path} of the files written. The time the figures and the report took
        is added to the timings (when the audit records timings) before audit.json is written.
        """
        from hjbcheck.audit.report import report_markdown
        from hjbcheck.support.plotting import save_png
        out_dir = Path(out_dir)
        t0 = time.perf_counter()
        written = {}
        pngs = {}
        for name, fig in self.figures().items():
            path = out_dir / FIGURES[name]
            save_png(fig, path)
            written[name] = path
            pngs[name] = FIGURES[name]
        if isinstance(self.audit.timings, dict):
            self.audit.timings["figures"] = round(time.perf_counter() - t0, 4)
        self.audit.figures = pngs
        report = report_markdown(self.audit)
        written["report"] = out_dir / "report.md"
        written["audit"] = out_dir / "audit.json"
        files.write_text(written["report"], report)
        files.write_json(written["audit"], self.audit.to_json())
        return written
