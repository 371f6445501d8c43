"""Tests for the conditional NAF-DSF (flowplan_jax/models/flow.py)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.models import flow as F

CFG = F.FlowConfig(dim=4, num_layers=3, hidden=16, num_hidden_layers=3, num_components=4,
                   context_dim=3)


@functools.partial(jax.jit, static_argnums=2)
def _perturb(params, key, scale=0.2):
    """Random non-identity parameters (the masks are re-applied inside the conditioner)."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    return unravel(flat + scale * jax.random.normal(key, flat.shape))


@pytest.fixture(scope="module")
def params():
    return _perturb(F.init_flow_params(CFG, jax.random.key(0)), jax.random.key(1))


@pytest.fixture(scope="module")
def contexts():
    return jax.random.normal(jax.random.key(2), (3, CFG.context_dim))


@pytest.fixture(scope="module")
def fwd():
    return jax.jit(lambda p, z, c: F.forward_and_log_det(p, z, c, CFG))


@pytest.fixture(scope="module")
def fwd_batch():
    return jax.jit(jax.vmap(lambda p, z, c: F.forward_and_log_det(p, z, c, CFG),
                            in_axes=(None, 0, None)))


@pytest.fixture(scope="module")
def inv_batch():
    return jax.jit(jax.vmap(lambda p, z, c: F.inverse_and_log_det(p, z, c, CFG),
                            in_axes=(None, 0, None)))


def test_made_masks_hand_example():
    # D = 3, 4 hidden units of degree 0,1,2,0, one hidden layer, 2 context inputs.
    m_in, m_out = F.made_masks(3, 4, 1, 2)
    expect_in = np.array(
        [[0, 1, 1, 0],  # x0 (degree 1) -> hidden of degree >= 1
         [0, 0, 1, 0],  # x1 (degree 2)
         [0, 0, 0, 0],  # x2 (degree 3) feeds nothing
         [1, 1, 1, 1],  # context
         [1, 1, 1, 1]], np.float32)
    expect_out = np.array(
        [[1, 1, 1],  # hidden degree 0 -> every output
         [0, 1, 1],  # degree 1 -> outputs of degree 2, 3
         [0, 0, 1],
         [1, 1, 1]], np.float32)
    np.testing.assert_array_equal(m_in, expect_in)
    np.testing.assert_array_equal(m_out, expect_out)


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_made_masks_are_autoregressive(dim):
    masks = F.made_masks(dim, 16, 3, 2)
    conn = masks[0][:dim]
    for m in masks[1:]:
        conn = (conn @ m > 0).astype(np.float32)
    # conn[j, i] > 0 iff output i can see input j: only j < i allowed.
    np.testing.assert_array_equal(conn > 0, np.triu(np.ones((dim, dim), bool), k=1))
    # every output sees the context through some hidden path (degree-0 units)
    ctx = masks[0][dim:]
    for m in masks[1:]:
        ctx = (ctx @ m > 0).astype(np.float32)
    assert np.all(ctx > 0)


def test_made_masks_bad_input():
    with pytest.raises(ValueError, match="made_masks"):
        F.made_masks(0, 8, 2, 1)


def test_dsf_transform_matches_float64_reference():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50,)).astype(np.float32) * 2
    raw_a = rng.normal(size=(50, 6)).astype(np.float32)
    b = rng.normal(size=(50, 6)).astype(np.float32)
    wl = rng.normal(size=(50, 6)).astype(np.float32)
    delta = 1e-6
    y, ld = F.dsf_transform(jnp.asarray(x), raw_a, b, wl, delta)

    x64, a64 = x.astype(np.float64), np.log1p(np.exp(raw_a.astype(np.float64))) + F.A_MIN
    w64 = np.exp(wl) / np.exp(wl.astype(np.float64)).sum(-1, keepdims=True)
    sig = 1 / (1 + np.exp(-(a64 * x64[:, None] + b)))
    s = (w64 * sig).sum(-1)
    p = (1 - delta) * s + delta / 2
    y_ref = np.log(p) - np.log1p(-p)
    dy_ref = (1 - delta) * (w64 * a64 * sig * (1 - sig)).sum(-1) / (p * (1 - p))
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ld, np.log(dy_ref), rtol=1e-5, atol=1e-5)


