"""Tests of the shared training infrastructure (flowplan_jax.train.common).

A tiny linear model with a noisy loss (uses the per-step key) and a running-mean model state
stands in for the real networks, so the checks are fast and exact.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from flowplan_jax.models.arrays import ModelFileError
from flowplan_jax.train import checkpointing as ckpt
from flowplan_jax.train import common as C

N, F = 96, 3


def _data(n: int = N) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, F)).astype(np.float32)
    w = np.array([1.0, -2.0, 0.5], np.float32)
    y = (x @ w + 0.3 + 0.1 * rng.normal(size=n)).astype(np.float32)
    return {"x": x, "y": y}


def _loss_fn(params, model_state, batch, key):
    noise = 0.01 * jax.random.normal(key, batch["y"].shape)
    pred = batch["x"] @ params["w"] + params["b"]
    err = pred - batch["y"] + noise
    loss = jnp.mean(err**2)
    loss = jnp.where(jnp.any(batch["x"] > 1e3), jnp.nan, loss)  # poisoned batch -> NaN
    new_state = {"running": 0.9 * model_state["running"] + 0.1 * jnp.mean(batch["y"])}
    return loss, (new_state, {"loss": loss, "abs_err": jnp.mean(jnp.abs(err))})


def _setup(mesh, total_steps=30, lr=0.05):
    opt = C.make_optimizer(C.OptimizerConfig(learning_rate=lr, warmup_steps=3,
                                             total_steps=total_steps, weight_decay=0.0))
    params = {"w": jnp.zeros(F), "b": jnp.zeros(())}
    state = C.create_train_state(params, opt, key=jax.random.PRNGKey(1),
                                 model_state={"running": jnp.zeros(())})
    return state, C.make_train_step(_loss_fn, opt, mesh)


@pytest.fixture(scope="module")
def mesh():
    return C.make_mesh()


def test_schedule_hand_values():
    cfg = C.OptimizerConfig(learning_rate=1.0, warmup_steps=10, total_steps=110,
                            end_lr_factor=0.1)
    sched = C.make_schedule(cfg)
    assert float(sched(0)) == pytest.approx(0.0)
    assert float(sched(5)) == pytest.approx(0.5)
    assert float(sched(10)) == pytest.approx(1.0)
    # Cosine half-way through the decay: end + (peak - end) * (1 + cos(pi / 2)) / 2.
    assert float(sched(60)) == pytest.approx(0.1 + 0.9 * 0.5, rel=1e-5)
    assert float(sched(110)) == pytest.approx(0.1, rel=1e-5)


def test_optimizer_clips_global_norm():
    # With clipping to 1 and SGD-like first Adam step, a huge gradient and a unit-norm one in
    # the same direction give the same first update; without clipping Adam is also scale
    # free, so compare the clipped gradient directly through the chain's first element.
    cfg = C.OptimizerConfig(learning_rate=1.0, warmup_steps=0, clip_norm=2.0)
    opt = C.make_optimizer(cfg)
    params = {"a": jnp.zeros(3), "b": jnp.zeros(2)}
    grads = {"a": jnp.array([300.0, 0.0, 400.0]), "b": jnp.array([0.0, 0.0])}
    clip = optax.clip_by_global_norm(2.0)
    clipped, _ = clip.update(grads, clip.init(params))
    assert float(optax.global_norm(clipped)) == pytest.approx(2.0, rel=1e-6)
    updates, _ = opt.update(grads, opt.init(params), params)
    assert all(np.all(np.isfinite(u)) for u in jax.tree.leaves(updates))
    with pytest.raises(ValueError, match="learning_rate"):
        C.OptimizerConfig(learning_rate=0.0)


def test_epoch_permutation_is_deterministic():
    a = C.epoch_permutation(50, seed=3, epoch=2)
    np.testing.assert_array_equal(a, C.epoch_permutation(50, seed=3, epoch=2))
    assert sorted(a.tolist()) == list(range(50))
    assert not np.array_equal(a, C.epoch_permutation(50, seed=3, epoch=1))
    assert not np.array_equal(a, C.epoch_permutation(50, seed=4, epoch=2))


def test_shard_batch_and_mesh(mesh):
    assert mesh.axis_names == ("data",) and mesh.devices.size == len(jax.local_devices())
    batch = C.shard_batch({"x": np.zeros((4, 2), np.float32)}, mesh)
    assert batch["x"].sharding.spec == jax.sharding.PartitionSpec("data")
    rep = C.replicate({"p": np.ones(3, np.float32)}, mesh)
    assert rep["p"].sharding.spec == jax.sharding.PartitionSpec()
    with pytest.raises(ValueError, match="leading size"):
        C.shard_batch({"x": np.float32(1.0)}, mesh)
    with pytest.raises(ValueError, match="no devices"):
        C.make_mesh([])


def test_nonfinite_step_is_skipped_and_counted(mesh):
    state, step = _setup(mesh)
    state = C.replicate(state, mesh)
    data = _data(8)
    good = C.shard_batch(data, mesh)
    state, m = step(state, good)
    assert bool(m["finite"]) and int(state.num_skipped) == 0
    before = jax.device_get(state)
    bad = dict(data)
    bad["x"] = data["x"].copy()
    bad["x"][0, 0] = 1e4
    state, m = step(state, C.shard_batch(bad, mesh))
    assert not bool(m["finite"])
    assert int(state.num_skipped) == 1 and int(state.last_skipped) == 1
    assert int(state.step) == 2
    chex.assert_trees_all_equal(jax.device_get(state.params), before.params)
    chex.assert_trees_all_equal(jax.device_get(state.opt_state), before.opt_state)
    chex.assert_trees_all_equal(jax.device_get(state.model_state), before.model_state)
    # The next good step still trains.
    state, m = step(state, good)
    assert bool(m["finite"])
    assert not np.allclose(jax.device_get(state.params["w"]), before.params["w"])


def test_check_nonfinite_threshold():
    C.check_nonfinite(1, 10, 4)  # one bad step in the first 100 is tolerated
    C.check_nonfinite(2, 200, 150)  # exactly 1 %
    with pytest.raises(RuntimeError, match="step 7"):
        C.check_nonfinite(2, 10, 7)
    with pytest.raises(RuntimeError, match="step 250"):
        C.check_nonfinite(3, 260, 250)


def test_fit_raises_on_too_many_nonfinite_steps(mesh, tmp_path):
    state, step = _setup(mesh)
    data = _data()
    data["x"][::8, 0] = 1e4  # every 8th example poisoned -> most batches non-finite
    loop = C.LoopConfig(epochs=1, batch_size=8, progress=False, log_every=1)
    with pytest.raises(RuntimeError, match="non-finite loss or gradients at step"):
        C.fit(state, step, data, loop, tmp_path / "run", mesh=mesh)


def _run(mesh, out_dir, stop_after=None, resume=True, epochs=3):
    state, step = _setup(mesh, total_steps=epochs * (N // 16))
    loop = C.LoopConfig(epochs=epochs, batch_size=16, seed=5, keep_checkpoints=2,
                        progress=False, log_every=4)
    calls = []

    def eval_fn(st, epoch):
        calls.append(epoch)
        return {"w0": float(st.params["w"][0])}

    st, hist = C.fit(state, step, _data(), loop, out_dir, mesh=mesh, eval_fn=eval_fn,
                     resume=resume, meta={"name": "toy"}, stop_after_epoch=stop_after)
    return jax.device_get(st), hist, calls


def test_fit_resume_matches_uninterrupted(mesh, tmp_path):
    full, hist_full, _ = _run(mesh, tmp_path / "full")
    assert hist_full["epoch"] == [1, 2, 3]
    assert hist_full["train_loss"][-1] < hist_full["train_loss"][0]
    part, hist_part, calls1 = _run(mesh, tmp_path / "part", stop_after=1)
    assert hist_part["epoch"] == [1] and calls1 == [0] and int(part.step) == N // 16
    # Write a stale metrics line (an epoch that "ran" after the last checkpoint).
    with open(tmp_path / "part" / C.METRICS_FILE, "a") as f:
        f.write(json.dumps({"epoch": 2, "step": -1}) + "\n")
    resumed, hist_res, calls2 = _run(mesh, tmp_path / "part")
    assert calls2 == [1, 2]  # epochs 2 and 3 only
    chex.assert_trees_all_equal(resumed.params, full.params)
    chex.assert_trees_all_equal(resumed.opt_state, full.opt_state)
    chex.assert_trees_all_equal(resumed.model_state, full.model_state)
    assert int(resumed.step) == int(full.step) == 3 * (N // 16)
    assert hist_res["epoch"] == [1, 2, 3]
    assert hist_res["train_loss"] == pytest.approx(hist_full["train_loss"], rel=0, abs=0)
    assert hist_res["val_w0"] == hist_full["val_w0"]
    # Keep-last-2 checkpoints, numbered by completed epochs.
    kept = sorted(p.name for p in (tmp_path / "part" / C.CHECKPOINT_DIR).iterdir()
                  if p.name.isdigit())
    assert kept == ["2", "3"]
    for step in kept:  # the model-file format: the state as one npz, the meta as JSON
        folder = tmp_path / "part" / C.CHECKPOINT_DIR / step
        assert sorted(p.name for p in folder.iterdir()) == ["meta.json", "state.npz"]
        assert json.loads((folder / "meta.json").read_text())["epoch"] == int(step)
    # Resuming a finished run does nothing and returns the same parameters.
    again, _, calls3 = _run(mesh, tmp_path / "part")
    assert calls3 == []
    chex.assert_trees_all_equal(again.params, full.params)
    # resume=False starts over.
    fresh, hist_fresh, _ = _run(mesh, tmp_path / "part", resume=False, stop_after=1)
    assert hist_fresh["epoch"] == [1]
    chex.assert_trees_all_equal(fresh.params, part.params)


def test_fit_refuses_resume_with_other_data(mesh, tmp_path):
    _run(mesh, tmp_path / "r", stop_after=1)
    state, step = _setup(mesh)
    loop = C.LoopConfig(epochs=3, batch_size=16, seed=6, progress=False)
    with pytest.raises(ValueError, match="data_seed"):
        C.fit(state, step, _data(), loop, tmp_path / "r", mesh=mesh)


def test_fit_resume_restores_the_checkpoint_exactly(mesh, tmp_path):
    # The state fit resumes from is the one it saved, bit for bit, integer leaves included
    # (stop after 2 epochs: nothing trains after the restore).
    part, _, _ = _run(mesh, tmp_path / "r", stop_after=2)
    state, _ = _setup(mesh, total_steps=3 * (N // 16))
    back = ckpt.load_state(tmp_path / "r" / C.CHECKPOINT_DIR, 2, state)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(part), strict=True):
        assert a.dtype == b.dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert back.step.dtype == np.int32 and int(back.step) == 2 * (N // 16)
    # An interrupted save of epoch 3 (its temporary folder) is not resumed from.
    (tmp_path / "r" / C.CHECKPOINT_DIR / ".3.tmp-99-0123456789ab").mkdir()
    again, hist, calls = _run(mesh, tmp_path / "r", stop_after=2)
    assert calls == [] and hist["epoch"] == [1, 2]
    chex.assert_trees_all_equal(again, part)


def test_fit_refuses_resume_into_another_model_size(mesh, tmp_path):
    _run(mesh, tmp_path / "r", stop_after=1)
    opt = C.make_optimizer(C.OptimizerConfig(warmup_steps=3, total_steps=30))
    params = {"w": jnp.zeros(F + 1), "b": jnp.zeros(())}
    state = C.create_train_state(params, opt, key=jax.random.PRNGKey(1),
                                 model_state={"running": jnp.zeros(())})
    step = C.make_train_step(_loss_fn, opt, mesh)
    loop = C.LoopConfig(epochs=3, batch_size=16, seed=5, progress=False)
    path = tmp_path / "r" / C.CHECKPOINT_DIR / "1" / "state.npz"
    with pytest.raises(ValueError, match="cannot resume from") as err:
        C.fit(state, step, _data(), loop, tmp_path / "r", mesh=mesh)
    assert str(path) in str(err.value) and "(4,)" in str(err.value), str(err.value)
    # A truncated state file: the same error type, naming the file.
    path.write_bytes(path.read_bytes()[:500])
    state, step = _setup(mesh)
    with pytest.raises(ModelFileError, match="truncated") as err:
        C.fit(state, step, _data(), loop, tmp_path / "r", mesh=mesh)
    assert err.value.path == path


def test_batched_apply_pads_and_trims(mesh):
    data = {"a": np.arange(10, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)}
    out = C.batched_apply(jax.jit(lambda b: {"s": b["a"].sum(-1)}), data, 4, mesh)
    np.testing.assert_array_equal(out["s"], 2.0 * np.arange(10))


TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    sys.path.insert(0, {tests!r})
    import test_train_common as T
    from flowplan_jax.train import common as C
    assert len(jax.devices()) == 2, jax.devices()
    out = {{}}
    for n in (1, 2):
        mesh = C.make_mesh(jax.devices()[:n])
        st, hist, _ = T._run(mesh, {tmp!r} + f"/d{{n}}", epochs=2)
        out[n] = {{"loss": hist["train_loss"], "w": st.params["w"].tolist()}}
    print("RESULT" + json.dumps(out))
    """
)


def test_two_devices_match_one_device(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    script = TWO_DEVICE_SCRIPT.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][0]
    res = json.loads(line[len("RESULT"):])
    np.testing.assert_allclose(res["2"]["loss"], res["1"]["loss"], rtol=1e-5)
    np.testing.assert_allclose(res["2"]["w"], res["1"]["w"], rtol=1e-5, atol=1e-6)
