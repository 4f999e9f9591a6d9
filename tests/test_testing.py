"""hjbcheck.testing: the strategies produce what they promise; the assertions pass and fail."""

import numpy as np
import scipy.linalg
from hypothesis import given, settings

from hjbcheck.tasks import LinearQuadraticTask
from hjbcheck.testing import lq_problems


@settings(max_examples=60, deadline=None)
@given(lq_problems(bounded=True))
def test_lq_problems_are_stabilisable_and_well_posed(p):
    assert isinstance(p, LinearQuadraticTask)
    n, m = p.state_dim, p.action_dim
    assert 1 <= n <= 4 and 1 <= m <= 3 and 0 <= p.rho <= 2
    assert p.u_max is not None and p.u_max.shape == (m,)
    np.testing.assert_allclose(p.Q, p.Q.T)
    np.testing.assert_allclose(p.R, p.R.T)
    assert np.linalg.eigvalsh(p.Q).min() > 0 and np.linalg.eigvalsh(p.R).min() > 0
    A_s = p.A - 0.5 * p.rho * np.eye(n)
    P = scipy.linalg.solve_continuous_are(A_s, p.B, p.Q, p.R)
    K = np.linalg.solve(p.R, p.B.T @ P)
    # Stabilisable pair: the LQR closed loop of the shifted system is Hurwitz.
    assert np.linalg.eigvals(A_s - p.B @ K).real.max() < 0
    res = A_s.T @ P + P @ A_s - P @ p.B @ K + p.Q
    assert np.linalg.norm(res) <= 1e-10 * (np.linalg.norm(P) ** 2 + np.linalg.norm(p.Q) + 1)
