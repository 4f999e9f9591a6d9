"""Discounted LQR (analytic.lqr): residuals, closed forms, cross-method agreement, the sign
convention against the problem definition and the simulator, bad input, and bound validity."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from analytic import lqr
from analytic.problem import LinearQuadraticProblem, ProblemError
from hjbcheck import testing
from hjbcheck.tasks import Simulator, make

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _pbh_margin(A_s, B):
    """Smallest sigma_min([lambda I - A_s, B]) over the eigenvalues with Re >= 0 (inf if none)."""
    n = A_s.shape[0]
    margins = [
        np.linalg.svd(np.hstack([lam * np.eye(n) - A_s, B]), compute_uv=False)[-1]
        for lam in np.linalg.eigvals(A_s)
        if lam.real >= 0
    ]
    return min(margins, default=np.inf)


@st.composite
def semidefinite_q_problems(draw, max_n=4, max_m=3):
    """Stabilisable LQ problems with a singular Q (rank 0..n-1), where P may be only PSD
    (hjbcheck.testing.lq_problems draws Q positive definite)."""
    n = draw(st.integers(1, max_n))
    m = draw(st.integers(1, max_m))
    rank_q = draw(st.integers(0, n - 1))
    rho = draw(st.one_of(st.just(0.0), st.floats(0.0, 2.0)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    G = rng.normal(size=(n, rank_q))
    H = rng.normal(size=(m, m))
    Q = G @ G.T
    R = H @ H.T + 0.1 * np.eye(m)
    A_s = A - 0.5 * rho * np.eye(n)
    # Keep away from the degenerate cases (they are tested on purpose below): unreachable
    # unstable modes and, with a singular Q, modes on the imaginary axis.
    assume(_pbh_margin(A_s, B) > 1e-2)
    assume(np.min(np.abs(np.linalg.eigvals(A_s).real)) > 1e-2)
    return {"A": A, "B": B, "Q": Q, "R": R, "rho": rho}


def lq_problems(max_n=4, max_m=3):
    """dict(A, B, Q, R, rho): the project's strategy (Q positive definite) or a singular Q."""
    definite = testing.lq_problems(max_state_dim=max_n, max_action_dim=max_m).map(
        lambda t: {"A": t.A, "B": t.B, "Q": t.Q, "R": t.R, "rho": t.rho}
    )
    return st.one_of(definite, semidefinite_q_problems(max_n, max_m))


def _shifted(prob):
    return prob["A"] - 0.5 * prob["rho"] * np.eye(prob["A"].shape[0])


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1.0)


# -- the solution and its residuals --------------------------------------------------------


@SETTINGS
@given(lq_problems())
def test_care_residual_is_machine_precision(prob):
    sol = lqr.solve(**prob)
    assert sol.care_residual < 1e-11
    assert sol.symmetry_defect < 1e-10
    assert np.allclose(sol.P, sol.P.T, rtol=0, atol=0)
    assert np.linalg.eigvalsh(sol.P)[0] >= -1e-10 * max(1.0, np.linalg.norm(sol.P))
    assert np.max(sol.closed_loop_eigs.real) < 0
    # The unshifted closed loop is the shifted one moved by +rho/2.
    np.testing.assert_allclose(
        np.sort_complex(sol.closed_loop_eigs_unshifted),
        np.sort_complex(sol.closed_loop_eigs + 0.5 * prob["rho"]),
        atol=1e-8 * max(1.0, np.abs(sol.closed_loop_eigs).max()),
    )
    np.testing.assert_allclose(sol.K, np.linalg.solve(prob["R"], prob["B"].T @ sol.P), atol=1e-10)


@SETTINGS
@given(lq_problems())
def test_agrees_with_python_control(prob):
    control = pytest.importorskip("control")
    sol = lqr.solve(**prob)
    A = prob["A"] if prob["rho"] == 0 else _shifted(prob)
    K, S, E = control.lqr(A, prob["B"], prob["Q"], prob["R"])
    assert _rel(sol.P, S) < 1e-8
    assert _rel(sol.K, K) < 1e-8
    np.testing.assert_allclose(
        np.sort_complex(sol.closed_loop_eigs), np.sort_complex(E), rtol=1e-7, atol=1e-9
    )


