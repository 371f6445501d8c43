"""The closed-loop GIF: a tiny synthetic episode gives a multi-frame GIF."""

from __future__ import annotations

import jax
import numpy as np
from PIL import Image

from flowplan_jax.planner import PlannerConfig
from flowplan_jax.sim import replay as R
from flowplan_jax.sim.animation import write_gif
from flowplan_jax.sim.synthetic import straight_episode


def test_gif_has_several_frames(tmp_path):
    cfg = R.SimConfig(max_steps=6, min_steps=2, max_candidates=2, route_points=128,
                      reactive=True)
    ep = straight_episode(cfg, [(-12.0, 0.0, 10.0), (20.0, 3.7, 10.0)])
    eps = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], ep)
    fn = R.planner_fn(None, PlannerConfig(sampler="fallback", num_samples=1,
                                          return_candidates=True))
    roll = R.make_simulator(fn, cfg)(eps, jax.random.PRNGKey(0))
    roll = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], roll)
    assert roll.candidates.shape[:2] == (6, 2)  # every step's candidates (2 fallbacks)
    out = tmp_path / "ep.gif"
    frames = write_gif(out, ep, roll, title="tiny")
    assert frames == 7
    with Image.open(out) as im:
        assert im.n_frames == frames > 1
