"""The audit's figures: slice maps (HJB residual, value and gradient errors), VGI contraction,
dt sweeps.

Each function takes plain arrays and returns a Figure (hjbcheck.support.plotting.new_figure).
The audit report, `hjbcheck figures` (hjbcheck.figures.run, hjbcheck.figures.study) and the
paper's figure scripts (paper_figs/) share them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure

from hjbcheck.support.plotting import TRUTH_COLOUR, new_figure

__all__ = [
    "contraction_figure",
    "dt_sweep_figure",
    "error_map_figure",
    "residual_map_figure",
    "shared_limit",
    "slice_map",
]


def _mark_region(ax, points) -> None:
    """Outline the convex hull of points (K, 2) (a scatter where there is no 2-D hull)."""
    from scipy.spatial import ConvexHull, QhullError

    points = np.asarray(points, dtype=float)
    label = "trajectory states (projected)"
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        ax.plot(points[:, 0], points[:, 1], "k.", ms=2, label=label)
        return
    ring = np.append(hull.vertices, hull.vertices[0])
    ax.plot(points[ring, 0], points[ring, 1], "k--", lw=1.2, label=label)


def slice_map(ax, axes: np.ndarray, values: np.ndarray, names, title: str,
              diverging: bool = True, limit: float | None = None, region=None):
    """Draw a (R, R) map over the slice axes (2, R) on `ax`; returns the mappable.

    values[a, b] is at (axes[0][a], axes[1][b]); NaN (no valid ground truth) stays blank.
    A diverging map is centred at 0 (residuals have a sign) over [-limit, limit]; otherwise a
    sequential one over [0, limit]. limit defaults to the map's own largest |value|; panels that
    are compared pass one limit. `region` (K, 2) is outlined (the states the checks cover).
    """
    data = np.ma.masked_invalid(np.asarray(values, dtype=float))
    finite = data.compressed()
    if limit is None:
        limit = float(np.max(np.abs(finite))) if finite.size else 1.0
    limit = limit or 1.0
    kwargs: dict[str, Any] = {"cmap": "RdBu_r" if diverging else "viridis", "shading": "auto"}
    if diverging:
        kwargs["norm"] = TwoSlopeNorm(vcenter=0.0, vmin=-limit, vmax=limit)
    else:
        kwargs.update(vmin=0.0, vmax=limit)
    mesh = ax.pcolormesh(axes[0], axes[1], data.T, **kwargs)
    if region is not None and len(region):
        _mark_region(ax, region)
        # the limits take in both: trajectory states may lie beyond the slice's box
        region = np.asarray(region, dtype=float)
        for k, set_lim in enumerate((ax.set_xlim, ax.set_ylim)):
            lo = min(float(axes[k][0]), float(region[:, k].min()))
            hi = max(float(axes[k][-1]), float(region[:, k].max()))
            pad = 0.02 * (hi - lo)
            set_lim(lo - pad, hi + pad)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.locator_params(nbins=5)
    ax.set_title(title)
    ax.set_aspect("equal")
    return mesh


def shared_limit(maps) -> float:
    """The largest finite |value| over the maps (1 where there is none): one colour limit for
    panels that are compared."""
    finite = [np.abs(m[np.isfinite(m)]) for m in map(np.asarray, maps)]
    peak = max((float(f.max()) for f in finite if f.size), default=1.0)
    return peak or 1.0


def _slice_panels(panels, axes, names, *, diverging: bool, label: str, fixed: str, region,
                  title: str | None) -> Figure:
    """Panels side by side on one colour scale (one colour bar), the region outlined."""
    fig = new_figure(4.6 * len(panels) + 1.2, 4.8)
    limit = shared_limit([values for _, values in panels])
    axs = fig.subplots(1, len(panels), squeeze=False)[0]
    meshes = [slice_map(ax, axes, values, names, name, diverging=diverging, limit=limit,
                        region=region) for ax, (name, values) in zip(axs, panels)]
    fig.colorbar(meshes[0], ax=list(axs), label=label, shrink=0.85)
    if region is not None and len(region):
        axs[0].legend(loc="upper left", fontsize=7, framealpha=0.8)
    lines = [t for t in (title, f"slice over {names[0]}, {names[1]}; {fixed}" if fixed else "")
             if t]
    if lines:
        fig.suptitle("\n".join(lines), fontsize=9)
    return fig


def residual_map_figure(axes, names, residual_true, residual_learned=None, *, fixed: str = "",
                        region=None, title: str | None = None) -> Figure:
    """HJB residual of the critic on the slice, with the true and (if given) the learned model.

    Parameters
    ----------
    axes : ndarray (2, R)
        The slice coordinates' grid values.
    names : (str, str)
        The two coordinates' names (axis labels).
    residual_true, residual_learned : ndarray (R, R)
    fixed : str
        What the other coordinates are held at (stated under the title).
    region : ndarray (K, 2), optional
        States whose hull is outlined (the trajectory distribution, projected).
    title : str, optional
        The run and task.
    """
    panels = [("HJB residual R(x), true model", residual_true)]
    if residual_learned is not None:
        panels.append(("HJB residual R(x), learned model", residual_learned))
    return _slice_panels(panels, axes, names, diverging=True, label="R(x)", fixed=fixed,
                         region=region, title=title)


def error_map_figure(axes, names, value_error, gradient_error, *, fixed: str = "",
                     region=None, title: str | None = None) -> Figure:
    """|V - V*| / rms |V*| beside |grad V - grad V*| / rms |grad V*| on the slice (one scale).

    Parameters as residual_map_figure's; value_error and gradient_error are (R, R).
    """
    panels = [("value error |V - V*| / rms |V*|", value_error),
              ("gradient error |∇V - ∇V*| / rms |∇V*|", gradient_error)]
    return _slice_panels(panels, axes, names, diverging=False, label="relative error",
                         fixed=fixed, region=region, title=title)


def contraction_figure(dt_grid, curves: dict, bound=None, dt_range=None,
                       title: str | None = None) -> Figure:
    """Contraction modulus e^{-rho dt} ||dx'/dx|| against dt.

    Parameters
    ----------
    dt_grid : sequence of float
    curves : dict
        {label: (max, p95)} per map, each a sequence over dt_grid.
    bound : sequence of float, optional
        The paper's bound e^{-rho dt}(1 + L_f dt).
    dt_range : (float, float), optional
        The task's dt range, shaded.
    title : str, optional
        The run and task.
    """
    fig = new_figure(6.4, 4.6)
    ax = fig.subplots()
    dt = np.asarray(dt_grid, dtype=float)
    for i, (label, (mx, p95)) in enumerate(curves.items()):
        color = f"C{i}"
        # later curves thinner, so that coinciding ones (an exact model) stay visible
        ax.plot(dt, _floats(mx), "-o", color=color, lw=3.0 - 0.8 * i, ms=8 - 2 * i,
                label=f"{label} (max over states)")
        ax.plot(dt, _floats(p95), "--", color=color, alpha=0.7, label=f"{label} (95th percentile)")
    if bound is not None:
        ax.plot(dt, _floats(bound), ":", color="k",
                label=r"paper bound $e^{-\rho\,dt}\,(1 + L_f\,dt)$")
    if dt_range is not None:
        ax.axvspan(dt_range[0], dt_range[1], color="0.9", zorder=0, label="task dt range")
    ax.axhline(1.0, color="r", lw=0.8, label=r"$\Vert A\Vert_2 = 1$: contracts below")
    ax.set_xlabel(r"decision interval $dt$ (s)")
    ax.set_ylabel(r"$\Vert A\Vert_2 = e^{-\rho\,dt}\,\Vert\partial x'/\partial x\Vert_2$")
    ax.set_title("VGI contraction modulus" + (f"\n{title}" if title else ""), fontsize=9)
    ax.legend(fontsize=7)
    return fig


def dt_sweep_figure(dt_grid, returns: dict, optimal: float | None,
                    random_dt: dict | None = None, dt_range=None, reference: dict | None = None,
                    title: str | None = None, colours: dict | None = None) -> Figure:
    """Mean return against dt for each policy, beside the optimal mean return.

    Parameters
    ----------
    dt_grid : sequence of float
    returns : dict
        {label: mean return per dt}.
    optimal : float or None
        The optimal mean return (dt-independent: the continuous-time optimum); None (not
        finite) draws no line.
    random_dt : dict, optional
        {label: mean return under the task's random dt}, drawn at the middle of dt_range.
    dt_range : (float, float), optional
    reference : dict, optional
        {label: mean return per dt} of reference laws under the same hold (the LQR law),
        drawn dashed in grey.
    title : str, optional
        The run and task.
    colours : dict, optional
        {label: colour} (method_colours); default matplotlib's cycle.
    """
    fig = new_figure(6.4, 4.6)
    ax = fig.subplots()
    dt = np.asarray(dt_grid, dtype=float)
    for i, (label, values) in enumerate(returns.items()):
        colour = (colours or {}).get(label, f"C{i}")
        # later curves thinner, so that coinciding ones (untrained actors) stay visible
        ax.plot(dt, _floats(values), "-o", color=colour, lw=max(3.0 - 0.8 * i, 1.0),
                ms=max(8 - 2 * i, 4), label=label)
        if random_dt and label in random_dt and dt_range is not None:
            ax.errorbar([np.mean(dt_range)], [_floats([random_dt[label]])[0]],
                        xerr=[[np.mean(dt_range) - dt_range[0]], [dt_range[1] - np.mean(dt_range)]],
                        fmt="s", color=colour, capsize=3, label=f"{label}, random dt")
    for k, (label, values) in enumerate((reference or {}).items()):
        ax.plot(dt, _floats(values), "--^", color=f"{0.35 + 0.2 * k:.2f}", ms=5, label=label)
    if optimal is not None:
        ax.axhline(optimal, color=TRUTH_COLOUR, ls=":", label="optimal V*(x0) (continuous time)")
    ax.set_xlabel("decision interval dt (s, held fixed in each rollout)")
    ax.set_ylabel("mean discounted return")
    ax.set_title("return against decision interval" + (f"\n{title}" if title else ""),
                 fontsize=9)
    ax.legend(fontsize=7)
    return fig


def _floats(values) -> np.ndarray:
    """None (a non-finite number in JSON) as NaN, so that the line breaks there."""
    return np.array([np.nan if v is None else float(v) for v in values])