@SETTINGS
@given(lq_problems())
def test_agrees_with_hamiltonian_stable_subspace(prob):
    """Slow reference: P = U2 U1^{-1} from the stable invariant subspace of the Hamiltonian."""
    A_s, B, Q, R = _shifted(prob), prob["B"], prob["Q"], prob["R"]
    n = A_s.shape[0]
    Ham = np.block([[A_s, -B @ np.linalg.solve(R, B.T)], [-Q, -A_s.T]])
    eigval, eigvec = np.linalg.eig(Ham)
    U = eigvec[:, eigval.real < 0]
    assume(U.shape[1] == n and np.linalg.cond(U[:n]) < 1e8)
    P_ref = np.real(U[n:] @ np.linalg.inv(U[:n]))
    assert _rel(lqr.solve(**prob).P, P_ref) < 1e-7


@settings(max_examples=10, deadline=None)
@given(lq_problems(max_n=3, max_m=2))
def test_agrees_with_lmi_form(prob):
    """P is the largest (max trace) P with [[A_s'P + P A_s + Q, PB], [B'P, R]] >= 0."""
    cp = pytest.importorskip("cvxpy")
    A_s, B, Q, R = _shifted(prob), prob["B"], prob["Q"], prob["R"]
    n = B.shape[0]
    P = cp.Variable((n, n), symmetric=True)
    M = cp.bmat([[A_s.T @ P + P @ A_s + Q, P @ B], [B.T @ P, R]])
    sdp = cp.Problem(cp.Maximize(cp.trace(P)), [0.5 * (M + M.T) >> 0])
    sdp.solve(solver=cp.CLARABEL)
    assert sdp.status == cp.OPTIMAL
    sol = lqr.solve(**prob)
    assert np.linalg.norm(P.value - sol.P) <= 1e-5 * max(1.0, np.linalg.norm(sol.P))


@SETTINGS
@given(
    a=st.floats(-3, 3),
    b=st.floats(0.1, 3) | st.floats(-3, -0.1),
    q=st.floats(0, 3),
    r=st.floats(0.1, 3),
    rho=st.floats(0, 2),
)
def test_scalar_closed_form(a, b, q, r, rho):
    a_s = a - rho / 2
    assume(q > 1e-3 or abs(a_s) > 1e-3)  # q = 0, a_s = 0 has no stabilising solution
    expected = r * (a_s + np.sqrt(a_s**2 + b**2 * q / r)) / b**2
    sol = lqr.solve([[a]], [[b]], [[q]], [[r]], rho)
    np.testing.assert_allclose(sol.P[0, 0], expected, rtol=1e-9, atol=1e-12 * r / b**2)
    np.testing.assert_allclose(sol.K[0, 0], b * expected / r, rtol=1e-9, atol=1e-12 / abs(b))


# -- the sign convention: against the problem's own definition and the simulator -----------------


@SETTINGS
@given(lq_problems(), st.integers(0, 2**32 - 1))
def test_hjb_residual_of_exact_value_is_zero(prob, seed):
    problem = LinearQuadraticProblem(**prob)
    sol = lqr.solve_problem(problem)
    X = np.random.default_rng(seed).normal(size=(16, problem.state_dim))
    V, dV, u = sol.value(X), sol.grad(X), sol.control(X)
    f, r = problem.dynamics(X, u), problem.reward(X, u)
    hamiltonian = np.einsum("mi,mi->m", dV, f) + r
    # Rounding scale of the sum: every product in it taken in absolute value.
    ax, au = np.abs(X), np.abs(u)
    scale = (
        np.abs(problem.rho * V)
        + np.einsum("mi,mi->m", np.abs(dV), ax @ np.abs(problem.A.T) + au @ np.abs(problem.B.T))
        + np.einsum("mi,ij,mj->m", ax, np.abs(problem.Q), ax)
        + np.einsum("mi,ij,mj->m", au, np.abs(problem.R), au)
    )
    assert np.all(np.abs(-problem.rho * V + hamiltonian) <= 1e-11 * scale)
    np.testing.assert_allclose(
        sol.hjb_residual(X), -problem.rho * V + hamiltonian, rtol=0, atol=1e-11 * scale.max()
    )
    assert np.all(V <= 0)
    # u* maximises the Hamiltonian: dH/du = f_u' grad V + r_u = 0, and H is concave in u.
    jac = problem.jacobians(X, u)
    dH_du = np.einsum("mij,mi->mj", jac["f_u"], dV) + jac["r_u"]
    assert np.abs(dH_du).max() <= 1e-9 * max(1.0, np.abs(jac["r_u"]).max())
    du = np.random.default_rng(seed + 1).normal(size=u.shape)
    perturbed = np.einsum("mi,mi->m", dV, problem.dynamics(X, u + du)) + problem.reward(X, u + du)
    assert np.all(perturbed < hamiltonian)


