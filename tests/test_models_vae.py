"""Tests of the conditional sigma-VAE (flowplan_jax.models.vae)."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.models import vae as V
from flowplan_jax.types import Trajectory

SMALL = {"conv_channels": (4, 4, 4), "kernel_size": 3, "hidden": 16}
T, H = 20, 20


def _arrays(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = (rng.normal(size=(n, T, 2)) * [1.0, 0.05]).astype(np.float32)
    c = np.concatenate(
        [rng.normal(size=(n, H, 2)) * [1.0, 0.05], 10.0 + 3.0 * rng.normal(size=(n, H, 1))], -1
    ).astype(np.float32)
    return x, c


def _smooth64(a: np.ndarray, sigma: float) -> np.ndarray:
    """Loop reference of the Gaussian smoothing along axis -2 (float64)."""
    a = np.asarray(a, np.float64)
    out = np.zeros_like(a)
    n = a.shape[-2]
    for t in range(n):
        w = np.array([math.exp(-0.5 * ((t - s) / sigma) ** 2) for s in range(n)])
        out[..., t, :] = np.tensordot(w / w.sum(), a, axes=([0], [a.ndim - 2]))
    return out


@pytest.fixture(scope="module")
def data():
    return _arrays(32)


@pytest.fixture(scope="module")
def norm(data):
    return V.compute_normalizer(*data)


@pytest.fixture(scope="module")
def model(norm):
    return V.init_vae(V.VAEConfig(latent_dim=5, **SMALL), norm, key=jax.random.PRNGKey(0))


def test_normalizer_matches_numpy(data, norm):
    x, c = data
    np.testing.assert_allclose(norm.x_mean, x.reshape(-1, 2).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.x_std, x.reshape(-1, 2).std(0), rtol=1e-5)
    np.testing.assert_allclose(norm.c_mean, c.reshape(-1, 3).mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.c_std, c.reshape(-1, 3).std(0), rtol=1e-5)
    const = V.compute_normalizer(np.ones((3, T, 2)), np.ones((3, H, 3)))
    assert np.all(np.asarray(const.x_std) > 0) and np.all(np.asarray(const.c_std) > 0)
    with pytest.raises(ValueError, match="non-finite"):
        V.compute_normalizer(np.full((3, T, 2), np.nan), c[:3])


def _route_lines() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Four ego-frame centerlines `(4, 64, 2)` with their masks and the hand-derived y and
    heading at `ROUTE_DISTANCES` ahead: a straight lane 1.5 m to the left; one rotated by
    0.3 rad through (0, -1); a left turn of radius 20 m starting at the ego; a short
    straight line (8 valid points, the end extended)."""
    from flowplan_jax.geometry import resample_polyline

    d = np.asarray(V.ROUTE_DISTANCES)
    t = np.linspace(-20.0, 60.0, 200)
    lines, masks, ys, hs = [], [], [], []

    def add(raw, y, h, n=64):
        line, mask = resample_polyline(raw, n)
        pad = np.zeros((64, 2), np.float32)
        pad[: line.shape[0]] = line
        full = np.zeros(64, bool)
        full[: mask.shape[0]] = mask
        lines.append(pad), masks.append(full), ys.append(y), hs.append(h)

    add(np.stack([t, np.full_like(t, 1.5)], -1), np.full_like(d, 1.5), 0 * d)
    th = 0.3  # foot of the origin on the line p(u) = (0, -1) + u (cos, sin): u0 = sin(th)
    u = t + np.sin(th)
    add(np.stack([u * np.cos(th), -1 + u * np.sin(th)], -1),
        -1 + (np.sin(th) + d) * np.sin(th), np.full_like(d, th))
    r, a = 20.0, np.linspace(-0.5, 2.0, 400)  # arc length r * a, a = 0 at the ego
    add(np.stack([r * np.sin(a), r * (1 - np.cos(a))], -1), r * (1 - np.cos(d / r)), d / r)
    add(np.stack([np.linspace(-4.0, 3.0, 8), np.zeros(8)], -1), 0 * d, 0 * d)
    return np.stack(lines), np.stack(masks), np.stack(ys), np.stack(hs)


def test_vae_context_channels():
    rng = np.random.default_rng(1)
    hc = rng.normal(size=(4, H, 2)).astype(np.float32)
    speed = rng.uniform(0, 20, size=(4, H + 1)).astype(np.float32)
    zeros = np.zeros((4, H + 1), np.float32)
    hist = Trajectory(zeros, zeros, zeros, speed, zeros, zeros)
    lines, masks, ys, hs = _route_lines()

    class _S:  # only the fields vae_context reads
        history_controls = hc
        history = hist
        centerline = lines
        centerline_mask = masks

    ctx = np.asarray(V.vae_context(_S()))
    k = len(V.ROUTE_DISTANCES)
    assert ctx.shape == (4, H, V.CONTEXT_CHANNELS) and V.CONTEXT_CHANNELS == 3 + 2 * k
    np.testing.assert_array_equal(ctx[..., :2], hc)
    np.testing.assert_array_equal(ctx[..., 2], speed[:, 1:])
    np.testing.assert_array_equal(ctx[:, -1, 2], speed[:, -1])  # the current speed is last
    # The route channels: the same in every row, the hand-derived values (the 20 m arc is
    # a resampled polyline: chord error ~ spacing^2 / (8 r), about 0.02 m and 0.01 rad).
    np.testing.assert_array_equal(ctx[:, :1, 3:].repeat(H, 1), ctx[..., 3:])
    np.testing.assert_allclose(ctx[:, 0, 3:3 + k], ys, atol=0.03)
    np.testing.assert_allclose(ctx[:, 0, 3 + k:], hs, atol=0.02)
    # One scene (no batch axis) gives that scene's row.
    one = type("_One", (), {"history_controls": hc[2], "history": jax.tree_util.tree_map(
        lambda a: a[2], hist), "centerline": lines[2], "centerline_mask": masks[2]})
    np.testing.assert_allclose(np.asarray(V.vae_context(one())), ctx[2], atol=1e-6)

    class _Bad:
        history_controls = hc
        history = Trajectory(zeros[:, :5], zeros, zeros, speed[:, :5], zeros, zeros)
        centerline = lines
        centerline_mask = masks

    with pytest.raises(ValueError, match="history.speed"):
        V.vae_context(_Bad())

    class _BadLine(_S):
        centerline = lines[:2]

    with pytest.raises(ValueError, match="centerline"):
        V.vae_context(_BadLine())