def _dsf_log_space_float64(x, raw_a, b, wl, delta):
    """float64 log-space reference (log-sum-exps only: no sigmoid is formed)."""
    x, raw_a, b, wl = (np.asarray(v, np.float64) for v in (x, raw_a, b, wl))
    a = np.logaddexp(0.0, raw_a) + F.A_MIN
    u = a * x[..., None] + b
    log_w = wl - np.logaddexp.reduce(wl, axis=-1, keepdims=True)
    ls_pos, ls_neg = -np.logaddexp(0.0, -u), -np.logaddexp(0.0, u)
    log_s = np.logaddexp.reduce(log_w + ls_pos, axis=-1)
    log_1ms = np.logaddexp.reduce(log_w + ls_neg, axis=-1)
    log_ds = np.logaddexp.reduce(log_w + np.log(a) + ls_pos + ls_neg, axis=-1)
    log_p = np.logaddexp(np.log1p(-delta) + log_s, np.log(delta / 2))
    log_1mp = np.logaddexp(np.log1p(-delta) + log_1ms, np.log(delta / 2))
    return log_p - log_1mp, np.log1p(-delta) + log_ds - log_p - log_1mp


def test_dsf_saturated_components_match_log_space_float64():
    """Every component far in a sigmoid tail (|u| up to ~600): the linear-space form
    must keep s, 1 - s and log ds/dx accurate, as the log-sum-exp form does."""
    rng = np.random.default_rng(1)
    x = (rng.choice([-1.0, 1.0], size=(200,)) * rng.uniform(5, 150, size=(200,))).astype(
        np.float32)
    raw_a = rng.normal(1.0, 1.0, size=(200, 8)).astype(np.float32)
    b = rng.normal(0.0, 3.0, size=(200, 8)).astype(np.float32)
    wl = rng.normal(0.0, 2.0, size=(200, 8)).astype(np.float32)
    y, ld = F.dsf_transform(jnp.asarray(x), raw_a, b, wl, 1e-6)
    y_ref, ld_ref = _dsf_log_space_float64(x, raw_a, b, wl, 1e-6)
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ld, ld_ref, rtol=1e-4, atol=2e-3)
    # ds/dx below float32's smallest normal (~1e-38): a naive product of sigmoids underflows.
    assert np.min(ld_ref) < -90


def test_dsf_finite_for_extreme_inputs_and_gradients():
    x = jnp.array([-1e6, -50.0, 0.0, 50.0, 1e6])
    raw = jnp.array([[-200.0, 0.0], [30.0, 1.0], [0.0, 0.0], [-5.0, 80.0], [1.0, 1.0]])
    y, ld = jax.jit(lambda x, r: F.dsf_transform(x, r, r * 3, r, 1e-6))(x, raw)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(ld))
    assert np.all(np.abs(y) <= CFG.output_bound + 1e-3)
    g = jax.jit(jax.grad(lambda r: jnp.sum(sum(F.dsf_transform(x, r, r * 3, r, 1e-6)))))(raw)
    assert np.all(np.isfinite(g))


