"""The Jacobians of a MuJoCo task's step, frame by frame in MuJoCo's tangent space.

A step of a MaMuJoCo task (hjbcheck.tasks.mamujoco) is k physics frames under one held action;
with the solver's warm start disabled a frame is a function of (qpos, qvel, ctrl) alone. Its
Jacobians (hjbcheck.tasks.step_jacobian.StepJacobians) are chained from the frames':

- each frame is differenced in MuJoCo's tangent space, z = (dq (nv), dqvel (nv), du (nu)):
  a position shift enters through mj_integratePos and the next positions are read back through
  mj_differentiatePos, so that the free joint's quaternion (the ant) is differenced on its
  sphere, not in its four coordinates. `mujoco.mjd_transitionFD` does the same, but refuses the
  RK4 integrator (swimmer, walker and ant use it); the frames are differenced here, centred,
  with h = step max(1, |z|) (positions: h = step; FRAME_STEP by default);
- the frame's reward is differenced with its state: the forward term w_f (x_after - x_before)
  / dt0 at the frame's midpoint discount, the control term and the ant's contact cost
  (mj_rnePostConstraint after each shifted frame, as the step evaluates it). The healthy term
  is constant between terminations and left out (its derivative is 0 almost everywhere; a copy
  that terminates is no part of a pathwise gradient);
- the frames chain as Phi <- A_f Phi, B <- A_f B + B_f, dR += dR_f Phi (the action held over
  the step); at the ends the tangent maps to the state (qpos, qvel) and back by differences of
  mj_differentiatePos and mj_integratePos (exact up to rounding: both are smooth, and a
  quaternion's scale is no direction of the dynamics, which normalise it);
- the coarse estimate (StepDerivatives.coarse) is the one-sided difference from the same
  shifted frames, (G(z + h) - G(z)) / h: its error is first order, so |coarse - centred| is a
  conservative bound on the centred estimate's error at no extra frame (halving the step would
  double the frames, the audit's largest cost on the ant);
- contacts and joint limits switch on with a jump in force (MuJoCo's soft constraints push
  back at once): a frame whose start lies within h of such a switch is a jump, and its centred
  difference is the jump over 2 h. Such a frame shows as a large gap between the centred and
  one-sided estimates and is differenced again at a step 100 times smaller (twice at most);
  the jump itself is no part of the pathwise gradient (the derivative of the path almost
  everywhere), which is what the comparison with the finite differences of returns measures.

The cost is 1 + 2 (2 nv + nu) frames per frame of the step, per copy.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from analytic.problem import ProblemError
from hjbcheck.tasks.step_jacobian import StepDerivatives, StepJacobians

# The task is a hjbcheck.tasks.mamujoco.MaMuJoCoTask (typed Any: mamujoco.py imports this
# module for its step_jacobian).
MaMuJoCoTask = Any
__all__ = ["FRAME_STEP", "frame_step_jacobian", "state_of_tangent", "tangent_of_state"]

# The frames' relative difference step (mjd_transitionFD's default eps): MuJoCo computes in
# double, so rounding is ~1e-16 / h ~ 1e-10, while a joint limit or contact that switches on
# within h of the trajectory (where the centred difference straddles it) is 100 x rarer than at
# the generic 1e-4.
FRAME_STEP = 1e-6

# A frame whose one-sided and centred differences disagree by more than _SWITCH (relative to
# max(1, |J|)) has a contact or joint limit switching on within the step of the trajectory (the
# frame map jumps there): it is differenced again at _SHRINK times the step, up to _RETRIES
# times, so that the Jacobian is the one of the side the trajectory is on; what remains of the
# disagreement is the frame's stated error.
_SWITCH, _SHRINK, _RETRIES = 1e-2, 1e-2, 2
# The step of the differences of mj_differentiatePos / mj_integratePos (smooth, near linear).
_MAP_STEP = 1e-6


def tangent_of_state(task: MaMuJoCoTask, x: np.ndarray) -> np.ndarray:
    """d (tangent) / d (qpos, qvel) at state x (n,): (2 nv, nq + nv)."""
    mj, model, nq, nv = task._mujoco, task.model, task.nq, task.nv
    qpos = np.array(x[:nq], dtype=float)
    out = np.zeros((2 * nv, nq + nv))
    plus, minus = np.zeros(nv), np.zeros(nv)
    for j in range(nq):
        shifted = qpos.copy()
        shifted[j] += _MAP_STEP
        mj.mj_differentiatePos(model, plus, 1.0, qpos, shifted)
        shifted[j] -= 2 * _MAP_STEP
        mj.mj_differentiatePos(model, minus, 1.0, qpos, shifted)
        out[:nv, j] = (plus - minus) / (2 * _MAP_STEP)
    out[nv:, nq:] = np.eye(nv)
    return out


def state_of_tangent(task: MaMuJoCoTask, x: np.ndarray) -> np.ndarray:
    """d (qpos, qvel) / d (tangent) at state x (n,): (nq + nv, 2 nv)."""
    mj, model, nq, nv = task._mujoco, task.model, task.nq, task.nv
    qpos = np.array(x[:nq], dtype=float)
    out = np.zeros((nq + nv, 2 * nv))
    for j in range(nv):
        ends = []
        for sign in (1.0, -1.0):
            q = qpos.copy()
            mj.mj_integratePos(model, q, sign * np.eye(nv)[j], _MAP_STEP)
            ends.append(q)
        out[:nq, j] = (ends[0] - ends[1]) / (2 * _MAP_STEP)
    out[nq:, nv:] = np.eye(nv)
    return out


class _Frame:
    """One copy's frames, shifted and not: the frame's outputs (next tangent relative to the
    unshifted frame's next state, and the frame's discounted reward) at shifted starts.

    The 2 (2 nv + nu) shifted frames of a frame are stepped in one loop that does nothing but
    set the start, mj_step and read back qpos, qvel (and cfrc_ext); the tangent differences and
    the rewards are then taken for all of them at once (the frame loop's Python cost was as
    large as MuJoCo's, docs/benchmarks)."""

    def __init__(self, task: MaMuJoCoTask, probe: Any):
        self.task, self.probe = task, probe
        self.mj, self.model = task._mujoco, task.model
        self.nv = task.nv
        self.count = 2 * (2 * task.nv + task.action_dim)
        self.qpos = np.zeros((self.count, task.nq))
        self.qvel = np.zeros((self.count, task.nv))
        self.forces = np.zeros((self.count, task.model.nbody, 6))
        self._dq = np.zeros(task.nv)

    def _discounts(self, f: int) -> tuple[float, float]:
        """(midpoint, held) of frame f: e^{-rho (f + 1/2) h} and the integral of e^{-rho s}
        over the frame."""
        h, rho = self.task.timestep, self.task.rho
        return (math.exp(-self.task.rho * (f + 0.5) * h),
                (math.exp(-rho * f * h) - math.exp(-rho * (f + 1) * h)) / rho)

    def _reward(self, x0, x1, usq, forces, f) -> np.ndarray:
        """The frame's discounted reward from root x x0 to x1 under |u|^2 = usq, with the
        contact forces after it (all (K,) but forces (K, nbody, 6))."""
        task = self.task
        midpoint, held = self._discounts(f)
        rate = task.ctrl_weight * usq / task.dt0
        if task.contact_weight:
            rate = rate + task.contact_cost(forces) / task.dt0
        return task.forward_weight / task.dt0 * midpoint * (x1 - x0) - rate * held

    def _step(self, qpos, qvel, u) -> None:
        d = self.probe
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos, qvel, u
        d.time = 0.0
        d.act[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        self.mj.mj_step(self.model, d)
        if self.task.contact_weight:
            self.mj.mj_rnePostConstraint(self.model, d)

    def run(self, qpos, qvel, u, f) -> tuple[np.ndarray, np.ndarray, float]:
        """One frame from (qpos, qvel) under u, the f-th of its step: (qpos', qvel', R_f)."""
        d = self.probe
        self._step(qpos, qvel, u)
        reward = self._reward(np.array([qpos[0]]), np.array([d.qpos[0]]),
                              np.array([float(u @ u)]), d.cfrc_ext[None], f)
        return d.qpos.copy(), d.qvel.copy(), float(reward[0])

    def outputs(self, base_qpos, base_qvel, z0, h, u0, f) -> tuple[np.ndarray, np.ndarray]:
        """(plus, minus), each (2 nv + 1, 2 nv + nu): column j the next tangent relative to
        the unshifted frame's next state (base_qpos, base_qvel) and R_f, from the start
        z0 = (qpos, qvel) under u0 shifted by +h_j and -h_j along tangent coordinate j."""
        mj, model, nv, d = self.mj, self.model, self.nv, self.probe
        nt = 2 * nv
        width = len(h)
        # The position a velocity or control shift starts from: mj_integratePos by 0 (which
        # normalises a quaternion, as the shifted positions are).
        still = z0[0].copy()
        mj.mj_integratePos(model, still, np.zeros(nv), 1.0)
        x0, usq = np.zeros(2 * width), np.zeros(2 * width)
        for k, (j, sign) in enumerate((j, s) for s in (1.0, -1.0) for j in range(width)):
            qpos, qvel, u = still, z0[1], u0
            if j < nv:
                qpos = z0[0].copy()
                shift = np.zeros(nv)
                shift[j] = sign * h[j]
                mj.mj_integratePos(model, qpos, shift, 1.0)
            elif j < nt:
                qvel = qvel.copy()
                qvel[j - nv] += sign * h[j]
            else:
                u = u.copy()
                u[j - nt] += sign * h[j]
            self._step(qpos, qvel, u)
            x0[k], usq[k] = qpos[0], float(u @ u)
            self.qpos[k], self.qvel[k] = d.qpos, d.qvel
            if self.task.contact_weight:
                self.forces[k] = d.cfrc_ext
        out = np.empty((2 * width, nt + 1))
        for k in range(2 * width):
            mj.mj_differentiatePos(model, self._dq, 1.0, base_qpos, self.qpos[k])
            out[k, :nv] = self._dq
        out[:, nv:nt] = self.qvel - base_qvel
        out[:, nt] = self._reward(x0, self.qpos[:, 0], usq, self.forces, f)
        return out[:width].T, out[width:].T


def frame_step_jacobian(task: MaMuJoCoTask, x: np.ndarray, u: np.ndarray, dt: np.ndarray,
                        step: float, rows: np.ndarray | None = None) -> StepDerivatives:
    """The step's Jacobians at states x (M, n), actions u (M, m), intervals dt (M,), chained
    over its frames (see the module docstring); rows: the copies to compute (others zero).

    Parameters
    ----------
    task : MaMuJoCoTask
    x : ndarray (M, n)
    u : ndarray (M, m)
    dt : ndarray (M,)
        Whole frames of the model's timestep.
    step : float
        The relative difference step.
    rows : ndarray (M,) of bool, optional
    """
    if task.model.na:
        raise ProblemError(f"{task.name}: actuator activations are no part of the state; the "
                           "frame Jacobian needs na = 0")
    x, u = np.atleast_2d(np.asarray(x, dtype=float)), task.clip_action(np.atleast_2d(u))
    M, n, m, nv = len(x), task.state_dim, task.action_dim, task.nv
    frames = np.rint(np.broadcast_to(np.asarray(dt, dtype=float), (M,)) / task.timestep)
    nt = 2 * nv
    schemes = {name: StepJacobians(np.zeros((M, n, n)), np.zeros((M, n, m)), np.zeros((M, n)),
                                   np.zeros((M, m))) for name in ("centred", "forward")}
    frame = _Frame(task, task._mujoco.MjData(task.model))
    which = np.ones(M, dtype=bool) if rows is None else np.asarray(rows, dtype=bool)
    for i in np.flatnonzero(which):
        z = (x[i, :task.nq].copy(), x[i, task.nq:].copy())
        h = step * np.maximum(1.0, np.abs(np.concatenate([np.zeros(nv), z[1], u[i]])))
        chain = {name: (np.eye(nt), np.zeros((nt, m)), np.zeros(nt), np.zeros(m))
                 for name in schemes}
        # An action at its bound is one-sided by the clip (its column halved, the one-sided
        # difference 0): no switch to dodge, and the clipped policy's Jacobian row there is 0.
        free = np.concatenate([np.ones(nt, dtype=bool),
                               np.abs(u[i]) < task.u_max - h[nt:]])
        for f in range(int(frames[i])):
            qpos_n, qvel_n, reward = frame.run(z[0], z[1], u[i], f)
            base_out = np.concatenate([np.zeros(nt), [reward]])
            for retry in range(_RETRIES + 1):  # a smaller step where one straddles a switch
                plus, minus = frame.outputs(qpos_n, qvel_n, z, h, u[i], f)
                estimates = {"centred": (plus - minus) / (2 * h),
                             "forward": (plus - base_out[:, None]) / h}
                gap = np.abs(estimates["centred"] - estimates["forward"])[:, free]
                if retry == _RETRIES or np.all(gap <= _SWITCH * np.maximum(
                        1.0, np.abs(estimates["centred"][:, free]))):
                    break
                h = h * _SHRINK
            h = step * np.maximum(1.0, np.abs(np.concatenate([np.zeros(nv), qvel_n, u[i]])))
            for name, jac in estimates.items():
                A, B, rx, ru = jac[:nt, :nt], jac[:nt, nt:], jac[nt, :nt], jac[nt, nt:]
                Phi, Bu, gx, gu = chain[name]
                chain[name] = (A @ Phi, A @ Bu + B, gx + rx @ Phi, gu + rx @ Bu + ru)
            z = (qpos_n, qvel_n)
        into = tangent_of_state(task, x[i])
        out = state_of_tangent(task, np.concatenate(z))
        for name, (Phi, Bu, gx, gu) in chain.items():
            s = schemes[name]
            s.dF_dx[i], s.dF_du[i] = out @ Phi @ into, out @ Bu
            s.dR_dx[i], s.dR_du[i] = gx @ into, gu
    return StepDerivatives(value=schemes["centred"], coarse=schemes["forward"],
                           scheme=(f"frame by frame in MuJoCo's tangent space, centred "
                                   f"differences at h = {step:g} max(1, |z|), checked against "
                                   "one-sided ones"))