@pytest.mark.parametrize("latent_dim", [3, 5, 8, 16, 32])
def test_shapes_every_latent_dim(latent_dim, data, norm):
    """Abstract evaluation (no compile) of init, encode, decode, sampling and the loss."""
    x, c = data
    cfg = V.VAEConfig(latent_dim=latent_dim, **SMALL)
    m = jax.eval_shape(lambda k: V.init_vae(cfg, norm, key=k), jax.random.PRNGKey(0))
    f32 = jnp.float32
    mean, log_std = jax.eval_shape(V.encode, m, x[:7], c[:7])
    assert mean.shape == log_std.shape == (7, latent_dim) and mean.dtype == f32
    assert jax.eval_shape(V.encode, m, x[0], c[0])[0].shape == (latent_dim,)
    z = jax.ShapeDtypeStruct((7, latent_dim), f32)
    assert jax.eval_shape(V.decode, m, z, c[:7]).shape == (7, T, 2)
    z1 = jax.ShapeDtypeStruct((latent_dim,), f32)
    assert jax.eval_shape(V.decode, m, z1, c[0]).shape == (T, 2)
    zz, ctrl = jax.eval_shape(lambda mm, k: V.sample_controls(mm, c[0], 6, key=k), m,
                              jax.random.PRNGKey(1))
    assert zz.shape == (6, latent_dim) and ctrl.shape == (6, T, 2)
    loss, (stats, metrics) = jax.eval_shape(
        lambda mm, k: V.sigma_vae_loss(mm.params, mm.batch_stats, norm, x, c, cfg, key=k),
        m, jax.random.PRNGKey(1))
    assert loss.shape == () and metrics["kl_per_dim"].shape == (latent_dim,)
    assert jax.tree.structure(stats) == jax.tree.structure(m.batch_stats)


def test_largest_latent_dim_runs(data, norm):
    x, c = data
    cfg = V.VAEConfig(latent_dim=32, **SMALL)
    m = V.init_vae(cfg, norm, key=jax.random.PRNGKey(32))
    loss, (_, metrics) = jax.jit(
        lambda mm: V.sigma_vae_loss(mm.params, mm.batch_stats, norm, x, c, cfg,
                                    key=jax.random.PRNGKey(1)))(m)
    assert np.isfinite(loss) and metrics["kl_per_dim"].shape == (32,)
    mean, _ = jax.jit(V.encode)(m, x, c)
    out = jax.jit(V.decode)(m, mean, c)
    assert out.shape == (32, T, 2) and np.all(np.isfinite(out))


def test_bad_shapes_raise(model, data):
    x, c = data
    with pytest.raises(ValueError, match="z: expected shape"):
        V.decode(model, jnp.zeros((4, 3)), c[:4])
    with pytest.raises(ValueError, match="context: expected shape"):
        V.decode(model, jnp.zeros((4, 5)), c[:4, :10])
    with pytest.raises(ValueError, match="batch shape"):
        V.decode(model, jnp.zeros((3, 5)), c[:4])
    with pytest.raises(ValueError, match="controls: expected shape"):
        V.encode(model, x[:4, :, :1], c[:4])
    with pytest.raises(ValueError, match="latent_dim"):
        V.VAEConfig(latent_dim=0)


def test_decoder_stays_inside_bounds(model, data):
    _, c = data
    bic = BicycleConfig(min_accel=-5.0, max_accel=2.0, max_steer=0.3)
    cfg = V.VAEConfig.from_bicycle(bic, latent_dim=5, **SMALL)
    m = model.replace(config=cfg)  # the bounds are static: same parameters
    # Blow up the output layer so the tanh saturates at both ends.
    params = jax.tree.map(lambda p: p * 50.0, m.params)
    m = m.replace(params=params)
    z = 30.0 * jax.random.normal(jax.random.PRNGKey(2), (32, 5))
    out = np.asarray(jax.jit(V.decode)(m, z, c))
    assert np.all(np.isfinite(out))
    assert out[..., 0].min() >= bic.min_accel and out[..., 0].max() <= bic.max_accel
    assert np.abs(out[..., 1]).max() <= bic.max_steer
    # The saturation really is reached (else the test could not fail).
    assert out[..., 0].min() < bic.min_accel + 0.5 and out[..., 0].max() > bic.max_accel - 0.5


def test_smoothing_matrix():
    np.testing.assert_array_equal(V.smoothing_matrix(5, 0.0), np.eye(5))
    w = V.smoothing_matrix(7, 1.5)
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-6)
    assert w[3, 2] == pytest.approx(w[3, 4]) and w[3, 3] > w[3, 2] > w[3, 1]
    assert w[3, 2] / w[3, 3] == pytest.approx(math.exp(-0.5 / 1.5**2), rel=1e-5)
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 20, 2))
    np.testing.assert_allclose(V.smooth_controls(jnp.asarray(a, jnp.float32), 1.5),
                               _smooth64(a, 1.5), rtol=1e-5, atol=1e-5)
    const = np.full((20, 2), 0.7, np.float32)  # constants pass through unchanged
    np.testing.assert_allclose(V.smooth_controls(const, 2.0), const, rtol=1e-6)


def test_squash_maps_zero_to_training_mean(norm):
    cfg = V.VAEConfig(**SMALL)
    out = np.asarray(V.squash(jnp.zeros((T, 2)), norm, cfg))
    np.testing.assert_allclose(out, np.broadcast_to(np.asarray(norm.x_mean), (T, 2)),
                               rtol=1e-5, atol=1e-6)


def test_batchnorm_train_vs_eval(model, norm, data):
    x, c = data
    cfg = model.config
    module = V.CVAE(cfg)
    x_n = (x - np.asarray(norm.x_mean)) / np.asarray(norm.x_std)
    c_n = (c - np.asarray(norm.c_mean)) / np.asarray(norm.c_std)
    x_n, c_n = x_n.astype(np.float32), c_n.astype(np.float32)
    x_alt = x_n.copy()
    x_alt[1:] = 3.0 * x_alt[1:] + 1.0  # change every example except the first
    c_alt = c_n.copy()
    c_alt[1:] = 2.0 * c_alt[1:] - 0.5

    def run(xn, cn, train):
        if train:
            (mean, _), upd = module.apply(model.variables, xn, cn, True, method=V.CVAE.encode,
                                          mutable=["batch_stats"])
            return np.asarray(mean), upd["batch_stats"]
        mean, _ = module.apply(model.variables, xn, cn, False, method=V.CVAE.encode)
        return np.asarray(mean), None

    eval_a, _ = run(x_n, c_n, False)
    eval_b, _ = run(x_alt, c_alt, False)
    np.testing.assert_allclose(eval_a[0], eval_b[0], rtol=1e-5, atol=1e-6)  # per example
    train_a, stats_a = run(x_n, c_n, True)
    train_b, _ = run(x_alt, c_alt, True)
    assert np.max(np.abs(train_a[0] - train_b[0])) > 1e-3  # batch statistics in train mode
    assert np.max(np.abs(train_a[0] - eval_a[0])) > 1e-3
    # Running averages move by (1 - momentum) toward the batch statistics.
    old = jax.tree.leaves(model.batch_stats)
    new = jax.tree.leaves(stats_a)
    assert any(np.max(np.abs(np.asarray(a) - np.asarray(b))) > 1e-4 for a, b in zip(old, new,
                                                                                   strict=True))
    # The first BatchNorm's batch mean is the mean of its conv output: check the update rule.
    conv = model.params["encoder"]["_ConvStack_0"]["Conv_0"]
    hist = np.concatenate([c_n, np.zeros((32, H, 1), np.float32)], -1)
    fut = np.concatenate([x_n, np.zeros((32, T, 1)), np.ones((32, T, 1))], -1)
    seq = np.concatenate([hist, fut], 1).astype(np.float64)
    kern, bias = np.asarray(conv["kernel"], np.float64), np.asarray(conv["bias"], np.float64)
    pad = np.pad(seq, ((0, 0), (1, 1), (0, 0)))
    y = sum(pad[:, k:k + H + T] @ kern[k] for k in range(3)) + bias
    old_mean = np.asarray(model.batch_stats["encoder"]["_ConvStack_0"]["BatchNorm_0"]["mean"])
    new_mean = np.asarray(stats_a["encoder"]["_ConvStack_0"]["BatchNorm_0"]["mean"])
    expected = cfg.bn_momentum * old_mean + (1 - cfg.bn_momentum) * y.mean((0, 1))
    np.testing.assert_allclose(new_mean, expected, rtol=1e-4, atol=1e-5)
    # The loss in eval mode leaves the batch statistics untouched.
    _, (stats_eval, _) = jax.jit(
        lambda m: V.sigma_vae_loss(m.params, m.batch_stats, norm, x, c, cfg,
                                   key=jax.random.PRNGKey(0), train=False))(model)
    chex.assert_trees_all_equal(stats_eval, model.batch_stats)