def test_identity_at_init(fwd_batch):
    p0 = F.init_flow_params(CFG, jax.random.key(3))
    z = jax.random.normal(jax.random.key(4), (64, CFG.dim)) * 1.5
    c = jax.random.normal(jax.random.key(5), (CFG.context_dim,))
    y, ld = fwd_batch(p0, z, c)
    # Each layer is g(x) = logit((1 - delta) sigmoid(x) + delta / 2); three layers compose
    # elementwise (the permutations cancel). float64 reference:
    d = CFG.delta
    ref = np.asarray(z, np.float64)
    ref_ld = np.zeros(z.shape[0])
    for _ in range(CFG.num_layers):
        s = 1 / (1 + np.exp(-ref))
        p = (1 - d) * s + d / 2
        ref_ld += np.log((1 - d) * s * (1 - s) / (p * (1 - p))).sum(-1)
        ref = np.log(p) - np.log1p(-p)
    np.testing.assert_allclose(y, ref, atol=2e-6)
    np.testing.assert_allclose(ld, ref_ld, atol=2e-5)
    # and that is the identity up to the analytic squeeze bound 3 * delta/2 * (2 + e^|x|)
    bound = CFG.num_layers * d / 2 * (2 + np.exp(np.abs(np.asarray(z)) + 0.01))
    assert np.all(np.abs(np.asarray(y) - np.asarray(z)) <= bound + 1e-6)
    # with delta = 0 the initial flow is exactly the identity (up to float rounding)
    cfg0 = F.FlowConfig(**{**CFG.__dict__, "delta": 0.0})
    y0, ld0 = jax.jit(jax.vmap(lambda v: F.forward_and_log_det(p0, v, c, cfg0)))(z)
    np.testing.assert_allclose(y0, z, atol=5e-6)
    np.testing.assert_allclose(ld0, 0.0, atol=5e-6)


def test_log_det_matches_slogdet_of_jacobian(params, contexts, fwd):
    zs = jax.random.normal(jax.random.key(6), (4, CFG.dim)) * 1.5
    jac_fn = jax.jit(jax.jacfwd(lambda p, v, c: F.forward_and_log_det(p, v, c, CFG)[0], 1))
    for c in contexts:
        for z in zs:
            jac = jac_fn(params, z, c)
            sign, ref = np.linalg.slogdet(np.asarray(jac, np.float64))
            assert sign > 0
            _, ld = fwd(params, z, c)
            np.testing.assert_allclose(ld, ref, rtol=1e-4, atol=1e-4)


def test_layer_jacobian_is_lower_triangular(params, contexts):
    lp = jax.tree.map(lambda a: a[0], params["layers"])
    z = jax.random.normal(jax.random.key(7), (CFG.dim,))
    jac = np.asarray(jax.jit(jax.jacfwd(lambda v: F.layer_forward(lp, v, contexts[0], CFG)[0]))(z))
    np.testing.assert_array_equal(np.triu(jac, k=1), 0.0)
    assert np.all(np.diag(jac) > 0)
    # and the strict lower triangle is actually used
    assert np.all(np.abs(jac[np.tril_indices(CFG.dim, k=-1)]) > 0)
    # the whole flow is triangular for a single layer
    cfg1 = F.FlowConfig(**{**CFG.__dict__, "num_layers": 1})
    p1 = {"layers": jax.tree.map(lambda a: a[:1], params["layers"])}
    jac1 = jax.jit(jax.jacfwd(lambda v: F.forward_and_log_det(p1, v, contexts[0], cfg1)[0]))(z)
    jac1 = np.asarray(jac1)
    np.testing.assert_array_equal(np.triu(jac1, k=1), 0.0)


def test_context_changes_the_output(params, contexts, fwd):
    z = jnp.ones((CFG.dim,)) * 0.3
    y0, _ = fwd(params, z, contexts[0])
    y1, _ = fwd(params, z, contexts[1])
    assert np.all(np.abs(np.asarray(y0) - np.asarray(y1)) > 1e-4)  # first dim too


def test_inverse_recovers_input(params, contexts, fwd_batch, inv_batch):
    key = jax.random.key(8)
    z0 = jnp.concatenate([
        jax.random.uniform(key, (48, CFG.dim), minval=-5.0, maxval=5.0),
        jax.random.normal(jax.random.key(9), (48, CFG.dim)),
    ])
    for c in contexts:
        zn, ld = fwd_batch(params, z0, c)
        assert np.max(np.abs(np.asarray(zn) - np.asarray(z0))) > 0.5  # far from the identity
        rec, ild = inv_batch(params, zn, c)
        assert np.max(np.abs(np.asarray(rec) - np.asarray(z0))) < 1e-4
        np.testing.assert_allclose(ild, -np.asarray(ld), atol=1e-4)