def test_value_equals_simulated_discounted_return():
    """V(x0) = -x0'P x0 is the discounted return of u* = -Kx on the paper's oscillator.

    The simulator holds u for dt, a perturbation of size O(dt) of the optimal control, so its
    return falls short of V by O(dt^2): below V, shrinking 4x per halving, and Richardson
    extrapolation of the two recovers V.
    """
    problem = make("oscillator")
    sol = lqr.solve_problem(problem)
    X0 = np.array([[1.0, 0.0, 1.0, 0.0], [0.9, 0.0, 1.1, 0.0], [1.1, 0.0, 0.95, 0.0]])
    V = sol.value(X0)
    assert np.all(V < 0)
    np.testing.assert_allclose(V, -np.einsum("mi,ij,mj->m", X0, sol.P, X0))
    returns = {}
    for dt in (0.02, 0.01):
        sim = Simulator(problem, fixed_dt=dt)
        x, total, discount = X0.copy(), np.zeros(len(X0)), 1.0
        for _ in range(round(8.0 / dt)):
            step = sim.step(x, sol.control(x))
            total += discount * step.discounted_reward
            discount *= np.exp(-problem.rho * dt)
            x = step.x_next
        returns[dt] = total
    err = {dt: (V - ret) / np.abs(V) for dt, ret in returns.items()}
    assert np.all(err[0.01] > 0) and np.all(err[0.01] < 3e-4)
    assert np.all((err[0.02] / err[0.01] > 3.5) & (err[0.02] / err[0.01] < 4.5))
    extrapolated = (4 * returns[0.01] - returns[0.02]) / 3
    np.testing.assert_allclose(extrapolated, V, rtol=1e-5)


# -- bad input ----------------------------------------------------------------------------


GOOD = {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "Q": np.eye(2), "R": [[1.0]]}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"A": [[1.0, 0.0], [0.0, -1.0]], "B": [[0.0], [1.0]]}, "not stabilisable"),
        ({"A": [[0.0, 1.0], [-1.0, 0.0]], "B": [[0.0], [0.0]]}, "not stabilisable"),
        # The unstable mode at 0.2 is unreachable; rho = 0.2 shifts it to 0.1 (still unstable).
        ({"A": [[0.2, 0.0], [0.0, -1.0]], "B": [[0.0], [1.0]], "rho": 0.2}, "not stabilisable"),
        ({"Q": [[1.0, 0.0], [0.0, -0.1]]}, "indefinite"),
        ({"Q": [[1.0, 0.5], [0.0, 1.0]]}, "not symmetric"),
        ({"R": [[0.0]]}, "not positive definite"),
        ({"R": [[-1.0]]}, "not positive definite"),
        ({"B": [[0.0, 1.0], [1.0, 0.0]], "R": [[1.0, 0.0], [0.0, 0.0]]}, "not positive definite"),
        ({"R": np.eye(2)}, "shapes do not fit"),
        ({"A": np.eye(3)}, "shapes do not fit"),
        ({"Q": [[np.nan, 0.0], [0.0, 1.0]]}, "non-finite"),
        ({"rho": -0.1}, "rho"),
    ],
)
def test_bad_input_raises_problem_error(change, message):
    with pytest.raises(ProblemError, match=message):
        lqr.solve(**{**GOOD, "rho": 0.0, **change})


def test_discount_shift_can_make_a_pair_stabilisable():
    # The unreachable mode at 0.2 is stable after the shift by -rho/2 = -0.25.
    sol = lqr.solve([[0.2, 0.0], [0.0, -1.0]], [[0.0], [1.0]], np.eye(2), [[1.0]], rho=0.5)
    assert np.max(sol.closed_loop_eigs.real) < 0
    # That mode is unweighted by the control, so its value is the discounted open-loop cost.
    np.testing.assert_allclose(sol.P[0, 0], 1.0 / (0.5 - 2 * 0.2))


def test_undetectable_q_gives_semidefinite_p():
    # Q = 0 and a stable A_s: the best is u = 0, V = 0, and the closed loop is A_s itself.
    sol = lqr.solve([[-1.0, 0.0], [0.0, -2.0]], np.eye(2), np.zeros((2, 2)), np.eye(2))
    np.testing.assert_allclose(sol.P, 0, atol=1e-14)
    assert np.max(sol.closed_loop_eigs.real) < 0