def test_loss_matches_float64_reference(model, norm, data):
    x, c = data
    cfg = model.config
    key = jax.random.PRNGKey(7)
    loss, (_, met) = jax.jit(
        lambda m: V.sigma_vae_loss(m.params, m.batch_stats, norm, x, c, cfg, key=key,
                                   train=False))(model)
    # Reference: same network outputs, the formula in numpy float64.
    mean, log_std = V.encode(model, x, c)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    z = np.asarray(mean, np.float64) + np.exp(np.asarray(log_std, np.float64)) * eps
    x_hat = np.asarray(V.decode(model, jnp.asarray(z, jnp.float32), c), np.float64)
    xm, xs = np.asarray(norm.x_mean, np.float64), np.asarray(norm.x_std, np.float64)
    xn, xhn = (_smooth64(x, cfg.smoothing_steps) - xm) / xs, (x_hat - xm) / xs
    mse = np.mean((xn - xhn) ** 2)
    ls = 0.5 * np.log(mse)
    ls = -6.0 + np.log1p(np.exp(ls + 6.0))
    nll = np.sum(0.5 * (xn - xhn) ** 2 / np.exp(2 * ls) + ls + 0.5 * math.log(2 * math.pi),
                 axis=(1, 2))
    mu, lsd = np.asarray(mean, np.float64), np.asarray(log_std, np.float64)
    kl = np.sum(0.5 * (mu**2 + np.exp(2 * lsd) - 1 - 2 * lsd), -1)
    np.testing.assert_allclose(float(loss), np.mean(nll + kl), rtol=1e-4)
    np.testing.assert_allclose(float(met["kl"]), np.mean(kl), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(met["mse"]), mse, rtol=1e-4)
    # Summed over the T*2 dimensions, not averaged: the NLL scales with them.
    assert float(met["nll"]) == pytest.approx(np.mean(nll), rel=1e-4)


def test_loss_gradients_finite_for_extreme_inputs(model, norm, data):
    x, c = data
    cfg = model.config

    def f(params, xx, cc):
        return V.sigma_vae_loss(params, model.batch_stats, norm, xx, cc, cfg,
                                key=jax.random.PRNGKey(0))[0]

    vg = jax.jit(jax.value_and_grad(f))
    x_big = np.clip(x * 1e3, -1e4, 1e4)  # far outside the bounds
    for xx, cc in ((x, c), (x_big, c * 100.0), (np.zeros_like(x) + np.asarray(norm.x_mean), c)):
        val, g = vg(model.params, jnp.asarray(xx), jnp.asarray(cc))
        assert np.isfinite(val)
        assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(g))
    # Decoder gradient w.r.t. z (the flow's training signal) is finite and non-zero.
    gz = jax.grad(lambda z: jnp.sum(V.decode(model, z, c[0])))(jnp.zeros(5))
    assert np.all(np.isfinite(gz)) and np.any(np.abs(gz) > 0)


def test_decode_jit_vmap_1024(model, data):
    _, c = data
    z = jax.random.normal(jax.random.PRNGKey(4), (1024, 5))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def many(m, zz, ctx):
        return jax.vmap(lambda zi: V.decode(m, zi, ctx))(zz)

    out = many(model, z, c[0])
    assert out.shape == (1024, T, 2)
    out2 = many(model, z * 0.5, c[1])  # no retrace for new values
    assert out2.shape == (1024, T, 2)
    ref = np.stack([np.asarray(V.decode(model, z[i], c[0])) for i in range(0, 1024, 256)])
    np.testing.assert_allclose(np.asarray(out)[::256], ref, rtol=1e-5, atol=1e-6)
    # vmap over scenes as well as latents.
    both = jax.jit(jax.vmap(lambda zi, ci: V.decode(model, zi, ci)))(z[:32], c)
    np.testing.assert_allclose(both, V.decode(model, z[:32], c), rtol=1e-5, atol=1e-6)


def test_save_load_round_trip(model, data, tmp_path):
    _, c = data
    V.save_vae(model, tmp_path / "m")
    loaded = V.load_vae(tmp_path / "m")
    assert loaded.config == model.config
    chex.assert_trees_all_equal(loaded.params, model.params)
    chex.assert_trees_all_equal(loaded.batch_stats, model.batch_stats)
    chex.assert_trees_all_equal(loaded.norm, model.norm)
    z = jnp.ones((3, 5))
    np.testing.assert_array_equal(V.decode(loaded, z, c[:3]), V.decode(model, z, c[:3]))
    with pytest.raises(ValueError, match="missing"):
        V.load_vae(tmp_path / "nothing")


# ----------------------------------------------------------------------------- loss options

LAT = {"steer_target": "lateral_accel", "min_steer_speed": 1.0, "per_channel_sigma": True,
       "position_weight": 1.0}


def _state0(n: int, speed: float | np.ndarray = 10.0) -> np.ndarray:
    s = np.zeros((n, 6), np.float32)
    s[:, 3] = speed
    return s


def test_default_options_need_no_state0_and_rollout_options_do(norm, data):
    x, c = data
    assert not V.VAEConfig().needs_state0
    cfg = V.VAEConfig(latent_dim=5, **SMALL, **LAT)
    assert cfg.needs_state0
    assert V.VAEConfig.from_dict(cfg.to_dict()) == cfg
    model = V.init_vae(cfg, norm, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="state0"):
        V.sigma_vae_loss(model.params, model.batch_stats, norm, jnp.asarray(x), jnp.asarray(c),
                         cfg, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="steer_target"):
        V.VAEConfig(steer_target="curvature")


def test_lateral_position_channel_zero_for_perfect_and_grows_with_steer_offset(norm, data):
    x, _ = data
    cfg = V.VAEConfig(**LAT)
    x = jnp.asarray(x[:8])
    s0 = jnp.asarray(_state0(8, 12.0))
    ch = V.reconstruction_channels(x, x, norm, cfg, s0)
    assert set(ch) == {"accel", "steer", "pos_x", "pos_y"}
    for name, (sq, w) in ch.items():
        assert sq.shape == (8, T) and w.shape == (8, T), name
        np.testing.assert_allclose(sq, 0.0, atol=1e-8, err_msg=name)
    errs = []
    for off in (0.002, 0.005, 0.01):
        x_hat = x.at[..., 1].add(off)
        errs.append(float(jnp.mean(V.reconstruction_channels(x, x_hat, norm, cfg, s0)
                                   ["pos_y"][0][:, -1])))
    assert 0 < errs[0] < errs[1] < errs[2]
    # Small-angle check: a constant steering offset d at speed v bends y_T by about
    # v^2 T'^2 d / (2 L) (T' = 2 s), so the squared error grows ~ d^2.
    assert errs[2] / errs[0] == pytest.approx(25.0, rel=0.1)


