"""experiments.flow_sweep: FlowPlan settings compared on the validation split."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments import flow_sweep as FS
from experiments.evaluate import load_split
from experiments.evaluation import select_scenes, split_meta
from experiments.profiles import PROFILES
from flowplan_jax.checkpoints import init_planner_params
from flowplan_jax.models import flow as F
from flowplan_jax.models import vae as V

FLOW = {"hidden": 8, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
        "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny random sigma-VAE and two random flows (two keys), saved as run folders; the
    second flow's train_config.json says temperature 0.25."""
    root = tmp_path_factory.mktemp("sweep")
    out = {}
    for i, name in enumerate(("a", "b")):
        params = init_planner_params(
            key=jax.random.key(i), latent_dim=3, flow_config=FLOW,
            vae_config=V.VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16))
        if i == 0:
            V.save_vae(params.vae, root / "vae")
        F.save_flow_model(params.flowplan, root / name / "model")
        if name == "b":
            (root / name / "train_config.json").write_text(
                json.dumps({"temperature": 0.25, "temperature_mode": "prior_iqr"}))
        out[name] = root / name
    out["vae"] = root / "vae"
    return out


def test_sweep_compares_each_flow_with_the_references_on_val(runs, tmp_path, capsys):
    out = tmp_path / "sweep.json"
    code = FS.main(["--vae", str(runs["vae"]), "--flows", f"a={runs['a']},b={runs['b']}",
                    "--profile", "quick", "--scenes", "6", "--seeds", "1", "--ns", "1,4,16",
                    "--references", "frenet_random=32,vae=8,vae_offset=8",
                    "--prior-accel-offset", "3", "--density-scenes", "3",
                    "--spread-samples", "4", "--oracle-samples", "8",
                    "--oracle-accel-offsets", "0,1", "--json", str(out)])
    assert code == 0
    rep = json.loads(out.read_text())
    assert rep["protocol"]["split"] == "val" and rep["protocol"]["num_scenes"] == 6
    assert set(rep["references"]) == {"frenet_random", "vae", "vae_offset"}
    # the offset ablation (the sigma-VAE prior with a 3 m/s^2 offset coordinate) plans
    # differently from the plain prior; its mean is the mean of its per-scene costs
    assert rep["protocol"]["prior_accel_offset"] == 3.0
    plain = np.asarray(rep["references"]["vae"]["cost"])
    offset = np.asarray(rep["references"]["vae_offset"]["cost"])
    assert not np.allclose(plain, offset)
    per = np.asarray(rep["per_scene_reference_cost"]["vae_offset"]).mean(0)[:, -1]
    assert offset[0] == pytest.approx(per.mean(), abs=1e-6)
    assert rep["references"]["frenet_random"]["requested_n"] == [32]
    assert set(rep["flows"]) == {"a", "b"}
    assert rep["flows"]["a"]["temperature"] == 1.0  # no train_config.json: the default
    assert rep["flows"]["b"]["temperature"] == 0.25
    a = rep["flows"]["a"]
    # best-of-n never rises with n (the first n of one sample set)
    assert np.all(np.diff(a["best_of_n"]["cost"]) <= 1e-6)
    for ref in ("frenet_random@32", "vae@8", "vae_offset@8"):
        se = a["sample_efficiency"][ref]
        sampler = ref.split("@")[0]
        # paired mean difference = difference of the two means over the same scenes
        want = np.asarray(a["best_of_n"]["cost"]) - rep["references"][sampler]["cost"][0]
        np.testing.assert_allclose(se["paired_diff"], want, rtol=1e-6, atol=1e-6)
        for (lo, hi), below in zip(se["paired_ci95"], se["paired_below"], strict=True):
            assert lo <= hi and below == (hi < 0)
    assert -1.0 <= a["density_cost"]["spearman"] <= 1.0
    spreads = [s for s in a["spread"]["lateral_spread"] if s is not None]
    assert spreads and all(s >= 0 for s in spreads)
    assert "@16 - frenet_random@32" in capsys.readouterr().out
    locs = [sc["location"] for sc in rep["scenes"]]
    assert set(a["by_location"]) == set(locs)
    for loc, g in a["by_location"].items():
        assert g["num_scenes"] == locs.count(loc)
        assert len(g["sample_efficiency"]["frenet_random@32"]["paired_diff"]) == 3
    assert rep["protocol"]["vae_decode"] == {}
    spread = rep["prior_cost_spread"]
    assert sum(spread["all"]["count"]) == 6
    assert sum(sum(g["count"]) for g in spread["by_location"].values()) == 6
    got = [v for v in spread["all"]["p50"] if v is not None]
    assert got and all(v >= 0 for v in got)
    assert 0.0 <= a["prior_spread_below_floor"] <= 1.0
    oracle = rep["latent_oracle"]
    assert oracle["accel_offsets"] == [0.0, 1.0] and len(oracle["per_scene_cost"]) == 2
    o = np.asarray(oracle["per_scene_cost"][0])
    fr = np.asarray(rep["per_scene_reference_cost"]["frenet_random"]).mean(0)[:, -1]
    d = oracle["minus_reference"][0]["frenet_random"]
    assert d["all"]["diff"] == pytest.approx(np.mean(o - fr), abs=1e-9)
    assert sum(d[loc]["num_scenes"] for loc in set(locs)) == 6
    fp16 = np.asarray(a["per_scene_cost"]).mean(0)[:, 2]
    assert a["minus_oracle"]["all"]["diff"] == pytest.approx(np.mean(fp16 - o), abs=1e-9)
    # the scenes are the protocol's sample of the VAL split: their current speeds fill the
    # speed bins that have a spread, and only those
    dataset, val = load_split(None, PROFILES["quick"], "val")
    _, _, idx = select_scenes(val, split_meta(dataset, "val"), 6, PROFILES["quick"].seed)
    bins = FS.coverage.speed_bin_index(np.asarray(val.history.speed)[idx, -1])
    for b, got in enumerate(a["spread"]["lateral_spread"]):
        assert (got is None) == (not np.any(bins == b))


