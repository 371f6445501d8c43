"""experiments.sample_figure: samples of each sampler on lane-change snippets."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments import sample_figure as SF
from flowplan_jax.checkpoints import init_planner_params
from flowplan_jax.models import flow as F
from flowplan_jax.models import vae as V

FLOW = {"hidden": 8, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
        "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}


def test_pick_lane_change_alternates_locations_and_keeps_only_lane_changes():
    meta = [{"location": "A", "lane_change": i in (0, 2, 4)} for i in range(6)]
    meta += [{"location": "B", "lane_change": i in (7, 9)} for i in range(6, 10)]
    got = SF.pick_lane_change(meta, 4, seed=0)
    assert len(got) == 4 and len(set(got)) == 4
    assert all(meta[i]["lane_change"] for i in got)
    assert [meta[i]["location"] for i in got] == ["A", "B", "A", "B"]
    assert sorted(SF.pick_lane_change(meta, 99, seed=1)) == [0, 2, 4, 7, 9]
    with pytest.raises(ValueError, match="no lane-change"):
        SF.pick_lane_change([{"location": "A", "lane_change": False}], 2, seed=0)


def test_panel_stats_hand_values():
    xy = np.zeros((3, 2, 2))
    xy[:, -1] = [[10.0, 0.0], [10.0, 3.0], [10.0, -3.0]]
    st = SF.panel_stats(xy, np.array([5.0, np.inf, 2.0]))
    assert st["best_cost"] == 2.0
    assert st["lateral_spread"] == pytest.approx(np.std([0.0, 3.0, -3.0]))
    assert st["endpoint_spread"] == pytest.approx((3 + 3 + 6) * 2 / 6)


def test_figure_on_synthetic_lane_changes(tmp_path, capsys):
    run = tmp_path / "models"
    params = init_planner_params(
        key=jax.random.key(0), latent_dim=3, flow_config=FLOW | {"accel_offset": 1.0},
        vae_config=V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16))
    V.save_vae(params.vae, run / "vae" / "model")
    F.save_flow_model(params.flowplan, run / "flowplan" / "model")
    out = tmp_path / "fig" / "samples.png"
    assert SF.main(["--checkpoint", str(run), "--profile", "quick", "--scenes", "2",
                    "--samples", "4", "--out", str(out)]) == 0
    assert out.is_file() and out.stat().st_size > 10_000
    res = json.loads(out.with_suffix(".json").read_text())
    assert res["samplers"] == ["flowplan", "vae", "vae_offset", "frenet_random"]
    assert len(res["scenes"]) == 2
    for row in res["scenes"]:
        for s in res["samplers"]:
            assert np.isfinite(row[s]["best_cost"]) and row[s]["lateral_spread"] >= 0
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["--checkpoint", "/nonexistent"], "--checkpoint"),
    (["--checkpoint", ".", "--samples", "1"], "--samples"),
    (["--checkpoint", ".", "--scenes", "0"], "--scenes"),
])
def test_bad_arguments_are_one_line_errors(argv, needle, capsys):
    assert SF.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_plot_scenes_draws_synthetic_snippets(tmp_path):
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset
    from flowplan_jax.data.plot import plot_scenes, scene_lane_bounds

    ds = load_dataset(None, DatasetConfig(synthetic_sizes=(4, 2, 2)))
    out = plot_scenes(ds.train, [0, 1], tmp_path / "scenes.png")
    assert out.is_file() and out.stat().st_size > 5_000
    assert scene_lane_bounds(ds.train.meta[0], None) is None  # synthetic: no lanelet file
