"""hjbcheck.audit_critic: exact critics pass, planted defects fail, numbers match hand computations."""

import json

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import hjbcheck
from analytic import lqr
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.audit import cache as audit_cache
from hjbcheck.audit import contraction, metrics
from hjbcheck.audit.callables import BatchFunction
from hjbcheck.audit.result import FIGURES, SCHEMA
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import make

torch.set_num_threads(1)
FEW = settings(max_examples=20, deadline=None)

# Small but complete audits: every part runs, on few states and a coarse slice.
SMALL = {"states": 64, "slice_resolution": 9, "dt_grid": (0.01, 0.15, 1.0)}


class QuadraticCritic(torch.nn.Module):
    """V(x) = -x'Px (the exact LQR critic when P solves the shifted CARE)."""

    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(np.asarray(P), dtype=torch.float64))

    def forward(self, x):
        return -torch.einsum("mi,ij,mj->m", x, self.P.to(x.dtype), x)


def lqr_policy(sol):
    K = torch.as_tensor(sol.K)

    def policy(x, dt):
        return -x @ K.to(x.dtype).T

    return policy


@pytest.fixture(scope="module")
def task():
    return make("oscillator")


@pytest.fixture(scope="module")
def sol(task):
    return lqr.solve_problem(task)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("gt-cache")


@pytest.fixture(scope="module")
def exact(task, sol, cache_dir):
    """The exact critic, the LQR policy and the task's exact models: the audit must pass."""
    return hjbcheck.audit_critic(QuadraticCritic(sol.P), task, lqr_policy(sol), TrueModel(task),
                                 cache_dir=cache_dir, **SMALL)


def test_exact_lqr_critic_passes(exact):
    d = exact.to_dict()
    assert exact.passed, exact.failed_checks
    assert d["schema"] == SCHEMA
    for key in ("task", "ground_truth", "value", "gradient", "policy", "hjb_residual", "model",
                "vgi_contraction", "dt_sweep", "verdict", "timings"):
        assert key in d
    assert d["critic"]["differentiation"] == "autograd"
    # a user's own critic: no run file, so none of the run's keys (RunSource)
    assert set(d["critic"]) == {"source", "differentiation", "input"}
    assert d["critic"]["source"] == "QuadraticCritic"
    assert d["gradient"]["rel_l2"] < 1e-10 and d["value"]["rel_l2"] < 1e-10
    assert d["gradient"]["cosine_mean"] == pytest.approx(1.0)
    assert d["policy"]["rel_l2"] < 1e-10
    assert d["hjb_residual"]["rel_mean_abs"] < 1e-10
    # the exact models are the true ones
    assert d["model"]["dynamics_rel_l2"] < 1e-10 and d["model"]["jacobian_rel_l2"] < 1e-8
    assert d["model"]["reward_grad_rel_l2"] < 1e-8
    # every number carries its distribution, count and seed
    for section in ("value", "gradient", "policy"):
        assert d[section]["distribution"] == "trajectory"
        assert d[section]["count"] == d["ground_truth"]["n_states"] and d[section]["seed"] == 0
    # on the paper's initial states the bound is inactive: LQR is the ground truth throughout
    assert d["ground_truth"]["methods"] == {"lqr": d["ground_truth"]["n_states"]}
    # on the box it is active at some states, where trajectory optimisation takes over
    assert d["ground_truth"]["by_distribution"]["box"]["method"].get("trajopt", 0) > 0
    json.dumps(d, allow_nan=False)


def test_the_clipped_lqr_law_is_not_the_ground_truth_where_the_bound_is_active(exact):
    d = exact.to_dict()
    # -x'Px is the unconstrained value; off the trajectories, where the bound is active, the
    # audit compares it with the constrained optimum and finds it wrong there.
    assert d["value"]["by_distribution"]["box"]["rel_l2"] > 1e-3


def test_exact_return_is_near_optimal_and_degrades_with_dt(exact):
    s = exact.to_dict()["dt_sweep"]
    gaps = s["policies"]["audited"]["return_gap"]
    assert 0 <= gaps[0] < 0.005  # dt 0.01: the sampled-data LQR law is nearly optimal
    assert gaps[0] < gaps[1] < gaps[2]


