"""Tests of flowplan_jax/coverage.py against independent references."""

from __future__ import annotations

import itertools
import json
import math

import jax
import numpy as np
import pytest

from flowplan_jax import coverage as cv


def _spearman_loop(a, b) -> float:
    """Reference: Pearson of ranks computed by counting (ties: average rank)."""
    def ranks(v):
        v = list(v)
        return [sum(1 for w in v if w < x) + (sum(1 for w in v if w == x) + 1) / 2 for x in v]

    ra, rb = np.array(ranks(a)), np.array(ranks(b))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / math.sqrt((ra**2).sum() * (rb**2).sum()))


def test_rankdata_and_spearman_match_loop_reference():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 30))
    b = a + rng.normal(size=(5, 30))
    b[0, :10] = 1.0  # ties
    a[1, ::3] = a[1, 0]
    np.testing.assert_allclose(cv.rankdata([3.0, 1.0, 3.0, 2.0]), [3.5, 1.0, 3.5, 2.0])
    rho = cv.spearman(a, b)
    ref = [_spearman_loop(x, y) for x, y in zip(a, b, strict=True)]
    np.testing.assert_allclose(rho, ref, rtol=1e-10)
    # monotone transforms do not change it; reversal flips it
    np.testing.assert_allclose(cv.spearman(np.exp(a), b ** 3), rho, rtol=1e-10)
    np.testing.assert_allclose(cv.spearman(a, a), 1.0)
    np.testing.assert_allclose(cv.spearman(a, -a), -1.0)
    assert np.isnan(cv.spearman(np.ones(5), np.arange(5.0)))


def test_calibration_slope_recovers_a_known_slope_per_scene_offsets():
    rng = np.random.default_rng(1)
    e = rng.normal(size=(6, 50))
    log_q = 0.7 * (-e) + rng.normal(size=(6, 1)) * 10  # any per-scene constant
    assert cv.calibration_slope(log_q, -e) == pytest.approx(0.7, abs=1e-9)
    assert cv.calibration_slope(-e, -e) == pytest.approx(1.0)


def test_binned_percentiles_match_np_percentile_on_hand_data():
    speed = np.array([0.5, 2.9, 3.0, 7.9, 8.0, 14.0, 15.0, 30.0, 10.0])
    vals = np.arange(9.0)[:, None] + np.array([[0.0, 0.5]])  # 2 samples per scene
    out = cv.binned_percentiles(vals, speed)
    assert out["count"] == [2, 2, 3, 2]
    groups = [[0, 1], [2, 3], [4, 5, 8], [6, 7]]
    for i, g in enumerate(groups):
        v = vals[g].reshape(-1)
        assert out["p50"][i] == pytest.approx(np.percentile(v, 50))
        assert out["p90"][i] == pytest.approx(np.percentile(v, 90))
    empty = cv.binned_percentiles(np.ones(2), np.array([1.0, 2.0]))
    assert empty["p90"][1:] == [None, None, None]


def test_coverage_ratio_ci_hand_cases():
    rng = np.random.default_rng(0)
    speed = np.concatenate([np.full(20, 5.0), np.full(30, 20.0), [1.0]])  # bins 1, 3, 0
    e = rng.uniform(0.1, 2.0, 51)
    # every sample of scene i is 1.3 x its expert's |y_T|: every resample's ratio is 1.3
    same = np.repeat(1.3 * e[:, None], 4, 1)
    ci = cv.coverage_ratio_ci(e, same, speed, num_resamples=200)
    assert ci[0] is None and ci[2] is None  # one scene / no scene
    for b in (1, 3):
        assert ci[b] == pytest.approx([1.3, 1.3])
    # noisy samples: the interval brackets the point ratio and widens with fewer scenes
    noisy = np.abs(rng.normal(0.0, 1.0, (51, 8)))
    ci = cv.coverage_ratio_ci(e, noisy, speed, num_resamples=500)
    for b, m in ((1, speed == 5.0), (3, speed == 20.0)):
        point = np.percentile(noisy[m], 90) / np.percentile(e[m], 90)
        assert ci[b][0] < point < ci[b][1]
    assert ci[1][1] - ci[1][0] > ci[3][1] - ci[3][0]


def test_endpoint_and_spread_stats_hand_values():
    speed = np.array([5.0, 20.0])
    y = np.array([[-1.0, 1.0, 3.0], [0.0, 0.0, 0.0]])
    st = cv.endpoint_stats(y, -y, speed)
    assert st["abs_y_T_p90"][1] == pytest.approx(np.percentile([1, 1, 3], 90))
    assert st["abs_heading_T_p50"][1] == pytest.approx(1.0)
    xy = np.stack([np.zeros_like(y), y], -1)
    sp = cv.spread_stats(xy, speed)
    pairs = [abs(a - b) for a, b in itertools.permutations([-1.0, 1.0, 3.0], 2)]
    assert sp["endpoint_spread"][1] == pytest.approx(np.mean(pairs))
    assert sp["lateral_spread"][1] == pytest.approx(np.std([-1.0, 1.0, 3.0]))
    assert sp["endpoint_spread"][3] == 0.0 and sp["endpoint_spread"][0] is None


