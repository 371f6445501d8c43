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
    moved = dataclasses.replace(scene, actor_state=scene.actor_state + 1.0)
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


def test_grad_with_respect_to_the_scene_is_finite(scene):
    def best_cost(actor_state):
        moved = dataclasses.replace(scene, actor_state=actor_state)
        return plan(None, moved, jax.random.key(0), PlannerConfig(sampler="fallback")).cost

    g = jax.grad(best_cost)(jnp.asarray(scene.actor_state))
    assert np.all(np.isfinite(np.asarray(g)))


def test_scene_without_actors_and_with_all_actors_masked_both_plan(scene):
    empty = make_scene(num_actors=0, speed=10.0)
    masked = dataclasses.replace(
        scene,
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