def test_lateral_accel_channel_scales_with_speed_and_masks_slow_steps(norm, data):
    x, _ = data
    cfg = V.VAEConfig(**LAT)
    x = jnp.asarray(x[:4]).at[..., 0].set(0.0)  # constant speed rollouts
    x_hat = x.at[..., 1].add(0.01)
    fast = V.reconstruction_channels(x, x_hat, norm, cfg, jnp.asarray(_state0(4, 20.0)))
    slow = V.reconstruction_channels(x, x_hat, norm, cfg, jnp.asarray(_state0(4, 10.0)))
    ratio = np.asarray(fast["steer"][0] / slow["steer"][0])
    np.testing.assert_allclose(ratio, 16.0, rtol=1e-2)  # (v^2)^2
    still = V.reconstruction_channels(x, x_hat, norm, cfg, jnp.asarray(_state0(4, 0.0)))
    np.testing.assert_allclose(still["steer"][1], 0.0)  # below min_steer_speed: weight 0
    np.testing.assert_allclose(still["steer"][0], 0.0, atol=1e-12)


def test_per_channel_sigma_loss_matches_reference_and_gradients_finite(norm, data):
    x, c = data
    cfg = V.VAEConfig(latent_dim=5, **SMALL, **LAT)
    model = V.init_vae(cfg, norm, key=jax.random.PRNGKey(0))
    s0 = jnp.asarray(_state0(x.shape[0], np.linspace(0.0, 25.0, x.shape[0])))
    key = jax.random.PRNGKey(3)
    loss, (_, met) = V.sigma_vae_loss(model.params, model.batch_stats, norm, jnp.asarray(x),
                                      jnp.asarray(c), cfg, key=key, train=False, state0=s0)
    # Reference: the channels of the same reconstruction, per-channel optimal sigma.
    mean, log_std = V.encode(model, x, c)
    z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    x_hat = V.decode(model, z, c)
    xs = V.smooth_controls(jnp.asarray(x), cfg.smoothing_steps)
    ch = V.reconstruction_channels(xs, x_hat, norm, cfg, s0)
    nll = 0.0
    for sq, w in ch.values():
        sq, w = np.asarray(sq, np.float64), np.asarray(w, np.float64)
        ls = 0.5 * np.log((w * sq).sum() / w.sum())
        ls = -6.0 + np.log1p(np.exp(ls + 6.0))
        nll = nll + np.sum(w * (0.5 * sq / np.exp(2 * ls) + ls + 0.5 * math.log(2 * math.pi)), 1)
    mu, lsd = np.asarray(mean, np.float64), np.asarray(log_std, np.float64)
    kl = np.sum(0.5 * (mu**2 + np.exp(2 * lsd) - 1 - 2 * lsd), -1)
    np.testing.assert_allclose(float(loss), np.mean(nll + kl), rtol=2e-4)
    assert met["sigma_channels"].shape == (4,)
    beta = V.VAEConfig(latent_dim=5, **SMALL, **LAT, kl_weight=3.0)
    loss3, _ = V.sigma_vae_loss(model.params, model.batch_stats, norm, jnp.asarray(x),
                                jnp.asarray(c), beta, key=key, train=False, state0=s0)
    np.testing.assert_allclose(float(loss3), np.mean(nll + 3.0 * kl), rtol=2e-4)

    def f(params):
        return V.sigma_vae_loss(params, model.batch_stats, norm, jnp.asarray(x), jnp.asarray(c),
                                cfg, key=key, state0=s0)[0]

    g = jax.jit(jax.grad(f))(model.params)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(g))
    assert any(np.any(np.abs(leaf) > 0) for leaf in jax.tree.leaves(g))


def test_lateral_accel_steer_output_gives_speed_independent_lateral_accel(norm):
    cfg = V.VAEConfig(steer_output="lateral_accel")
    u = jnp.zeros((3, T, 2)).at[..., 1].set(0.05)
    speed = jnp.array([8.0, 15.0, 25.0])
    out = np.asarray(V.squash(u, norm, cfg, speed), np.float64)
    a_lat = np.asarray(speed)[:, None] ** 2 * np.tan(out[..., 1]) / cfg.wheelbase
    np.testing.assert_allclose(a_lat, cfg.max_lateral_accel * np.tanh(0.05), rtol=2e-3)
    # the acceleration channel is the original squash; steering stays inside the bound
    np.testing.assert_allclose(out[..., 0], np.asarray(V.squash(u, norm, V.VAEConfig()))[..., 0])
    big = np.asarray(V.squash(jnp.full((1, T, 2), 50.0), norm, cfg, jnp.array([0.0])))
    assert np.all(np.abs(big[..., 1]) <= cfg.max_steer)
    with pytest.raises(ValueError, match="speed"):
        V.squash(u, norm, cfg)


# ----------------------------------------------------------------------------- split decoder


