"""experiments.evaluation compiles one function per static config and passes the weights
as arguments: a second set of weights of the same shapes reuses the executable, and is
the set that is planned with."""

from __future__ import annotations

import jax
import numpy as np

from experiments import evaluation as ev
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.models import vae as V
from flowplan_jax.planner import PlannerConfig, plan_jit
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.train.vae import scene_arrays


def test_two_weight_sets_share_one_executable_and_each_plans_with_its_own():
    scenes = jax.tree.map(np.asarray, synthetic_scenes(3, seed=7).scenes)
    arr = scene_arrays(scenes)
    norm = V.compute_normalizer(arr["x"], arr["c"])
    vae_config = V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16)
    params = [SamplerParams(vae=V.init_vae(vae_config, norm, key=jax.random.PRNGKey(i)))
              for i in (1, 2)]
    keys = ev.seed_keys(jax.random.key(0), 1)
    ns = (1, 8)
    cfg = ev.sampler_config("vae", max(ns), PlannerConfig(), return_candidates=True)
    fn = ev._best_of_n_fn(cfg, ns)
    before = fn._cache_size()
    got = [np.asarray(ev.best_of_n_per_scene(p, scenes, "vae", ns, keys=keys)["cost"])
           for p in params]
    assert fn._cache_size() == before + 1  # compiled once for both weight sets
    assert not np.allclose(got[0], got[1])
    # independent reference: each scene planned on its own with plan_jit, with the key
    # map_chunks gives scene i (fold_in(key, i))
    for p, g in zip(params, got, strict=True):
        for i in range(3):
            scene = jax.tree.map(lambda a, i=i: a[i], scenes)
            costs = np.asarray(plan_jit(p, scene, jax.random.fold_in(keys[0], i),
                                        cfg).candidate_costs)
            np.testing.assert_allclose(g[0, i], [costs[0], costs.min()], rtol=1e-5, atol=1e-5)

    table_cfg = ev.sampler_config("vae", 4, PlannerConfig())
    metrics = ev._planner_metrics_fn(table_cfg)
    before = metrics._cache_size()
    rows = [ev.planner_per_scene(p, scenes, table_cfg, keys)["cost"] for p in params]
    assert metrics._cache_size() == before + 1
    assert not np.allclose(rows[0], rows[1])
