"""FlowPlan with an acceleration-offset coordinate (`FlowConfig.accel_offset`): decoding,
shapes, training, saving and the density-cost proposal."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from flowplan_jax.checkpoints import init_planner_params
from flowplan_jax.data.dataset import DatasetConfig, load_dataset
from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.models import flow as F
from flowplan_jax.models import vae as V
from flowplan_jax.models.flow_setup import FlowArchitecture, flow_dim
from flowplan_jax.samplers import learned

TINY_FLOW = {"hidden": 8, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
             "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}
TINY_VAE = V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16)


@pytest.fixture(scope="module")
def setup():
    ds = load_dataset(None, DatasetConfig(synthetic_sizes=(16, 4, 4)))
    params = init_planner_params(key=jax.random.key(0), latent_dim=3,
                                 flow_config=TINY_FLOW | {"accel_offset": 1.5},
                                 vae_config=TINY_VAE)
    return ds, params, ds.val.scene(0)


def test_with_accel_offset_hand_values():
    bic = BicycleConfig(min_accel=-8.0, max_accel=4.0)
    u = np.zeros((2, 3, 2), np.float32)
    u[..., 0] = [[1.0, 3.0, -7.0], [0.0, 0.0, 0.0]]
    u[..., 1] = 0.1
    out = np.asarray(learned.with_accel_offset(u, np.array([2.0, -9.0]), bic))
    np.testing.assert_allclose(out[0, :, 0], [3.0, 4.0, -5.0])  # 5 clipped to max 4
    np.testing.assert_allclose(out[1, :, 0], [-8.0, -8.0, -8.0])  # clipped to min -8
    np.testing.assert_allclose(out[..., 1], 0.1)


def test_architecture_dims_and_errors():
    assert FlowArchitecture("flowplan", accel_offset=1.0).flow_config(4).accel_offset == 1.0
    vae = type("VAE", (), {"config": TINY_VAE})()
    assert flow_dim("flowplan", vae, 20, 1.0) == 4 and flow_dim("flowplan", vae, 20) == 3
    with pytest.raises(ValueError, match="only the \"flowplan\""):
        FlowArchitecture("il", accel_offset=1.0)
    with pytest.raises(ValueError, match="accel_offset"):
        FlowArchitecture("flowplan", accel_offset=-1.0)
    with pytest.raises(ValueError, match="accel_offset"):
        F.FlowConfig(accel_offset=-0.5)


def test_decode_adds_the_scaled_last_coordinate_to_the_vae_plan(setup):
    _, params, scene = setup
    bic = BicycleConfig()
    ops = learned.latent_ops("flowplan", params, scene, bic)
    assert ops.dim == 4
    z, log_q = ops.sample(jax.random.key(1), 6)
    assert z.shape == (6, 4) and log_q.shape == (6,)
    got = np.asarray(ops.decode(z))
    ctx = V.vae_context(learned.observation_of(scene))
    base = np.asarray(V.decode(params.vae, z[:, :3], np.broadcast_to(ctx, (6, *ctx.shape))))
    want = np.clip(base[..., 0] + 1.5 * np.asarray(z[:, 3])[:, None], bic.min_accel,
                   bic.max_accel)
    np.testing.assert_allclose(got[..., 0], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[..., 1], base[..., 1], rtol=1e-5, atol=1e-6)
    # the sigma-VAE sampler of the same params is untouched (3-d, no offset)
    assert learned.latent_ops("vae", params, scene, bic).dim == 3


def test_a_flow_whose_dim_does_not_match_names_both(setup):
    _, params, scene = setup
    wrong = init_planner_params(key=jax.random.key(0), latent_dim=2, flow_config=TINY_FLOW
                                | {"accel_offset": 1.5},
                                vae_config=V.VAEConfig(latent_dim=2, conv_channels=(4, 4, 4),
                                                       hidden=16))
    mixed = learned.SamplerParams(vae=params.vae, flowplan=wrong.flowplan)
    with pytest.raises(ValueError, match="3 dimensions.*latent 3.*expected 4"):
        learned.latent_ops("flowplan", mixed, scene, BicycleConfig())


def test_train_save_load_plan_and_density_cost(setup, tmp_path):
    from flowplan_jax.checkpoints import load_flow_checkpoint
    from flowplan_jax.coverage import density_cost
    from flowplan_jax.planner import PlannerConfig, plan_jit
    from flowplan_jax.train import flow as TF
    from flowplan_jax.train.vae import scene_arrays

    ds, _, _ = setup
    arr = scene_arrays(ds.train)
    vae = V.init_vae(TINY_VAE, V.compute_normalizer(arr["x"], arr["c"]),
                     key=jax.random.PRNGKey(0))
    cfg = TF.FlowTrainConfig(variant="flowplan", epochs=1, batch_size=8, eval_scenes=4,
                             reference_samples=8, temperature_samples=4, accel_offset=1.0,
                             num_samples=4, eval_samples=4, progress=False,
                             **{k: v for k, v in TINY_FLOW.items()})
    model, hist = TF.train_flow(ds, cfg, tmp_path / "run", vae=vae, resume=False)
    assert np.all(np.isfinite(hist["val_objective"]))
    loaded = load_flow_checkpoint(tmp_path / "run")
    assert loaded.flow_config.dim == 4 and loaded.flow_config.accel_offset == 1.0
    params = learned.SamplerParams(vae=vae, flowplan=loaded)
    scene = ds.val.scene(0)
    p = plan_jit(params, scene, jax.random.key(0), PlannerConfig(sampler="flowplan",
                                                                 num_samples=8))
    assert np.isfinite(float(p.cost))
    sub = jax.tree.map(lambda a: a[:2], ds.val.scenes)
    out = density_cost(params, sub, key=jax.random.key(1), densities=("flowplan", "vae"),
                       num_prior=8, num_frenet=4, cem_iterations=1, cem_samples=8,
                       cem_elites=2, chunk=2, temperature_mode="prior_iqr")
    assert out["proposal"]["accel_offset"] == 1.0
    for name in ("flowplan", "vae"):
        assert -1.0 <= out[name]["spearman"] <= 1.0 and np.isfinite(out[name]["slope"])


def test_flow_variable_decoder_matches_a_manual_decode_and_checks_width(setup):
    _, params, scene = setup
    bic = BicycleConfig()
    ctx = V.vae_context(learned.observation_of(scene))
    z = jax.random.normal(jax.random.key(3), (5, 4))
    got = np.asarray(learned.flow_variable_decoder(params.vae, ctx, bic, 2.0)(z))
    base = np.asarray(V.decode(params.vae, z[:, :3], np.broadcast_to(ctx, (5, *ctx.shape))))
    want = np.clip(base[..., 0] + 2.0 * np.asarray(z[:, 3])[:, None], bic.min_accel,
                   bic.max_accel)
    np.testing.assert_allclose(got[..., 0], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[..., 1], base[..., 1], rtol=1e-5, atol=1e-6)
    plain = np.asarray(learned.flow_variable_decoder(params.vae, ctx, bic)(z[:, :3]))
    np.testing.assert_allclose(plain, base, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expected 4 coordinates.*latent 3"):
        learned.flow_variable_decoder(params.vae, ctx, bic, 2.0)(z[:, :3])


def test_prior_accel_offset_is_the_vae_prior_in_the_flow_variable(setup):
    """The ablation of the offset coordinate: N(0, I) of D + 1 dims, decoded like the
    flow's variable; it reaches the planner through PlannerConfig.prior_accel_offset."""
    from flowplan_jax.candidates import scene_costs
    from flowplan_jax.planner import PlannerConfig, plan_jit

    _, params, scene = setup
    bic = BicycleConfig()
    ops = learned.latent_ops("vae", params, scene, bic, prior_accel_offset=1.5)
    assert ops.dim == 4
    z, log_q = ops.sample(jax.random.key(2), 7)
    np.testing.assert_allclose(np.asarray(z), np.asarray(jax.random.normal(
        jax.random.key(2), (7, 4))))
    np.testing.assert_allclose(np.asarray(log_q),
                               -0.5 * np.sum(np.asarray(z) ** 2, 1) - 2 * np.log(2 * np.pi),
                               rtol=1e-5)
    # the same decode as FlowPlan's (same scale) on the same z
    flow_ops = learned.latent_ops("flowplan", params, scene, bic)
    np.testing.assert_allclose(np.asarray(ops.decode(z)), np.asarray(flow_ops.decode(z)),
                               rtol=1e-6, atol=1e-6)
    cfg = PlannerConfig(sampler="vae", num_samples=7, include_fallbacks=False,
                        return_candidates=True, prior_accel_offset=1.5)
    p = plan_jit(params, scene, jax.random.key(2), cfg)
    want, _ = jax.jit(lambda u: scene_costs(u, scene, bic, cfg.cost))(ops.decode(z))
    np.testing.assert_allclose(np.asarray(p.candidate_costs), np.asarray(want), rtol=1e-4,
                               atol=1e-4)
    plain = plan_jit(params, scene, jax.random.key(2),
                     PlannerConfig(sampler="vae", num_samples=7, include_fallbacks=False,
                                   return_candidates=True))
    assert not np.allclose(np.asarray(plain.candidate_costs), np.asarray(want))
    with pytest.raises(ValueError, match="prior_accel_offset.*'vae' only"):
        PlannerConfig(sampler="flowplan", prior_accel_offset=1.0)
    with pytest.raises(ValueError, match="prior_accel_offset"):
        learned.latent_ops("vae", params, scene, bic, prior_accel_offset=-1.0)
