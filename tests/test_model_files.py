"""Model files: atomic writes, and a clear `ModelFileError` for a missing, truncated or
mismatched file (naming the file and the retrain command)."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from flowplan_jax import checkpoints
from flowplan_jax.models import vae as V
from flowplan_jax.models.arrays import ModelFileError, load_tree, save_tree
from flowplan_jax.train import checkpointing as ckpt
from flowplan_jax.train import common


def _tree():
    return {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": {"c": np.ones(4, np.float32)}}


def test_save_tree_is_atomic_and_round_trips(tmp_path, monkeypatch):
    path = tmp_path / "m" / "arrays.npz"
    path.parent.mkdir()
    save_tree(_tree(), path)
    assert [p.name for p in path.parent.iterdir()] == ["arrays.npz"]  # no temp left
    back = load_tree(path, _tree(), "test")
    np.testing.assert_array_equal(back["a"], _tree()["a"])
    before = path.read_bytes()

    class Boom(Exception):
        pass

    def boom(*args, **kwargs):
        raise Boom

    # An interrupted save (the write itself fails) leaves the previous file intact.
    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(Boom):
        save_tree({"a": np.zeros((2, 3), np.float32), "b": {"c": np.zeros(4)}}, path)
    assert path.read_bytes() == before


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage", "shape", "key", "nan"])
def test_bad_model_file_is_a_model_file_error(tmp_path, damage):
    path = tmp_path / "arrays.npz"
    save_tree(_tree(), path)
    template = _tree()
    if damage == "missing":
        path.unlink()
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: os.path.getsize(path) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    elif damage == "shape":
        template["a"] = np.zeros((3, 3), np.float32)
    elif damage == "key":
        template["d"] = np.zeros(1, np.float32)
    else:
        save_tree({"a": np.full((2, 3), np.nan, np.float32), "b": {"c": np.ones(4)}}, path)
    with pytest.raises(ModelFileError) as err:
        load_tree(path, template, "load_test")
    text = str(err.value)
    assert str(path) in text and "load_test" in text and "experiments.run" in text


def _vae_run(tmp_path):
    norm = V.compute_normalizer(np.zeros((1, 1, 2)), np.zeros((1, 1, 3)))
    model = V.init_vae(V.VAEConfig(latent_dim=2), norm, key=jax.random.key(0))
    run = tmp_path / "run"
    checkpoints.save_model_dir(lambda d: V.save_vae(model, d),
                               checkpoints.model_dir(run, "vae"))
    return run, checkpoints.model_dir(run, "vae")


def test_truncated_vae_files_name_the_file(tmp_path):
    run, folder = _vae_run(tmp_path)
    assert sorted(p.name for p in folder.parent.iterdir()) == ["model"]  # atomic folder
    params = checkpoints.load_planner_params(run, None)
    assert params.vae is not None
    arrays = folder / "vae_arrays.npz"
    arrays.write_bytes(arrays.read_bytes()[:2000])
    with pytest.raises(ModelFileError, match="vae_arrays.npz.*retrain"):
        checkpoints.load_planner_params(run, None)
    _, folder = _vae_run(tmp_path)  # a rewrite replaces the whole folder
    config = folder / "vae_config.json"
    config.write_text(config.read_text()[:10])
    with pytest.raises(ModelFileError, match="vae_config.json"):
        checkpoints.load_planner_params(run, None)


# ------------------------------------------------------------------ epoch checkpoints
# The trainers' checkpoints use the same format (train.checkpointing): RUN/checkpoints/
# <step>/state.npz (the TrainState through save_tree) + meta.json.


def _state(key):
    opt = common.make_optimizer(common.OptimizerConfig(warmup_steps=2, total_steps=10))
    rng = np.random.default_rng(3)
    params = {"w": jax.numpy.asarray(rng.normal(size=(3, 2)).astype(np.float32)),
              "b": jax.numpy.asarray(np.float32(np.pi))}
    st = common.create_train_state(params, opt, key=key,
                                   model_state={"n": jax.numpy.asarray([7, -3], np.int32)})
    grads = jax.tree.map(lambda x: 0.1 * x + 1e-7, params)  # a non-trivial opt state
    updates, opt_state = opt.update(grads, st.opt_state, params)
    return st.replace(params=jax.tree.map(lambda p, u: p + u, params, updates),
                      opt_state=opt_state, step=jax.numpy.asarray(123456789, np.int32),
                      num_skipped=jax.numpy.asarray(2, np.int32),
                      last_skipped=jax.numpy.asarray(-1, np.int32))


def _leaves(tree):
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
        x.dtype, jax.dtypes.prng_key) else x) for x in jax.tree.leaves(tree)]


@pytest.mark.parametrize("typed_key", [False, True])
def test_checkpoint_round_trips_bit_exact(tmp_path, typed_key):
    key = jax.random.key(11) if typed_key else jax.random.PRNGKey(11)
    state = _state(key)
    folder = ckpt.save(tmp_path, 4, state, {"epoch": 4, "name": "t"}, keep=2)
    assert sorted(p.name for p in folder.iterdir()) == ["meta.json", "state.npz"]
    assert ckpt.read_meta(tmp_path, 4) == {"epoch": 4, "name": "t"}
    template = _state(jax.random.key(0) if typed_key else jax.random.PRNGKey(0))
    back = ckpt.load_state(tmp_path, 4, template)
    assert jax.tree.structure(back) == jax.tree.structure(state)
    if typed_key:
        assert jax.dtypes.issubdtype(back.key.dtype, jax.dtypes.prng_key)
        assert jax.random.key_impl(back.key) == jax.random.key_impl(key)
    dtypes = set()
    for a, b in zip(_leaves(back), _leaves(state), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()  # bit for bit, not just close
        dtypes.add(a.dtype.kind)
    assert dtypes == {"f", "i", "u"}  # params / mu / nu, counters, key data
    assert int(back.step) == 123456789  # no float32 detour (that would give 123456792)
    # The same draws after the round trip.
    np.testing.assert_array_equal(
        jax.random.normal(jax.random.fold_in(back.key, 5), (3,)),
        jax.random.normal(jax.random.fold_in(state.key, 5), (3,)))


def test_checkpoint_keeps_last_k_and_ignores_temporary_folders(tmp_path):
    state = _state(jax.random.PRNGKey(0))
    assert ckpt.steps(tmp_path / "none") == [] and ckpt.latest_step(tmp_path) is None
    # Left-overs of interrupted saves: ours (atomic_replace_dir's hidden sibling) and the
    # folder name of the orbax checkpoints of earlier versions; neither is a step.
    (tmp_path / ".3.tmp-1234-abcdef").mkdir()
    (tmp_path / ".3.tmp-1234-abcdef" / "state.npz").write_bytes(b"partial")
    (tmp_path / "3.orbax-checkpoint-tmp-1234567").mkdir()
    assert ckpt.latest_step(tmp_path) is None
    for step in range(1, 6):
        ckpt.save(tmp_path, step, state, {"epoch": step}, keep=2)
    assert ckpt.steps(tmp_path) == [4, 5] and ckpt.latest_step(tmp_path) == 5
    assert not (tmp_path / "1").exists() and not (tmp_path / "3").exists()
    with pytest.raises(ValueError, match="keep"):
        ckpt.save(tmp_path, 6, state, {"epoch": 6}, keep=0)


def test_interrupted_checkpoint_save_leaves_the_previous_step(tmp_path, monkeypatch):
    state = _state(jax.random.PRNGKey(0))
    ckpt.save(tmp_path, 1, state, {"epoch": 1}, keep=3)

    class Boom(Exception):
        pass

    def boom(*args, **kwargs):
        raise Boom

    monkeypatch.setattr(ckpt, "atomic_write_json", boom)  # dies after state.npz is written
    with pytest.raises(Boom):
        ckpt.save(tmp_path, 2, state, {"epoch": 2}, keep=3)
    assert ckpt.latest_step(tmp_path) == 1 and not (tmp_path / "2").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["1"]


@pytest.mark.parametrize("damage", ["truncated", "missing", "meta", "shape", "dtype", "orbax"])
def test_bad_checkpoint_names_the_file(tmp_path, damage):
    state = _state(jax.random.PRNGKey(0))
    folder = ckpt.save(tmp_path, 2, state, {"epoch": 2}, keep=1)
    template, bad = state, folder / "state.npz"
    if damage == "truncated":
        bad.write_bytes(bad.read_bytes()[:300])
    elif damage == "missing":
        bad.unlink()
    elif damage == "meta":
        bad = folder / "meta.json"
        bad.write_text('{"epo')
    elif damage == "shape":
        template = state.replace(params={"w": np.zeros((4, 2), np.float32),
                                         "b": state.params["b"]})
    elif damage == "dtype":
        template = state.replace(step=np.zeros((), np.float32))
    else:  # an orbax step folder of an earlier version
        for p in folder.iterdir():
            p.unlink()
        (folder / "state").mkdir()
        bad = folder
    with pytest.raises(ModelFileError) as err:
        ckpt.read_meta(tmp_path, 2)
        ckpt.load_state(tmp_path, 2, template)
    text = str(err.value)
    assert err.value.path == bad and str(bad) in text, text
    assert "cannot resume from this checkpoint" in text and "--no-resume" in text, text
    if damage == "shape":
        assert "['w']" in text and "(4, 2)" in text, text
