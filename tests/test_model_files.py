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


def test_orbax_leaves_no_partial_checkpoint_visible(tmp_path):
    # orbax writes each step to `<step>.orbax-checkpoint-tmp-*` and renames it when done; a
    # folder left by an interruption is not a checkpoint to resume from.
    (tmp_path / common.CHECKPOINT_DIR / "3.orbax-checkpoint-tmp-1234567").mkdir(parents=True)
    mngr = common._manager(tmp_path, 2)
    try:
        assert mngr.latest_step() is None
    finally:
        mngr.close()
