"""experiments.evaluation.table_with_fallbacks_per_scene: the deployed-setting table derived
from the fallback-free one equals planning every row again with the fallbacks in."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from experiments import evaluation as ev
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.models import vae as V
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.tail import TailConfig
from flowplan_jax.train.vae import scene_arrays

ROWS = {"Polynomial Frenet (grid)": "frenet_grid",
        "sigma-VAE": "vae"}


@pytest.fixture(scope="module")
def setup():
    scenes = jax.tree.map(np.asarray, synthetic_scenes(6, seed=5).scenes)
    arr = scene_arrays(scenes)
    vae = V.init_vae(V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16),
                     V.compute_normalizer(arr["x"], arr["c"]), key=jax.random.PRNGKey(1))
    return scenes, SamplerParams(vae=vae)


def test_derived_table_equals_planning_with_the_fallbacks_in(setup):
    scenes, params = setup
    keys = ev.seed_keys(jax.random.key(4), 2)
    table = ev.table_per_scene(params, scenes, num_samples=8, keys=keys, rows=ROWS)
    derived = ev.table_with_fallbacks_per_scene(params, scenes, table, key=keys[0])
    direct = ev.table_per_scene(params, scenes, num_samples=8, keys=keys[:1], rows=ROWS,
                                include_fallbacks=True, size_grid=False)
    assert derived.keys() == direct.keys()
    chosen = []
    for row in direct:
        assert derived[row]["num_samples"] == direct[row]["num_samples"], row
        want, got = direct[row]["values"], derived[row]["values"]
        assert got.keys() == want.keys(), row
        for metric in want:
            np.testing.assert_allclose(got[metric], want[metric], rtol=1e-5, atol=1e-5,
                                       err_msg=f"{row}/{metric}")
        if row != "Human":
            chosen += list(np.asarray(want["is_fallback"]).ravel())
    # Both branches of the merge are exercised: some scenes keep a sample, some a fallback.
    assert 0 < sum(chosen) < len(chosen), chosen


def test_a_tail_is_refused(setup):
    scenes, params = setup
    with pytest.raises(ValueError, match="tail"):
        ev.table_with_fallbacks_per_scene(
            params, scenes, {}, key=jax.random.key(0),
            base=PlannerConfig(tail=TailConfig(steps=5)))
