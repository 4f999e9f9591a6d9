"""How many rollouts the gradient references take (hjbcheck.audit.environment.repeats: a fixed
count, or "auto" until the stated uncertainty is at most a target) and how the pathwise and the
finite-difference gradients are judged to agree (pathwise.agreement), on answers known by
construction."""

from types import SimpleNamespace

import numpy as np
import pytest

from analytic.problem import LinearQuadraticProblem
from hjbcheck.audit.environment.pathwise import AGREEMENT_CRITERION, agreement, pathwise_gradient
from hjbcheck.audit.environment.repeats import (
    GRADIENT_AUTO_START,
    RepeatPlan,
    auto_repeats,
)
from hjbcheck.audit.environment.return_differences import finite_difference_gradient
from hjbcheck.audit.environment.writer import check_settings
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import AsEnvironment
from hjbcheck.tasks.rollout import TASK_LAW, DtLaw

# --- auto_repeats on a synthetic estimator ----------------------------------------------------

def _synthetic(means, spreads, bound=0.0):
    """An estimator of `means` (M, n) whose rollouts scatter by `spreads` (M,) per coordinate,
    with a fixed error `bound`; it records every call's rows and batch."""
    means = np.asarray(means, dtype=float)
    calls = []

    def draw(rows, batch, call):
        calls.append((tuple(int(r) for r in rows), batch))
        rng = np.random.default_rng(call)
        return [means[m] + spreads[m] * rng.standard_normal((batch, means.shape[1]))
                for m in rows]

    def summarise(samples):
        grad = np.stack([np.concatenate(s).mean(axis=0) for s in samples])
        se = np.stack([np.concatenate(s).std(axis=0, ddof=1) / np.sqrt(len(np.concatenate(s)))
                       for s in samples])
        return grad, bound + 2 * se, se

    return draw, summarise, calls


def test_a_deterministic_estimator_stops_at_the_first_batch():
    # no scatter: the standard error is 0, so doubling cannot help, even where the bound
    # alone is above the target
    for bound in (0.0, 5.0):
        draw, summarise, calls = _synthetic([[1.0, 2.0], [3.0, 0.5]], [0.0, 0.0], bound)
        _, repeats = auto_repeats(draw, 2, summarise, RepeatPlan(None, 0.1, 4, 64))
        assert calls == [((0, 1), 4)] and list(repeats) == [4, 4]


def test_auto_doubles_only_where_the_uncertainty_is_and_meets_the_target():
    # state 0: a large gradient that scatters (needs many rollouts); states 1 and 2: small
    # and quiet (their share is met at once)
    means = [[20.0, 0.0], [1.0, 1.0], [0.5, -0.5]]
    draw, summarise, calls = _synthetic(means, [30.0, 0.01, 0.01])
    samples, repeats = auto_repeats(draw, 3, summarise, RepeatPlan(None, 0.1, 4, 4096))
    grad, u, _ = summarise(samples)
    assert np.linalg.norm(u) <= 0.1 * np.linalg.norm(grad)  # the target is met
    assert list(repeats[1:]) == [4, 4] and repeats[0] > 64  # where the scatter is
    assert repeats[0] == 4 * 2 ** (len(calls) - 1)  # doubled each round
    assert all(rows == (0,) for rows, _ in calls[1:])
    # Known answer for the count: 2 SE = 60 / sqrt(R) must fall to about 0.1 ||g|| = 2.
    assert 0.5 * (60 / 2.0) ** 2 <= repeats[0] <= 2 * 2 * (60 / 2.0) ** 2


def test_the_cap_and_a_fixed_count():
    draw, summarise, calls = _synthetic([[1.0]], [100.0])
    _, repeats = auto_repeats(draw, 1, summarise, RepeatPlan(None, 0.01, 4, 24))
    assert list(repeats) == [24] and [b for _, b in calls] == [4, 4, 8, 8]  # 24 at most
    draw, summarise, calls = _synthetic([[1.0], [2.0]], [100.0, 0.0])
    _, repeats = auto_repeats(draw, 2, summarise, RepeatPlan(7))
    assert calls == [((0, 1), 7)] and list(repeats) == [7, 7]


def test_bad_plans_are_user_errors():
    for bad in ((0,), (1.5,), (None, 0.0), (None, 0.1, 1), (None, 0.1, 8, 4)):
        with pytest.raises(UserError):
            RepeatPlan(*bad)
    with pytest.raises(UserError, match="gradient-repeats"):
        check_settings(4, 0.01, "auto", 1)
    with pytest.raises(UserError, match="gradient-repeats"):
        check_settings(4, 0.01, "auto", "many")
    check_settings(4, 0.01, "auto", "auto")


# --- auto on the real estimators --------------------------------------------------------------

def _lq_env():
    A = np.array([[0.0, 1.0], [-1.0, -0.2]])
    problem = LinearQuadraticProblem(A, np.array([[0.0], [1.0]]), np.diag([1.0, 0.5]),
                                     np.array([[0.3]]), rho=0.5, dt_range=(0.05, 0.15))
    K = np.array([[0.7, 0.4]])
    return (AsEnvironment(problem), lambda x, d: -x @ K.T,
            lambda x, d: np.broadcast_to(-K, (len(x), 1, 2)))