def test_inverse_clips_outside_the_bounds(params, contexts, inv_batch):
    big = jnp.full((1, CFG.dim), 100.0)
    rec, ild = inv_batch(params, big, contexts[0])
    assert np.all(np.isfinite(rec)) and np.all(np.isfinite(ild))
    assert np.all(np.abs(np.asarray(rec)) <= CFG.bound)
    assert not bool(F.in_range(big, CFG)[0])
    assert bool(F.in_range(jnp.zeros((CFG.dim,)), CFG))


@pytest.mark.parametrize("n", [32, F.BATCHED_MIN_SAMPLES])  # per-example / feature-major
def test_sample_log_prob_consistent_with_inverse_log_prob(params, contexts, n):
    zn, lq = jax.jit(lambda p, c: F.sample_and_log_prob(p, c, CFG, key=jax.random.key(10), n=n))(
        params, contexts[0])
    assert zn.shape == (n, CFG.dim) and lq.shape == (n,)
    lp = jax.jit(lambda p, z, c: F.log_prob(p, z, c, CFG))(params, zn, contexts[0])
    np.testing.assert_allclose(lp, lq, atol=2e-4)


def test_density_integrates_to_one_1d():
    cfg = F.FlowConfig(dim=1, num_layers=2, hidden=16, num_components=4, context_dim=2)
    p = _perturb(F.init_flow_params(cfg, jax.random.key(11)), jax.random.key(12), 0.3)
    c = jnp.array([0.5, -1.0])
    ends = jax.jit(jax.vmap(lambda v: F.forward_and_log_det(p, v, c, cfg)[0]))(
        jnp.array([[-8.0], [8.0]]))
    lo, hi = float(ends[0, 0]), float(ends[1, 0])  # the image of [-8, 8] holds all the mass
    grid = jnp.linspace(lo, hi, 2001)[:, None]
    dens = np.exp(np.asarray(jax.jit(lambda z: F.log_prob(p, z, c, cfg))(grid), np.float64))
    assert dens.max() > 2 * dens.mean()  # not uniform: a real change of variables
    mass = np.trapezoid(dens, np.asarray(grid[:, 0], np.float64))
    assert abs(mass - 1.0) < 2e-3


def test_inverse_sample_log_prob_matches_data_log_prob(params, contexts):
    x, lq = jax.jit(lambda p, c: F.inverse_sample(p, c, CFG, key=jax.random.key(13), n=16))(
        params, contexts[1])
    assert x.shape == (16, CFG.dim) and lq.shape == (16,)
    ref = jax.jit(lambda p, x, c: F.data_log_prob(p, x, c, CFG))(params, x, contexts[1])
    np.testing.assert_allclose(lq, ref, atol=2e-4)


def test_batch_equals_per_element_loop(params, contexts, fwd):
    z = jax.random.normal(jax.random.key(14), (6, CFG.dim))
    yb, ldb = jax.vmap(fwd, in_axes=(None, 0, 0))(params, z, jnp.tile(contexts[:2], (3, 1)))
    for i in range(6):
        y, ld = fwd(params, z[i], contexts[i % 2])
        np.testing.assert_allclose(yb[i], y, atol=1e-6)
        np.testing.assert_allclose(ldb[i], ld, atol=1e-6)


@pytest.mark.parametrize("delta", [CFG.delta, 0.0])
def test_batched_forward_equals_vmapped_per_example(params, contexts, delta):
    # The sampler's feature-major path (conditioner_batched, dsf_transform on (D, K, N),
    # unrolled layers) against the per-example map under vmap: values and parameter
    # gradients, for an odd layer count (the final reversal) and the log-space DSF.
    cfg = F.FlowConfig(**{**CFG.__dict__, "delta": delta})
    z = jax.random.normal(jax.random.key(16), (37, CFG.dim)) * 1.5
    c = contexts[1]
    ref = jax.vmap(lambda v, p: F.forward_and_log_det(p, v, c, cfg), in_axes=(0, None))
    new = lambda v, p: F.forward_and_log_det_batched(p, v, c, cfg)  # noqa: E731
    y0, ld0 = jax.jit(ref)(z, params)
    y1, ld1 = jax.jit(new)(z, params)
    np.testing.assert_allclose(y1, y0, atol=2e-5, rtol=1e-5)
    np.testing.assert_allclose(ld1, ld0, atol=2e-5, rtol=1e-5)
    loss = lambda f: lambda p: jnp.sum(jnp.sin(f(z, p)[0])) + jnp.sum(f(z, p)[1])  # noqa: E731
    g0 = jax.jit(jax.grad(loss(ref)))(params)
    g1 = jax.jit(jax.grad(loss(new)))(params)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        np.testing.assert_allclose(b, a, atol=2e-4, rtol=1e-4)
    with pytest.raises(ValueError, match=r"z0 must have shape \(N, 4\)"):
        F.forward_and_log_det_batched(params, z[0], c, cfg)