def _split_decode_reference(model: V.VAEModel, z: np.ndarray, c: np.ndarray) -> np.ndarray:
    """float64 numpy forward of the "split" decoder for one context `(H, 3)`: the conv
    stack (SAME padding, eval BatchNorm, ReLU) on the normalised history, then
    relu(W_c h_c + b_c + W_z z) -> hidden layers -> output; squashed by `V.squash`."""
    cfg = model.config
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), model.params["decoder"])
    bs = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), model.batch_stats["decoder"])
    _, cs = V._prepare(None, jnp.asarray(c[None]), cfg)
    c_n = (np.asarray(cs, np.float64)[0] - np.asarray(model.norm.c_mean)) / np.asarray(
        model.norm.c_std)
    h = c_n  # (H, C)
    k = cfg.kernel_size
    for i in range(len(cfg.conv_channels)):
        w = p["_ConvStack_0"][f"Conv_{i}"]["kernel"]  # (k, in, out)
        padded = np.pad(h, ((k // 2, k - 1 - k // 2), (0, 0)))
        out = np.stack([np.einsum("ki,kio->o", padded[t:t + k], w) for t in range(h.shape[0])])
        out = out + p["_ConvStack_0"][f"Conv_{i}"]["bias"]
        bn_p, bn_s = p["_ConvStack_0"][f"BatchNorm_{i}"], bs["_ConvStack_0"][f"BatchNorm_{i}"]
        out = (out - bn_s["mean"]) / np.sqrt(bn_s["var"] + 1e-5) * bn_p["scale"] + bn_p["bias"]
        h = np.maximum(out, 0.0)
    hc = h.reshape(-1) @ p["context_proj"]["kernel"] + p["context_proj"]["bias"]
    hid = np.maximum(hc[None] + np.asarray(z, np.float64) @ p["latent_proj"]["kernel"], 0.0)
    for i in range(cfg.decoder_layers - 1):
        hid = np.maximum(hid @ p[f"hidden_{i}"]["kernel"] + p[f"hidden_{i}"]["bias"], 0.0)
    u = hid @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    u = u.reshape(len(z), cfg.horizon, 2).astype(np.float32)
    speed = jnp.full((len(z),), cs[0, -1, 2])
    return np.asarray(V.squash(jnp.asarray(u), model.norm, cfg, speed))


@pytest.fixture(scope="module")
def split_model(norm):
    config = V.VAEConfig(latent_dim=5, decoder="split", decoder_layers=2, **SMALL)
    model = V.init_vae(config, norm, key=jax.random.PRNGKey(3))
    # Non-trivial BatchNorm statistics, so the reference checks they are applied.
    rng = np.random.default_rng(0)
    stats = jax.tree_util.tree_map(
        lambda a: jnp.asarray(np.abs(rng.normal(size=a.shape)) + 0.5, jnp.float32),
        model.batch_stats)
    return model.replace(batch_stats=stats)


def test_split_decoder_matches_numpy_reference_and_the_per_sample_path(split_model, data):
    _, c = data
    z = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (7, 5)))
    shared = np.asarray(V.decode_for_context(split_model, jnp.asarray(z), jnp.asarray(c[2])))
    np.testing.assert_allclose(shared, _split_decode_reference(split_model, z, c[2]),
                               rtol=1e-4, atol=1e-5)
    per_sample = V.decode(split_model, jnp.asarray(z), jnp.broadcast_to(c[2], (7, H, 3)))
    np.testing.assert_allclose(shared, per_sample, rtol=1e-5, atol=1e-6)
    # The latent changes the output (the head is not a constant of the context).
    assert np.max(np.abs(shared[0] - shared[1])) > 1e-4


def test_tiled_decoder_for_context_equals_broadcast_decode(model, data):
    _, c = data
    z = jax.random.normal(jax.random.PRNGKey(6), (9, 5))
    np.testing.assert_allclose(
        V.decode_for_context(model, z, c[1]), V.decode(model, z, jnp.broadcast_to(c[1], (9, H, 3))),
        rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="context"):
        V.decode_for_context(model, z, c[:2])


def test_split_decoder_costs_a_fraction_of_the_tiled_per_sample(norm, data):
    """XLA's FLOP count of decoding 1024 latents of one scene (paper-sized decoders)."""
    _, c = data

    def flops(config: V.VAEConfig) -> float:
        m = V.init_vae(config, norm, key=jax.random.PRNGKey(0))
        z = jnp.zeros((1024, 5))
        lowered = jax.jit(lambda zz: V.decode_for_context(m, zz, c[0])).lower(z).compile()
        analysis = lowered.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
        return float(analysis["flops"])

    tiled = flops(V.VAEConfig(latent_dim=5))
    split = flops(V.VAEConfig(latent_dim=5, decoder="split"))
    assert split < tiled / 5, (split, tiled)


def test_split_decoder_round_trips_and_config_is_checked(split_model, data, tmp_path):
    _, c = data
    V.save_vae(split_model, tmp_path / "m")
    loaded = V.load_vae(tmp_path / "m")
    assert loaded.config.decoder == "split"
    z = jnp.ones((3, 5))
    np.testing.assert_array_equal(V.decode(loaded, z, c[:3]), V.decode(split_model, z, c[:3]))
    with pytest.raises(ValueError, match="decoder"):
        V.VAEConfig(decoder="mlp")
    with pytest.raises(ValueError, match="decoder_layers"):
        V.VAEConfig(decoder="split", decoder_layers=0)


# ----------------------------------------------------------------------------- latent gate


def _gate_reference(model: V.VAEModel, c: np.ndarray) -> np.ndarray:
    """float64 numpy gain `(D,)` of `latent_gate` for one context `(H, 3)`:
    2 sigmoid(W_2 relu(W_1 flatten(c_n) + b_1) + b_2)."""
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), model.params["decoder"])
    _, cs = V._prepare(None, jnp.asarray(c[None]), model.config)
    c_n = (np.asarray(cs, np.float64)[0] - np.asarray(model.norm.c_mean)) / np.asarray(
        model.norm.c_std)
    h = np.maximum(c_n.reshape(-1) @ p["gate_hidden"]["kernel"] + p["gate_hidden"]["bias"], 0)
    return 2.0 / (1.0 + np.exp(-(h @ p["gate_out"]["kernel"] + p["gate_out"]["bias"])))


def _ungated(model: V.VAEModel) -> V.VAEModel:
    """The same decoder without the gate's parameters (config latent_gate=False)."""
    import dataclasses

    dec = {k: v for k, v in model.params["decoder"].items() if not k.startswith("gate_")}
    return V.VAEModel({**model.params, "decoder": dec}, model.batch_stats, model.norm,
                      dataclasses.replace(model.config, latent_gate=False))


@pytest.mark.parametrize("decoder", ["tiled", "split"])
def test_latent_gate_scales_z_by_the_context_gain(decoder, norm, data):
    _, c = data
    cfg = V.VAEConfig(latent_dim=5, decoder=decoder, latent_gate=True, **SMALL)
    gated = V.init_vae(cfg, norm, key=jax.random.PRNGKey(7))
    z = jax.random.normal(jax.random.PRNGKey(8), (6, 5))
    ctx = jnp.broadcast_to(c[3], (6, H, 3))
    plain = _ungated(gated)
    # At init the gain is exactly 1: the gated decoder is the ungated one.
    np.testing.assert_allclose(_gate_reference(gated, c[3]), 1.0)
    np.testing.assert_allclose(V.decode(gated, z, ctx), V.decode(plain, z, ctx), atol=1e-6)
    # A context-dependent gain: decode(z) == ungated decode(z * g(c)), g from numpy.
    rng = np.random.default_rng(1)
    dec = dict(gated.params["decoder"])
    dec["gate_out"] = {"kernel": jnp.asarray(rng.normal(size=(32, 5)) * 0.5, jnp.float32),
                       "bias": jnp.asarray([-3.0, -1.0, 0.0, 1.0, 2.0], jnp.float32)}
    gated = gated.replace(params={**gated.params, "decoder": dec})
    plain = _ungated(gated)
    g = _gate_reference(gated, c[3])
    assert np.ptp(g) > 0.5 and np.all((g > 0) & (g < 2))
    np.testing.assert_allclose(V.decode(gated, z, ctx),
                               V.decode(plain, z * jnp.asarray(g, jnp.float32), ctx),
                               rtol=1e-4, atol=1e-5)
    # The one-context path agrees with the per-sample path.
    np.testing.assert_allclose(V.decode_for_context(gated, z, c[3]), V.decode(gated, z, ctx),
                               rtol=1e-5, atol=1e-6)
    # Different contexts get different gains (it is a function of c, not a constant).
    assert np.max(np.abs(_gate_reference(gated, c[4]) - g)) > 1e-3


@pytest.mark.parametrize("decoder", ["tiled", "split"])
def test_closed_latent_gate_makes_the_decoder_ignore_z(decoder, norm, data, tmp_path):
    _, c = data
    cfg = V.VAEConfig(latent_dim=5, decoder=decoder, latent_gate=True, **SMALL)
    m = V.init_vae(cfg, norm, key=jax.random.PRNGKey(9))
    dec = dict(m.params["decoder"])
    dec["gate_out"] = {**dec["gate_out"], "bias": jnp.full((5,), -40.0, jnp.float32)}
    m = m.replace(params={**m.params, "decoder": dec})
    z = 3.0 * jax.random.normal(jax.random.PRNGKey(10), (4, 5))
    out = np.asarray(V.decode_for_context(m, z, c[0]))
    np.testing.assert_allclose(out, out[:1].repeat(4, 0), atol=1e-6)
    np.testing.assert_allclose(out[0], np.asarray(V.decode_for_context(
        m, jnp.zeros((1, 5)), c[0]))[0], atol=1e-6)
    # gradients through the gate are finite; the model round-trips with its gate
    V.save_vae(m, tmp_path / "g")
    loaded = V.load_vae(tmp_path / "g")
    assert loaded.config.latent_gate
    np.testing.assert_array_equal(V.decode(loaded, z, c[:4]), V.decode(m, z, c[:4]))


