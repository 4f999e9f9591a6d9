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
output column. So calls on chunks of a batch give the numbers of one call on all of it: the
audit calls every function through `Chunked`, CHUNK_STATES rows at a time, and holds what it
audits (critic, policy, learned models, compared policies, the true model) as one `Audited`.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np

from hjbcheck.support.errors import UserError

__all__ = [
    "CHUNK_STATES",
    "FD_STEP",
    "Audited",
    "AuditedPolicy",
    "BatchFunction",
    "Chunked",
    "LearnedModels",
    "accepts_dt",
    "check_rows",
    "critic_on",
    "in_chunks",
    "require_finite",
]

# Central-difference step relative to max(1, |x_i|): truncation ~ h^2 |f'''|, rounding
# ~ eps |f| / h, both ~1e-10 for float64 functions at this step.
FD_STEP = 1e-5
# States per call of a critic, policy, model or the true model. Autograd keeps a call's graph
# (every layer's activations, every RK substep of the true model) for all of its rows until the
# backward pass, so one call on all states made an audit's memory grow with --states; rows are
# independent (see above), so calls on chunks give the same numbers.
CHUNK_STATES = 4096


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


def in_chunks(fn, args):
    """fn(*args) evaluated CHUNK_STATES rows at a time, the outputs (arrays, or tuples or dicts
    of arrays) concatenated along the rows."""
    count = np.shape(args[0])[0]
    if count <= CHUNK_STATES:
        return fn(*args)
    parts = [fn(*(np.asarray(a)[lo:lo + CHUNK_STATES] for a in args))
             for lo in range(0, count, CHUNK_STATES)]
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p) for p in zip(*parts))
    if isinstance(parts[0], dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)


class Chunked:
    """A BatchFunction (`__call__`, `value_and_jacobian`) called on chunks of CHUNK_STATES rows:
    memory bounded by the chunk, not the batch."""

    def __init__(self, fn: BatchFunction):
        self.fn = fn
        self.kind = fn.kind
        self.differentiation = fn.differentiation

    def __call__(self, *args) -> np.ndarray:
        return in_chunks(self.fn, args)

    def value_and_jacobian(self, *args) -> tuple[np.ndarray, np.ndarray]:
        return in_chunks(self.fn.value_and_jacobian, args)


class LearnedModels:
    """The learned models behind one interface: next_state, rate, reward (BatchFunctions)."""

    def __init__(self, models, probe_x, probe_u, probe_dt, device):
        if isinstance(models, (tuple, list)) and len(models) == 2:
            dynamics, reward = models
        else:
            dynamics = reward = models
        for obj, attr in ((dynamics, "next_state"), (dynamics, "rate"), (reward, "reward")):
            if not callable(getattr(obj, attr, None)):
                raise UserError(
                    f"models must have next_state(x, u, dt), rate(x, u, dt) and reward(x, u) "
                    f"(or be a (dynamics, reward) pair); {type(obj).__name__} has no {attr}()"
                )
        dt = np.full(probe_x.shape[0], probe_dt)
        n = probe_x.shape[1]
        self.next_state = Chunked(BatchFunction(dynamics.next_state, "dynamics model",
                                                (probe_x, probe_u, dt), device, outputs=n))
        self.rate = Chunked(BatchFunction(dynamics.rate, "dynamics model rate",
                                          (probe_x, probe_u, dt), device, outputs=n))
        self.reward = Chunked(BatchFunction(reward.reward, "reward model", (probe_x, probe_u),
                                            device, outputs=1))

    @property
    def differentiation(self) -> str:
        return self.next_state.differentiation


class AuditedPolicy:
    """act(x, dt) -> clipped joint action (numpy), for policies with or without a dt input."""

    def __init__(self, policy, task, probe_x, device):
        self.takes_dt = accepts_dt(policy)
        dt = np.full(probe_x.shape[0], float(np.mean(task.dt_range)))
        probe = (probe_x, dt) if self.takes_dt else (probe_x,)
        self.fn = Chunked(BatchFunction(policy, "policy", probe, device,
                                        outputs=task.action_dim))
        self.task = task

    def __call__(self, x, dt):
        dt = np.broadcast_to(np.asarray(dt, dtype=float), (x.shape[0],))
        u = self.fn(x, dt) if self.takes_dt else self.fn(x)
        return self.task.clip_action(np.asarray(u, dtype=float).reshape(x.shape[0], -1))


@dataclass
class Audited:
    """What an audit evaluates, each called in chunks.

    Attributes
    ----------
    critic : Chunked
        V(x).
    policy : AuditedPolicy or None
        The audited policy (None: not given).
    models : LearnedModels or None
        The learned models (None: not given).
    compare : dict of str to AuditedPolicy
        Other policies of the dt sweep, by label.
    true_next : Chunked
        The task's exact one-step map x' (x, u, dt), what the learned models are compared with.
    """

    critic: Chunked
    policy: AuditedPolicy | None
    models: LearnedModels | None
    compare: dict[str, AuditedPolicy]
    true_next: Chunked

    @classmethod
    def probe(cls, task, critic, policy, models, compare, device, seed: int) -> Audited:
        """The user's functions and the true model, each tried on two initial states of the
        task (drawn with `seed`), so that one that cannot run fails before any ground truth
        is computed.

        Parameters
        ----------
        task : Problem
            The audited task.
        critic, policy, models, compare, device
            As hjbcheck.audit_critic takes them (policy, models and compare may be None).
        seed : int
            Seeds the two probe states.
        """
        probe_x = task.sample_initial(np.random.default_rng(seed), 2)
        probe_u = np.zeros((2, task.action_dim))
        dt = float(np.mean(task.dt_range))
        true_next = Chunked(BatchFunction(_true_model(task).next_state, "true model",
                                          (probe_x, probe_u, np.full(2, dt)), "cpu"))
        critic_fn = Chunked(BatchFunction(critic, "critic", (probe_x,), device, outputs=1))
        return cls(
            critic=critic_fn,
            policy=None if policy is None else AuditedPolicy(policy, task, probe_x, device),
            models=(None if models is None
                    else LearnedModels(models, probe_x, probe_u, dt, device)),
            compare={label: AuditedPolicy(p, task, probe_x, device)
                     for label, p in dict(compare or {}).items()},
            true_next=true_next,
        )


def _true_model(task):
    from hjbcheck.algorithms.networks import TrueModel

    return TrueModel(task, substeps=16)


def critic_on(critic, X, states: str) -> tuple[np.ndarray, np.ndarray]:
    """The critic's V (M,) and grad V (M, n) at X, both finite (else one line saying where)."""
    V, G = critic.value_and_jacobian(X)
    V, G = V.reshape(-1), G.reshape(X.shape)
    require_finite(V, "critic", states, X)
    require_finite(G, "critic's gradient", states, X)
    return V, G
