"""User functions on batches (critics, policies, models), called on numpy or on torch.

An audit takes whatever the user has: a torch module, a bound method of a trained algorithm, a
plain numpy function. `BatchFunction` finds out once, on a probe batch, which inputs the function
takes (torch float64, torch float32 or numpy float64, in that order) and from then on calls it
that way and returns numpy float64. Derivatives with respect to the first argument come from
autograd where the output is connected to the input's graph, else from central differences; the
`differentiation` attribute says which, and the audit reports it.

Outputs are checked where the audit knows what they must be: one row per state of the batch
(`outputs` values each), finite at finite states. A function that breaks this gets one line
naming what it returned and where (`check_rows`, `require_finite`), not a numpy broadcast error
or a verdict of "-".

Every function must treat the rows of a batch independently (no batch statistics): the
Jacobian of output column i is then the gradient of the column's sum, one backward pass per
output column.
"""

from __future__ import annotations

import inspect

import numpy as np

from hjbcheck.support.errors import UserError

__all__ = ["FD_STEP", "BatchFunction", "accepts_dt", "check_rows", "require_finite"]

# Central-difference step relative to max(1, |x_i|): truncation ~ h^2 |f'''|, rounding
# ~ eps |f| / h, both ~1e-10 for float64 functions at this step.
FD_STEP = 1e-5


def _torch():
    import torch

    return torch


def _module_dtype_device(fn):
    """(dtype, device) of the parameters of a module, or of the module a method is bound to."""
    torch = _torch()
    owner = fn if isinstance(fn, torch.nn.Module) else getattr(fn, "__self__", None)
    if isinstance(owner, torch.nn.Module):
        for p in owner.parameters():
            return p.dtype, p.device
    return None


def accepts_dt(fn) -> bool:
    """Whether a policy takes (x, dt) rather than x alone (MADDPG's policy takes no dt)."""
    torch = _torch()
    target = fn.forward if isinstance(fn, torch.nn.Module) else fn
    try:
        params = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature: assume the documented (x, dt)
        return True
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        return True
    return len(positional) >= 2


def check_rows(out, name: str, count: int, outputs: int) -> None:
    """UserError unless `out` holds one row of `outputs` numbers per state of a batch of count."""
    shape = np.shape(out)
    want = f"({count},) or ({count}, 1)" if outputs == 1 else f"({count}, {outputs})"
    if len(shape) == 0:
        raise UserError(f"the {name} returns a scalar for a batch of {count} states; it must "
                        f"return one row per state, shape {want}")
    if shape[0] != count or int(np.prod(shape)) != count * outputs:
        raise UserError(f"the {name} returns shape {tuple(shape)} for a batch of {count} states; "
                        f"it must return shape {want}")


