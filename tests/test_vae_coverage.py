"""experiments.vae_coverage: a VAE folder's prior coverage on a split, from the command line."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments import vae_coverage as VC
from experiments.evaluate import load_split
from experiments.evaluation import select_scenes, split_meta
from experiments.profiles import PROFILES
from flowplan_jax.models import vae as V
from flowplan_jax.train.vae import scene_arrays


@pytest.fixture(scope="module")
def vae_dir(tmp_path_factory):
    _, train = load_split(None, PROFILES["quick"], "train")
    arr = scene_arrays(train)
    model = V.init_vae(V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16),
                       V.compute_normalizer(arr["x"], arr["c"]), key=jax.random.PRNGKey(0))
    out = tmp_path_factory.mktemp("vae")
    V.save_vae(model, out)
    return out


def test_cli_reports_the_val_split_per_speed_bin(vae_dir, tmp_path, capsys):
    out = tmp_path / "cov.json"
    assert VC.main(["--vae", str(vae_dir), "--profile", "quick", "--scenes", "24",
                    "--samples", "8", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["split"] == "val" and "target met" in capsys.readouterr().out
    # The experts' p90 |y_T| per bin, recomputed with numpy on the same 24 val scenes.
    dataset, val = load_split(None, PROFILES["quick"], "val")
    _, _, idx = select_scenes(val, split_meta(dataset, "val"), 24, PROFILES["quick"].seed)
    speed = np.asarray(val.history.speed)[idx, -1]
    y_t = np.abs(np.asarray(val.expert.y)[idx, -1])
    for (lo, hi), got, n in zip(rep["speed_bins"], rep["expert"]["abs_y_T_p90"],
                                rep["expert"]["count"], strict=True):
        hi = np.inf if hi is None else hi
        sel = (speed >= lo) & (speed < hi)
        assert n == int(sel.sum())
        if n:
            assert got == pytest.approx(float(np.percentile(y_t[sel], 90)), rel=1e-5)
    ratio = rep["vae"]["ratio_abs_y_T_p90"]
    assert len(ratio) == 4 and isinstance(rep["vae"]["met"], bool)
    assert any(r is not None and np.isfinite(r) for r in ratio)


def test_missing_model_folder_is_a_clear_error(tmp_path, capsys):
    code = VC.main(["--vae", str(tmp_path / "nope"), "--profile", "quick"])
    assert code != 0
    assert "nope" in capsys.readouterr().err
