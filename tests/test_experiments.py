"""The quick profile end to end on a small slice of the real data, and the evaluate CLI."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from experiments import evaluate as evaluate_cli
from experiments.profiles import QUICK
from experiments.run import Stages, run

ROWS = ("Human", "Polynomial Frenet", "NAF", "sigma-VAE", "FlowPlan", "IL")


@pytest.fixture(scope="module")
def quick_run(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    results = run(data_dir, out, QUICK)
    return out, results


def _all_finite(x) -> bool:
    if isinstance(x, dict):
        return all(_all_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_all_finite(v) for v in x)
    if isinstance(x, float):
        return math.isfinite(x)
    return True


def test_report_files_exist_with_the_documented_layout(quick_run):
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    report = (out / "report.md").read_text()
    for row in ROWS:
        entry = results["table"][row]
        assert set(entry) >= {"jerk", "lat_accel", "progress", "collision", "cost"}
        assert set(entry["collision"]) == {"0.5", "1.0", "1.5", "2.0"}
        assert _all_finite(entry), row
        assert f"| {row} |" in report
        assert set(entry["ci95"]) >= {"jerk", "lat_accel", "progress", "collision", "cost"}
        lo, hi = entry["ci95"]["cost"]
        assert lo <= entry["cost"] <= hi
        assert "fallback_rate" in results["table_with_fallbacks"][row] or row == "Human"
    # the paper's protocol: no fallbacks, the same N for every sampler (the grid sized to it)
    for row in ROWS[1:]:
        assert results["table"][row]["fallback_rate"] == 0.0
        assert results["table"][row]["num_samples"] <= QUICK.table_samples
    assert results["table"]["Polynomial Frenet (grid)"]["num_samples"] >= QUICK.table_samples // 2
    assert results["num_seeds"] == QUICK.num_seeds
    for sampler in ("flowplan", "vae", "naf", "il", "frenet_random", "frenet_grid"):
        curve = results["best_of_n"][sampler]
        assert len(curve["n"]) == len(curve["cost"]) == len(curve["ci95"]) >= 1
        assert curve["requested_n"] == list(QUICK.best_of_ns)
        assert _all_finite(curve["cost"])
    assert "flowplan - frenet_random" in results["paired_differences"]["best_of_n"]
    assert sum(g["num_scenes"] for g in results["by_location"].values()) == \
        results["num_eval_scenes"]
    assert sum(g["num_scenes"] for g in results["by_lane_change"].values()) == \
        results["num_eval_scenes"]
    assert set(results["provenance"]) >= {"vae", "flowplan", "naf", "il"}
    assert all(p["action"] == "trained" for p in results["provenance"].values())
    assert results["provenance"]["flowplan"]["upstream_hash"] == \
        results["provenance"]["vae"]["model_hash"]
    per_scene = json.loads((out / results["per_scene_file"]).read_text())
    assert len(per_scene["scenes"]) == results["num_eval_scenes"]
    assert "Results by location" in report and "Provenance" in report
    assert any(w in report for w in ("not separated", "FlowPlan below", "FlowPlan above"))
    # best-of-N is non-increasing in N by construction of the same sample set
    fp = results["best_of_n"]["flowplan"]["cost"]
    assert all(b <= a + 1e-6 for a, b in zip(fp, fp[1:], strict=False))
    assert results["config"]["profile"]["name"] == "quick"
    assert results["data"]["hash"] and results["data"]["snippets"]["test"] > 0
    assert results["versions"]["jax"]
    assert results["latent_sweep"]["latent_dim"] == list(QUICK.latent_sweep)
    assert set(results["partition"]) >= {"flowplan", "vae"}
    for name in results["figures"].values():
        assert (out / "figures" / name).stat().st_size > 1000
    # every number of the table in report.md comes from results.json
    assert f"{results['table']['FlowPlan']['cost']:.2f}" in report
    assert "paper's published table" in report


def test_the_quick_profile_means_something(quick_run):
    # issue 15 item 6: the first run a newcomer sees must not show FlowPlan as the untrained
    # prior. The quick profile trains the sigma-VAE and FlowPlan enough (and FlowPlan at
    # temperature 0.2) that the flow is sharper than its prior and the samples beat the
    # safety fallbacks in most scenes.
    out, results = quick_run
    table, bon = results["table"], results["best_of_n"]
    fp, prior = table["FlowPlan"], table["sigma-VAE"]
    # The rows differ (an untrained flow gave the prior's row to the last digit), checked
    # per (seed, scene) rather than on the means: two trained rows can have means within
    # print precision by coincidence (an AMD EPYC machine trained a flow whose mean cost
    # came 0.02 from the prior's while its scene costs differed by up to 1.5).
    per_scene = json.loads((out / "per_scene.json").read_text())["table"]
    for metric in ("cost", "progress"):
        diff = np.abs(np.asarray(per_scene["FlowPlan"]["values"][metric])
                      - np.asarray(per_scene["sigma-VAE"]["values"][metric]))
        assert np.mean(diff > 0.05) > 0.5, (metric, diff)
    assert fp["cost"] != prior["cost"] and fp["progress"] != prior["progress"]
    # Not asserted here: FlowPlan below the prior at N = 1. On the synthetic scenes it is
    # (test split -23.7 vs -22.5, val -25.5 vs -22.9), but on this 6-file NGSIM slice the
    # flow stops on its validation plateau after 4 epochs and sits 0.2 below the prior with
    # intervals ~8 wide: not a property that holds robustly. The curves exist and start at 1.
    assert bon["flowplan"]["n"][0] == bon["vae"]["n"][0] == 1
    # as deployed (fallbacks in the candidate set), the latent samplers' own samples win in
    # most scenes
    for row in ("FlowPlan", "sigma-VAE", "IL"):
        assert results["table_with_fallbacks"][row]["fallback_rate"] < 0.5, row
    # the report says at the top what it is
    report = (out / "report.md").read_text().splitlines()
    assert report[0] == "# FlowPlan reproduction report"
    assert "quick profile" in report[2] and "smoke test" in report[2]
    assert "files of" in report[2]  # the real-data slice, not "synthetic scenes"


def test_rerun_skips_trained_stages(quick_run, data_dir):
    out, _ = quick_run
    stages = Stages(out / "models", None, None, resume=True)
    vae = stages.vae("vae", out / "models" / "vae", QUICK.vae)
    assert stages.skipped == ["vae"] and vae.config.latent_dim == QUICK.vae.latent_dim


def test_evaluate_cli_reads_the_run_folder(quick_run, data_dir, tmp_path):
    # The CLI on run()'s model files, data and profile evaluates the same weights and scenes,
    # so it finds run()'s finished sections by their key (weights, scenes, profile) and
    # recomputes only the one removed here: the whole evaluation is not repeated in CI.
    # (Its numbers come from the same evaluation function as run()'s: a smoke test of the
    # CLI and of the key, not an independent reference.)
    out, results = quick_run
    sections = tmp_path / "eval-sections"
    shutil.copytree(out / "eval-sections", sections)
    copied = sorted(p.stem.replace("__", "/") for p in sections.glob("*.json"))
    assert "table" in copied and len(copied) > 3
    (sections / "table.json").unlink()
    code = evaluate_cli.main([
        "--checkpoint", str(out / "models"), "--data", str(data_dir), "--out", str(tmp_path),
        "--profile", "quick", "--split", "test",
    ])
    assert code == 0
    again = json.loads((tmp_path / "results.json").read_text())
    assert sorted(again["resumed_sections"]) == [c for c in copied if c != "table"]
    assert set(again["table"]) == set(results["table"]) and _all_finite(again["table"])
    assert set(again["best_of_n"]) == set(results["best_of_n"])


def test_a_run_folder_of_another_profile_is_refused(quick_run, data_dir):
    out, _ = quick_run
    from experiments.profiles import PAPER

    with pytest.raises(ValueError, match="profile 'quick'"):
        run(data_dir, out, PAPER)


# ----------------------------------------------------------------------------- fast helpers


def _meta():
    # 3 locations with unequal file / scene counts, scenes listed in file order
    meta = []
    for loc, files in (("A", {"a1": 30, "a2": 2}), ("B", {"b1": 5}), ("C", {"c1": 3, "c2": 3})):
        for f, n in files.items():
            meta += [{"location": loc, "file": f, "lane_change": i % 4 == 0} for i in range(n)]
    return meta


def test_evaluated_scenes_are_a_seeded_sample_spread_over_locations_and_files():
    from experiments.evaluation import sample_scenes

    meta = _meta()
    idx = sample_scenes(meta, 9, seed=0)
    assert len(set(idx.tolist())) == 9 and list(idx) == sorted(idx)
    locs = [meta[i]["location"] for i in idx]
    assert locs.count("A") == locs.count("B") == locs.count("C") == 3  # equal shares
    files = [meta[i]["file"] for i in idx]
    assert {"a1", "a2", "c1", "c2"} <= set(files)  # every file before a second from one
    assert list(sample_scenes(meta, 9, seed=0)) == list(idx)  # seeded
    assert any(list(sample_scenes(meta, 9, seed=s)) != list(idx) for s in range(1, 5))
    # B runs out (5 scenes): the rest comes from A and C
    big = sample_scenes(meta, 20, seed=1)
    assert sum(meta[i]["location"] == "B" for i in big) == 5
    assert list(sample_scenes(meta, 100, seed=0)) == list(range(len(meta)))
    # not the first K in file order (all of them from file a1)
    assert list(sample_scenes(meta, 9, seed=0)) != list(range(9))
    assert len(sample_scenes([{}] * 10, 4, seed=0)) == 4  # no location / file: plain sample


def test_protocol_summary_means_intervals_groups_and_differences():
    import numpy as np

    from experiments.evaluation import summarise_protocol

    rng = np.random.default_rng(0)
    n, seeds = 40, 2
    meta = [{"location": "A" if i < 30 else "B", "lane_change": i % 5 == 0} for i in range(n)]
    scene = rng.normal(10.0, 3.0, size=n)

    def values(offset, s=seeds):
        cost = scene + offset + rng.normal(0, 0.05, size=(s, n))
        vals = {"jerk": cost * 0.1, "lateral_acceleration": cost * 0.2, "progress": cost,
                "cost": cost, "is_fallback": np.zeros((s, n))}
        vals |= {f"collision_{t:.1f}s": np.zeros((s, n)) for t in (0.5, 1.0, 1.5, 2.0)}
        return {k: v.tolist() for k, v in vals.items()}

    table = {"Human": {"sampler": "expert", "num_samples": 0, "values": values(0.0, 1)},
             "FlowPlan": {"sampler": "flowplan", "num_samples": 8, "values": values(-1.0)},
             "Polynomial Frenet": {"sampler": "frenet_random", "num_samples": 8,
                                   "values": values(0.0)}}
    ns = [1, 4]
    bon = {s: {"n": ns, "requested_n": ns,
               "cost": np.stack([scene[None] + off + rng.normal(0, 0.05, (seeds, n)),
                                 scene[None] + off - 0.5 + np.zeros((seeds, n))], -1).tolist()}
           for s, off in (("flowplan", -1.0), ("frenet_random", 0.0))}
    out = summarise_protocol({"table": table, "best_of_n": bon}, meta, num_resamples=500)
    fp = out["table"]["FlowPlan"]
    assert fp["cost"] == pytest.approx(np.mean(table["FlowPlan"]["values"]["cost"]))
    lo, hi = fp["ci95"]["cost"]
    assert lo < fp["cost"] < hi
    assert set(fp["ci95"]["collision"]) == {"0.5", "1.0", "1.5", "2.0"}
    assert fp["num_samples"] == 8 and fp["fallback_rate"] == 0.0
    curve = out["best_of_n"]["flowplan"]
    assert curve["n"] == ns and len(curve["ci95"]) == len(curve["cost"]) == 2
    # scenes vary (sd 3) much more than samplers differ (1): the paired difference is sharp
    diff = out["paired_differences"]["best_of_n"]["flowplan - frenet_random"]
    assert diff["requested_n"] == ns
    assert all(-1.1 < lo < -0.9 and -1.1 < hi < -0.9 for lo, hi in diff["ci95"])
    d_table = out["paired_differences"]["table"]["FlowPlan - Polynomial Frenet"]
    assert d_table["ci95"][1] < 0
    assert out["by_location"]["A"]["num_scenes"] == 30
    assert out["by_location"]["B"]["num_scenes"] == 10
    assert set(out["by_lane_change"]) == {"lane_change", "keep_lane"}
    b_cost = np.mean(np.asarray(table["FlowPlan"]["values"]["cost"])[:, 30:])
    assert out["by_location"]["B"]["table"]["FlowPlan"]["cost"] == pytest.approx(b_cost)
    assert "frenet_random" in out["by_lane_change"]["keep_lane"]["best_of_n"]


def test_report_claims_only_where_intervals_separate():
    from experiments.report import comparison_sentences

    bon = {"flowplan": {"n": [1, 4], "requested_n": [1, 4], "cost": [5.0, 3.0],
                        "ci95": [[4.0, 6.0], [2.5, 3.5]]},
           "frenet_random": {"n": [1, 4], "requested_n": [1, 4], "cost": [5.5, 4.5],
                             "ci95": [[4.5, 6.5], [4.0, 5.0]]}}
    text = " ".join(comparison_sentences(bon))
    assert "FlowPlan below Polynomial Frenet (random) at N = [4]" in text
    assert "not separated at N = [1]" in text