def test_scaled_gradient_fails(task, sol, cache_dir, exact):
    # `exact` is audited into cache_dir first: the hit below does not depend on the tests' order
    res = hjbcheck.audit_critic(QuadraticCritic(1.3 * sol.P), task, lqr_policy(sol),
                                cache_dir=cache_dir, **SMALL)
    assert not res.passed
    assert "gradient.rel_l2" in res.failed_checks
    assert res.to_dict()["gradient"]["rel_l2"] == pytest.approx(0.3, rel=1e-6)
    assert res.to_dict()["ground_truth"]["cache"]["status"] == "hit"


def test_rotated_gradient_fails(task, sol, cache_dir):
    # A P with the right eigenvalues and the wrong eigenvectors: a wrong gradient direction.
    w, V = np.linalg.eigh(sol.P)
    R = scipy.linalg.expm(0.3 * (np.triu(np.ones((4, 4)), 1) - np.tril(np.ones((4, 4)), -1)))
    P_rot = (R @ V) @ np.diag(w) @ (R @ V).T
    res = hjbcheck.audit_critic(QuadraticCritic(P_rot), task, cache_dir=cache_dir, **SMALL)
    d = res.to_dict()
    assert "gradient.rel_l2" in res.failed_checks
    assert d["gradient"]["cosine_mean"] < 0.99


def test_unshifted_care_ground_truth_is_flagged(task, sol, cache_dir):
    unshifted = lqr.solve(task.A, task.B, task.Q, task.R, rho=0.0)
    res = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, ground_truth=unshifted,
                                cache_dir=cache_dir, **SMALL)
    d = res.to_dict()
    assert "ground_truth.hjb_residual_rel" in res.failed_checks
    assert d["ground_truth"]["method"] == "override:LQRSolution"
    assert d["ground_truth"]["self_check"]["hjb_residual"]["rel_mean_abs"] > 0.1
    # ... and the correctly shifted solution, injected the same way, passes the self-check
    shifted = lqr.solve(task.A, task.B, task.Q, task.R, rho=task.rho)
    ok = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, ground_truth=shifted,
                               cache_dir=cache_dir, **SMALL)
    assert "ground_truth.hjb_residual_rel" not in ok.failed_checks


def test_reward_scale_mismatch_is_flagged(task, sol, cache_dir):
    # A CARE on ten times the reward the task trains with (the paper's unnormalised reward).
    other = lqr.solve(task.A, task.B, 10 * task.Q, 10 * task.R, rho=task.rho)
    res = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, ground_truth=other,
                                cache_dir=cache_dir, **SMALL)
    assert "ground_truth.hjb_residual_rel" in res.failed_checks


class RippledReward(TrueModel):
    """The exact model with a small ripple on the reward: close in value, far in gradient."""

    def reward(self, x, u):
        return super().reward(x, u) + 1e-4 * torch.sin(200.0 * x).sum(dim=1)


def test_reward_gradient_error_is_reported_apart_from_the_reward_error(task, sol, cache_dir):
    res = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, lqr_policy(sol), RippledReward(task),
                                cache_dir=cache_dir, **SMALL,
                                thresholds={"model.reward_rel_l2": 0.05,
                                            "model.reward_grad_rel_l2": 0.05})
    d = res.to_dict()["model"]
    assert d["reward_rel_l2"] < 0.01
    assert d["reward_grad_rel_l2"] > 0.2
    assert d["jacobian_rel_l2"] < 1e-8
    assert res.failed_checks == ["model.reward_grad_rel_l2"]


def test_numpy_critic_gets_central_differences(task, sol, cache_dir):
    P = sol.P

    def critic(x):
        return -np.einsum("mi,ij,mj->m", x, P, x)

    res = hjbcheck.audit_critic(critic, task, cache_dir=cache_dir, **SMALL)
    d = res.to_dict()
    assert d["critic"]["differentiation"] == "central_difference"
    assert d["critic"]["input"] == "numpy"
    assert d["gradient"]["rel_l2"] < 1e-7
    assert res.passed


def test_sections_without_policy_or_models_are_skipped(task, sol, cache_dir):
    d = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, cache_dir=cache_dir,
                              **SMALL).to_dict()
    assert "skipped" in d["policy"] and "skipped" in d["dt_sweep"] and "skipped" in d["model"]
    assert "skipped" in d["vgi_contraction"]["learned"]
    assert "skipped" in d["hjb_residual"]["learned_model"]
    assert d["hjb_residual"]["action"].startswith("u*")
    status = {c["name"]: c["status"] for c in d["verdict"]["checks"]}
    assert status["policy.rel_l2"] == "skipped" and status["policy.return_gap"] == "skipped"
    assert d["verdict"]["pass"]


