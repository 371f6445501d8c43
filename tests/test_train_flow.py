"""Tests for the flow trainer (flowplan_jax/train/flow.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from flowplan_jax import diagnostics as dg
from flowplan_jax.data.dataset import DatasetConfig, load_dataset
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.models import flow as F
from flowplan_jax.models import vae as V
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.train import flow as TF
from flowplan_jax.train.common import (  # noqa: I001
    OptimizerConfig,
    create_train_state,
    make_mesh,
    make_optimizer,
    make_train_step,
)
from flowplan_jax.train.vae import scene_arrays

SMALL = dict(num_layers=1, hidden=16, num_hidden_layers=2, num_components=4, context_dim=8,
             encoder_hidden=16, actor_hidden=8, num_samples=4, eval_samples=4, progress=False)


# ----------------------------------------------------------------------------- toy target

MODES = np.array([[-1.5, 0.0], [1.5, 0.0]], np.float32)
MODE_STD = 0.5


def _toy_energy(z: jnp.ndarray) -> jnp.ndarray:
    """-log of the normalised mixture 0.5 N(m1, s^2 I) + 0.5 N(m2, s^2 I), `(..., 2)`."""
    d2 = jnp.sum((z[..., None, :] - MODES) ** 2, -1) / MODE_STD**2  # (..., 2)
    log_comp = -0.5 * d2 - 2 * math.log(MODE_STD) - math.log(2 * math.pi) + math.log(0.5)
    return -jax.nn.logsumexp(log_comp, axis=-1)


def test_reverse_kl_recovers_both_modes_of_a_toy_boltzmann_target():
    cfg = F.FlowConfig(dim=2, num_layers=3, hidden=32, num_hidden_layers=2, num_components=8,
                       context_dim=0)
    params = F.init_flow_params(cfg, jax.random.key(0))
    opt = optax.adam(3e-3)
    ctx = jnp.zeros((0,))

    def loss(p, key):
        z, log_q = F.sample_and_log_prob(p, ctx, cfg, key=key, n=256)
        return TF.reverse_kl_objective(_toy_energy(z), log_q, z, temperature=1.0,
                                       boundary=10.0, boundary_weight=0.0)[0]

    @jax.jit
    def train(p, key):
        def step(carry, k):
            p, s = carry
            val, g = jax.value_and_grad(loss)(p, k)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), val

        (p, _), losses = jax.lax.scan(step, (p, opt.init(p)), jax.random.split(key, 600))
        return p, losses

    params, losses = train(params, jax.random.key(1))
    assert float(jnp.mean(losses[-50:])) < float(jnp.mean(losses[:10]))
    z, log_q = jax.jit(lambda p: F.sample_and_log_prob(p, ctx, cfg, key=jax.random.key(2),
                                                       n=8000))(params)
    z = np.asarray(z)
    left = np.mean(z[:, 0] < 0)
    assert 0.35 < left < 0.65  # the target puts mass 1/2 on each mode
    for side, m in ((z[:, 0] < 0, MODES[0]), (z[:, 0] >= 0, MODES[1])):
        np.testing.assert_allclose(z[side].mean(0), m, atol=0.15)
        np.testing.assert_allclose(z[side].std(0), MODE_STD, atol=0.12)
    # the target is normalised (log Z = 0), and the fit is close in reverse KL
    energy = _toy_energy(jnp.asarray(z))
    assert abs(float(dg.log_partition(energy, log_q))) < 0.1
    assert float(dg.reverse_kl(energy, log_q)) < 0.1


# ----------------------------------------------------------------------------- real subset


@pytest.fixture(scope="module")
def real(data_dir):
    ds = load_dataset(data_dir, DatasetConfig(max_files=1), progress=False)
    scenes = jax.tree.map(lambda a: np.asarray(a)[:8], ds.train.scenes)
    arr = scene_arrays(jax.tree.map(lambda a: np.asarray(a)[:64], ds.train.scenes))
    vae = V.init_vae(V.VAEConfig(), V.compute_normalizer(arr["x"], arr["c"]),
                     key=jax.random.PRNGKey(0))  # a frozen (untrained) decoder
    return scenes, vae


@pytest.fixture(scope="module")
def trainer(real):
    scenes, vae = real
    cfg = TF.FlowTrainConfig(variant="flowplan", learning_rate=3e-3, **SMALL)
    dim = vae.config.latent_dim
    params = TF.init_params(cfg, dim, jax.tree.map(lambda a: a[0], scenes),
                            key=jax.random.PRNGKey(1))
    mesh = make_mesh()
    opt = make_optimizer(OptimizerConfig(learning_rate=3e-3, warmup_steps=0, total_steps=100))

    def loss_fn(p, ms, batch, key):
        loss, metrics = TF.flow_loss(p, batch, key, config=cfg, dim=dim, vae=vae)
        return loss, (ms, {"loss": loss, **metrics})

    step = make_train_step(loss_fn, opt, mesh)
    # the step donates its state argument: every test starts from a fresh copy
    def fresh_state():
        return create_train_state(jax.tree.map(jnp.copy, params), opt, key=jax.random.PRNGKey(2))

    return step, fresh_state, scenes


def test_flowplan_loss_decreases_on_a_real_subset(trainer):
    step, fresh_state, scenes = trainer
    state = fresh_state()
    losses, entropies = [], []
    for _ in range(30):
        state, m = step(state, scenes)
        losses.append(float(m["loss"]))
        entropies.append(float(m["entropy"]))
        assert bool(m["finite"])
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.05 * abs(np.mean(losses[:5]))
    assert int(state.num_skipped) == 0


def test_nan_guard_skips_and_counts_a_step(trainer):
    step, fresh_state, scenes = trainer
    state = fresh_state()
    bad = scenes.replace(history=scenes.history.replace(
        speed=np.full_like(np.asarray(scenes.history.speed), np.nan)))
    before = jax.tree.map(np.array, jax.device_get(state.params))
    state, m = step(state, bad)
    assert not bool(m["finite"])
    assert int(state.num_skipped) == 1 and int(state.last_skipped) == 0
    after = jax.device_get(state.params)
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- variants


@pytest.fixture(scope="module")
def synth():
    sb = synthetic_scenes(2, seed=5)
    scenes = jax.tree.map(np.asarray, sb.scenes)
    arr = scene_arrays(scenes)
    vae = V.init_vae(V.VAEConfig(latent_dim=3), V.compute_normalizer(arr["x"], arr["c"]),
                     key=jax.random.PRNGKey(3))
    return jax.tree.map(lambda a: a[0], scenes), vae


@pytest.mark.parametrize("variant", ["flowplan", "naf", "il", "vae"])
def test_variants_construct_and_sample_with_correct_shapes(synth, variant):
    scene, vae = synth
    n = 6
    horizon = scene.expert_controls.shape[0]
    if variant == "vae":
        sp, dim = SamplerParams(vae=vae), 3
    else:
        cfg = TF.FlowTrainConfig(variant=variant, **SMALL)
        dim = TF.flow_dim(variant, vae, horizon)
        model = TF.build_model(TF.init_params(cfg, dim, scene, key=jax.random.PRNGKey(4)),
                               cfg, dim)
        assert model.direction == ("maf" if variant == "il" else "iaf")
        sp = TF._sampler_params(variant, model, vae)
    fn = jax.jit(lambda s, k: TF.sample_candidates(variant, sp, s, key=k, n=n))
    controls, log_q, z = fn(scene, jax.random.PRNGKey(5))
    assert controls.shape == (n, horizon, 2) and log_q.shape == (n,) and z.shape == (n, dim)
    assert np.all(np.isfinite(controls)) and np.all(np.isfinite(log_q))
    assert dim == (2 * horizon if variant == "naf" else 3)


def test_flow_model_save_load_round_trip(synth, tmp_path):
    scene, vae = synth
    cfg = TF.FlowTrainConfig(variant="il", **SMALL)
    model = TF.build_model(TF.init_params(cfg, 3, scene, key=jax.random.PRNGKey(6)), cfg, 3)
    F.save_flow_model(model, tmp_path / "m")
    loaded = F.load_flow_model(tmp_path / "m", scene)
    assert loaded.direction == "maf" and loaded.flow_config == model.flow_config
    for a, b in zip(jax.tree.leaves(model), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="missing"):
        F.load_flow_model(tmp_path / "nothing", scene)


def test_evaluate_best_of_n_is_monotone_and_matches_a_direct_minimum(synth):
    scene, vae = synth
    scenes = jax.tree.map(lambda a: np.stack([a, a]), scene)
    sp = SamplerParams(vae=vae)
    table, diag = TF.evaluate_best_of_n({"vae": sp}, scenes, key=jax.random.PRNGKey(7),
                                        ns=(1, 2, 8), chunk=2)
    vals = table["vae"]
    assert len(vals) == 3 and vals[0] >= vals[1] >= vals[2]
    # scene 1 is scene 0 again; recompute scene 0's best-of-8 by hand
    controls, _, _ = TF.sample_candidates("vae", sp, scene, key=jax.random.fold_in(
        jax.random.PRNGKey(7), 0), n=8)
    c0 = np.asarray(TF.scene_costs(controls, scene, TF.BicycleConfig(), TF.CostConfig())[0])
    controls, _, _ = TF.sample_candidates("vae", sp, scene, key=jax.random.fold_in(
        jax.random.PRNGKey(7), 1), n=8)
    c1 = np.asarray(TF.scene_costs(controls, scene, TF.BicycleConfig(), TF.CostConfig())[0])
    np.testing.assert_allclose(vals[2], 0.5 * (c0.min() + c1.min()), rtol=1e-4)
    np.testing.assert_allclose(vals[0], 0.5 * (c0[0] + c1[0]), rtol=1e-4)
    assert set(diag["vae"]) == {"mean_log_z", "mean_reverse_kl", "mean_ess"}


def test_config_rejects_vae_variant_and_bad_temperature():
    with pytest.raises(ValueError, match="nothing to"):
        TF.FlowTrainConfig(variant="vae")
    with pytest.raises(ValueError, match="temperature"):
        TF.FlowTrainConfig(temperature=0.0)
    with pytest.raises(ValueError, match="min_cost_spread"):
        TF.FlowTrainConfig(min_cost_spread=0.0)
    with pytest.raises(ValueError, match="needs a sigma-VAE"):
        TF.flow_dim("flowplan", None, 20)


def test_boundary_penalty_hand_values():
    z = jnp.array([[0.0, 3.5, -4.0], [2.9, -2.9, 3.0]])
    np.testing.assert_allclose(TF.boundary_penalty(z, 3.0), [0.25 + 1.0, 0.0])


# ----------------------------------------------------------------------------- temperature


@pytest.mark.parametrize("mode", ["prior_iqr", "prior_std"])
def test_normalised_energy_is_invariant_to_shifting_and_scaling_a_scene_cost(mode):
    rng = np.random.default_rng(0)
    cost = jnp.asarray(rng.gamma(2.0, 5.0, size=(3, 12)), jnp.float32)
    prior = jnp.asarray(rng.gamma(2.0, 5.0, size=(3, 40)), jnp.float32)
    e = TF.normalised_energy(cost, prior, 0.5, mode)
    for a, b in ((1.0, 100.0), (7.0, -3.0), (0.05, 0.0)):  # spreads stay above the floor
        e2 = TF.normalised_energy(a * cost + b, a * prior + b, 0.5, mode)
        np.testing.assert_allclose(e2, e, rtol=1e-4, atol=1e-4)
    # the centre and the scale: median 0, spread 1 / temperature over the prior itself
    ep = np.asarray(TF.normalised_energy(prior, prior, 1.0, mode))
    np.testing.assert_allclose(np.median(ep, -1), 0.0, atol=1e-5)
    spread = (np.percentile(ep, 75, -1) - np.percentile(ep, 25, -1) if mode == "prior_iqr"
              else ep.std(-1))
    np.testing.assert_allclose(spread, 1.0, rtol=1e-4)
    # fixed mode is cost / temperature; a constant prior hits the floor, stays finite
    np.testing.assert_allclose(TF.normalised_energy(cost, prior, 2.0, "fixed"), cost / 2.0)
    flat = TF.normalised_energy(cost, jnp.ones((3, 40)), 1.0, mode, min_spread=0.5)
    np.testing.assert_allclose(flat, (cost - 1.0) / 0.5, rtol=1e-5)
    # no gradient flows into the normaliser
    g = jax.grad(lambda p: jnp.sum(TF.normalised_energy(cost, p, 1.0, mode)))(prior)
    np.testing.assert_array_equal(g, 0.0)


def test_plateau_stopper_on_hand_sequences():
    pr = TF.plateau_reached
    seq = [10.0, 8.0, 7.0, 6.9, 6.85, 6.84]
    # patience 2, 1 %: after 5 values the best before the last two is 7.0 and the last two
    # reach 6.85 (2 %: go on); after 6, 6.9 -> 6.84 is 0.9 %: plateau.
    assert [pr(seq[:k], 2, 0.01) for k in range(1, 7)] == [False, False, False, False,
                                                           False, True]
    assert not pr(seq, 0, 0.01)  # patience 0: never
    assert not pr([5.0, 4.0], 2, 0.5)  # too short
    assert pr([5.0, 5.0, 5.1], 2, 0.0)  # no improvement at all
    assert not pr([-5.0, -6.0, -7.0], 1, 0.1)  # negative values: relative to |best|
    assert pr([-5.0, -6.0, -6.1], 1, 0.1)
    assert pr([1.0, float("nan"), float("inf")], 2, 0.01)
    assert not pr([float("nan"), 3.0], 1, 0.01)


def test_train_flow_stops_on_a_plateau_and_logs_reverse_kl_and_ess(tmp_path):
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset

    ds = load_dataset(None, DatasetConfig(synthetic_sizes=(16, 4, 4)))
    arr = scene_arrays(ds.train)
    vae = V.init_vae(V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16),
                     V.compute_normalizer(arr["x"], arr["c"]), key=jax.random.PRNGKey(0))
    cfg = TF.FlowTrainConfig(variant="flowplan", epochs=6, batch_size=8, eval_scenes=4,
                             reference_samples=8, temperature_samples=4, plateau_patience=1,
                             plateau_min_rel=100.0, **SMALL)
    _, hist = TF.train_flow(ds, cfg, tmp_path / "run", vae=vae, resume=False)
    assert hist["epoch"] == [1, 2]  # a 100x improvement is never reached: stop after 1 + 1
    for k in ("val_objective", "val_reverse_kl", "val_ess", "val_reverse_kl_ref", "val_mass"):
        assert len(hist[k]) == 2 and np.all(np.isfinite(hist[k])), k
    assert 0 < hist["val_ess"][-1] <= 1.0 + 1e-5
    stop = json.loads((tmp_path / "run" / "stopping.json").read_text())
    assert stop["stopped_on_plateau"] and stop["epochs_run"] == 2


def test_naf_energy_is_normalised_by_the_vae_prior_costs_of_the_scene(synth):
    """NAF's reverse-KL target uses the sigma-VAE prior's cost spread (as FlowPlan's does),
    not the spread of its own N(0, I) over squashed controls."""
    from flowplan_jax.costs import batched_planner_cost
    from flowplan_jax.dynamics import initial_state_from, rollout_bicycle

    scene, vae = synth
    cfg = TF.FlowTrainConfig(variant="naf", temperature_mode="prior_iqr", temperature=2.0,
                             temperature_samples=32, **SMALL)
    dim = TF.flow_dim("naf", vae, scene.expert_controls.shape[0])
    model = TF.build_model(TF.init_params(cfg, dim, scene, key=jax.random.PRNGKey(8)), cfg, dim)
    sp = TF._sampler_params("naf", model, vae)
    ops = TF.learned.latent_ops("naf", sp, scene, cfg.bicycle)
    cost = jnp.array([1.0, 5.0, 20.0])
    key = jax.random.PRNGKey(9)
    energy = TF._scene_energy(TF._energy_prior(ops, scene, cfg, vae), scene, cost, key, cfg)

    # Independent reference: decode the VAE prior draws, roll out, cost, IQR in numpy.
    z0 = jax.random.normal(key, (32, 3), jnp.float32)
    controls = V.decode(vae, z0, jnp.broadcast_to(V.vae_context(scene), (32, *V.vae_context(
        scene).shape)))
    state0 = jnp.broadcast_to(initial_state_from(scene.history), (32, 6))
    c0 = np.asarray(batched_planner_cost(rollout_bicycle(state0, controls, cfg.bicycle),
                                         scene, cfg.cost)[0], np.float64)
    spread = max(np.percentile(c0, 75) - np.percentile(c0, 25), cfg.min_cost_spread)
    ref = (np.asarray(cost) - np.median(c0)) / (2.0 * spread)
    np.testing.assert_allclose(energy, ref, rtol=1e-4, atol=1e-4)
    # Without a VAE the variant's own prior is the only one there is.
    own = TF._scene_energy(TF._energy_prior(ops, scene, cfg, None), scene, cost, key, cfg)
    assert not np.allclose(own, energy)


def test_cli_passes_architecture_flags_to_the_config(monkeypatch, tmp_path):
    """`--hidden / --num-layers / --num-components` reach FlowTrainConfig (and so the saved
    model's FlowConfig), not only the defaults."""
    seen = {}

    def fake_train(dataset, cfg, out, vae=None, resume=True):
        seen["cfg"] = cfg
        Path(out).mkdir(parents=True)
        return None, {"train_time_s": [0.0]}

    monkeypatch.setattr(TF, "train_flow", fake_train)
    rc = TF.main(["--synthetic", "8", "--variant", "naf", "--out", str(tmp_path / "run"),
                  "--hidden", "24", "--num-layers", "3", "--num-components", "5",
                  "--no-progress"])
    assert rc == 0
    cfg = seen["cfg"]
    assert (cfg.hidden, cfg.num_layers, cfg.num_components) == (24, 3, 5)
    assert cfg.flow_config(dim=4).num_components == 5


@pytest.mark.parametrize("flag, want", [(None, "paper"), ("paper", "paper"),
                                        ("driving", "driving")])
def test_cli_cost_flag_reaches_the_config(monkeypatch, tmp_path, flag, want):
    """`--cost {paper,driving}` selects the planner cost the flow is trained for
    (default the paper's, so the default config and its hash are unchanged)."""
    from flowplan_jax import costs
    from flowplan_jax import provenance as prov

    seen = {}

    def fake_train(dataset, cfg, out, vae=None, resume=True):
        seen["cfg"] = cfg
        Path(out, "model").mkdir(parents=True)
        Path(out, "model", "flow_config.json").write_text("{}")
        return None, {"train_time_s": [0.0]}

    monkeypatch.setattr(TF, "train_flow", fake_train)
    argv = ["--synthetic", "8", "--out", str(tmp_path / "run"), "--no-progress"]
    rc = TF.main(argv + ([] if flag is None else ["--cost", flag]))
    assert rc == 0
    cfg = seen["cfg"]
    assert cfg.cost == {"paper": costs.PAPER_COST, "driving": costs.DRIVING_COST}[want]
    default = TF.FlowTrainConfig(variant="flowplan", progress=False)
    same_hash = prov.config_hash(cfg) == prov.config_hash(default)
    assert same_hash == (want == "paper")
    # The CLI records the config it trained with (no VAE given: no upstream hash).
    rec = prov.read(tmp_path / "run" / "model")
    assert rec["config_hash"] == prov.config_hash(cfg) and rec["upstream_hash"] is None


def test_cli_eval_costs_the_table_with_the_cost_flag(monkeypatch, capsys):
    """`--eval --cost driving` ranks the samplers by the driving cost (default: paper)."""
    from flowplan_jax import costs

    seen = []

    def fake_eval(samplers, scenes, key, temperature=1.0, cost=costs.PAPER_COST, **kw):
        seen.append(cost)
        return {"frenet": [0.0] * len(TF.BEST_OF_NS)}, {}

    monkeypatch.setattr(TF, "evaluate_best_of_n", fake_eval)
    for flag in ([], ["--cost", "driving"]):
        assert TF.main(["--synthetic", "8", "--eval", "--eval-scenes", "2", *flag]) == 0
    assert seen == [costs.PAPER_COST, costs.DRIVING_COST]
    assert '"cost": "driving"' in capsys.readouterr().out
