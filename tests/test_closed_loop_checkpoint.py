"""`experiments.closed_loop --flowplan-checkpoint DIR` (issue 13): a flow folder replaces the
FlowPlan flow of `--checkpoint`, whose sigma-VAE it must have been trained on."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from experiments import closed_loop as CL
from flowplan_jax import provenance as prov
from flowplan_jax.checkpoints import init_planner_params, model_dir, save_model_dir
from flowplan_jax.models.flow import save_flow_model
from flowplan_jax.models.vae import save_vae

TINY = {"hidden": 16, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
        "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}


def _leaves(model) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(model)]


def _same(a, b) -> bool:
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    a = init_planner_params(key=jax.random.key(1), flow_config=TINY)
    # Another flow of the same shapes (every weight shifted): what a second training gives.
    b = a.replace(flowplan=jax.tree_util.tree_map(
        lambda x: x + 0.5 if np.issubdtype(np.asarray(x).dtype, np.floating) else x,
        a.flowplan))
    run = root / "run"
    save_model_dir(lambda d: save_vae(a.vae, d), model_dir(run, "vae"))
    save_model_dir(lambda d: save_flow_model(a.flowplan, d), model_dir(run, "flowplan"))
    flow = root / "flow_other"  # a flow training run folder: flow_other/model
    save_model_dir(lambda d: save_flow_model(b.flowplan, d), flow / "model")
    return a, b, run, flow


def test_flowplan_checkpoint_replaces_only_the_flow(runs):
    a, b, run, flow = runs
    prov.write(flow / "model", "flowplan", "cfg", prov.model_hash(model_dir(run, "vae")))
    base = CL.load_params(run, None)
    swapped = CL.load_params(run, None, flow)
    assert _same(base.flowplan, a.flowplan) and not _same(base.flowplan, b.flowplan)
    assert _same(swapped.flowplan, b.flowplan)
    assert _same(swapped.vae, base.vae)  # the VAE stays --checkpoint's


def test_flowplan_checkpoint_checks_the_upstream_vae(runs, capsys):
    _, b, run, flow = runs
    prov.write(flow / "model", "flowplan", "cfg", "0123456789abcdef")
    with pytest.raises(ValueError, match="trained on the VAE"):
        CL.load_params(run, None, flow)
    (flow / "model" / prov.FILE).unlink()  # no record: loads, with a warning
    assert _same(CL.load_params(run, None, flow).flowplan, b.flowplan)
    assert "records no upstream VAE" in capsys.readouterr().err
    with pytest.raises(ValueError, match="needs --checkpoint"):
        CL.load_params(None, None, flow)