def test_pathwise_auto_stops_at_the_first_batch_on_a_deterministic_process():
    env, policy, jac = _lq_env()
    x = np.array([[1.0, -0.5], [-0.8, 0.9]])
    g = pathwise_gradient(env, policy, jac, x, law=DtLaw(0.1), repeats=None, horizon=10.0)
    assert list(g.repeats) == [GRADIENT_AUTO_START] * 2
    assert np.all(g.standard_error <= 1e-12 * np.abs(g.grad).max())  # 0 up to rounding
    # the first batch is the fixed count's: the same seed, the same rows
    fixed = pathwise_gradient(env, policy, jac, x, law=DtLaw(0.1),
                              repeats=GRADIENT_AUTO_START, horizon=10.0)
    np.testing.assert_array_equal(g.grad, fixed.grad)


def test_auto_reaches_a_target_under_the_random_dt_law_for_both_references():
    # Under the task's U(0.05, 0.15) law the return's gradient varies with the dt draws: a
    # tight target makes auto add rollouts, a loose one is met by the first batch.
    env, policy, jac = _lq_env()
    x = np.array([[1.0, -0.5], [-0.8, 0.9]])
    loose = pathwise_gradient(env, policy, jac, x, law=TASK_LAW, repeats=None, horizon=10.0)
    assert list(loose.repeats) == [GRADIENT_AUTO_START] * 2
    assert np.all(loose.standard_error > 0)
    tight = pathwise_gradient(env, policy, jac, x, law=TASK_LAW, repeats=None, horizon=10.0,
                              target=1e-3, max_repeats=64)
    rel = np.linalg.norm(tight.uncertainty) / np.linalg.norm(tight.grad)
    assert tight.repeats.max() > GRADIENT_AUTO_START
    assert rel <= 1e-3 or tight.repeats.max() == 64
    assert rel < np.linalg.norm(loose.uncertainty) / np.linalg.norm(loose.grad)
    fd = finite_difference_gradient(env, policy, x, law=TASK_LAW, repeats=None, horizon=10.0,
                                    target=1e-3, max_repeats=32)
    assert fd.repeats.max() > GRADIENT_AUTO_START
    # the two estimate one gradient, each within its own uncertainty's reach of the other
    match = agreement(tight, fd)
    assert match["fraction_within"] == 1.0 and match["criterion"] == AGREEMENT_CRITERION


# --- the agreement statistic ------------------------------------------------------------------

def _reference(grad, bound, se, terminated=None):
    grad = np.asarray(grad, dtype=float)
    return SimpleNamespace(grad=grad, bound=np.full(grad.shape, bound),
                           standard_error=np.full(grad.shape, se),
                           uncertainty=np.full(grad.shape, bound + 2 * se),
                           terminated=np.zeros(len(grad), bool) if terminated is None
                           else np.asarray(terminated))


def test_agreement_counts_the_states_within_the_combined_uncertainty():
    # one coordinate per state: the allowance is b_pw + b_fd + 2 sqrt(s_pw^2 + s_fd^2)
    # = 0.1 + 0.2 + 2 sqrt(0.3^2 + 0.4^2) = 1.3
    pw = _reference([[1.0], [1.0], [1.0], [1.0], [5.0]], 0.1, 0.3,
                    terminated=[False, False, False, False, True])
    fd = _reference([[1.0], [2.29], [-0.31], [2.5], [0.0]], 0.2, 0.4)
    match = agreement(pw, fd)
    # states 0 and 1 within (gaps 0 and 1.29), state 2 just outside (1.31); state 3 differs
    # by 1.5: within ||u_pw|| + ||u_fd|| = 0.7 + 1.0 = 1.7 but not within the combined
    # allowance 1.3 (the standard errors add in quadrature); state 4 terminated, left out
    assert match["states"] == 4 and match["within"] == 2
    assert match["fraction_within"] == pytest.approx(0.5)
    assert match["rel_l2_difference"] == pytest.approx(
        np.sqrt(0 + 1.29 ** 2 + 1.31 ** 2 + 1.5 ** 2)
        / np.sqrt(1 + 2.29 ** 2 + 0.31 ** 2 + 2.5 ** 2))
    # equal references agree everywhere, at any uncertainty
    same = agreement(_reference([[3.0, 4.0]] * 3, 0.0, 0.0), _reference([[3.0, 4.0]] * 3, 0, 0))
    assert same["fraction_within"] == 1.0 and same["cosine_mean"] == pytest.approx(1.0)


def test_agreement_in_norm_over_the_coordinates():
    # two coordinates: the gap and the allowance are L2 norms over them
    pw = _reference([[0.0, 0.0], [0.0, 0.0]], 0.0, 0.5)
    fd = _reference([[1.3, 1.3], [1.5, 1.5]], 0.0, 0.5)
    # allowance 2 sqrt(2 (0.25 + 0.25)) = 2; gaps 1.84 and 2.12
    assert agreement(pw, fd)["within"] == 1