def test_thresholds_are_settable_and_checked(task, sol, cache_dir):
    res = hjbcheck.audit_critic(QuadraticCritic(sol.P), task, cache_dir=cache_dir,
                                thresholds={"box.value.rel_l2": 1e-6}, **SMALL)
    assert res.failed_checks == ["box.value.rel_l2"]
    with pytest.raises(UserError, match="unknown threshold"):
        hjbcheck.audit_critic(QuadraticCritic(sol.P), task, cache_dir=cache_dir,
                              thresholds={"gradient.rel_l3": 0.1}, **SMALL)


def test_cache_is_keyed_by_settings(task, sol, tmp_path):
    tiny = {"states": 16, "slice_resolution": 3, "dt_grid": (0.05,)}
    critic = QuadraticCritic(sol.P)
    first = hjbcheck.audit_critic(critic, task, cache_dir=tmp_path, **tiny).to_dict()
    entries = sorted(p.name for p in (tmp_path / "audit-reference").iterdir())
    again = hjbcheck.audit_critic(critic, task, cache_dir=tmp_path, **tiny).to_dict()
    reseeded = hjbcheck.audit_critic(critic, task, cache_dir=tmp_path, seed=1, **tiny).to_dict()
    off = hjbcheck.audit_critic(critic, task, cache=False, **tiny).to_dict()
    status = [d["ground_truth"]["cache"]["status"] for d in (first, again, reseeded, off)]
    assert status == ["miss", "hit", "miss", "off"]
    key = first["ground_truth"]["cache"]["key"]
    assert entries == [f"{key}.{ext}" for ext in ("json", "lock", "npz")]  # lock: cache.py
    assert reseeded["ground_truth"]["cache"]["key"] != first["ground_truth"]["cache"]["key"]
    assert again["gradient"] == first["gradient"] == off["gradient"]
    assert len(list((tmp_path / "audit-reference").iterdir())) == 6  # nothing from cache=False
    other = make("oscillator", rho=1.2).params()
    assert audit_cache.cache_key({"task": other}) != audit_cache.cache_key({"task": task.params()})


def test_write_files(exact, tmp_path):
    written = exact.write(tmp_path / "out")
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == sorted(["audit.json", "report.md", *FIGURES.values()])
    d = json.loads(written["audit"].read_text())
    assert d["schema"] == SCHEMA and d["figures"]["dt_sweep"] == "dt_sweep.png"
    report = written["report"].read_text()
    for png in FIGURES.values():
        assert f"]({png})" in report
    assert "**Verdict: PASS**" in report
    assert (tmp_path / "out" / "residual_map.png").read_bytes()[:4] == b"\x89PNG"


# ---------------------------------------------------------------------------------------------
# VGI contraction and fixed point against hand computations
# ---------------------------------------------------------------------------------------------


def test_contraction_against_hand_computation(exact, task):
    c = exact.to_dict()["vgi_contraction"]
    rho, A = task.rho, task.A
    for i, dt in enumerate(c["dt_grid"]):
        # exact one-step map of x' = Ax + Bu: dx'/dx = expm(A dt), the same at every state
        exact_mod = np.exp(-rho * dt) * np.linalg.svd(scipy.linalg.expm(A * dt))[1][0]
        first = np.exp(-rho * dt) * np.linalg.svd(np.eye(4) + A * dt)[1][0]
        assert c["true"]["max"][i] == pytest.approx(exact_mod, rel=1e-9)
        assert c["true"]["p95"][i] == pytest.approx(exact_mod, rel=1e-9)
        assert c["first_order"]["max"][i] == pytest.approx(first, rel=1e-9)
        bound = np.exp(-rho * dt) * (1 + np.linalg.svd(A)[1][0] * dt)
        assert c["paper_bound"][i] == pytest.approx(bound, rel=1e-9)
    # docs/algorithms/vip.md's numbers ("VGI contraction on the oscillator")
    # for the first-order map at rho 0.95: 0.99, 0.88, 0.58
    assert np.round(c["first_order"]["max"], 2).tolist() == [0.99, 0.88, 0.58]
    # the paper's bound exceeds 1 at small dt here (L_f = ||A|| > rho): it proves nothing
    # there, while the log-norm condition holds (mu_2(A) = 0 < rho) and the exact map contracts
    assert c["paper_bound"][0] > 1 and c["paper_bound"][1] > 1
    assert c["log_norm"]["mu2_max"] == pytest.approx(0.0, abs=1e-12)
    assert c["log_norm"]["condition_holds"]
    assert c["true"]["largest_contracting_dt"] == 1.0
    assert c["learned"]["max"] == pytest.approx(c["true"]["max"], rel=1e-9)  # exact models