def test_vae_decode_override_reaches_every_sampler_and_split_test(runs, tmp_path):
    """Freezing the steering at every speed (0-100 m/s) changes the sigma-VAE reference and
    the flow's decoded plans, and the protocol records it. Both runs re-measure on the test
    split (`--split test`) with a `--scenes` above its size: every test scene, whose speeds
    fill the spread's speed bins."""
    reps = {}
    for name, extra in (("plain", []),
                        ("frozen", ["--vae-decode", "steer_freeze_speeds=99,100"])):
        out = tmp_path / f"{name}.json"
        assert FS.main(["--vae", str(runs["vae"]), "--flows", f"a={runs['a']}",
                        "--profile", "quick", "--scenes", "1000", "--seeds", "1",
                        "--ns", "1,16", "--references", "vae=8", "--density-scenes", "2",
                        "--spread-samples", "4", "--split", "test", "--json", str(out),
                        *extra]) == 0
        reps[name] = json.loads(out.read_text())
    assert reps["frozen"]["protocol"]["vae_decode"] == {"steer_freeze_speeds": [99.0, 100.0]}
    for get in (lambda r: r["references"]["vae"]["cost"],
                lambda r: r["flows"]["a"]["best_of_n"]["cost"]):
        assert not np.allclose(get(reps["plain"]), get(reps["frozen"]))
    _, test = load_split(None, PROFILES["quick"], "test")
    speeds = np.asarray(test.history.speed)[:, -1]
    assert reps["plain"]["protocol"]["split"] == "test"
    assert reps["plain"]["protocol"]["num_scenes"] == len(speeds) == PROFILES[
        "quick"].synthetic_sizes[2]
    bins = FS.coverage.speed_bin_index(speeds)
    for b, got in enumerate(reps["plain"]["flows"]["a"]["spread"]["lateral_spread"]):
        assert (got is None) == (not np.any(bins == b))


def test_parse_vae_decode():
    assert FS.parse_vae_decode(["steer_freeze_speeds=1,3", "steer_hold_speeds=none"]) == {
        "steer_freeze_speeds": (1.0, 3.0), "steer_hold_speeds": None}
    for bad, needle in ((["latent_dim=3"], "FIELD"), (["steer_freeze_speeds=3,1"],
                        "steer_freeze_speeds"), (["steer_hold_speeds=1"], "LO,HI")):
        with pytest.raises(ValueError, match=needle):
            FS.parse_vae_decode(bad)


@pytest.mark.parametrize("argv, needle", [
    (["--flows", "a"], "NAME=FLOW_RUN"),
    (["--flows", "a=/nonexistent/run"], "/nonexistent/run"),
    (["--flows", "a={a},a={a}"], "unique"),
    (["--flows", "a={a}", "--ns", "16,4"], "--ns"),
    (["--flows", "a={a}", "--ns", "1,4"], "16"),
    (["--flows", "a={a}", "--references", "frenet=1024"], "--references"),
    (["--flows", "a={a}", "--vae-decode", "steer_freeze_speeds=3,1"], "steer_freeze_speeds"),
    (["--flows", "a={a}", "--oracle-accel-offsets", "0,-1"], "--oracle-accel-offsets"),
    (["--flows", "a={a}", "--oracle-samples", "-1"], "--oracle-samples"),
    (["--flows", "a={a}", "--references", "vae_offset=8"], "--prior-accel-offset"),
    (["--flows", "a={a}", "--prior-accel-offset", "1"], "--prior-accel-offset"),
    (["--flows", "a={a}", "--prior-accel-offset", "-1"], "--prior-accel-offset"),
])
def test_bad_arguments_are_one_line_errors(runs, argv, needle, capsys):
    argv = [a.format(a=runs["a"]) for a in argv]
    assert FS.main(["--vae", str(runs["vae"]), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
