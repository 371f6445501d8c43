"""The quick profile end to end on a small slice of the real data, and evaluate == run."""

from __future__ import annotations

import json
import math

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
    for sampler in ("flowplan", "vae", "naf", "il", "frenet_random", "frenet_grid"):
        curve = results["best_of_n"][sampler]
        assert len(curve["n"]) == len(curve["cost"]) >= 1
        assert _all_finite(curve["cost"])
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


def test_rerun_skips_trained_stages(quick_run, data_dir):
    out, _ = quick_run
    stages = Stages(out / "models", None, None, resume=True)
    vae = stages.vae("vae", out / "models" / "vae", QUICK.vae)
    assert stages.skipped == ["vae"] and vae.config.latent_dim == QUICK.vae.latent_dim


def test_evaluate_reproduces_the_run_numbers(quick_run, data_dir, tmp_path):
    out, results = quick_run
    code = evaluate_cli.main([
        "--checkpoint", str(out / "models"), "--data", str(data_dir), "--out", str(tmp_path),
        "--profile", "quick", "--split", "test",
    ])
    assert code == 0
    again = json.loads((tmp_path / "results.json").read_text())
    for row in ROWS:
        for k in ("jerk", "lat_accel", "progress", "cost"):
            want = results["table"][row][k]
            assert again["table"][row][k] == pytest.approx(want, rel=1e-5, abs=1e-5)
    for sampler, curve in results["best_of_n"].items():
        assert again["best_of_n"][sampler]["n"] == curve["n"]
        assert again["best_of_n"][sampler]["cost"] == pytest.approx(curve["cost"], rel=1e-5)


def test_a_run_folder_of_another_profile_is_refused(quick_run, data_dir):
    out, _ = quick_run
    from experiments.profiles import PAPER

    with pytest.raises(ValueError, match="profile 'quick'"):
        run(data_dir, out, PAPER)