def test_first_order_map_stops_contracting_at_small_rho():
    # docs/algorithms/vip.md: at rho 0.05 the first-order modulus exceeds 1 from dt 0.1
    A = make("oscillator").A
    dts = np.array([0.05, 0.1, 0.2])
    jac = np.eye(4)[None] + dts[:, None, None] * A[None]
    mod = contraction.contraction_modulus(jac, 0.05, dts)
    assert mod[0] < 1 < mod[1] < mod[2]


def test_fixed_point_tends_to_the_true_gradient(exact):
    rows = exact.to_dict()["vgi_contraction"]["fixed_point"]["by_dt"]
    err = [r["true_rel_l2"] for r in rows]
    assert err[0] < 0.03  # dt 0.01
    assert err[0] < err[1] < err[2]  # the VGI target's bias grows with dt
    assert [r["learned_rel_l2"] for r in rows] == pytest.approx(err, rel=1e-9)


def test_vgi_fixed_point_matches_a_loop():
    rng = np.random.default_rng(3)
    A = 0.4 * rng.normal(size=(3, 7, 4, 4))
    b = rng.normal(size=(3, 7, 4))
    g = contraction.vgi_fixed_point(A, b)
    for j in range(3):
        nxt = np.zeros(4)
        for k in range(6, -1, -1):
            nxt = b[j, k] + A[j, k] @ nxt
            assert np.allclose(g[j, k], nxt)


@FEW
@given(st.integers(1, 5), st.floats(0.0, 2.0), st.floats(1e-3, 1.0))
def test_contraction_modulus_is_the_spectral_norm(n, rho, dt):
    J = np.random.default_rng(n).normal(size=(5, n, n))
    mod = contraction.contraction_modulus(J, rho, dt)
    ref = [np.exp(-rho * dt) * np.linalg.svd(Jm, compute_uv=False)[0] for Jm in J]
    assert np.allclose(mod, ref)
    # the log norm bounds the spectral norm of the exact flow: ||e^{J dt}|| <= e^{mu dt}
    E = np.stack([scipy.linalg.expm(Jm * dt) for Jm in J])
    assert np.all(np.linalg.norm(E, 2, axis=(1, 2)) <= np.exp(contraction.log_norm(J) * dt)
                  * (1 + 1e-9))


@FEW
@given(st.floats(0.01, 100.0))
def test_rel_l2_and_cosine_are_scale_invariant(scale):
    rng = np.random.default_rng(0)
    g, g_true = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    a = metrics.gradient_errors(g, g_true)
    b = metrics.gradient_errors(scale * g, scale * g_true)
    assert a["rel_l2"] == pytest.approx(b["rel_l2"])
    assert a["cosine_mean"] == pytest.approx(b["cosine_mean"])


# ---------------------------------------------------------------------------------------------
# Callables
# ---------------------------------------------------------------------------------------------


def test_batch_function_kinds():
    x = np.random.default_rng(1).normal(size=(6, 3))
    W = np.arange(9.0).reshape(3, 3) / 10

    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    f32 = BatchFunction(net, "critic", (x[:2],))
    assert (f32.kind, f32.dtype, f32.differentiation) == ("torch", torch.float32, "autograd")
    out, jac = f32.value_and_jacobian(x)
    assert out.shape == (6, 1) and jac.shape == (6, 1, 3)

    tfun = BatchFunction(lambda x: (x @ torch.as_tensor(W, dtype=x.dtype)) ** 2, "f", (x[:2],))
    assert (tfun.kind, tfun.dtype) == ("torch", torch.float64)
    nfun = BatchFunction(lambda x: (x @ W) ** 2, "f", (x[:2],))
    assert (nfun.kind, nfun.differentiation) == ("numpy", "central_difference")
    _, jt = tfun.value_and_jacobian(x)
    _, jn = nfun.value_and_jacobian(x)
    exact = 2 * (x @ W)[:, :, None] * W.T[None]
    assert np.allclose(jt, exact, atol=1e-12) and np.allclose(jn, exact, atol=1e-7)

    with pytest.raises(UserError, match="the critic failed"):
        BatchFunction(lambda x: x.no_such_method(), "critic", (x[:2],))


