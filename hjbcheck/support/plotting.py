"""Plotting plumbing every figure shares: one colour per method, a Figure on its own Agg canvas
(matplotlib.figure.Figure, no pyplot and no global backend change, so it is safe in servers,
tests and notebooks alike), and its PNG and PDF bytes (`render`) or an atomic PNG (`save_png`).
"""

from __future__ import annotations

import io
import zlib

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hjbcheck.support import files

__all__ = [
    "ALGORITHM_COLOURS",
    "FORMATS",
    "TRUTH_COLOUR",
    "VARIANT_COLOURS",
    "method_colours",
    "new_figure",
    "render",
    "save_png",
]


# One colour per registered algorithm (hjbcheck.algorithms.registry.ALGORITHMS), in every figure.
ALGORITHM_COLOURS = {"vip": "#1f77b4", "vip-novgi": "#ff7f0e", "maddpg": "#d62728",
                     "dpi": "#9467bd", "ipi": "#8c564b", "hjbppo": "#e377c2", "ctmbrl": "#bcbd22",
                     "mappo": "#637939", "matd3": "#393b79", "maddpg-torchrl": "#17becf"}
TRUTH_COLOUR = "k"  # ground truth and the optimum
# Labels that share their algorithm with another label in a figure (variants of one method)
# take one of these, none of them an algorithm's colour.
VARIANT_COLOURS = ("#2ca02c", "#e6550d", "#843c39", "#3182bd", "#d6616b", "#e7ba52",
                   "#00a087", "#7f7f7f", "#5254a3", "#ce6dbd", "#8c6d31", "#7b4173")
# Colours nearer than this (RGB distance, channels in [0, 1]) read as one in a legend.
_DISTINCT = 0.2
FORMATS = ("png", "pdf")


def method_colours(methods: dict) -> dict:
    """{label: colour} for {label: algorithm name or None}: one mapping for every figure.

    A label whose algorithm no other label has gets the algorithm's colour (vip is always the
    same blue). The others (variants of one algorithm, unknown algorithms) get a colour of
    VARIANT_COLOURS picked by a hash of the label, the next free one on a collision, taken in
    sorted label order: a label has the same colour in every figure drawn for the same labels.
    """
    algos = list(methods.values())
    out: dict = {}
    for label, algo in methods.items():
        if algo in ALGORITHM_COLOURS and algos.count(algo) == 1:
            out[label] = ALGORITHM_COLOURS[algo]
    taken = list(out.values())
    for label in sorted(label for label in methods if label not in out):
        start = zlib.crc32(label.encode("utf-8")) % len(VARIANT_COLOURS)
        order = [VARIANT_COLOURS[(start + k) % len(VARIANT_COLOURS)]
                 for k in range(len(VARIANT_COLOURS))]
        # the first colour distinct from every one in use, else the farthest from them
        distance = {c: min((_rgb_distance(c, t) for t in taken), default=1.0) for c in order}
        colour = next((c for c in order if distance[c] >= _DISTINCT),
                      max(order, key=lambda c: distance[c]))
        out[label] = colour
        taken.append(colour)
    return {label: out[label] for label in methods}


def _rgb_distance(a: str, b: str) -> float:
    rgb = [[int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)] for c in (a, b)]
    return float(sum((x - y) ** 2 for x, y in zip(*rgb)) ** 0.5)


def new_figure(width: float = 6.4, height: float = 4.8) -> Figure:
    """A Figure on its own Agg canvas."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path, dpi: int = 120) -> None:
    """Write the figure as PNG, atomically."""
    files.write_bytes(path, render(fig, ("png",), dpi)["png"])


def render(fig: Figure, formats=FORMATS, dpi: int = 120) -> dict:
    """{format: the figure's bytes} for each of `formats` (rendered in memory, so that a
    command can draw every figure before it writes any)."""
    out = {}
    for fmt in formats:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=dpi)
        out[fmt] = buf.getvalue()
    return out
