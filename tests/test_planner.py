"""plan(): determinism, jit/vmap/grad composition, no recompilation, fallbacks, refinement."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_factory import make_scene

from flowplan_jax.costs import batched_planner_cost
from flowplan_jax.planner import PlannerConfig, plan, plan_batch_jit, plan_jit
from flowplan_jax.refine import RefineConfig
from flowplan_jax.types import Plan

RANDOM = PlannerConfig(sampler="frenet_random", num_samples=64, return_candidates=True)


@pytest.fixture(scope="module")
def scene():
    # A slow car 30 m ahead in the ego lane: the planner must trade progress against it.
    return make_scene(num_actors=1, speed=10.0, actor_xy=((30.0, 0.0),))


def test_plan_is_deterministic_given_the_key(scene):
    a = plan_jit(None, scene, jax.random.key(3), RANDOM)
    b = plan_jit(None, scene, jax.random.key(3), RANDOM)
    c = plan_jit(None, scene, jax.random.key(4), RANDOM)
    chex.assert_trees_all_equal(a, b)
    assert not np.allclose(np.asarray(a.candidate_costs), np.asarray(c.candidate_costs))


def test_plan_picks_the_cheapest_candidate_and_reports_it(scene):
    p = plan_jit(None, scene, jax.random.key(0), RANDOM)
    assert isinstance(p, Plan)
    assert p.candidates.x.shape == (64 + 2, 21)
    assert p.num_samples == 64
    costs = np.asarray(p.candidate_costs)
    assert int(p.index) == int(np.argmin(costs))
    np.testing.assert_allclose(float(p.cost), costs.min(), rtol=1e-6)
    # The breakdown sums to the total and recomputes from the returned trajectory.
    total = sum(float(v) for v in p.cost_terms.values())
    np.testing.assert_allclose(total, float(p.cost), rtol=1e-5)
    recomputed, _ = batched_planner_cost(p.candidates[jnp.array([p.index])], scene, RANDOM.cost)
    np.testing.assert_allclose(float(recomputed[0]), float(p.cost), rtol=1e-5)
    assert p.controls.shape == (20, 2)
    assert bool(p.is_fallback) == (int(p.index) >= 64)


def test_fallbacks_are_always_candidates(scene):
    p = plan_jit(None, scene, jax.random.key(0), RANDOM)
    fallback = p.candidates[jnp.arange(64, 66)]
    # max braking decelerates, keep-lane holds the current speed
    assert float(fallback.speed[0, -1]) < float(fallback.speed[0, 0])
    np.testing.assert_allclose(np.asarray(fallback.speed[1]), 10.0, atol=1e-4)
    only = plan_jit(None, scene, jax.random.key(0), PlannerConfig(sampler="fallback"))
    assert bool(only.is_fallback) and only.num_samples == 0


def test_jit_does_not_recompile_on_a_second_call(scene):
    traced = []

    def counted(params, s, key):
        traced.append(1)
        return plan(params, s, key, RANDOM)

    fn = jax.jit(counted)
    fn(None, scene, jax.random.key(0))
    moved = scene.replace(actor_state=scene.actor_state + 1.0)
    fn(None, moved, jax.random.key(1))
    assert len(traced) == 1


def test_vmap_over_scenes_matches_per_scene_calls(scene):
    other = make_scene(num_actors=0, speed=5.0, y0=0.5)
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), scene, other)
    cfg = RANDOM
    out = plan_batch_jit(None, batch, jax.random.key(0), cfg)
    keys = jax.random.split(jax.random.key(0), 2)
    for i, s in enumerate([scene, other]):
        single = plan_jit(None, s, keys[i], cfg)
        np.testing.assert_allclose(float(out.cost[i]), float(single.cost), rtol=1e-5, atol=1e-5)
        assert int(out.index[i]) == int(single.index)
        np.testing.assert_allclose(
            np.asarray(out.trajectory.xy[i]), np.asarray(single.trajectory.xy), atol=1e-4
        )
        # Frenet controls come from the iterative (Levenberg-Marquardt) inverse, whose float32
        # iterates depend on the reduction order that batching changes: ~1e-4 apart.
        np.testing.assert_allclose(
            np.asarray(out.controls[i]), np.asarray(single.controls), atol=2e-3
        )


def _generic_scene():
    """Two moving actors with distinct, noisy prediction modes, 7 m beside the ego's path.

    A generic point (no ties between actors, modes or circle pairs), so the plan cost is
    smooth around it. The actors stay beyond the obstacle radius of every candidate, so the
    gradient w.r.t. `actor_state` and `predictions` flows only through the scene encoder ->
    flow -> VAE decoder -> rollout -> cost: the learned-sampler path.
    """
    s = make_scene(num_actors=2, speed=8.0, actor_xy=((10.0, 7.0), (20.0, -7.0)))
    s = jax.tree_util.tree_map(jnp.asarray, s)
    k_yaw, k_noise = jax.random.split(jax.random.key(3))
    state = s.actor_state.at[:2, 2:].set(jnp.array([[0.1, 3.0], [-0.15, 5.0]]))
    num_modes, horizon = s.predictions.shape[1], s.predictions.shape[2]
    t = jnp.arange(1, horizon + 1) * 0.1
    yaw = state[:2, 2][:, None, None] + 0.05 * jax.random.normal(k_yaw, (2, num_modes, 1))
    dist = jnp.broadcast_to(state[:2, 3][:, None, None] * t, (2, num_modes, horizon))
    xy = state[:2, None, None, :2] + dist[..., None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    modes = jnp.concatenate([xy, jnp.broadcast_to(yaw, dist.shape)[..., None]], -1)
    modes = modes + 0.05 * jax.random.normal(k_noise, modes.shape)
    return s.replace(actor_state=state, predictions=s.predictions.at[:2].set(modes))


def test_grad_of_the_plan_cost_through_the_learned_sampler_matches_finite_differences():
    from flowplan_jax.checkpoints import init_planner_params

    scene = _generic_scene()
    params = init_planner_params(
        scene,
        key=jax.random.key(0),
        flow_config={"hidden": 32, "num_layers": 2, "context_dim": 16, "encoder_hidden": 32,
                     "actor_hidden": 16},
    )
    # The flow is the identity at init (zeroed last hidden layer), so its samples would
    # ignore the encoder's context: perturb the flow weights as training would.
    model = params.flowplan
    leaves, treedef = jax.tree_util.tree_flatten(model.flow_params)
    keys = jax.random.split(jax.random.key(7), len(leaves))
    noisy = [w + 0.3 * jax.random.normal(k, w.shape) for w, k in zip(leaves, keys, strict=True)]
    params = dataclasses.replace(
        params, flowplan=model.replace(flow_params=jax.tree_util.tree_unflatten(treedef, noisy))
    )
    # Without fallbacks the winner is a flow sample, so the cost depends on the encoder.
    cfg = PlannerConfig(sampler="flowplan", num_samples=8, include_fallbacks=False)

    def cost(predictions, actor_state):
        moved = scene.replace(predictions=predictions, actor_state=actor_state)
        p = plan(params, moved, jax.random.key(1), cfg)
        return p.cost, (p.index, p.cost_terms["obstacle"])

    x_pred, x_state = scene.predictions, scene.actor_state
    (g_pred, g_state), (index, obstacle) = jax.jit(
        jax.grad(cost, argnums=(0, 1), has_aux=True)
    )(x_pred, x_state)
    g_pred, g_state = np.asarray(g_pred), np.asarray(g_state)
    assert float(obstacle) == 0.0
    assert np.all(np.isfinite(g_pred)) and np.all(np.isfinite(g_state))
    # Nonzero through the encoder for both inputs; padded actors never reach it.
    assert np.linalg.norm(g_state[:2]) > 1e-2 and np.linalg.norm(g_pred[:2]) > 1e-1
    assert not np.any(g_state[2:]) and not np.any(g_pred[2:])

    # Central differences, all in one vmapped call: the 8 actor-state coordinates of the two
    # actors (step 0.03) and 4 random directions in prediction space (step 0.003). The heading
    # enters the encoder through cos/sin: a 0.1 rad step had a 7 % O(h^2) error there.
    h_state, h_pred = 0.03, 0.003
    e_state = np.zeros((8, *x_state.shape), np.float32)
    for i in range(8):
        e_state[i, i // 4, i % 4] = 1.0
    valid = (np.arange(x_pred.shape[0]) < 2)[:, None, None, None]
    d_pred = np.asarray(jax.random.normal(jax.random.key(11), (4, *x_pred.shape))) * valid
    dp = np.concatenate([np.zeros((8, *x_pred.shape), np.float32), h_pred * d_pred])
    ds = np.concatenate([h_state * e_state, np.zeros((4, *x_state.shape), np.float32)])
    dp, ds = np.concatenate([dp, -dp]), np.concatenate([ds, -ds])
    c, (idx, obs) = jax.jit(jax.vmap(cost))(x_pred + dp, x_state + ds)
    c, idx, obs = np.asarray(c, np.float64), np.asarray(idx), np.asarray(obs)
    # The same candidate wins at every perturbed point and no actor comes into range.
    assert np.all(idx == int(index)) and np.all(obs == 0.0)
    fd = (c[:12] - c[12:]) / (2 * np.concatenate([np.full(8, h_state), np.full(4, h_pred)]))
    fd_state, fd_pred = fd[:8], fd[8:]
    lin_state = g_state[:2].reshape(-1)
    lin_pred = (d_pred * g_pred).reshape(4, -1).sum(-1)
    # Tolerance: float32 rounding of a cost ~1e2 is ~1e-5, i.e. ~3e-4 in a difference
    # quotient with step 0.03 (~2e-3 with step 0.003), against gradients of norm ~0.3 (state)
    # and ~10 (directional, predictions); the O(h^2) truncation measured ~0.2 % (state)
    # and ~0.05 % (predictions). 2 % of the norm leaves a 10x margin.
    assert np.linalg.norm(fd_state - lin_state) <= 0.02 * np.linalg.norm(lin_state), (
        fd_state, lin_state)
    assert np.linalg.norm(fd_pred - lin_pred) <= 0.02 * np.linalg.norm(lin_pred), (
        fd_pred, lin_pred)


def test_scene_without_actors_and_with_all_actors_masked_both_plan(scene):
    empty = make_scene(num_actors=0, speed=10.0)
    masked = scene.replace(
        actor_mask=np.zeros_like(scene.actor_mask),
        prediction_probs=np.zeros_like(scene.prediction_probs),
        actor_future_mask=np.zeros_like(scene.actor_future_mask),
    )
    masked.validate()
    a = plan_jit(None, empty, jax.random.key(0), RANDOM)
    b = plan_jit(None, masked, jax.random.key(0), RANDOM)
    assert np.isfinite(float(a.cost)) and np.isfinite(float(b.cost))
    assert float(a.cost_terms["obstacle"]) == 0.0
    np.testing.assert_allclose(float(a.cost), float(b.cost), rtol=1e-5)


def test_refinement_never_returns_a_worse_plan(scene):
    base = plan_jit(None, scene, jax.random.key(0), RANDOM)
    cfg = dataclasses.replace(RANDOM, refine=RefineConfig(steps=15, top_m=3))
    refined = plan_jit(None, scene, jax.random.key(0), cfg)
    assert float(refined.cost) <= float(base.cost) + 1e-5
    # The refined plan's reported cost is the cost of its own trajectory.
    again, _ = batched_planner_cost(
        jax.tree_util.tree_map(lambda x: x[None], refined.trajectory), scene, cfg.cost
    )
    np.testing.assert_allclose(float(again[0]), float(refined.cost), rtol=1e-5, atol=1e-5)


def test_refined_controls_stay_inside_the_bounds_and_reproduce_the_trajectory():
    # An empty road rewards acceleration: with Adam steps of ~1 m/s^2 the unprojected iterate
    # left the 4 m/s^2 bound (8.4 m/s^2 returned as Plan.controls before the fix) while the
    # trajectory was rolled out from the clipped controls.
    from flowplan_jax.dynamics import initial_state_from, rollout_bicycle

    # Refined from the fallbacks (constant speed / braking): Frenet candidates now arrive
    # re-rolled inside the bounds and near-optimal, so refinement may not improve on them.
    empty = make_scene(num_actors=0, speed=5.0)
    cfg = PlannerConfig(
        sampler="fallback",
        num_samples=16,
        refine=RefineConfig(steps=10, top_m=2, learning_rate=1.0),
    )
    base = plan_jit(None, empty, jax.random.key(0), dataclasses.replace(cfg, refine=RefineConfig()))
    p = plan_jit(None, empty, jax.random.key(0), cfg)
    assert float(p.cost) < float(base.cost)  # the refined candidate was chosen
    u, b = np.asarray(p.controls), cfg.bicycle
    assert np.all((u[:, 0] >= b.min_accel) & (u[:, 0] <= b.max_accel)), u[:, 0]
    assert np.all(np.abs(u[:, 1]) <= b.max_steer), u[:, 1]
    again = rollout_bicycle(initial_state_from(empty.history, -1), p.controls, b)
    chex.assert_trees_all_close(again, p.trajectory, atol=1e-5)
    # The rolled-out trajectory carries the controls it was rolled out from.
    np.testing.assert_allclose(np.asarray(p.trajectory.acceleration[1:]), u[:, 0], atol=1e-6)


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="sampler"):
        PlannerConfig(sampler="bogus")
    from flowplan_jax.cem import CEMConfig

    with pytest.raises(ValueError, match="latent space"):
        PlannerConfig(sampler="frenet_grid", cem=CEMConfig(iterations=2))
    with pytest.raises(ValueError, match="needs trained SamplerParams"):
        plan(None, make_scene(), jax.random.key(0), PlannerConfig(sampler="flowplan"))


@pytest.fixture(scope="module")
def real_scenes(data_dir):
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset

    test = load_dataset(data_dir, DatasetConfig(max_files=6), progress=False).test
    return jax.tree_util.tree_map(lambda a: a[:2], test.scenes)


@pytest.mark.parametrize("objective", ["cost", "density"])
def test_cem_lowers_its_objective_on_real_scenes(real_scenes, objective):
    from flowplan_jax.cem import CEMConfig, run_cem
    from flowplan_jax.checkpoints import init_planner_params
    from flowplan_jax.dynamics import initial_state_from, rollout_bicycle
    from flowplan_jax.samplers import learned

    scene0 = jax.tree_util.tree_map(lambda a: a[0], real_scenes)
    params = init_planner_params(scene0, key=jax.random.key(0), flow_config={"hidden": 32})
    cem = CEMConfig(iterations=4, num_samples=32, num_elites=4)

    def curve(scene, key):
        ops = learned.latent_ops("flowplan", params, scene, PlannerConfig().bicycle)

        def cost(z):
            state = initial_state_from(scene.history, -1)
            trajs = rollout_bicycle(jnp.broadcast_to(state, (z.shape[0], 6)), ops.decode(z))
            return batched_planner_cost(trajs, scene)[0]

        fn = cost if objective == "cost" else (lambda z: -ops.log_prob(z))
        return run_cem(fn, jnp.zeros(ops.dim), jnp.ones(ops.dim), cem, key=key).mean_objective

    keys = jax.random.split(jax.random.key(1), 2)
    curves = np.asarray(jax.jit(jax.vmap(curve))(real_scenes, keys))
    assert curves.shape == (2, 4)
    assert np.all(curves[:, -1] < curves[:, 0]), curves


# ----------------------------------------------------- observation-only planning (helper-1)


def _small_params(scene):
    from flowplan_jax.checkpoints import init_planner_params

    return init_planner_params(
        scene, key=jax.random.key(0),
        flow_config={"hidden": 16, "num_layers": 1, "context_dim": 8, "encoder_hidden": 16,
                     "actor_hidden": 8},
    )


def _labels_changed(scene):
    """The scene with every label array changed (the planner must not notice)."""
    expert = jax.tree_util.tree_map(lambda v: np.asarray(v) + np.float32(5.0), scene.expert)
    return scene.replace(
        expert=expert,
        expert_controls=np.asarray(scene.expert_controls) + np.float32(1.0),
        actor_future=np.asarray(scene.actor_future) + np.float32(3.0),
        actor_future_mask=~np.asarray(scene.actor_future_mask) & np.asarray(
            scene.actor_mask)[:, None],
    )


@pytest.mark.parametrize("sampler", ["flowplan", "frenet_random"])
def test_plan_reads_only_the_observation(scene, sampler):
    params = _small_params(scene) if sampler == "flowplan" else None
    cfg = PlannerConfig(sampler=sampler, num_samples=16, return_candidates=True)
    fn = jax.jit(lambda p, s, k: plan(p, s, k, cfg))
    key = jax.random.key(2)
    from_scene = fn(params, scene, key)
    from_obs = fn(params, scene.observation, key)
    chex.assert_trees_all_equal(from_scene, from_obs)
    changed = _labels_changed(scene)
    assert not np.array_equal(np.asarray(changed.expert_controls),
                              np.asarray(scene.expert_controls))
    chex.assert_trees_all_equal(fn(params, changed, key), from_scene)


def test_include_fallbacks_false_works_for_every_sampler(scene):
    from flowplan_jax.planner import FRENET_SAMPLERS, LATENT_SAMPLERS
    from flowplan_jax.samplers.frenet import frenet_grid_config_for

    params = _small_params(scene)
    for sampler in LATENT_SAMPLERS + FRENET_SAMPLERS:
        cfg = PlannerConfig(sampler=sampler, num_samples=8, include_fallbacks=False,
                            return_candidates=True, frenet=frenet_grid_config_for(8))
        p = plan_jit(params, scene, jax.random.key(0), cfg)
        n = cfg.frenet.grid_size if sampler == "frenet_grid" else 8
        assert p.candidates.x.shape == (n, 21), sampler
        assert not bool(p.is_fallback), sampler
        assert np.isfinite(float(p.cost)), sampler
        assert 0 <= int(p.index) < n
        if sampler in LATENT_SAMPLERS:
            assert int(p.num_infeasible) == 0
    with pytest.raises(ValueError, match="include_fallbacks"):
        PlannerConfig(sampler="fallback", include_fallbacks=False)


def test_frenet_plans_are_bicycle_rollouts_of_their_controls(scene):
    from flowplan_jax.dynamics import initial_state_from, rollout_bicycle

    cfg = PlannerConfig(sampler="frenet_random", num_samples=64, return_candidates=True,
                        include_fallbacks=False)
    p = plan_jit(None, scene, jax.random.key(5), cfg)
    again = rollout_bicycle(initial_state_from(scene.history, -1), p.controls, cfg.bicycle)
    chex.assert_trees_all_close(again, p.trajectory, atol=1e-5)
    b = cfg.bicycle
    u = np.asarray(p.controls)
    assert np.all((u[:, 0] >= b.min_accel) & (u[:, 0] <= b.max_accel))
    assert np.all(np.abs(u[:, 1]) <= b.max_steer)
    # Every candidate is within the bounds: accelerations of the re-rolled candidates.
    acc = np.asarray(p.candidates.acceleration[:, 1:])
    assert acc.max() <= b.max_accel + 1e-5 and acc.min() >= b.min_accel - 1e-5
    assert 0 <= int(p.num_infeasible) <= 64


def test_horizon_comes_from_the_config(scene):
    with pytest.raises(ValueError, match="frenet.horizon"):
        PlannerConfig(horizon=30)
    with pytest.raises(ValueError, match="horizon"):
        plan(None, scene, jax.random.key(0), PlannerConfig(
            sampler="fallback", horizon=10,
            frenet=dataclasses.replace(PlannerConfig().frenet, horizon=10)))


def test_make_planner_plans_like_plan_jit_with_the_weights_compiled_in(scene):
    from flowplan_jax.planner import make_planner, plan_batch_jit

    params = _small_params(scene)
    cfg = PlannerConfig(sampler="flowplan", num_samples=16)
    key = jax.random.key(3)
    obs = scene.observation
    ref = plan_jit(params, obs, key, cfg)
    got = make_planner(params, cfg)(obs, key)
    assert int(got.index) == int(ref.index)
    chex.assert_trees_all_close(got, ref, rtol=1e-5, atol=1e-5)

    two = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), obs, _generic_scene().observation)
    ref_b = plan_batch_jit(params, two, key, cfg)
    got_b = make_planner(params, cfg, batched=True)(two, key)
    np.testing.assert_array_equal(np.asarray(got_b.index), np.asarray(ref_b.index))
    chex.assert_trees_all_close(got_b, ref_b, rtol=1e-5, atol=1e-5)
    # The sigma-VAE sampler reads only the sigma-VAE: the flows are not compiled in.
    from flowplan_jax.planner import _used_params

    kept = _used_params(params, "vae")
    assert kept.vae is params.vae and kept.flowplan is None and kept.il is None
