"""Tests of the sigma-VAE trainer (flowplan_jax.train.vae) on a small real NGSIM subset."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import chex
import jax
import numpy as np
import pytest

from flowplan_jax.data.dataset import DatasetConfig, load_dataset
from flowplan_jax.dynamics import BicycleConfig, rollout_bicycle
from flowplan_jax.models.vae import VAEConfig, decode, encode, load_vae
from flowplan_jax.train import vae as TV
from flowplan_jax.train.common import CHECKPOINT_DIR, make_mesh

MAX_FILES = 4
TINY = {"conv_channels": (8, 8, 8), "hidden": 32, "batch_size": 64, "progress": False,
        "learning_rate": 3e-3, "warmup_epochs": 0.5}
# output_match_weight 0 in the training curves of the 2-device test: the batch-level MMD's
# reductions run in another order per device, which moved the val mse after one epoch by
# 2.7e-3 (relative) where the per-example loss moves it by 1.2e-3; that test checks the MMD
# on one sharded batch instead.
TINY_TWO_DEVICE = TINY | {"output_match_weight": 0.0}


@pytest.fixture(scope="module")
def dataset(data_dir):
    ds = load_dataset(data_dir, DatasetConfig(max_files=MAX_FILES), cache=True, progress=False)
    assert len(ds.train) >= 128 and len(ds.val) >= 8, (len(ds.train), len(ds.val))
    return ds


@pytest.fixture(scope="module")
def full_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("vae_full")
    cfg = TV.VAETrainConfig(epochs=3, seed=1, latent_dim=5, **TINY)
    model, hist = TV.train_vae(dataset, cfg, out, resume=False)
    return cfg, model, hist, out


def test_loss_decreases_on_real_subset(full_run):
    cfg, model, hist, out = full_run
    assert hist["epoch"] == [1, 2, 3]
    assert hist["train_loss"][-1] < hist["train_loss"][0]
    assert hist["val_mse"][-1] < hist["val_mse"][0]
    for k in ("val_pos_err_1s_median", "val_pos_err_2s_median", "val_pos_err_2s_p95",
              "val_kl", "val_sigma"):
        assert all(np.isfinite(v) and v >= 0 for v in hist[k]), k
    assert len(hist["val_kl_per_dim"][-1]) == cfg.latent_dim
    assert hist["val_pos_err_2s_p95"][-1] >= hist["val_pos_err_2s_median"][-1]
    assert all(n == 0 for n in hist["num_skipped"])
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["epoch"] for ln in lines] == [1, 2, 3]
    loaded = load_vae(out / "model")
    chex.assert_trees_all_equal(loaded.params, jax.device_get(model.params))


def test_resume_after_interrupt_matches_uninterrupted(full_run, dataset, tmp_path):
    cfg, model, hist, _ = full_run
    _, h1 = TV.train_vae(dataset, cfg, tmp_path, stop_after_epoch=1)
    assert h1["epoch"] == [1]
    assert (tmp_path / CHECKPOINT_DIR / "1" / "state.npz").is_file()
    resumed, h2 = TV.train_vae(dataset, cfg, tmp_path, resume=True)
    chex.assert_trees_all_equal(jax.device_get(resumed.params), jax.device_get(model.params))
    chex.assert_trees_all_equal(jax.device_get(resumed.batch_stats),
                                jax.device_get(model.batch_stats))
    assert h2["epoch"] == [1, 2, 3]
    assert h2["train_loss"] == hist["train_loss"]
    assert h2["val_pos_err_2s_median"] == hist["val_pos_err_2s_median"]


def test_evaluate_matches_per_example_loop(full_run, dataset):
    _, model, _, _ = full_run
    data = TV.scene_arrays(dataset.val)
    sub = {k: v[:9] for k, v in data.items()}
    res = TV.evaluate_vae(model, sub, mesh=make_mesh(), batch_size=4)
    bic = BicycleConfig()

    @jax.jit
    def one(x, c, s0):  # unbatched: (T, 2), (H, 3), (6,)
        mean, log_std = encode(model, x, c)
        traj = rollout_bicycle(s0, decode(model, mean, c), bic)
        ref = rollout_bicycle(s0, x, bic)
        return traj.x - ref.x, traj.y - ref.y, mean, log_std

    e1, e2, kl = [], [], []
    for i in range(9):
        dx, dy, mean, log_std = one(sub["x"][i], sub["c"][i], sub["state0"][i])
        d = np.hypot(np.asarray(dx, np.float64), np.asarray(dy, np.float64))
        e1.append(d[10])
        e2.append(d[20])
        m, s = np.asarray(mean, np.float64), np.asarray(log_std, np.float64)
        kl.append(np.sum(0.5 * (m**2 + np.exp(2 * s) - 1 - 2 * s)))
    assert res["pos_err_1s_median"] == pytest.approx(np.median(e1), rel=1e-4, abs=1e-5)
    assert res["pos_err_2s_median"] == pytest.approx(np.median(e2), rel=1e-4, abs=1e-5)
    assert res["pos_err_2s_p95"] == pytest.approx(np.percentile(e2, 95), rel=1e-4, abs=1e-5)
    assert res["kl"] == pytest.approx(np.mean(kl), rel=1e-4, abs=1e-5)


def test_vae_config_takes_every_shared_field():
    # vae_config passes the fields generically: each one this config shares with VAEConfig
    # arrives, whatever its value; the bicycle sets the bounds.
    shared = ({f.name for f in dataclasses.fields(VAEConfig)}
              & {f.name for f in dataclasses.fields(TV.VAETrainConfig)})
    assert {"latent_dim", "conv_channels", "decoder", "decoder_layers", "kl_weight",
            "steer_target", "position_weight", "latent_gate",
            "prior_match_weight", "output_match_weight", "route_features",
            "steer_hold_speeds", "steer_hold_steps", "steer_freeze_speeds"} <= shared
    assert len(shared) == 22
    bic = BicycleConfig(max_steer=0.5, wheelbase=3.0)
    cfg = TV.VAETrainConfig(latent_dim=7, conv_channels=[4, 6, 8], kernel_size=5, hidden=16,
                            smoothing_steps=0.0, init_log_std=-1.0, steer_target="angle",
                            min_steer_speed=0.5, per_channel_sigma=False, position_weight=0.2,
                            steer_output="lateral_accel", kl_weight=2.0, decoder="split",
                            decoder_layers=3, latent_gate=True, prior_match_weight=5.0,
                            prior_match_bandwidth=2.0, output_match_weight=9.0,
                            route_features=False, steer_hold_speeds=(1.0, 2.0),
                            steer_hold_steps=7, bicycle=bic)
    v = cfg.vae_config()
    for name in shared - {"conv_channels"}:
        assert getattr(v, name) == getattr(cfg, name), name
    assert v.conv_channels == (4, 6, 8) and (v.max_steer, v.wheelbase) == (0.5, 3.0)
    assert v.horizon == VAEConfig().horizon  # not a train-config field: VAEConfig's default
    # The CLI flags still reach the model.
    seen = {}

    def fake_train(dataset, config, out_dir, resume):
        seen["cfg"] = config
        raise SystemExit(0)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(TV, "train_vae", fake_train)
        mp.setattr(TV, "load_cli_dataset", lambda *a: None)
        with pytest.raises(SystemExit):
            TV.main(["--out", "unused", "--decoder", "split", "--decoder-layers", "4",
                     "--kl-weight", "3", "--latent-gate", "1",
                     "--prior-match-weight", "7", "--output-match-weight", "11",
                     "--route-features", "0", "--steer-hold-speeds", "2,6",
                     "--steer-hold-steps", "3"])
    v = seen["cfg"].vae_config()
    assert (v.decoder, v.decoder_layers, v.kl_weight, v.latent_gate, v.prior_match_weight,
            v.output_match_weight, v.route_features) == ("split", 4, 3.0, True, 7.0, 11.0, False)
    assert (v.steer_hold_speeds, v.steer_hold_steps) == ((2.0, 6.0), 3)
    # "none" turns the hold off; a bad pair is a one-line usage error
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(TV, "train_vae", fake_train)
        mp.setattr(TV, "load_cli_dataset", lambda *a: None)
        with pytest.raises(SystemExit):
            TV.main(["--out", "unused", "--steer-hold-speeds", "none"])
    assert seen["cfg"].vae_config().steer_hold_speeds is None
    with pytest.raises(SystemExit) as err:
        TV.main(["--out", "unused", "--steer-hold-speeds", "8,3"])
    assert err.value.code == 2
    assert TV.VAETrainConfig().vae_config().route_features  # the trained default reads it


def test_bad_dataset_raises(dataset):
    with pytest.raises(ValueError, match="expected a batched Scene"):
        TV.scene_arrays(np.zeros(3), "dataset.train")


TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset
    from flowplan_jax.train import vae as TV
    from flowplan_jax.train.common import make_mesh
    assert len(jax.devices()) == 2, jax.devices()
    ds = load_dataset({data!r}, DatasetConfig(max_files={mf}), cache=True, progress=False)
    ds.train, ds.val = ds.train.subset(slice(0, 512)), ds.val.subset(slice(0, 64))
    cfg = TV.VAETrainConfig(epochs=2, seed=1, latent_dim=5, **{tiny!r})
    out = {{}}
    for n in (1, 2):
        _, h = TV.train_vae(ds, cfg, {tmp!r} + f"/d{{n}}", resume=False,
                            mesh=make_mesh(jax.devices()[:n]))
        out[n] = {{"loss": h["train_loss"], "mse": h["val_mse"]}}
    # The batch-level trajectory MMD (output_match_weight) on a batch split over 2 devices
    # against the same batch on one: one loss and gradient, not a training curve.
    import dataclasses
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec as P
    from flowplan_jax.models import vae as V
    arr = TV.scene_arrays(ds.train)
    # steer_freeze_speeds off: it was measured without it, and with it (the steering of slow
    # snippets gets no gradient) the float reduction-order difference relative to the
    # largest gradient entry was 1.2e-4 instead of under 1e-4; the freeze is per-example
    # and has no cross-device part.
    vcfg = dataclasses.replace(cfg.vae_config(), output_match_weight=300.0,
                               steer_freeze_speeds=None)
    m = V.init_vae(vcfg, V.compute_normalizer(arr["x"], arr["c"]), key=jax.random.PRNGKey(0))
    b = {{k: jnp.asarray(arr[k][:64]) for k in ("x", "c", "state0")}}
    lg = jax.jit(jax.value_and_grad(lambda p, b: V.sigma_vae_loss(
        p, m.batch_stats, m.norm, b["x"], b["c"], vcfg, key=jax.random.PRNGKey(3),
        state0=b["state0"])[0]))
    l1, g1 = lg(m.params, b)
    mesh = make_mesh(jax.devices()[:2])
    l2, g2 = lg(m.params, jax.device_put(b, NamedSharding(mesh, P(mesh.axis_names[0]))))
    out["mmd_loss"] = [float(l1), float(l2)]
    diff = max(float(jnp.max(jnp.abs(a - c)))
               for a, c in zip(jax.tree.leaves(g2), jax.tree.leaves(g1)))
    out["mmd_grad_rel"] = diff / max(float(jnp.max(jnp.abs(c))) for c in jax.tree.leaves(g1))
    print("RESULT" + json.dumps(out))
    """
)


def test_two_devices_match_one_device(data_dir, dataset, tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    script = TWO_DEVICE_SCRIPT.format(data=str(data_dir), mf=MAX_FILES, tiny=TINY_TWO_DEVICE,
                                      tmp=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][0]
    res = json.loads(line[len("RESULT"):])
    # Same global batch, batch-norm statistics and sigma over all devices: same curve.
    np.testing.assert_allclose(res["2"]["loss"], res["1"]["loss"], rtol=2e-4)
    # (val mse: 2e-3; the default loss's rollout channels sum in another order per device,
    # measured 1.2e-3 after one epoch while the training losses agree to 2e-4)
    np.testing.assert_allclose(res["2"]["mse"], res["1"]["mse"], rtol=2e-3)
    assert res["mmd_loss"][1] == pytest.approx(res["mmd_loss"][0], rel=1e-5)
    assert res["mmd_grad_rel"] < 1e-4, res