def test_coverage_target_rule():
    expert = {"abs_y_T_p90": [0.1, 1.0, 1.0, 1.0]}
    assert cv.coverage_target(expert, {"abs_y_T_p90": [5.0, 0.8, 1.2, 1.25]})["met"]
    assert not cv.coverage_target(expert, {"abs_y_T_p90": [0.1, 0.7, 1.0, 1.0]})["met"]
    assert not cv.coverage_target(expert, {"abs_y_T_p90": [0.1, 1.0, None, 1.0]})["met"]


@pytest.fixture(scope="module")
def tiny():
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset
    from flowplan_jax.models import vae as V
    from flowplan_jax.train.vae import scene_arrays

    ds = load_dataset(None, DatasetConfig(synthetic_sizes=(16, 8, 8)))
    arr = scene_arrays(ds.train)
    norm = V.compute_normalizer(arr["x"], arr["c"])
    cfg = V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16)
    vae = V.init_vae(cfg, norm, key=jax.random.PRNGKey(0))
    return vae, jax.tree.map(np.asarray, ds.val.scenes)


def test_coverage_report_shape_and_json(tiny):
    vae, scenes = tiny
    lc = np.zeros(scenes.actor_mask.shape[0], bool)
    lc[:2] = True
    out = cv.coverage_report(vae, scenes, lane_change=lc, num_samples=4,
                             key=jax.random.PRNGKey(0))
    json.dumps(out, allow_nan=False)
    assert out["speed_bins"] == [[0.0, 3.0], [3.0, 8.0], [8.0, 15.0], [15.0, None]]
    for k in ("abs_y_T_p50", "abs_y_T_p90", "abs_heading_T_p50", "abs_heading_T_p90"):
        assert len(out["expert"][k]) == 4 and len(out["vae"][k]) == 4
    assert len(out["vae"]["endpoint_spread"]) == 4
    assert len(out["vae_model"]["kl_per_dim"]) == 3
    assert out["vae_model"]["lane_change_count"] == 2
    # expert percentiles are those of the data
    speed = scenes.history.speed[:, -1]
    ref = cv.binned_percentiles(np.abs(scenes.expert.y[:, -1]), speed)
    assert out["expert"]["abs_y_T_p90"] == ref["p90"]


def test_density_cost_prior_density_against_direct_computation(tiny):
    from flowplan_jax.models.flow import standard_normal_log_prob
    from flowplan_jax.samplers.learned import SamplerParams

    vae, scenes = tiny
    sub = jax.tree.map(lambda a: a[:3], scenes)
    out = cv.density_cost(SamplerParams(vae=vae), sub, key=jax.random.PRNGKey(1),
                          densities=("vae",), num_prior=8, num_frenet=4, cem_iterations=3,
                          cem_samples=8, cem_elites=2, chunk=2)
    json.dumps(out)
    assert out["proposal"]["num_scenes"] == 3
    assert -1.0 <= out["vae"]["spearman"] <= 1.0
    assert len(out["vae"]["cem_mean_cost"]) == 4
    assert np.isfinite(out["vae"]["slope"])
    # CEM on N(0, I) climbs the density (iteration 1 still samples the initial N(0, I))
    dens = out["vae"]["cem_log_density"]
    assert dens[-1] > dens[0] + 0.5
    assert float(standard_normal_log_prob(np.zeros((1, 3)))[0]) >= dens[-1]


def test_density_cost_slope_follows_the_spread_floor(tiny):
    """With the floor above every scene's prior cost IQR the energy is (cost - median) /
    (T * floor): a 10 times larger floor shrinks it 10 times, so the calibration slope of
    log q against -energy grows exactly 10 times; the Spearman (no energy) is unchanged."""
    from flowplan_jax.samplers.learned import SamplerParams

    vae, scenes = tiny
    sub = jax.tree.map(lambda a: a[:2], scenes)
    outs = [cv.density_cost(SamplerParams(vae=vae), sub, key=jax.random.PRNGKey(1),
                            densities=("vae",), num_prior=8, num_frenet=4, cem_iterations=1,
                            cem_samples=8, cem_elites=2, chunk=2, temperature_mode="prior_iqr",
                            min_cost_spread=floor) for floor in (1e5, 1e6)]
    assert outs[1]["proposal"]["min_cost_spread"] == 1e6
    assert outs[1]["vae"]["slope"] == pytest.approx(10.0 * outs[0]["vae"]["slope"], rel=1e-3)
    assert outs[1]["vae"]["spearman"] == pytest.approx(outs[0]["vae"]["spearman"])