def test_elu_matches_jax_nn_elu():
    h = jnp.linspace(-30.0, 5.0, 4001)
    np.testing.assert_allclose(F._elu(h), jax.nn.elu(h), atol=1e-7)
    g = jax.vmap(jax.grad(F._elu))(h)
    np.testing.assert_allclose(g, jax.vmap(jax.grad(jax.nn.elu))(h), atol=1e-6)


def test_jit_does_not_retrace(params, contexts):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(p, c, key):
        return F.sample_and_log_prob(p, c, CFG, key=key, n=8)

    chex.clear_trace_counter()
    for i in range(3):
        f(params, contexts[i], jax.random.key(i))
    p2 = jax.tree.map(lambda a: a * 1.01, params)
    f(p2, contexts[0], jax.random.key(5))


def test_gradients_are_finite(params, contexts):
    def loss(p):
        zn, lq = F.sample_and_log_prob(p, contexts[0], CFG, key=jax.random.key(15), n=8)
        return jnp.mean(jnp.sum(zn**2, -1) + lq)

    g = jax.jit(jax.grad(loss))(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))
    assert any(np.any(x != 0) for x in jax.tree.leaves(g))


def test_batched_bijector_and_its_density(params, contexts):
    # The batched bijector view (formerly a distrax.Bijector): maps, inverse, and the density
    # of a pushed-forward standard normal against scipy's normal log-pdf minus the log-det.
    from scipy.stats import norm

    z = jax.random.normal(jax.random.key(16), (2, 3, CFG.dim))

    @jax.jit
    def run(p, c, z):
        bij = F.ConditionalDSF(p, c, CFG)
        y, ld = bij.forward_and_log_det(z)
        x, ild = bij.inverse_and_log_det(y)
        return y, ld, x, ild, F.log_prob(p, y, c, CFG)

    y, ld, x, ild, lq = run(params, contexts[2], z)
    assert y.shape == (2, 3, CFG.dim) and ld.shape == (2, 3)
    y_ref, ld_ref = jax.jit(lambda p, v, c: F.forward_and_log_det(p, v, c, CFG))(
        params, z[1, 2], contexts[2])
    np.testing.assert_allclose(y[1, 2], y_ref, atol=1e-6)
    np.testing.assert_allclose(ld[1, 2], ld_ref, atol=1e-6)
    assert np.max(np.abs(np.asarray(x) - np.asarray(z))) < 1e-4
    np.testing.assert_allclose(ild, -np.asarray(ld), atol=1e-4)
    z64 = np.asarray(z, np.float64)
    lq_ref = norm.logpdf(z64).sum(-1) - np.asarray(ld, np.float64)
    np.testing.assert_allclose(np.asarray(lq), lq_ref, atol=2e-4)


def test_bad_shapes_raise(params):
    with pytest.raises(ValueError, match="z0 must have shape"):
        F.forward_and_log_det(params, jnp.zeros((CFG.dim + 1,)), jnp.zeros(3), CFG)
    with pytest.raises(ValueError, match="context must have shape"):
        F.forward_and_log_det(params, jnp.zeros((CFG.dim,)), jnp.zeros(4), CFG)
    with pytest.raises(ValueError, match="log_prob"):
        F.log_prob(params, jnp.zeros((2, 7)), jnp.zeros(3), CFG)
    with pytest.raises(ValueError, match="FlowConfig.delta"):
        F.FlowConfig(delta=1.5)