def test_latent_gate_default_off_and_old_configs_load(model, tmp_path):
    assert V.VAEConfig().latent_gate is False
    assert not any(k.startswith("gate_") for k in model.params["decoder"])
    V.save_vae(model, tmp_path / "old")
    import json

    path = tmp_path / "old" / "vae_config.json"
    d = json.loads(path.read_text())
    d.pop("latent_gate")  # a model saved before the field existed
    path.write_text(json.dumps(d))
    assert V.load_vae(tmp_path / "old").config.latent_gate is False


def test_latent_gate_loss_gradients_reach_the_gate(norm, data):
    x, c = data
    cfg = V.VAEConfig(latent_dim=5, decoder="split", latent_gate=True, **SMALL)
    m = V.init_vae(cfg, norm, key=jax.random.PRNGKey(11))
    g = jax.jit(jax.grad(lambda p: V.sigma_vae_loss(p, m.batch_stats, norm, jnp.asarray(x[:8]),
                                                    jnp.asarray(c[:8]), cfg,
                                                    key=jax.random.PRNGKey(0))[0]))(m.params)
    leaves = jax.tree.leaves(g["decoder"]["gate_out"])
    assert all(np.all(np.isfinite(v)) for v in leaves)
    assert np.any(np.abs(np.asarray(g["decoder"]["gate_out"]["kernel"])) > 0)


# ----------------------------------------------------------------------------- prior match


def _mmd_reference(z, e, v, h):
    z, e, v = (np.asarray(a, np.float64) for a in (z, e, v))
    c = 2.0 * z.shape[1]
    total = 0.0
    for i in range(len(z)):
        for j in range(len(z)):
            kv = math.exp(-0.5 * ((v[i] - v[j]) / h) ** 2)
            k = lambda a, b: c / (c + float(np.sum((a - b) ** 2)))  # noqa: E731
            total += kv * (k(z[i], z[j]) + k(e[i], e[j]) - 2 * k(z[i], e[j]))
    return total / len(z) ** 2


def test_conditional_mmd_matches_loop_reference_and_sees_per_speed_holes():
    rng = np.random.default_rng(0)
    z, e = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    v = np.array([2.0, 5.0, 20.0, 21.0, 9.0, 30.0])
    got = float(V.conditional_mmd(jnp.asarray(z), jnp.asarray(e), jnp.asarray(v), 3.0))
    assert got == pytest.approx(_mmd_reference(z, e, v, 3.0), rel=1e-5)
    assert float(V.conditional_mmd(jnp.asarray(e), jnp.asarray(e), jnp.asarray(v), 3.0)) == \
        pytest.approx(0.0, abs=1e-7)
    # A marginally N(0, I) latent whose per-speed distributions are not (slow: z > 0, fast:
    # z < 0): the unconditional MMD (huge bandwidth) barely sees it, the conditional does.
    n = 400
    v = np.r_[np.full(n // 2, 5.0), np.full(n // 2, 25.0)]
    zz = np.abs(rng.normal(size=(n, 2))) * np.where(v < 10, 1.0, -1.0)[:, None]
    ee = rng.normal(size=(n, 2))
    cond = float(V.conditional_mmd(jnp.asarray(zz), jnp.asarray(ee), jnp.asarray(v), 3.0))
    marg = float(V.conditional_mmd(jnp.asarray(zz), jnp.asarray(ee), jnp.asarray(v), 1e6))
    assert cond > 3 * marg and cond > 0.02


def test_prior_match_weight_adds_the_mmd_to_the_loss(norm, data):
    x, c = data
    base = V.VAEConfig(latent_dim=5, **SMALL)
    m = V.init_vae(base, norm, key=jax.random.PRNGKey(12))
    key = jax.random.PRNGKey(3)
    args = (m.params, m.batch_stats, norm, jnp.asarray(x[:16]), jnp.asarray(c[:16]))
    l0, (_, m0) = jax.jit(lambda *a: V.sigma_vae_loss(*a, base, key=key, train=False))(*args)
    cfg = V.VAEConfig(latent_dim=5, prior_match_weight=50.0, **SMALL)
    l1, (_, m1) = jax.jit(lambda *a: V.sigma_vae_loss(*a, cfg, key=key, train=False))(*args)
    assert float(m0["prior_mmd"]) == 0.0 and float(m1["prior_mmd"]) > 0
    assert float(l1) == pytest.approx(float(l0) + 50.0 * float(m1["prior_mmd"]), rel=1e-5)
    g = jax.jit(jax.grad(lambda p: V.sigma_vae_loss(p, *args[1:], cfg, key=key)[0]))(m.params)
    assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves(g))
    with pytest.raises(ValueError, match="prior_match"):
        V.VAEConfig(prior_match_bandwidth=0.0)


def test_output_features_of_hand_derived_rollouts():
    from flowplan_jax.dynamics import rollout_bicycle

    bic = BicycleConfig()
    s0 = jnp.asarray(_state0(3, 10.0))
    u = np.zeros((3, T, 2), np.float32)
    u[1, :, 0] = 1.0  # +1 m/s^2 for 2 s: 0.5 a t^2 = 2 m beyond constant speed
    kappa = 0.01  # a 100 m circle: heading v t kappa, lateral (1 - cos) / kappa
    u[2, :, 1] = math.atan(kappa * bic.wheelbase)
    f = np.asarray(V.output_features(rollout_bicycle(s0, jnp.asarray(u), bic), s0[:, 3]))
    np.testing.assert_allclose(f[0], 0.0, atol=1e-4)
    np.testing.assert_allclose(f[1], [2.0, 0.0, 0.0, 0.0], atol=1e-3)
    th_half, th_end = 10.0 * 1.0 * kappa, 10.0 * 2.0 * kappa
    want = [math.sin(th_end) / kappa - 20.0, (1 - math.cos(th_half)) / kappa,
            (1 - math.cos(th_end)) / kappa, th_end]
    np.testing.assert_allclose(f[2], want, atol=2e-3)


def test_output_match_weight_adds_the_trajectory_mmd_of_decoded_prior_draws(norm, data):
    from flowplan_jax.dynamics import rollout_bicycle

    x, c = data
    s0 = jnp.asarray(_state0(16, 8.0 + np.arange(16, dtype=np.float32)))
    base = V.VAEConfig(latent_dim=5, **SMALL, **LAT)
    cfg = V.VAEConfig(latent_dim=5, **SMALL, **LAT, output_match_weight=5.0)
    assert cfg.needs_state0 and V.VAEConfig.from_dict(cfg.to_dict()) == cfg
    m = V.init_vae(cfg, norm, key=jax.random.PRNGKey(4))
    key = jax.random.PRNGKey(7)
    xs, cs = jnp.asarray(x[:16]), jnp.asarray(c[:16])
    args = (m.params, m.batch_stats, norm, xs, cs)
    l0, (_, m0) = V.sigma_vae_loss(*args, base, key=key, train=False, state0=s0)
    l1, (_, m1) = V.sigma_vae_loss(*args, cfg, key=key, train=False, state0=s0)
    assert float(m0["output_mmd"]) == 0.0 and float(m1["output_mmd"]) > 0
    assert float(l1) == pytest.approx(float(l0) + 5.0 * float(m1["output_mmd"]), rel=1e-5)
    # Independent wiring check: decode the same prior draws with the public decoder, roll
    # both out, and take the MMD of the standardised features with a float64 loop.
    e = jax.random.normal(jax.random.fold_in(key, 2), (16, 5))
    bic = cfg.bicycle()
    smooth = V.smooth_controls(xs, cfg.smoothing_steps)
    fp = np.asarray(V.output_features(rollout_bicycle(s0, V.decode(m, e, cs), bic), s0[:, 3]),
                    np.float64)
    fe = np.asarray(V.output_features(rollout_bicycle(s0, smooth, bic), s0[:, 3]), np.float64)
    scale = fe.std(0) + 1e-3
    fp, fe, v = fp / scale, fe / scale, np.asarray(c[:16, -1, 2], np.float64)
    cs = [8.0 * s for s in V.OUTPUT_MMD_SCALES]  # C = 2 D s, D = 4 features
    k = lambda a, b: sum(c_ / (c_ + np.sum((a - b) ** 2)) for c_ in cs)  # noqa: E731
    ref = np.mean([[math.exp(-0.5 * ((v[i] - v[j]) / 3.0) ** 2)
                    * (k(fp[i], fp[j]) + k(fe[i], fe[j]) - k(fp[i], fe[j]) - k(fe[i], fp[j]))
                    for j in range(16) if j != i] for i in range(16)])
    assert float(m1["output_mmd"]) == pytest.approx(ref, rel=1e-3, abs=1e-6)
    g = jax.jit(jax.grad(
        lambda p: V.sigma_vae_loss(p, *args[1:], cfg, key=key, state0=s0)[0]))(m.params)
    assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves(g))
    with pytest.raises(ValueError, match="output_match_weight"):
        V.VAEConfig(output_match_weight=-1.0)


