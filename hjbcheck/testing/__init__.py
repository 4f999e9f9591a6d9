"""Hypothesis strategies and assertions for users' own property tests of HJB critics.

Example (a user's test file)::

    from hypothesis import given, strategies as st
    from hjbcheck.testing import oscillator_chains, states, assert_gradient_close

    @given(task=oscillator_chains(), data=st.data())
    def test_my_critic(task, data):
        assert_gradient_close(my_critic(task), task, data.draw(states(task, "initial")), rtol=0.05)

A critic is a torch module or callable on state batches (M, n) -> (M,) or (M, 1), differentiated
by autograd, or a numpy callable, differentiated by central differences. Every assertion
returns the number it measured and, on failure, raises AssertionError with that number, the
threshold and the worst state. Ground truth (LQR, a closed form, or hjbcheck.groundtruth) is
refused with a UserError where it does not hold, never used. Learned models get
`assert_model_derivatives_close` (dx'/dx and grad_x r, what the VGI target is built from).

The kit is three modules: `strategies` (the draws), `quantities` (the paper's quantities at a
batch: V and grad V, the Hamiltonian maximiser, the HJB residual, the VGI contraction modulus)
and `assertions` (those against ground truth or their thresholds). Import from here.
"""

from hjbcheck.testing.assertions import (
    assert_gradient_close,
    assert_hjb_residual_small,
    assert_model_derivatives_close,
    assert_value_close,
    assert_vgi_contraction,
    assert_vgi_fixed_point,
)
from hjbcheck.testing.quantities import (
    contraction_modulus,
    critic_value_grad,
    hamiltonian_maximiser,
    hjb_residual,
)

# PAPER_RHO is public but, as before the split, not in __all__: the default rho is drawn around it.
from hjbcheck.testing.strategies import PAPER_RHO as PAPER_RHO
from hjbcheck.testing.strategies import (
    actions,
    dt_values,
    lq_problems,
    oscillator_chains,
    states,
)

__all__ = [
    "actions",
    "assert_gradient_close",
    "assert_hjb_residual_small",
    "assert_model_derivatives_close",
    "assert_value_close",
    "assert_vgi_contraction",
    "assert_vgi_fixed_point",
    "contraction_modulus",
    "critic_value_grad",
    "dt_values",
    "hamiltonian_maximiser",
    "hjb_residual",
    "lq_problems",
    "oscillator_chains",
    "states",
]