def test_no_stabilising_solution_is_reported():
    # a_s = 0, q = 0: the Hamiltonian has eigenvalues on the imaginary axis.
    with pytest.raises(ProblemError, match="CARE"):
        lqr.solve([[0.25]], [[1.0]], [[0.0]], [[1.0]], rho=0.5)


def test_batch_shapes_are_checked():
    sol = lqr.solve(**GOOD)
    X = np.ones((5, 2))
    assert sol.value(X).shape == (5,)
    assert sol.grad(X).shape == (5, 2)
    assert sol.control(X).shape == (5, 1)
    with pytest.raises(ProblemError, match="batch"):
        sol.value(np.ones(2))
    with pytest.raises(ProblemError, match="linear-quadratic"):
        lqr.solve_problem(object())


# -- validity under input bounds ----------------------------------------------------------


def _reference_max_u(sol, x0, u_max, t_end=12.0, dt=1e-3):
    """Slow reference: |K x(t)| on a dense grid from the eigendecomposition of F = A - BK,
    x(t) = V e^{Lambda t} V^{-1} x0, one state at a time."""
    lam, V = np.linalg.eig(sol.A - sol.B @ sol.K)
    assert np.linalg.cond(V) < 1e6  # the tests use diagonalisable closed loops
    ts = np.arange(0.0, t_end, dt)
    traj = np.real((V[None] * np.exp(np.outer(ts, lam))[:, None, :]) @ np.linalg.solve(V, x0))
    u = np.abs(traj @ sol.K.T)
    over = np.flatnonzero(np.any(u > u_max, axis=1))
    return u.max(axis=0), (ts[over[0]] if over.size else np.nan)


def test_oscillator_box_is_largely_invalid_and_paper_states_valid():
    problem = make("oscillator")
    sol = lqr.solve_problem(problem)
    rng = np.random.default_rng(0)
    box = problem.sample_box(rng, 3000)
    bv = lqr.bound_validity(sol, box, problem.u_max)
    at_start = np.any(np.abs(sol.control(box)) > problem.u_max, axis=1)
    assert abs(at_start.mean() - 0.38) < 0.03  # DESIGN: 38% violate at t = 0
    assert np.all(~bv.valid[at_start])
    assert np.all(bv.first_violation_time[at_start] == 0)
    assert 1 - bv.valid.mean() > 1 / 3
    assert not bv.undetermined.any()

    initial = problem.sample_initial(rng, 500)
    bv0 = lqr.bound_validity(sol, initial, problem.u_max)
    assert bv0.valid.all() and np.isnan(bv0.first_violation_time).all()
    assert np.all(bv0.max_abs_u >= np.abs(sol.control(initial)))
    assert bv0.max_abs_u.max() < problem.u_max[0]
    centre = lqr.bound_validity(sol, np.array([[1.0, 0.0, 1.0, 0.0]]), problem.u_max)
    np.testing.assert_allclose(centre.max_abs_u, 7.24, atol=0.01)  # DESIGN: |u| ~ 7.2


def test_bound_validity_matches_dense_reference():
    """Includes states with u(0) = 0 (K x0 = 0) that leave the bound later."""
    problem = make("oscillator")
    sol = lqr.solve_problem(problem)
    rng = np.random.default_rng(1)
    null = scipy.linalg.null_space(sol.K)  # (4, 2)
    late = (null @ rng.normal(size=(2, 6))).T
    late *= rng.uniform(3.0, 20.0, size=(6, 1)) / np.linalg.norm(late, axis=1, keepdims=True)
    X0 = np.vstack([problem.sample_box(rng, 10), late])
    bv = lqr.bound_validity(sol, X0, problem.u_max)
    assert np.isfinite(bv.first_violation_time[10:]).any()  # some of them do leave it later
    assert np.all(bv.first_violation_time[10:][np.isfinite(bv.first_violation_time[10:])] > 0)
    for i, x0 in enumerate(X0):
        ref_max, ref_first = _reference_max_u(sol, x0, problem.u_max)
        np.testing.assert_allclose(bv.max_abs_u[i], ref_max, rtol=2e-3, atol=1e-9)
        if np.all(np.abs(ref_max - problem.u_max) > 1e-2 * problem.u_max):
            assert bv.valid[i] == np.all(ref_max <= problem.u_max)
            if np.isfinite(ref_first):
                assert abs(bv.first_violation_time[i] - ref_first) <= bv.dt + 1e-3