def test_bad_arguments(task, sol, cache_dir):
    critic = QuadraticCritic(sol.P)
    with pytest.raises(UserError, match="slice dims"):
        hjbcheck.audit_critic(critic, task, slice_dims=(1, 1), cache_dir=cache_dir)
    with pytest.raises(UserError, match="dt grid"):
        hjbcheck.audit_critic(critic, task, dt_grid=(0.1, -1.0), cache_dir=cache_dir)
    with pytest.raises(UserError, match="policy returns shape"):
        hjbcheck.audit_critic(critic, task, lambda x, dt: x, cache_dir=cache_dir, **SMALL)


def test_nonlinear_closed_form_task(tmp_path):
    # The coupled Duffing chain: ground truth from its closed form, the true one-step map by
    # RK4 (TrueModel), trajectories by integrating the optimal closed loop.
    duffing = make("coupled_duffing")
    res = hjbcheck.audit_critic(duffing.value, duffing, lambda x, dt: duffing.control(x),
                                TrueModel(duffing), states=16, slice_resolution=3,
                                dt_grid=(0.05, 0.1), cache_dir=tmp_path)
    d = res.to_dict()
    assert res.passed, res.failed_checks
    assert d["ground_truth"]["methods"] == {"closed_form": 16}
    assert d["ground_truth"]["trajectories"]["method"] == {"closed_form": 2}
    assert d["gradient"]["rel_l2"] < 1e-12 and d["critic"]["differentiation"] == "autograd"
    c = d["vgi_contraction"]
    # the first-order map agrees with the exact one up to O(dt^2)
    gap = [abs(f - t) for f, t in zip(c["first_order"]["max"], c["true"]["max"])]
    assert gap[0] < 0.02 * c["true"]["max"][0] and gap[0] < gap[1]
    # the VGI fixed point with the exact model approaches grad V* as dt shrinks
    fp = [r["true_rel_l2"] for r in c["fixed_point"]["by_dt"]]
    assert fp[0] < fp[1] < 0.1


def test_critic_outputs_are_checked_with_the_reason(task, sol, cache_dir):
    P = sol.P

    def audit(critic, **kw):
        return hjbcheck.audit_critic(critic, task, cache_dir=cache_dir, **SMALL, **kw)

    cases = {
        "returns a scalar for a batch of 2 states": lambda x: float(np.sum(x)),
        r"returns shape \(2, 4\) for a batch of 2 states; it must return shape \(2,\) or "
        r"\(2, 1\)": lambda x: x,
        r"returns shape \(1,\)": lambda x: np.sum(x, axis=(0, 1), keepdims=True)[0],
        "critic returned NaN at 2 of 2 probe states": lambda x: np.full(len(x), np.nan),
    }
    for message, critic in cases.items():
        with pytest.raises(UserError, match=message) as err:
            audit(critic)
        assert "\n" not in str(err.value)

    def nan_off_the_probe(x):  # finite at the initial states (at rest), NaN where |v_1| > 0.5
        v = -np.einsum("mi,ij,mj->m", x, P, x)
        return np.where(np.abs(x[:, 1]) > 0.5, np.nan, v)

    with pytest.raises(UserError, match=r"the critic returned NaN at \d+ of 64 (trajectory|box) "
                                        r"states \(first at x = \[") as err:
        audit(nan_off_the_probe)
    assert "\n" not in str(err.value)

    def inf_gradient(x):
        t = torch.as_tensor(x)
        return -torch.sqrt(torch.abs(t[:, 0]))  # d/dx1 is inf where x1 = 0 (the slice)

    with pytest.raises(UserError, match="critic's gradient returned"):
        audit(inf_gradient)


def test_policy_and_model_outputs_are_checked_with_the_reason(task, sol, cache_dir):
    critic = QuadraticCritic(sol.P)
    K = sol.K
    with pytest.raises(UserError, match="the policy returns a scalar"):
        hjbcheck.audit_critic(critic, task, lambda x, dt: 0.0, cache_dir=cache_dir, **SMALL)
    with pytest.raises(UserError, match=r"the policy returned NaN at \d+ of 64 (trajectory|box) "
                                        r"states"):
        hjbcheck.audit_critic(
            critic, task, lambda x, dt: np.where(np.abs(x[:, 1:2]) > 0.5, np.nan, -x @ K.T),
            cache_dir=cache_dir, **SMALL)

    class BadReward(TrueModel):
        def reward(self, x, u):
            return np.asarray(super().reward(x, u)).reshape(-1)[:1]

    with pytest.raises(UserError, match=r"the reward model returns shape \(1,\) for a batch of "
                                        r"2 states"):
        hjbcheck.audit_critic(critic, task, lqr_policy(sol), BadReward(task),
                              cache_dir=cache_dir, **SMALL)