# ------------------------------------------------------------------------- route features


def _with_route(c: np.ndarray, seed: int) -> np.ndarray:
    """A 3-channel context `(N, H, 3)` with 10 route channels, constant over the rows."""
    rng = np.random.default_rng(seed)
    route = (rng.normal(size=(c.shape[0], 1, V.CONTEXT_CHANNELS - 3))
             * ([2.0] * 5 + [0.2] * 5)).astype(np.float32)
    return np.concatenate([c, np.repeat(route, c.shape[1], 1)], -1)


@pytest.mark.parametrize("decoder", ["split", "tiled"])
def test_route_features_reach_encoder_and_decoder_only_when_on(decoder, data, tmp_path):
    x, c3 = data
    c = _with_route(c3, 0)
    c_other = _with_route(c3, 1)  # the same history, another route
    norm13 = V.compute_normalizer(x, c)
    assert np.asarray(norm13.c_mean).shape == (V.CONTEXT_CHANNELS,)
    on = V.init_vae(V.VAEConfig(route_features=True, decoder=decoder, **SMALL), norm13,
                    key=jax.random.PRNGKey(0))
    off = V.init_vae(V.VAEConfig(decoder=decoder, **SMALL), norm13, key=jax.random.PRNGKey(0))
    assert on.config.context_channels == V.CONTEXT_CHANNELS and off.config.context_channels == 3
    assert np.asarray(off.norm.c_mean).shape == (3,)  # a model keeps what it reads
    z = jax.random.normal(jax.random.PRNGKey(2), (8, 5))
    # The route-conditioned model's decoder and encoder read the route channels ...
    a, b = V.decode(on, z, c[:8]), V.decode(on, z, c_other[:8])
    assert float(jnp.max(jnp.abs(a - b))) > 1e-4
    ma, mb = V.encode(on, x[:8], c[:8])[0], V.encode(on, x[:8], c_other[:8])[0]
    assert float(jnp.max(jnp.abs(ma - mb))) > 1e-4
    # ... and equal decode_for_context of one shared context.
    np.testing.assert_allclose(V.decode_for_context(on, z, c[3]),
                               V.decode(on, z, jnp.broadcast_to(c[3], (8, *c.shape[1:]))),
                               rtol=1e-5, atol=1e-6)
    # The model without them ignores them: the 13-channel and 3-channel contexts agree.
    np.testing.assert_array_equal(V.decode(off, z, c[:8]), V.decode(off, z, c_other[:8]))
    np.testing.assert_array_equal(V.decode(off, z, c[:8]), V.decode(off, z, c3[:8]))
    # The loss reads them too, and stays finite with gradients into the route weights.
    loss = lambda p, cc: V.sigma_vae_loss(  # noqa: E731
        p, on.batch_stats, on.norm, x, cc, on.config, key=jax.random.PRNGKey(3))[0]
    assert abs(float(loss(on.params, c)) - float(loss(on.params, c_other))) > 1e-4
    grads = jax.jit(jax.grad(loss))(on.params, c)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    # A history-only context is refused by name; the model round-trips through its files.
    with pytest.raises(ValueError, match=r"context: expected shape \(\.\.\., 20, C\) with C >= 13"):
        V.decode(on, z, c3[:8])
    V.save_vae(on, tmp_path / "m")
    loaded = V.load_vae(tmp_path / "m")
    assert loaded.config == on.config
    np.testing.assert_array_equal(V.decode(loaded, z, c[:8]), a)


def _hold_reference(controls, current, speed, hold, max_steer, K):
    """Loop float64 reference of `hold_current_steering` for one sample."""
    v_hold, v_free = hold
    a = min(max((v_free - speed) / (v_free - v_hold), 0.0), 1.0)
    out = np.array(controls, np.float64)
    d0 = out[0, 1]
    for t in range(len(out)):
        ramp = max(1.0 - t / K, 0.0)
        out[t, 1] = min(max(out[t, 1] + a * (current - d0) * ramp, -max_steer), max_steer)
    return out


@pytest.mark.parametrize("speed, K", [(0.5, 5), (3.0, 20), (5.5, 5), (5.5, 1), (8.0, 5),
                                      (20.0, 5)])
