"""Tests for the scene encoder (flowplan_jax/models/encoder.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.models.encoder import EncoderConfig, SceneEncoder, encode_scene, init_encoder

CFG = EncoderConfig(context_dim=16, hidden=32, actor_hidden=16)


@pytest.fixture(scope="module")
def scenes():
    return synthetic_scenes(4, seed=3)


@pytest.fixture(scope="module")
def scene(scenes):
    # the scene with the most valid actors (at least 2, so a permutation means something)
    counts = np.asarray(scenes.scenes.actor_mask).sum(-1)
    i = int(np.argmax(counts))
    assert counts[i] >= 2
    return scenes.scene(i)


@pytest.fixture(scope="module")
def params(scene):
    return init_encoder(CFG, scene, key=jax.random.key(0))


@pytest.fixture(scope="module")
def enc():
    return jax.jit(lambda p, s: encode_scene(p, s, CFG))


def _with_actors(scene, perm):
    """Scene with the actor axis re-indexed by `perm` (an index array)."""
    return scene.replace(**{
        f: np.asarray(getattr(scene, f))[perm]
        for f in ("actor_state", "actor_size", "actor_mask", "predictions", "prediction_probs",
                  "actor_future", "actor_future_mask")
    })


def test_output_shape_finite_and_scene_dependent(scenes, params, enc, scene):
    c = enc(params, scene)
    assert c.shape == (CFG.context_dim,) and c.dtype == jnp.float32
    assert np.all(np.isfinite(c))
    batch = jax.vmap(lambda s: encode_scene(params, s, CFG))(scenes.scenes)
    assert batch.shape == (4, CFG.context_dim)
    assert np.std(np.asarray(batch), axis=0).max() > 1e-3  # different scenes, different contexts


def test_invariant_to_actor_order(params, enc, scene):
    a = scene.actor_mask.shape[0]
    perm = np.random.default_rng(0).permutation(a)
    np.testing.assert_allclose(enc(params, _with_actors(scene, perm)), enc(params, scene),
                               atol=1e-5)


def test_depends_on_the_actors(params, enc, scene):
    moved = scene.replace(actor_state=np.asarray(scene.actor_state) + np.float32(3.0))
    assert np.max(np.abs(np.asarray(enc(params, moved)) - np.asarray(enc(params, scene)))) > 1e-4


def test_invariant_to_padding(params, scene):
    base = np.asarray(encode_scene(params, scene, CFG))
    a = scene.actor_mask.shape[0]
    pad = 5
    idx = np.concatenate([np.arange(a), np.zeros(pad, int)])
    zeros = _with_actors(scene, idx)
    zeros = zeros.replace(**{
        f: np.concatenate([np.asarray(getattr(scene, f)),
                           np.zeros((pad, *np.shape(getattr(scene, f))[1:]),
                                    np.asarray(getattr(scene, f)).dtype)])
        for f in ("actor_state", "actor_size", "actor_mask", "predictions", "prediction_probs",
                  "actor_future", "actor_future_mask")
    })
    np.testing.assert_allclose(encode_scene(params, zeros, CFG), base, atol=1e-5)

    rng = np.random.default_rng(1)
    garbage = zeros.replace(
        actor_state=np.concatenate([np.asarray(scene.actor_state),
                                    rng.normal(size=(pad, 4)).astype(np.float32) * 50]),
        predictions=np.concatenate([np.asarray(scene.predictions),
                                    rng.normal(size=(pad, *scene.predictions.shape[1:]))
                                    .astype(np.float32) * 50]),
        prediction_probs=np.concatenate([np.asarray(scene.prediction_probs),
                                         np.full((pad, scene.prediction_probs.shape[1]), np.nan,
                                                 np.float32)]),
    )
    np.testing.assert_allclose(encode_scene(params, garbage, CFG), base, atol=1e-5)
    # existing padded slots and the padded centerline may hold garbage too
    mask = np.asarray(scene.actor_mask)
    st = np.asarray(scene.actor_state).copy()
    st[~mask] = 1e3
    cl = np.asarray(scene.centerline).copy()
    cl[~np.asarray(scene.centerline_mask)] = -77.0
    np.testing.assert_allclose(encode_scene(params, scene.replace(actor_state=st, centerline=cl),
                                            CFG), base, atol=1e-5)


def test_no_valid_actor_is_finite_with_finite_gradients(params, scene):
    empty = scene.replace(actor_mask=np.zeros_like(np.asarray(scene.actor_mask)))
    c = encode_scene(params, empty, CFG)
    assert np.all(np.isfinite(c))
    g = jax.grad(lambda p: jnp.sum(encode_scene(p, empty, CFG) ** 2))(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_batched_scene_raises(params, scenes):
    with pytest.raises(ValueError, match="unbatched"):
        SceneEncoder(CFG).apply({"params": params}, scenes.scenes)


# ------------------------------------------------------- lane options in the context (helper-1)


def _with_left_lane(scene, num_valid, garbage=None):
    cl = np.asarray(scene.centerline)
    side = np.zeros(np.shape(scene.side_lanes), np.float32)
    mask = np.zeros(np.shape(scene.side_lanes_mask), bool)
    side[0] = cl + np.array([0.0, 3.6], np.float32)
    mask[0, :num_valid] = True
    if garbage is not None:
        side[0, num_valid:] = garbage
        side[1] = garbage  # the missing right lane holds garbage too
    return scene.replace(side_lanes=side, side_lanes_mask=mask)


def test_side_lanes_and_speed_limit_reach_the_context(params, enc, scene):
    absent = np.asarray(enc(params, scene))
    present = np.asarray(enc(params, _with_left_lane(scene, 40)))
    assert np.max(np.abs(present - absent)) > 1e-4
    limited = np.asarray(enc(params, scene.replace(speed_limit=np.float32(25.0))))
    assert np.max(np.abs(limited - absent)) > 1e-4
    # An Observation and its Scene give the same context.
    np.testing.assert_array_equal(np.asarray(enc(params, scene.observation)), absent)


def test_invariant_to_values_at_masked_side_lane_points(params, enc, scene):
    clean = np.asarray(enc(params, _with_left_lane(scene, 30, garbage=0.0)))
    dirty = np.asarray(enc(params, _with_left_lane(scene, 30, garbage=-55.0)))
    np.testing.assert_allclose(dirty, clean, atol=1e-6)