def require_finite(values, name: str, states: str, x) -> None:
    """UserError naming how often, and first where, a function returned NaN or inf at states x."""
    x = np.asarray(x, dtype=float)
    rows = np.asarray(values, dtype=float).reshape(x.shape[0], -1)
    bad = ~np.all(np.isfinite(rows), axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        what = "NaN" if np.isnan(rows[first]).any() else "inf"
        raise UserError(
            f"the {name} returned {what} at {int(bad.sum())} of {x.shape[0]} {states} (first at "
            f"x = [{', '.join(f'{v:.4g}' for v in x[first])}]); it must be finite there")


class BatchFunction:
    """A function on batches, evaluated on the inputs it accepts, returning numpy float64.

    Parameters
    ----------
    fn : callable
        Takes arrays whose first axis is the batch (M, ...) and returns (M,) or (M, k).
    name : str
        What it is ("critic", "policy", "dynamics model"), for error messages.
    probe : tuple of ndarray
        Example arguments (a small batch) used to find the input kind.
    device : str
        Where torch inputs go when the function is not a module with parameters.
    outputs : int, optional
        Numbers per row the function must return; checked on the probe batch, with finiteness
        there (`check_rows`, `require_finite`).

    Attributes
    ----------
    kind : str
        "torch" or "numpy".
    dtype : torch.dtype or None
        The torch dtype the function takes.
    differentiation : str
        "autograd" or "central_difference" (derivatives with respect to the first argument).
    """

    def __init__(self, fn, name: str, probe: tuple, device="cpu", outputs: int | None = None):
        if not callable(fn):
            raise UserError(f"the {name} must be callable, got {type(fn).__name__}")
        self.fn = fn
        self.name = name
        self.device = device
        self.kind, self.dtype, self.differentiation = self._probe(probe)
        if outputs is not None:
            out = self(*probe)
            check_rows(out, name, np.shape(probe[0])[0], outputs)
            require_finite(out, name, "probe states", probe[0])

    # -- finding the input kind -------------------------------------------------------------
    def _candidates(self):
        torch = _torch()
        known = _module_dtype_device(self.fn)
        if known is not None:
            return [known]
        dev = torch.device(self.device)
        return [(torch.float64, dev), (torch.float32, dev)]

    def _probe(self, args):
        torch = _torch()
        first_error = None
        for dtype, dev in self._candidates():
            xs = [torch.tensor(np.asarray(a, dtype=float), dtype=dtype, device=dev) for a in args]
            xs[0].requires_grad_(True)
            try:
                out = self.fn(*xs)
            except (TypeError, RuntimeError, ValueError, AttributeError) as exc:
                # a numpy function, or a dtype the function does not take
                first_error = first_error or exc
                continue
            if not isinstance(out, torch.Tensor):
                break  # it took tensors but computes outside torch: treat it as numpy
            self.device = dev
            differentiable = out.requires_grad and out.grad_fn is not None
            return "torch", dtype, "autograd" if differentiable else "central_difference"
        try:
            out = self.fn(*[np.asarray(a, dtype=float) for a in args])
            np.asarray(out, dtype=float)
        except Exception as exc:  # noqa: BLE001 - any failure of a user function is reported
            cause = first_error or exc
            raise UserError(
                f"the {self.name} failed on a probe batch of shape {np.shape(args[0])} as torch "
                f"and as numpy input: {type(cause).__name__}: {str(cause).splitlines()[0][:120]}"
            ) from None
        return "numpy", None, "central_difference"

    # -- evaluation ---------------------------------------------------------------------------
    def _tensors(self, args, grad_first=False):
        torch = _torch()
        xs = [torch.tensor(np.asarray(a, dtype=float), dtype=self.dtype, device=self.device)
              for a in args]
        if grad_first:
            xs[0].requires_grad_(True)
        return xs

    def __call__(self, *args) -> np.ndarray:
        if self.kind == "torch":
            torch = _torch()
            with torch.no_grad():
                out = self.fn(*self._tensors(args))
            return out.detach().cpu().double().numpy()
        return np.asarray(self.fn(*[np.asarray(a, dtype=float) for a in args]), dtype=float)

    def value_and_jacobian(self, *args) -> tuple[np.ndarray, np.ndarray]:
        """f and its Jacobian with respect to the first argument.

        Returns
        -------
        out : ndarray (M, k)
        jac : ndarray (M, k, n)
            d out / d args[0], n = args[0].shape[1].
        """
        x = np.asarray(args[0], dtype=float)
        count, n = x.shape
        if self.differentiation == "autograd":
            torch = _torch()
            xs = self._tensors(args, grad_first=True)
            out = self.fn(*xs).reshape(count, -1)
            k = out.shape[1]
            rows = []
            for i in range(k):  # rows are independent, so d sum_m out[m, i] / d x[m] = d out[m, i] / d x[m]
                (g,) = torch.autograd.grad(out[:, i].sum(), xs[0], retain_graph=i + 1 < k,
                                           allow_unused=True)
                rows.append(torch.zeros_like(xs[0]) if g is None else g)
            jac = torch.stack(rows, dim=1)
            return (out.detach().cpu().double().numpy(), jac.detach().cpu().double().numpy())
        out = self(*args).reshape(count, -1)
        k = out.shape[1]
        h = FD_STEP * np.maximum(1.0, np.abs(x))  # (M, n)
        # One call on the 2n shifted copies of the batch, rows ordered (i, sign, m).
        shift = np.eye(n)[:, None, None, :] * np.array([1.0, -1.0])[None, :, None, None]
        shifted = (x[None, None] + shift * h[None, None]).reshape(-1, n)
        rest = [np.concatenate([np.asarray(a)] * (2 * n), axis=0) for a in args[1:]]
        vals = self(shifted, *rest).reshape(n, 2, count, k)
        jac = (vals[:, 0] - vals[:, 1]) / (2.0 * h.T[:, :, None])  # (n, M, k)
        return out, jac.transpose(1, 2, 0)