def test_hold_current_steering_matches_loop_reference(speed, K):
    cfg = V.VAEConfig(steer_hold_speeds=(3.0, 8.0), steer_hold_steps=K, max_steer=0.6)
    rng = np.random.default_rng(7)
    x = (rng.normal(size=(4, T, 2)) * [1.0, 0.2]).astype(np.float32)
    c = np.zeros((4, H, 3), np.float32)
    c[:, -1, 1] = [0.6, -0.6, 0.05, -0.3]  # the current steering, at the bound in two
    c[:, -1, 2] = speed
    c[:, :-1, 1] = 0.3  # earlier history rows are not read
    got = np.asarray(V.hold_current_steering(jnp.asarray(x), jnp.asarray(c), cfg))
    for i in range(4):
        want = _hold_reference(x[i], float(c[i, -1, 1]), speed, (3.0, 8.0), 0.6, K)
        np.testing.assert_allclose(got[i], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got[..., 0], x[..., 0])  # acceleration untouched
    if speed <= 3.0:  # fully held: the plan starts at the current steering
        np.testing.assert_allclose(got[:, 0, 1], c[:, -1, 1], atol=1e-6)
    if speed >= 8.0:
        np.testing.assert_array_equal(got, x)
    np.testing.assert_array_equal(got[:, K:, 1], np.clip(x[:, K:, 1], -0.6, 0.6))  # ramp over
    off = V.VAEConfig()
    assert off.steer_hold_speeds is None
    np.testing.assert_array_equal(V.hold_current_steering(jnp.asarray(x), jnp.asarray(c), off), x)


@pytest.mark.parametrize("speed", [0.0, 0.5, 1.0, 1.8, 3.0, 6.0])
def test_steer_freeze_matches_loop_reference(speed):
    """Hold (3, 8) m/s with K = 5, then the freeze (1, 3) m/s: a float64 loop of the hold,
    then delta_0 + b (steering - delta_0) with b = clip((v - 1) / 2, 0, 1)."""
    cfg = V.VAEConfig(steer_hold_speeds=(3.0, 8.0), steer_hold_steps=5,
                      steer_freeze_speeds=(1.0, 3.0), max_steer=0.6)
    rng = np.random.default_rng(3)
    x = (rng.normal(size=(3, T, 2)) * [1.0, 0.2]).astype(np.float32)
    c = np.zeros((3, H, 3), np.float32)
    c[:, -1, 1] = [0.02, -0.4, 0.0]
    c[:, -1, 2] = speed
    got = np.asarray(V.hold_current_steering(jnp.asarray(x), jnp.asarray(c), cfg))
    b = min(max((speed - 1.0) / 2.0, 0.0), 1.0)
    for i in range(3):
        d0 = float(c[i, -1, 1])
        want = _hold_reference(x[i], d0, speed, (3.0, 8.0), np.inf, 5)  # one clip, last
        want[:, 1] = np.clip(d0 + b * (want[:, 1] - d0), -0.6, 0.6)
        np.testing.assert_allclose(got[i], want, rtol=1e-5, atol=1e-6)
    if speed <= 1.0:  # frozen: a standing car's plan keeps its steering, no twist at all
        np.testing.assert_allclose(got[..., 1], np.broadcast_to(c[:, -1, 1:2], (3, T)),
                                   atol=1e-7)
    if speed >= 3.0:  # thawed: the hold alone
        hold_only = V.VAEConfig(steer_hold_speeds=(3.0, 8.0), steer_hold_steps=5, max_steer=0.6)
        np.testing.assert_allclose(
            got, np.asarray(V.hold_current_steering(jnp.asarray(x), jnp.asarray(c), hold_only)),
            rtol=0, atol=1e-7)
    np.testing.assert_array_equal(got[..., 0], x[..., 0])


def test_steer_freeze_config_round_trip_and_errors(tmp_path):
    cfg = V.VAEConfig(steer_freeze_speeds=(1, 3))
    assert cfg.steer_freeze_speeds == (1.0, 3.0)
    assert V.VAEConfig.from_dict(cfg.to_dict()) == cfg
    old = cfg.to_dict()
    del old["steer_freeze_speeds"]  # a model saved before the field: no freeze
    assert V.VAEConfig.from_dict(old).steer_freeze_speeds is None
    for bad in ((3.0, 1.0), (-1.0, 2.0), (1.0,)):
        with pytest.raises(ValueError, match="steer_freeze_speeds"):
            V.VAEConfig(steer_freeze_speeds=bad)


def test_held_steering_keeps_the_rollout_curvature_continuous_and_cuts_the_twist():
    """A slow car whose current steering is 0.5 rad and a plan of straight steering: with the
    hold its first planned curvature equals the current one, and the twist (sum of squared
    curvature rates) drops from the jump's (tan(0.5) / L / dt)^2 to a ramp's 1/T of it."""
    from flowplan_jax.dynamics import BicycleConfig, rollout_bicycle

    bic = BicycleConfig()
    cfg = V.VAEConfig(steer_hold_speeds=(3.0, 8.0), steer_hold_steps=10)
    x = np.zeros((1, T, 2), np.float32)
    c = np.zeros((1, H, 3), np.float32)
    c[:, -1, 1], c[:, -1, 2] = 0.5, 1.5
    held = V.hold_current_steering(jnp.asarray(x), jnp.asarray(c), cfg)
    k0 = math.tan(0.5) / bic.wheelbase
    s0 = jnp.array([[0.0, 0.0, 0.0, 1.5, 0.0, k0]], jnp.float32)
    twist = {}
    for name, u in (("raw", jnp.asarray(x)), ("held", held)):
        kappa = np.asarray(rollout_bicycle(s0, u, bic).curvature[0], np.float64)
        twist[name] = float(np.sum((np.diff(kappa) / 0.1) ** 2))
        if name == "held":
            assert kappa[1] == pytest.approx(k0, rel=1e-5)
    assert twist["raw"] == pytest.approx((k0 / 0.1) ** 2, rel=1e-4)  # one jump, then straight
    assert twist["held"] < twist["raw"] / 5  # ~1/10 (tan is not linear)


def test_steer_hold_speeds_in_decode_loss_and_files(norm, data, tmp_path):
    _, c = data
    slow = np.array(c)
    slow[:, -1, 2] = 1.0  # below v_hold: every decoded plan starts at the current steering
    cfg = V.VAEConfig(latent_dim=5, steer_hold_speeds=(3.0, 8.0), **SMALL)
    model = V.init_vae(cfg, norm, key=jax.random.PRNGKey(0))
    z = jax.random.normal(jax.random.PRNGKey(1), (6, 5))
    out = V.decode(model, z, jnp.asarray(slow[:6]))
    np.testing.assert_allclose(out[:, 0, 1], slow[:6, -1, 1], atol=1e-6)
    np.testing.assert_allclose(V.decode_for_context(model, z, slow[2]),
                               V.decode(model, z, jnp.broadcast_to(slow[2], (6, H, 3))),
                               rtol=1e-5, atol=1e-6)
    # the reconstruction in the loss is the held one: the loss changes with the current steering
    x = data[0]
    other = np.array(slow)
    other[:, -1, 1] += 0.2
    loss = lambda cc: float(V.sigma_vae_loss(  # noqa: E731
        model.params, model.batch_stats, model.norm, x, cc, cfg, key=jax.random.PRNGKey(3))[0])
    assert abs(loss(slow) - loss(other)) > 1e-4
    V.save_vae(model, tmp_path / "m")
    loaded = V.load_vae(tmp_path / "m")
    assert loaded.config.steer_hold_speeds == (3.0, 8.0)
    np.testing.assert_array_equal(V.decode(loaded, z, jnp.asarray(slow[:6])), out)
    for bad in ((8.0, 3.0), (-1.0, 2.0), (3.0,)):
        with pytest.raises(ValueError, match="steer_hold_speeds"):
            V.VAEConfig(steer_hold_speeds=bad)
    with pytest.raises(ValueError, match="steer_hold_steps"):
        V.VAEConfig(steer_hold_steps=0)
