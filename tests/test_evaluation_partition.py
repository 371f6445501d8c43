"""experiments.evaluation.partition_estimates: the target is the training one, and the
reference log Z does not depend on the sampler."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import evaluation as ev
from flowplan_jax.costs import batched_planner_cost
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.dynamics import initial_state_from, rollout_bicycle
from flowplan_jax.models import vae as V
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.train.vae import scene_arrays


@pytest.fixture(scope="module")
def vae_setup():
    sb = synthetic_scenes(3, seed=11)
    scenes = jax.tree.map(np.asarray, sb.scenes)
    arr = scene_arrays(scenes)
    vae = V.init_vae(V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16),
                     V.compute_normalizer(arr["x"], arr["c"]), key=jax.random.PRNGKey(1))
    return scenes, SamplerParams(vae=vae)


def _prior_costs(params: SamplerParams, scene, z: np.ndarray) -> np.ndarray:
    ctx = V.vae_context(scene)
    controls = V.decode(params.vae, jnp.asarray(z), jnp.broadcast_to(ctx, (len(z), *ctx.shape)))
    state0 = jnp.broadcast_to(initial_state_from(scene.history), (len(z), 6))
    traj = rollout_bicycle(state0, controls, PlannerConfig().bicycle)
    return np.asarray(batched_planner_cost(traj, scene, PlannerConfig().cost)[0], np.float64)


def test_the_prior_as_sampler_agrees_with_the_reference_and_modes_change_the_target(vae_setup):
    scenes, params = vae_setup
    key = jax.random.PRNGKey(2)
    fixed = ev.partition_estimates(params, scenes, key=key, samplers=("vae",), n=8192,
                                   temperature=20.0)["vae"]
    iqr = ev.partition_estimates(params, scenes, key=key, samplers=("vae",), n=8192,
                                 temperature=1.0, temperature_mode="prior_iqr",
                                 temperature_samples=16)["vae"]
    for d in (fixed, iqr):
        # q = the prior: two independent estimates of one log Z (importance weights are
        # heavy-tailed here: ESS ~ 4 %, ~300 effective draws per scene), and q holds the mass.
        assert abs(d["log_z"] - d["log_z_ref"]) < 0.25, d
        assert 0.7 < d["mass"] < 1.4, d
    assert iqr["temperature_mode"] == "prior_iqr" and fixed["temperature_mode"] == "fixed"

    # Independent reference of the fixed-temperature log Z_ref: numpy log-mean-exp of
    # -(cost / T + 10 relu(|z| - 3)^2) - log N(z) over fresh prior draws of each scene.
    rng = np.random.default_rng(0)
    ref = []
    for i in range(scenes.actor_mask.shape[0]):
        scene = jax.tree.map(lambda a, i=i: a[i], scenes)
        z = rng.normal(size=(8192, 3)).astype(np.float32)
        log_p = -0.5 * np.sum(z.astype(np.float64) ** 2, -1) - 1.5 * np.log(2 * np.pi)
        edge = 10.0 * np.sum(np.maximum(np.abs(z) - 3.0, 0.0) ** 2, -1)
        lw = -_prior_costs(params, scene, z) / 20.0 - edge - log_p
        ref.append(np.logaddexp.reduce(lw) - np.log(len(lw)))
    assert abs(fixed["log_z_ref"] - np.mean(ref)) < 0.25, (fixed["log_z_ref"], np.mean(ref))
    assert abs(iqr["log_z_ref"] - fixed["log_z_ref"]) > 0.5  # a different target
