"""`load_planner_params(path)` without an example scene (issue 15, item 2).

Tiny random models are saved into a run folder the way the trainers write them; loading
takes only the path (the observation sizes are stored with each flow model, templates come
from `jax.eval_shape`), reads only the named samplers' models, and gives back exactly the
saved weights: planning with them equals planning with the weights before saving.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from flowplan_jax import make_scene
from flowplan_jax.checkpoints import (
    ModelFileError,
    init_planner_params,
    load_planner_params,
    model_dir,
    save_model_dir,
)
from flowplan_jax.models.flow import save_flow_model
from flowplan_jax.models.inputs import ObservationSizes
from flowplan_jax.models.vae import save_vae
from flowplan_jax.planner import PlannerConfig, plan_jit

TINY = {"hidden": 16, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
        "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}


def save_run(params, run: Path) -> Path:
    """Write every model of `params` into `run` as the trainers do (atomic folders)."""
    save_model_dir(lambda d: save_vae(params.vae, d), model_dir(run, "vae"))
    for name in ("flowplan", "naf", "il"):
        model = getattr(params, name)
        save_model_dir(lambda d, m=model: save_flow_model(m, d), model_dir(run, name))
    return run


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    params = init_planner_params(key=jax.random.key(3), flow_config=TINY)
    return params, save_run(params, tmp_path_factory.mktemp("run"))


def _example_observation():
    t = np.arange(-20, 1) * 1.0
    hist = np.stack([t, np.zeros(21), np.zeros(21), np.full(21, 10.0)], -1)
    route = np.array([[-30.0, 0.0], [150.0, 0.0]])
    actors = np.array([[25.0, 0.2, 0.0, 6.0], [15.0, 3.5, 0.0, 9.0]])
    return make_scene(hist, route, actors, np.tile([4.5, 1.8], (2, 1)),
                      lanes=[route + [0.0, 3.5]])


def _assert_same(a, b) -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) and jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_load_with_only_a_path_reads_the_named_samplers(saved):
    params, run = saved
    cfg = json.loads((model_dir(run, "flowplan") / "flow_config.json").read_text())
    assert cfg["input_sizes"] == ObservationSizes().to_dict()
    loaded = load_planner_params(run)  # default: ("flowplan",) -> the VAE and FlowPlan
    assert loaded.naf is None and loaded.il is None
    _assert_same(loaded.vae, params.vae)
    _assert_same(loaded.flowplan, params.flowplan)
    assert loaded.flowplan.input_sizes == ObservationSizes()
    only = load_planner_params(run, samplers=("naf",))
    assert only.vae is None and only.flowplan is None and only.il is None
    _assert_same(only.naf, params.naf)
    every = load_planner_params(run, samplers="all")
    _assert_same(every, params)
    assert load_planner_params(run, samplers=("frenet_grid",)) == type(params)()


def test_plan_with_loaded_params_equals_before_saving(saved):
    params, run = saved
    obs = _example_observation()
    config = PlannerConfig(sampler="flowplan", num_samples=16)
    before = plan_jit(params, obs, jax.random.key(5), config)
    after = plan_jit(load_planner_params(run), obs, jax.random.key(5), config)
    _assert_same(after, before)
    assert np.isfinite(float(after.cost))


def test_missing_unknown_and_legacy(saved, tmp_path):
    params, run = saved
    with pytest.raises(ValueError, match="unknown samplers"):
        load_planner_params(run, samplers=("flowplanx",))
    with pytest.raises(ValueError, match="does not exist"):
        load_planner_params(tmp_path / "nowhere")
    part = tmp_path / "part"
    save_model_dir(lambda d: save_flow_model(params.naf, d), model_dir(part, "naf"))
    assert load_planner_params(part, "naf").naf is not None
    with pytest.raises(ModelFileError, match=r"vae/model/vae_config\.json"):
        load_planner_params(part)  # "flowplan" needs the VAE, which was never saved
    # Old call sites pass an example scene second: every model present is read.
    legacy = load_planner_params(run, _example_observation())
    _assert_same(legacy, params)


def test_folder_without_stored_sizes(tmp_path):
    """A flow folder written before the sizes were stored: the defaults are assumed, an
    example scene fixes other sizes, and a misfit says what to do."""
    sizes = ObservationSizes(num_centerline_points=32, max_actors=4)
    params = init_planner_params(key=jax.random.key(1), flow_config=TINY, sizes=sizes)
    run = save_run(params, tmp_path / "old")
    cfg_path = model_dir(run, "flowplan") / "flow_config.json"
    meta = json.loads(cfg_path.read_text())
    del meta["input_sizes"]
    cfg_path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="has no input_sizes"):
        load_planner_params(run)
    example = sizes.zeros()
    loaded = load_planner_params(run, example_scene=example)
    _assert_same(loaded.flowplan.flow_params, params.flowplan.flow_params)
    _assert_same(loaded.flowplan.encoder_params, params.flowplan.encoder_params)


def test_truncated_model_file_is_a_model_file_error(saved, tmp_path):
    params, _ = saved
    run = save_run(params, tmp_path / "bad")
    arrays = model_dir(run, "flowplan") / "flow_arrays.npz"
    arrays.write_bytes(arrays.read_bytes()[:100])
    with pytest.raises(ModelFileError, match=r"flowplan/model/flow_arrays\.npz"):
        load_planner_params(run)


def test_inference_does_not_import_the_trainer():
    code = (
        "import sys\n"
        "import flowplan_jax, flowplan_jax.checkpoints, flowplan_jax.planner\n"
        "import flowplan_jax.samplers.learned, flowplan_jax.samplers.frenet\n"
        "bad = sorted(m for m in sys.modules if m.startswith('flowplan_jax.train'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])
