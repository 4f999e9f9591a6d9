"""Error measures of a learned quantity against ground truth, over a batch of states.

All errors are over the rows where the ground truth is valid; the caller passes that mask.

    rel_l2(a, b)   = ||a - b||_F / ||b||_F          (over all rows and components)
    max_abs        = max over rows of ||a_m - b_m||_2 (the largest per-state error)
    cosine_mean    = mean over rows of a_m'b_m / (|a_m| |b_m|), rows with b_m = 0 left out
"""

from __future__ import annotations

import numpy as np

__all__ = ["finite_or_none", "gradient_errors", "policy_errors", "rel_l2", "rel_l2_from",
           "squared_norms", "value_errors"]


def finite_or_none(x) -> float | None:
    """A float for JSON: None for nan or inf (JSON has no such numbers)."""
    x = float(x)
    return x if np.isfinite(x) else None


def rel_l2(pred: np.ndarray, true: np.ndarray) -> float:
    """||pred - true||_F / ||true||_F (inf when true is 0 and pred is not, 0 when both are)."""
    err = float(np.linalg.norm(np.asarray(pred) - np.asarray(true)))
    scale = float(np.linalg.norm(true))
    if scale == 0.0:
        return 0.0 if err == 0.0 else float("inf")
    return err / scale


def squared_norms(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """[||pred - true||_F^2, ||true||_F^2]: the parts of rel_l2, which add over row chunks."""
    diff = np.asarray(pred, dtype=float) - np.asarray(true, dtype=float)
    true = np.asarray(true, dtype=float)
    return np.array([np.sum(diff * diff), np.sum(true * true)])


def rel_l2_from(squared: np.ndarray) -> float:
    """rel_l2 from the summed squared_norms of its chunks (the same cases at 0)."""
    err, scale = float(np.sqrt(squared[0])), float(np.sqrt(squared[1]))
    if scale == 0.0:
        return 0.0 if err == 0.0 else float("inf")
    return err / scale


def _rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a.reshape(a.shape[0], -1)


def value_errors(v: np.ndarray, v_true: np.ndarray) -> dict:
    """rel_l2, max_abs and mean_abs of values (M,)."""
    d = np.abs(np.asarray(v, float) - np.asarray(v_true, float))
    return {
        "rel_l2": finite_or_none(rel_l2(v, v_true)),
        "max_abs": finite_or_none(d.max()) if d.size else None,
        "mean_abs": finite_or_none(d.mean()) if d.size else None,
    }


def gradient_errors(g: np.ndarray, g_true: np.ndarray) -> dict:
    """rel_l2, cosine_mean, cosine_min and max_abs of gradients (M, n)."""
    g, g_true = _rows(g), _rows(g_true)
    norm_true = np.linalg.norm(g_true, axis=1)
    norm = np.linalg.norm(g, axis=1)
    # Where the true gradient vanishes (the origin) the direction is undefined.
    keep = norm_true > 1e-12 * max(float(norm_true.max(initial=0.0)), 1e-300)
    denom = np.where(norm[keep] > 0, norm[keep] * norm_true[keep], np.inf)
    cos = np.einsum("mi,mi->m", g[keep], g_true[keep]) / denom
    err = np.linalg.norm(g - g_true, axis=1)
    return {
        "rel_l2": finite_or_none(rel_l2(g, g_true)),
        "cosine_mean": finite_or_none(cos.mean()) if cos.size else None,
        "cosine_min": finite_or_none(cos.min()) if cos.size else None,
        "max_abs": finite_or_none(err.max()) if err.size else None,
    }


def policy_errors(u: np.ndarray, u_true: np.ndarray) -> dict:
    """rel_l2 and max_abs of joint actions (M, m)."""
    err = np.linalg.norm(_rows(u) - _rows(u_true), axis=1)
    return {
        "rel_l2": finite_or_none(rel_l2(u, u_true)),
        "max_abs": finite_or_none(err.max()) if err.size else None,
    }
