"""Log-replay simulator on one real NGSIM file: scene rebuilding, replay, braking, planner."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.data.commonroad import read_recording
from flowplan_jax.data.scenes import SceneError, build_scene, prepare_recording
from flowplan_jax.dynamics import rollout_bicycle
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.sim import metrics as M
from flowplan_jax.sim import replay as R

FILE = "USA_US101-10_1_T-1.xml"
CFG = R.SimConfig(max_steps=40)
scene_at = jax.jit(R.scene_at, static_argnames="config")


@pytest.fixture(scope="module")
def prep(data_dir):
    return prepare_recording(read_recording(data_dir / FILE), CFG.scene)


@pytest.fixture(scope="module")
def episodes(prep):
    pairs = R.episode_candidates(prep, CFG)
    # A short and a few full-length episodes (deterministic picks).
    eps, metas = R.build_episodes(prep, [pairs[0], pairs[10], pairs[20], pairs[30]], CFG)
    assert eps is not None and len(metas) == 4
    return eps, metas


def one(eps: R.Episode, i: int) -> R.Episode:
    return jax.tree_util.tree_map(lambda a: a[i], eps)


def test_step0_scene_equals_the_data_scene(prep, episodes):
    eps, metas = episodes
    i = 1
    ep = one(eps, i)
    scene = scene_at(ep, *R.initial_buffers(ep, CFG), jnp.int32(0), config=CFG)
    scene = jax.tree_util.tree_map(np.asarray, scene)
    scene.validate()
    ref, _ = build_scene(prep, metas[i]["vehicle_id"], metas[i]["t0"], CFG.scene)
    for f in ("x", "y", "heading", "speed"):
        np.testing.assert_allclose(getattr(scene.history, f), getattr(ref.history, f), atol=1e-4)
    np.testing.assert_allclose(scene.history_controls, ref.history_controls, atol=5e-3)
    np.testing.assert_array_equal(scene.centerline_mask, ref.centerline_mask)
    np.testing.assert_allclose(scene.centerline, ref.centerline, atol=0.05)
    # Lane options: the same side lanes (each windowed from the ego's projection on it).
    np.testing.assert_array_equal(scene.side_lanes_mask, ref.side_lanes_mask)
    assert scene.side_lanes_mask.any()
    np.testing.assert_allclose(scene.side_lanes, ref.side_lanes, atol=0.05)
    np.testing.assert_allclose(scene.speed_limit, ref.speed_limit)
    np.testing.assert_array_equal(scene.actor_mask, ref.actor_mask)
    np.testing.assert_allclose(scene.actor_state, ref.actor_state, atol=1e-4)
    np.testing.assert_allclose(scene.actor_size, ref.actor_size)
    np.testing.assert_array_equal(scene.actor_future_mask, ref.actor_future_mask)
    np.testing.assert_allclose(scene.actor_future, ref.actor_future, atol=1e-4)
    np.testing.assert_allclose(scene.predictions, ref.predictions, atol=1e-3)
    np.testing.assert_allclose(scene.expert.x, ref.expert.x, atol=1e-4)


@pytest.fixture(scope="module")
def replayed(episodes):
    eps, _ = episodes
    return R.make_simulator(R.replay_fn, CFG)(eps, jax.random.PRNGKey(0))


def test_replaying_logged_controls_reproduces_the_log(episodes, replayed):
    eps, metas = episodes
    s = CFG.max_steps
    states = np.asarray(replayed.states)
    # Reference: the logged controls rolled out open loop in one call (the re-roll).
    reroll = rollout_bicycle(
        jnp.asarray(eps.expert_states[:, 0]), jnp.asarray(eps.expert_controls[:, :s])
    )
    reroll_xy = np.asarray(reroll.xy)
    logged_xy = eps.expert_states[:, : s + 1, :2]
    for i, meta in enumerate(metas):
        n = meta["num_steps"]
        np.testing.assert_allclose(states[i, : n + 1, :2], reroll_xy[i, : n + 1], atol=1e-3)
        np.testing.assert_allclose(states[i, : n + 1, 3], np.asarray(reroll.speed)[i, : n + 1],
                                   atol=1e-3)
        reroll_err = np.hypot(*(reroll_xy[i, : n + 1] - logged_xy[i, : n + 1]).T).max()
        sim_err = np.hypot(*(states[i, : n + 1, :2] - logged_xy[i, : n + 1]).T).max()
        assert sim_err <= reroll_err + 1e-3
        assert reroll_err < 0.5, (meta, reroll_err)
        # Frozen after the log ends.
        frozen = np.broadcast_to(states[i, n], states[i, n:].shape)
        np.testing.assert_array_equal(states[i, n:], frozen)
    m = M.batch_metrics(replayed, eps)
    np.testing.assert_allclose(m["progress_ratio"], 1.0, atol=0.02)
    assert not m["collision"].any()


def test_reactive_replay_with_the_logged_ego_is_the_log(episodes, replayed):
    """Replaying the ego's logged controls (within ~3 cm of its log) with reactive agents:
    no vehicle has a leader closer than in the log, so every vehicle replays its log."""
    eps, _ = episodes
    cfg = dataclasses.replace(CFG, reactive=True)
    out = R.make_simulator(R.replay_fn, cfg)(eps, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(out.actor_xyh), eps.actor_xyh)
    np.testing.assert_array_equal(np.asarray(out.actor_present), eps.actor_present)
    np.testing.assert_allclose(np.asarray(out.states), np.asarray(replayed.states), atol=1e-5)


def test_reactive_followers_do_not_rear_end_a_braking_ego(episodes):
    eps, metas = episodes

    def brake(scene, key, step):
        return R.Decision(jnp.tile(jnp.array([[-6.0, 0.0]]), (CFG.scene.horizon_steps, 1)),
                          jnp.asarray(False), jnp.float32(0.0))

    plain = M.batch_metrics(R.make_simulator(brake, CFG)(eps, jax.random.PRNGKey(0)), eps)
    cfg = dataclasses.replace(CFG, reactive=True)
    out = R.make_simulator(brake, cfg)(eps, jax.random.PRNGKey(0))
    react = M.batch_metrics(out, eps)
    assert plain["collision"].sum() >= 1  # hard braking in traffic is rear-ended in the log
    assert react["collision"].sum() < plain["collision"].sum()
    # Only vehicles behind the ego react: those ahead of it keep their log.
    ahead = eps.actor_xyh[:, :, R.YAW_STEPS - 1, 0] > 10.0
    dev = np.abs(np.asarray(out.actor_xyh) - eps.actor_xyh).max((-1, -2))
    assert np.all(dev[ahead] == 0.0)


def test_scene_midway_selects_nearest_present_actors(episodes, replayed):
    eps, _ = episodes
    i, k = 2, 15
    ep = one(eps, i)
    h = CFG.scene.history_steps
    states_buf = jnp.concatenate([jnp.asarray(ep.history_states), replayed.states[i, 1:]])
    controls_buf = jnp.concatenate([jnp.asarray(ep.history_controls), replayed.controls[i]])
    scene = jax.tree_util.tree_map(
        np.asarray, scene_at(ep, states_buf, controls_buf, jnp.int32(k), config=CFG)
    )
    scene.validate()
    ego = np.asarray(states_buf[h + k])
    np.testing.assert_allclose(scene.history.x[-1], 0.0, atol=1e-5)
    np.testing.assert_allclose(scene.history.heading[-1], 0.0, atol=1e-6)
    # Loop reference of the actor selection (numpy float64).
    col = R.YAW_STEPS - 1 + k
    d = []
    for j in range(ep.actor_present.shape[0]):
        if ep.actor_present[j, col]:
            dist = np.hypot(*(ep.actor_xyh[j, col, :2].astype(np.float64) - ego[:2]))
            if dist <= CFG.scene.actor_radius:
                d.append((dist, j))
    d.sort()
    d = d[: CFG.scene.max_actors]
    assert scene.actor_mask.sum() == len(d) > 0
    c, s = np.cos(ego[2]), np.sin(ego[2])
    for slot, (_, j) in enumerate(d):
        dx, dy = ep.actor_xyh[j, col, :2] - ego[:2]
        np.testing.assert_allclose(scene.actor_state[slot, :2], [c * dx + s * dy, -s * dx + c * dy],
                                   atol=1e-3)
        np.testing.assert_allclose(scene.actor_state[slot, 3], ep.actor_speed[j, col])
    # The route window starts route_behind m behind the ego (straight freeway).
    np.testing.assert_allclose(scene.centerline[0, 0], -CFG.scene.route_behind, atol=0.5)


def test_braking_planner_never_moves_backwards(episodes):
    eps, metas = episodes
    t = CFG.scene.horizon_steps

    def brake(scene, key, step):
        return R.Decision(jnp.tile(jnp.array([[-4.0, 0.0]]), (t, 1)), jnp.asarray(False),
                          jnp.float32(0.0))

    out = R.make_simulator(brake, CFG)(eps, jax.random.PRNGKey(1))
    st = np.asarray(out.states)
    assert np.all(st[..., 3] >= 0.0)
    assert np.all(np.diff(st[..., 3], axis=-1) <= 1e-6)
    step = np.diff(st[..., :2], axis=-2)
    along = step[..., 0] * np.cos(st[:, :-1, 2]) + step[..., 1] * np.sin(st[:, :-1, 2])
    assert np.all(along >= -1e-5)
    for i, meta in enumerate(metas):
        v0 = eps.expert_states[i, 0, 3]
        if meta["num_steps"] * 0.1 > v0 / 4.0 + 0.2:  # long enough to stop
            assert st[i, meta["num_steps"], 3] == 0.0
            # Stopping distance v0^2 / (2 * 4) (straight line, exact arc integration).
            dist = np.hypot(*(st[i, meta["num_steps"], :2] - st[i, 0, :2]))
            np.testing.assert_allclose(dist, v0**2 / 8.0, rtol=1e-3)


def test_planner_drives_with_fallbacks_only(episodes):
    eps, metas = episodes
    sub = jax.tree_util.tree_map(lambda a: a[:2], eps)
    fn = R.planner_fn(None, PlannerConfig(sampler="fallback", num_samples=1))
    out = R.make_simulator(fn, CFG)(sub, jax.random.PRNGKey(2))
    m = M.batch_metrics(out, sub)
    for v in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(v, np.float32)))
    lengths = [metas[0]["num_steps"], metas[1]["num_steps"]]
    np.testing.assert_array_equal(m["num_fallbacks"], lengths)
    assert not np.any(np.asarray(out.is_fallback)[~sub.step_valid])


def test_build_episodes_errors(prep):
    with pytest.raises(SceneError, match="no dynamicObstacle"):
        R.build_episodes(prep, [(-5, 20)], CFG, skip_errors=False)
    eps, metas = R.build_episodes(prep, [(-5, 20)], CFG)
    assert eps is None and metas == []
    with pytest.raises(ValueError, match="min_steps"):
        R.SimConfig(max_steps=10, min_steps=20)
