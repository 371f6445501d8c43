"""Reactive log-replay agents (IDM on the logged path) on hand-built straight-road episodes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax.sim import metrics as M
from flowplan_jax.sim import reactive as RA
from flowplan_jax.sim import replay as R

S, DT = 40, 0.1
CFG = R.SimConfig(max_steps=S, min_steps=10, max_candidates=3)
T = CFG.scene.horizon_steps
H = CFG.scene.history_steps
L, W = 4.8, 1.9


def straight(x0: float, y0: float, v: float, steps: int, t0: float = 0.0) -> np.ndarray:
    """`(steps+1, 6)` states along +x at constant speed v, x = x0 at time t0."""
    t = t0 + np.arange(steps + 1) * DT
    out = np.zeros((steps + 1, 6), np.float32)
    out[:, 0] = x0 + v * t
    out[:, 1] = y0
    out[:, 3] = v
    return out


def episode(actors: list[tuple[float, float, float]], ego_y: float = 0.0) -> R.Episode:
    """Ego logged at 10 m/s along +x from (0, ego_y); actors (x0, y0, v) at constant speed."""
    g = CFG.num_columns
    m = CFG.max_candidates
    xyh = np.zeros((m, g, 3), np.float32)
    speed = np.zeros((m, g), np.float32)
    present = np.zeros((m, g), bool)
    size = np.zeros((m, 2), np.float32)
    t = (np.arange(g) - (R.YAW_STEPS - 1)) * DT
    for i, (x0, y0, v) in enumerate(actors):
        xyh[i, :, 0] = x0 + v * t
        xyh[i, :, 1] = y0
        speed[i] = v
        present[i] = True
        size[i] = (L, W)
    route = np.zeros((CFG.route_points, 2), np.float32)
    route[:, 0] = np.arange(CFG.route_points) * CFG.route_spacing - 20.0
    route[:, 1] = ego_y
    ep = R.Episode(
        history_states=straight(-10.0 * H * DT, ego_y, 10.0, H),
        history_controls=np.zeros((H, 2), np.float32),
        expert_states=straight(0.0, ego_y, 10.0, S + T),
        expert_controls=np.zeros((S + T, 2), np.float32),
        expert_valid=np.ones((S + T + 1,), bool),
        step_valid=np.ones((S,), bool),
        ego_size=np.array([L, W], np.float32),
        route=route,
        route_mask=np.ones((CFG.route_points,), bool),
        actor_xyh=xyh,
        actor_speed=speed,
        actor_present=present,
        actor_size=size,
    )
    return R.with_actor_paths(ep, CFG.path_points)


def batch(ep: R.Episode) -> R.Episode:
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[None], ep)


def brake(scene, key, step):
    del key, step
    return R.Decision(jnp.tile(jnp.array([[-4.0, 0.0]]), (T, 1)), jnp.asarray(False),
                      jnp.float32(0.0))


def keep_speed(scene, key, step):
    del key, step
    return R.Decision(jnp.zeros((T, 2)), jnp.asarray(False), jnp.float32(0.0))


def run(ep: R.Episode, plan_fn, reactive: bool) -> tuple[R.Rollout, dict]:
    cfg = dataclasses.replace(CFG, reactive=reactive)
    eps = batch(ep)
    out = R.make_simulator(plan_fn, cfg)(eps, jax.random.PRNGKey(0))
    return out, M.batch_metrics(out, eps)


def test_idm_acceleration_by_hand():
    c = RA.IDMConfig()
    # Free road: a (1 - (v / v0)^4).
    np.testing.assert_allclose(
        RA.idm_acceleration(10.0, 20.0, 1e3, 0.0, False, c), 1.5 * (1 - 1 / 16), rtol=1e-6)
    # Equal speeds at the desired gap s* = s0 + v T = 17 m: a (1 - 1/16 - 1).
    np.testing.assert_allclose(
        RA.idm_acceleration(10.0, 20.0, 17.0, 10.0, True, c), -1.5 / 16, rtol=1e-5)
    # Closing fast on a short gap: clipped at the physical limit.
    np.testing.assert_allclose(RA.idm_acceleration(20.0, 20.0, 2.0, 0.0, True, c), -8.0)


def test_actor_paths_parameterise_the_log_by_arc_length():
    ep = episode([(-12.0, 0.0, 10.0), (5.0, 3.7, 0.0)])
    g = CFG.num_columns
    np.testing.assert_allclose(ep.actor_path_s[0], np.arange(g) * 1.0, atol=1e-4)
    col = 17
    pose = RA.path_pose(jnp.asarray(ep.actor_path[0]), ep.actor_spacing[0],
                        jnp.float32(ep.actor_path_s[0, col]))
    np.testing.assert_allclose(np.asarray(pose), ep.actor_xyh[0, col], atol=1e-4)
    # A standing car: a 1 m straight path along its heading, arc length 0 throughout.
    np.testing.assert_allclose(ep.actor_path_s[1], 0.0)
    np.testing.assert_allclose(ep.actor_path[1, -1, :2], [6.0, 3.7], atol=1e-5)
    np.testing.assert_allclose(ep.actor_vmax, [10.0, 0.0, 0.0])


def test_follower_brakes_behind_a_braking_ego_only_when_reactive():
    # Follower 12 m behind (7.2 m bumper gap) at the ego's logged 10 m/s; a car ahead in the
    # ego's lane and one in the next lane. The ego brakes at 4 m/s^2 to a stop.
    ep = episode([(-12.0, 0.0, 10.0), (30.0, 0.0, 10.0), (-4.0, 3.7, 10.0)])
    log_out, log_m = run(ep, brake, reactive=False)
    out, m = run(ep, brake, reactive=True)
    assert bool(log_m["collision"][0])  # the log-replaying follower rear-ends the ego
    assert not bool(m["collision"][0])
    ego = np.asarray(out.states)[0]
    cols = slice(R.YAW_STEPS - 1, R.YAW_STEPS + S)
    fx = np.asarray(out.actor_xyh)[0, 0, cols, 0]
    gap = ego[:, 0] - fx - L
    assert gap.min() > 0.5, gap.min()
    fv = np.asarray(out.actor_speed)[0, 0, cols]
    assert fv[-1] < 1.0 and np.all(np.diff(fv) <= 1e-5)  # it brakes to (nearly) a stop
    assert np.all(np.asarray(out.actor_xyh)[0, 0, cols, 1] == 0.0)  # on its logged path
    # Nobody else reacts: the car ahead and the one alongside replay their logs exactly.
    np.testing.assert_array_equal(np.asarray(out.actor_xyh)[0, 1:], ep.actor_xyh[1:])
    np.testing.assert_array_equal(np.asarray(out.actor_speed)[0, 1:], ep.actor_speed[1:])
    # Non-reactive rollouts carry the log itself.
    np.testing.assert_array_equal(np.asarray(log_out.actor_xyh)[0], ep.actor_xyh)


def test_reactive_replay_is_the_log_while_the_ego_is_far_or_as_logged():
    actors = [(-12.0, 0.0, 10.0), (30.0, 0.0, 10.0), (-4.0, 3.7, 10.0)]
    # The ego as logged (constant speed): no leader is closer than in the log.
    out, _ = run(episode(actors), keep_speed, reactive=True)
    np.testing.assert_array_equal(np.asarray(out.actor_xyh)[0], episode(actors).actor_xyh)
    # The ego far away (200 m to the side) braking: nobody has it in their corridor.
    far = episode(actors, ego_y=200.0)
    out, _ = run(far, brake, reactive=True)
    np.testing.assert_array_equal(np.asarray(out.actor_xyh)[0], far.actor_xyh)
    np.testing.assert_array_equal(np.asarray(out.actor_present)[0], far.actor_present)


def test_lagging_vehicle_catches_up_but_never_passes_its_log():
    # The ego brakes for 1 s then holds its speed; the follower falls back, then catches up
    # with its log (free-road IDM) and is capped by it.
    ep = episode([(-12.0, 0.0, 10.0)])

    def brake_then_go(scene, key, step):
        a = jnp.where(step < 10, -4.0, 0.0)
        return R.Decision(jnp.zeros((T, 2)).at[:, 0].set(a), jnp.asarray(False),
                          jnp.float32(0.0))

    out, m = run(ep, brake_then_go, reactive=True)
    assert not bool(m["collision"][0])
    x = np.asarray(out.actor_xyh)[0, 0, :, 0]
    assert np.all(x <= ep.actor_xyh[0, :, 0] + 1e-4)
    assert np.any(x < ep.actor_xyh[0, :, 0] - 0.5)


def test_reactive_needs_paths():
    ep = episode([(-12.0, 0.0, 10.0)]).replace(actor_path=None)
    with pytest.raises(ValueError, match="actor paths"):
        R.simulate(ep, brake, key=jax.random.PRNGKey(0),
                   config=dataclasses.replace(CFG, reactive=True))