def test_prior_cost_spread_matches_a_per_scene_loop(tiny):
    """Against a loop over scenes: decode the same N(0, I) draws, cost them, np.percentile."""
    from flowplan_jax.candidates import scene_costs
    from flowplan_jax.costs import CostConfig
    from flowplan_jax.dynamics import BicycleConfig
    from flowplan_jax.models import vae as V

    vae, scenes = tiny
    sub = jax.tree.map(lambda a: a[:3], scenes)
    key = jax.random.PRNGKey(4)
    got = cv.prior_cost_spread(vae, sub, key=key, num_samples=8, chunk=2)
    assert got.shape == (3,)
    for i in range(3):
        scene = jax.tree.map(lambda a, i=i: a[i], sub)
        z = jax.random.normal(jax.random.fold_in(key, i), (8, vae.config.latent_dim))
        ctx = V.vae_context(scene)
        controls = V.decode(vae, z, np.broadcast_to(ctx, (8, *ctx.shape)))
        c = np.asarray(scene_costs(controls, scene, BicycleConfig(), CostConfig())[0],
                       np.float64)
        want = np.percentile(c, 75) - np.percentile(c, 25)
        assert got[i] == pytest.approx(want, rel=1e-4, abs=1e-4)


@pytest.mark.parametrize("offset", [0.0, 1.5])
def test_latent_oracle_matches_a_per_scene_loop(tiny, offset):
    """Against a loop: the same uniform box draws (and offsets), decoded, costed, min."""
    from flowplan_jax.candidates import scene_costs
    from flowplan_jax.costs import CostConfig
    from flowplan_jax.dynamics import BicycleConfig
    from flowplan_jax.models import vae as V

    vae, scenes = tiny
    sub = jax.tree.map(lambda a: a[:3], scenes)
    key = jax.random.PRNGKey(5)
    got = cv.latent_oracle(vae, sub, key=key, num_samples=16, box=2.0, accel_offset=offset,
                           chunk=2)
    bic = BicycleConfig()
    for i in range(3):
        scene = jax.tree.map(lambda a, i=i: a[i], sub)
        k_z, k_a = jax.random.split(jax.random.fold_in(key, i))
        z = np.asarray(jax.random.uniform(k_z, (16, vae.config.latent_dim), minval=-2.0,
                                          maxval=2.0))
        assert np.abs(z).max() <= 2.0
        ctx = V.vae_context(scene)
        u = np.array(V.decode(vae, z, np.broadcast_to(ctx, (16, *ctx.shape))))
        if offset:
            a = np.asarray(jax.random.uniform(k_a, (16, 1), minval=-offset, maxval=offset))
            u[..., 0] = np.clip(u[..., 0] + a, bic.min_accel, bic.max_accel)
        c = np.asarray(scene_costs(u, scene, bic, CostConfig())[0], np.float64)
        assert got[i] == pytest.approx(c.min(), rel=1e-4, abs=1e-4)


def test_results_sections_with_a_flow_gives_both_keys(tiny):
    from flowplan_jax.samplers.learned import SamplerParams
    from flowplan_jax.train import flow as TF

    vae, scenes = tiny
    sub = jax.tree.map(lambda a: a[:2], scenes)
    cfg = TF.FlowTrainConfig(num_layers=1, hidden=8, num_hidden_layers=1, num_components=2,
                             context_dim=4, encoder_hidden=8, actor_hidden=4, progress=False)
    example = jax.tree.map(lambda a: a[0], sub)
    flow = TF.build_model(TF.init_params(cfg, 3, example, key=jax.random.PRNGKey(2)), cfg, 3)
    meta = [{"lane_change": True}, {"lane_change": False}]
    out = cv.results_sections(SamplerParams(vae=vae, flowplan=flow), sub, meta,
                              key=jax.random.PRNGKey(3), num_samples=4, density_scenes=2,
                              frenet=False, num_prior=6, num_frenet=2, cem_iterations=1,
                              cem_samples=4, cem_elites=2, chunk=2)
    json.dumps(out)
    assert set(out["coverage"]) >= {"speed_bins", "expert", "vae", "flowplan", "vae_model"}
    assert set(out["density_cost"]) == {"proposal", "flowplan", "vae"}
    assert {"spearman", "slope"} <= set(out["density_cost"]["flowplan"])
    assert out["coverage"]["vae_model"]["lane_change_count"] == 1