# ---------------------------------------------------------------------------------------------
# Figures a reader can trust
# ---------------------------------------------------------------------------------------------


def _meshes(fig):
    """The maps of a slice figure's panels (not of its colour bar)."""
    return [ax.collections[0] for ax in fig.axes if ax.get_xlabel()]


def test_slice_figures_share_colour_limits_name_coordinates_and_mark_the_region(exact, task):
    figs = exact.figures()
    for name in ("residual_map", "gradient_error_map"):
        fig = figs[name]
        meshes = _meshes(fig)
        assert len(meshes) == 2, name  # true / learned model; value / gradient error
        assert meshes[0].norm.vmin == meshes[1].norm.vmin
        assert meshes[0].norm.vmax == meshes[1].norm.vmax
        panels = [ax for ax in fig.axes if ax.get_xlabel()]
        # 1-based names (x1, v1, x2, v2: coordinates 0 and 2 are x1 and x2), the rest stated
        assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in panels] == [("x1", "x2")] * 2
        suptitle = fig.get_suptitle()
        assert "task oscillator" in suptitle and "QuadraticCritic" in suptitle
        assert "v1 = v2 = 0" in suptitle
        # the trajectory states' region, outlined and in the legend
        labels = [ln.get_label() for ln in panels[0].get_lines()]
        assert "trajectory states (projected)" in labels
    # the value error map beside the gradient error map, on the same slice
    titles = [ax.get_title() for ax in figs["gradient_error_map"].axes if ax.get_xlabel()]
    assert titles[0].startswith("value error") and titles[1].startswith("gradient error")
    # the residual's shared limit is the larger panel's largest |R|
    m = exact.maps
    peak = max(np.nanmax(np.abs(m.residual_true)), np.nanmax(np.abs(m.residual_learned)))
    assert _meshes(figs["residual_map"])[0].norm.vmax == pytest.approx(peak)


def test_contraction_figure_renders_its_mathematics_and_labels_every_line(exact):
    fig = exact.figures()["contraction"]
    ax = fig.axes[0]
    handles, labels = ax.get_legend_handles_labels()
    drawn = [ln for ln in ax.get_lines()]
    assert all(not ln.get_label().startswith("_") for ln in drawn)  # every line is labelled
    assert len([h for h in handles if h in drawn]) == len(drawn)  # and in the legend
    assert any("$" in lab and r"\rho" in lab for lab in labels)  # mathtext, not e^{-ρdt}
    assert "$" in ax.get_ylabel() and "task oscillator" in ax.get_title()
    fig.canvas.draw()  # the mathematics parses


def test_dt_sweep_shows_the_lqr_law_under_the_same_hold(exact, sol, task):
    s = exact.to_dict()["dt_sweep"]
    law = s["lqr_law"]
    # the exact LQR critic's policy is the LQR law: the same returns, rollout for rollout
    assert law["mean_return"] == pytest.approx(s["policies"]["audited"]["mean_return"],
                                               rel=1e-12)
    assert law["return_gap"][0] < 0.005
    ax = exact.figures()["dt_sweep"].axes[0]
    labels = [ln.get_label() for ln in ax.get_lines()]
    assert "LQR law clip(-Kx), same hold" in labels and "audited" in labels
    assert "QuadraticCritic" in ax.get_title()


def test_policies_swept_together_return_what_each_returns_alone(task, sol):
    from hjbcheck.audit import dt_sweep

    x0 = task.sample_initial(np.random.default_rng(3), 5)

    def law(x, dt):
        return task.clip_action(-x @ sol.K.T)

    def broken(x, dt):  # NaN where x1 > 1: those rollouts stop at -inf, the others go on
        u = law(x, dt)
        u[x[:, 0] > 1.0] = np.nan
        return u

    alone = [dt_sweep.policy_return(task, a, x0, 3.0, 0.1) for a in (law, broken)]
    together = dt_sweep.policy_returns(task, [law, broken], x0, 3.0, 0.1)
    assert np.isinf(alone[1]).any() and np.isfinite(alone[1]).any()
    np.testing.assert_allclose(together[0], alone[0], rtol=1e-12)
    np.testing.assert_allclose(together[1], alone[1], rtol=1e-12)