def test_refinement_finds_a_violation_between_grid_points():
    problem = make("oscillator")
    sol = lqr.solve_problem(problem)
    x0 = 5.0 * scipy.linalg.null_space(sol.K)[:, :1].T  # u(0) = 0, |u| peaks later
    coarse = lqr.bound_validity(sol, x0, 1e6)
    fine = lqr.bound_validity(sol, x0, 1e6, dt=coarse.dt / 50)
    assert coarse.valid[0] and fine.valid[0]
    # The peak of u_1 lies between the coarse grid points; put the bound below it.
    gap = fine.max_abs_u[0] - coarse.max_abs_u[0]
    assert gap.max() > 0
    j = int(np.argmax(gap))
    u_max = np.full(2, 1e6)
    u_max[j] = coarse.max_abs_u[0, j] + 0.5 * gap[j]
    bv = lqr.bound_validity(sol, x0, u_max)
    assert not bv.valid[0] and not bv.undetermined[0]
    t_peak = _reference_max_u(sol, x0[0], u_max)[1]
    assert abs(bv.first_violation_time[0] - t_peak) <= coarse.dt
    # Without refinement the ambiguous step can only be reported undetermined.
    unrefined = lqr.bound_validity(sol, x0, u_max, refine_levels=0)
    assert unrefined.undetermined[0] and np.isnan(unrefined.first_violation_time[0])


def test_trajectory_touching_the_bound_is_undetermined():
    problem = make("oscillator")
    sol = lqr.solve_problem(problem)
    x0 = np.array([[1.0, 0.0, 1.0, 0.0]])  # |u| = 7.24 at t = 0, then decreasing
    u0 = np.abs(sol.control(x0))[0]
    touching = lqr.bound_validity(sol, x0, u0)
    assert touching.undetermined[0] and not touching.valid[0]
    assert np.isnan(touching.first_violation_time[0])
    # A relative slack of 1e-6 is resolved by the refined margins.
    assert lqr.bound_validity(sol, x0, u0 * (1 + 1e-6)).valid[0]
    assert lqr.bound_validity(sol, x0, u0 * (1 - 1e-9)).first_violation_time[0] == 0.0


@SETTINGS
@given(lq_problems(max_n=3, max_m=2), st.integers(0, 2**32 - 1))
def test_valid_states_never_leave_the_bound(prob, seed):
    sol = lqr.solve(**prob)
    assume(np.linalg.cond(np.linalg.eig(sol.A - sol.B @ sol.K)[1]) < 1e6)
    rng = np.random.default_rng(seed)
    X0 = rng.normal(size=(8, sol.state_dim))
    u_max = np.median(np.abs(sol.control(X0)), axis=0) + 1e-3  # roughly half start outside
    bv = lqr.bound_validity(sol, X0, u_max)
    assert np.all(bv.valid | bv.undetermined | np.isfinite(bv.first_violation_time))
    assert not np.any(bv.valid & np.isfinite(bv.first_violation_time))
    for i in np.flatnonzero(bv.valid):
        ref_max, _ = _reference_max_u(sol, X0[i], u_max, t_end=5.0, dt=2e-3)
        assert np.all(ref_max <= u_max * (1 + 1e-9))


def test_unstable_unshifted_closed_loop():
    # a_s = -0.5 is stable but F = a - bK = 1 - 0.618 > 0: u grows like e^{0.382 t}.
    sol = lqr.solve([[1.0]], [[1.0]], [[1.0]], [[1.0]], rho=3.0)
    assert sol.closed_loop_eigs_unshifted.real.max() > 0
    bv = lqr.bound_validity(sol, np.array([[1.0], [1e-6], [0.0]]), 1.0)
    k, f = sol.K[0, 0], 1.0 - sol.K[0, 0]
    assert abs(bv.first_violation_time[0] - np.log(1 / k) / f) <= bv.dt
    assert not bv.valid[0] and not bv.valid[1] and bv.undetermined[1]
    assert bv.undetermined[2]  # nothing is certified when A - BK is unstable
    assert "unstable" in bv.method


def test_bound_validity_bad_input():
    sol = lqr.solve(**GOOD)
    with pytest.raises(ProblemError, match="u_max"):
        lqr.bound_validity(sol, np.ones((2, 2)), -1.0)
    with pytest.raises(ProblemError, match="batch"):
        lqr.bound_validity(sol, np.ones((2, 3)), 1.0)
