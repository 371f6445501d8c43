"""Actor predictions: hand-derived hypotheses, masks, jit/vmap, finite gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.predict import (
    BRAKE_DECEL,
    MAX_YAW_RATE,
    MODE_PROBS,
    estimate_yaw_rate,
)
from flowplan_jax.predict import predict_actors as _predict_eager

# Jitted once per input structure (eager op-by-op dispatch is slow on a loaded CPU).
predict_actors = jax.jit(_predict_eager, static_argnames=("horizon", "dt", "yaw_window"))

DT = 0.1
T = 20


def _state():
    # actor 0 moving along 30 deg at 10 m/s, actor 1 stopped, actor 2 padding.
    return (
        np.array([[1.0, 2.0, np.pi / 6, 10.0], [-5.0, 3.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]],
                 np.float32),
        np.array([True, True, False]),
    )


def test_shapes_probs_and_padding():
    state, mask = _state()
    preds, probs = predict_actors(state, mask, horizon=T, dt=DT)
    assert preds.shape == (3, 3, T, 3) and preds.dtype == jnp.float32
    assert probs.shape == (3, 3)
    np.testing.assert_allclose(np.asarray(probs[:2]), np.tile(MODE_PROBS, (2, 1)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(probs[:2]).sum(-1), 1.0, rtol=1e-6)
    assert np.all(np.asarray(probs[2]) == 0) and np.all(np.asarray(preds[2]) == 0)


def test_constant_velocity_and_braking_hand_derived():
    state, mask = _state()
    preds = np.asarray(predict_actors(state, mask, horizon=T, dt=DT)[0])
    t = np.arange(1, T + 1) * DT
    x0, y0, th, v = (float(a) for a in state[0])
    np.testing.assert_allclose(preds[0, 0, :, 0], x0 + v * t * np.cos(th), atol=1e-4)
    np.testing.assert_allclose(preds[0, 0, :, 1], y0 + v * t * np.sin(th), atol=1e-4)
    np.testing.assert_allclose(preds[0, 0, :, 2], th, atol=1e-6)
    # Braking: v t - b t^2 / 2 until v / b = 3.33 s (> 2 s horizon here).
    dist = v * t - 0.5 * BRAKE_DECEL * t**2
    np.testing.assert_allclose(preds[0, 1, :, 0], x0 + dist * np.cos(th), atol=1e-4)
    # A stopped actor stays put in every mode.
    np.testing.assert_allclose(preds[1, :, :, :2], np.broadcast_to(state[1, :2], (3, T, 2)),
                               atol=1e-6)


def test_braking_stops_at_stopping_distance():
    state = np.array([[0.0, 0.0, 0.0, 3.0]], np.float32)  # stops after 1 s, 1.5 m
    preds = np.asarray(predict_actors(state, np.array([True]), horizon=T, dt=DT)[0])
    np.testing.assert_allclose(preds[0, 1, 9:, 0], 3.0**2 / (2 * BRAKE_DECEL), atol=1e-5)
    assert np.all(np.diff(preds[0, 1, :, 0]) >= -1e-6)


def test_constant_turn_rate_lies_on_circle():
    v, omega = 8.0, 0.3  # yaw rate from a linear heading history
    state = np.array([[0.0, 0.0, 0.0, v]], np.float32)
    lags = np.arange(-10, 1) * DT
    hist = np.stack([np.zeros(11), np.zeros(11), omega * lags], -1)[None].astype(np.float32)
    preds = np.asarray(predict_actors(state, np.array([True]), history=hist)[0])
    centre = np.array([0.0, v / omega])
    radius = np.hypot(preds[0, 2, :, 0] - centre[0], preds[0, 2, :, 1] - centre[1])
    np.testing.assert_allclose(radius, v / omega, rtol=1e-4)
    np.testing.assert_allclose(preds[0, 2, :, 2], omega * np.arange(1, T + 1) * DT, atol=1e-5)


def test_yaw_rate_estimate_masks_and_clip():
    heading = np.tile(0.05 * np.arange(11, dtype=np.float32), (2, 1))
    mask = np.ones((2, 11), bool)
    mask[1, :8] = False  # only the last 3 samples recorded: lag 2 steps
    omega = np.asarray(jax.jit(estimate_yaw_rate)(heading, mask))
    np.testing.assert_allclose(omega, [0.5, 0.5], rtol=1e-5)
    # Wrap-around: +pi - 0.05 -> -pi + 0.05 is a +0.1 rad change.
    wrap = np.array([[np.pi - 0.05, -np.pi + 0.05]], np.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(estimate_yaw_rate)(wrap)), [1.0], rtol=1e-4)
    # A huge yaw rate is clipped to MAX_YAW_RATE at low speed-independent limit.
    state = np.array([[0.0, 0.0, 0.0, 1.0]], np.float32)
    hist = np.zeros((1, 11, 3), np.float32)
    hist[0, :, 2] = 2.0 * np.arange(11) * DT
    preds = np.asarray(predict_actors(state, np.array([True]), history=hist)[0])
    np.testing.assert_allclose(preds[0, 2, -1, 2], MAX_YAW_RATE * T * DT, rtol=1e-5)


def test_jit_vmap_match_and_finite_gradients():
    state, mask = _state()
    batch = np.stack([state, state + 1.0])
    masks = np.stack([mask, mask])
    fn = jax.jit(jax.vmap(lambda s, m: _predict_eager(s, m)))
    preds, _ = fn(batch, masks)
    for i in range(2):
        ref, _ = predict_actors(batch[i], masks[i])
        np.testing.assert_allclose(np.asarray(preds[i]), np.asarray(ref), atol=1e-5)
    hist = np.zeros((3, 11, 3), np.float32)

    def loss(s):
        p, _ = _predict_eager(s, mask, history=hist)
        return jnp.sum(p**2)

    g = jax.jit(jax.grad(loss))(jnp.asarray(state))
    assert np.all(np.isfinite(np.asarray(g)))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="actor_state"):
        _predict_eager(np.zeros((3, 3), np.float32), np.ones(3, bool))
    with pytest.raises(ValueError, match="actor_mask"):
        _predict_eager(np.zeros((3, 4), np.float32), np.ones(2, bool))
    with pytest.raises(ValueError, match="history"):
        _predict_eager(np.zeros((3, 4), np.float32), np.ones(3, bool),
                       history=np.zeros((2, 5, 3), np.float32))
