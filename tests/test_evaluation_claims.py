"""results.json's "sample_efficiency" (issue 12, 3a) and report.md's sentence about it, on
hand-made per-scene values in `best_of_n_per_scene`'s layout (no models)."""

import numpy as np
import pytest

from experiments.evaluation import smallest_from, summarise_protocol
from experiments.report import markdown, sample_efficiency_sentences

SEEDS, SCENES, RESAMPLES = 2, 40, 1000


def _curve(base: np.ndarray, shifts, rng, noise: float) -> np.ndarray:
    """(S, N, K) best-of-n costs: scene base + a per-n shift + seed/scene noise."""
    k = len(shifts)
    return (base[None, :, None] + np.asarray(shifts, np.float64)[None, None, :]
            + rng.normal(0.0, noise, size=(SEEDS, SCENES, k)))


def _per(fp_shifts, fp_ns, *, noise=1.0, frenet_ns=(1, 16, 1024), vae_ns=(1, 16, 64),
         seed=0):
    """FlowPlan's cost at each n = the reference's (Frenet best-of-1024 = sigma-VAE
    best-of-64 = the scene base) + fp_shifts[n] + noise; other n of the references are worse
    by 3."""
    rng = np.random.default_rng(seed)
    scene = rng.normal(10.0, 3.0, size=SCENES)  # scenes vary much more than samplers

    def ref(ns):
        return {"n": list(ns), "requested_n": list(ns),
                "cost": _curve(scene, [3.0] * (len(ns) - 1) + [0.0], rng, 0.1).tolist()}

    return {"best_of_n": {
        "flowplan": {"n": list(fp_ns), "requested_n": list(fp_ns),
                     "cost": _curve(scene, fp_shifts, rng, noise).tolist()},
        "frenet_random": ref(frenet_ns), "vae": ref(vae_ns)}}


def _seed_mean(entry, k):
    return np.asarray(entry["cost"], np.float64)[..., k].mean(0)  # (N,)


def test_paired_difference_matches_hand_computation_and_plain_bootstrap():
    ns = [1, 4, 16]
    per = _per([2.0, 0.0, -5.0], ns)
    se = summarise_protocol(per, num_resamples=RESAMPLES)["sample_efficiency"]
    e = se["frenet_random@1024"]
    ref = _seed_mean(per["best_of_n"]["frenet_random"], -1)
    r = e["reference"]
    assert (r["sampler"], r["n"], r["n_target"], r["samples"], r["fallback"]) == (
        "frenet_random", 1024, 1024, 1024, False)
    assert r["cost"] == pytest.approx(ref.mean())
    rng = np.random.default_rng(123)  # an independent plain bootstrap
    idx = rng.integers(0, SCENES, size=(4000, SCENES))
    for k in range(len(ns)):
        d = _seed_mean(per["best_of_n"]["flowplan"], k) - ref
        assert e["paired_diff"][k] == pytest.approx(d.mean(), abs=1e-12)
        assert e["flowplan_cost"][k] == pytest.approx(
            _seed_mean(per["best_of_n"]["flowplan"], k).mean(), abs=1e-12)
        lo, hi = e["paired_ci95"][k]
        assert lo < d.mean() < hi
        plain = np.quantile(d[idx].mean(-1), [0.025, 0.975])
        se_mean = d.std() / np.sqrt(SCENES)
        assert lo == pytest.approx(plain[0], abs=0.3 * se_mean)
        assert hi == pytest.approx(plain[1], abs=0.3 * se_mean)
    # shift -5 with noise 1: the paired interval is below 0; shifts 0 and +2: not
    assert e["paired_below"] == [False, False, True]
    assert e["paired_ci95"][1][0] < 0.0 < e["paired_ci95"][1][1]
    # the reference's interval is best_of_n's, FlowPlan's too: the unpaired criterion
    out = summarise_protocol(per, num_resamples=RESAMPLES)
    assert e["reference"]["ci95"] == out["best_of_n"]["frenet_random"]["ci95"][-1]
    fp_ci = out["best_of_n"]["flowplan"]["ci95"]
    assert e["interval_below"] == [fp_ci[k][1] < e["reference"]["ci95"][0] for k in range(3)]


def test_paired_and_unpaired_criteria_differ_when_scenes_vary():
    # a small, consistent improvement (-0.5, noise 0.1) against scene spread 3: the paired
    # interval is below 0, the two unpaired intervals overlap
    per = _per([-0.5, -0.5], [16, 64], noise=0.1)
    e = summarise_protocol(per, num_resamples=RESAMPLES)["sample_efficiency"]["vae@64"]
    assert e["paired_below"] == [True, True] and e["smallest_n_paired_below"] == 16
    assert e["interval_below"] == [False, False] and e["smallest_n_interval_below"] is None


def test_smallest_n_needs_the_criterion_at_every_larger_n():
    assert smallest_from([1, 2, 4, 8], [True, False, True, True]) == 4
    assert smallest_from([1, 2, 4, 8], [True, True, True, False]) is None
    assert smallest_from([1, 2, 4, 8], [True] * 4) == 1
    assert smallest_from([8, 1, 4, 2], [True, True, True, False]) == 4  # order-free
    assert smallest_from([], []) is None
    # end to end: below at n = 1, back above at 2 (must not count), below from 4 on
    ns = [1, 2, 4, 8, 16]
    per = _per([-6.0, 0.0, -6.0, -6.0, -6.0], ns, noise=0.5)
    se = summarise_protocol(per, num_resamples=RESAMPLES)["sample_efficiency"]
    for e in se.values():
        assert e["flowplan_n"] == ns
        assert e["paired_below"] == [True, False, True, True, True]
        assert e["interval_below"] == [True, False, True, True, True]
        assert e["smallest_n_paired_below"] == 4 and e["smallest_n_interval_below"] == 4
    # below everywhere but the largest n: no smallest n
    per = _per([-6.0, -6.0, 0.0], [1, 4, 16], noise=0.5)
    e = summarise_protocol(per, num_resamples=RESAMPLES)["sample_efficiency"]["vae@64"]
    assert e["paired_below"] == [True, True, False]
    assert e["smallest_n_paired_below"] is None and e["smallest_n_interval_below"] is None


def test_reference_falls_back_to_its_largest_requested_n():
    per = _per([-6.0, -6.0], [4, 16], frenet_ns=(1, 64, 256), vae_ns=(1, 16, 32))
    se = summarise_protocol(per, num_resamples=RESAMPLES)["sample_efficiency"]
    fr, vae = se["frenet_random@1024"]["reference"], se["vae@64"]["reference"]
    assert (fr["n"], fr["n_target"], fr["fallback"]) == (256, 1024, True)
    assert (vae["n"], vae["n_target"], vae["fallback"]) == (32, 64, True)
    ref = _seed_mean(per["best_of_n"]["frenet_random"], 2)
    assert fr["cost"] == pytest.approx(ref.mean())
    sentences = sample_efficiency_sentences(se)
    assert "best-of-256 (its largest N; 1024 was not evaluated)" in sentences[0]
    # a missing reference sampler, or no FlowPlan: no entry / no section
    del per["best_of_n"]["vae"]
    assert list(summarise_protocol(per, num_resamples=100)["sample_efficiency"]) == [
        "frenet_random@1024"]
    del per["best_of_n"]["flowplan"]
    assert "sample_efficiency" not in summarise_protocol(per, num_resamples=100)


def test_report_states_both_criteria_and_nothing_more():
    per = _per([0.0, -0.5, -6.0, -6.0], [1, 4, 16, 64], noise=0.1)
    results = summarise_protocol(per, num_resamples=RESAMPLES)
    se = results["sample_efficiency"]
    e = se["frenet_random@1024"]
    assert e["smallest_n_interval_below"] == 16 and e["smallest_n_paired_below"] == 4
    text = markdown(results)
    assert ("Sample efficiency vs Polynomial Frenet (random) best-of-1024 (cost "
            in text)
    assert ("FlowPlan's interval lies below it from N = 16 (paired difference below 0 "
            "from N = 4)." in text)
    assert "Sample efficiency vs sigma-VAE best-of-64" in text
    # nowhere below / below only at a smaller n: said so, no "from N"
    per = _per([0.0, -6.0, 0.0], [1, 4, 16], noise=0.1)
    text = markdown(summarise_protocol(per, num_resamples=RESAMPLES))
    assert ("FlowPlan's interval lies below it at N = [4] only, not at every larger N up to "
            "16 (paired difference below 0 at N = [4] only" in text)
    per = _per([1.0, 1.0], [1, 4], noise=0.1)
    text = markdown(summarise_protocol(per, num_resamples=RESAMPLES))
    assert ("FlowPlan's interval is not below it at any N up to 4 (paired difference not "
            "below 0 at any N up to 4)." in text)
    assert "from N =" not in text.split("Sample efficiency", 1)[1]


def test_sample_efficiency_per_location_uses_only_that_groups_scenes():
    """FlowPlan wins by 5 on location A's 30 scenes and loses by 5 on B's 10: each group's
    paired difference is the hand mean over its own scenes, and only A's lies below 0."""
    per = _per([0.0, -5.0], [1, 16], noise=0.5)
    fp = np.asarray(per["best_of_n"]["flowplan"]["cost"], np.float64)
    fp[:, 30:, :] += 10.0
    per["best_of_n"]["flowplan"]["cost"] = fp.tolist()
    meta = [{"location": "A" if i < 30 else "B"} for i in range(SCENES)]
    out = summarise_protocol(per, meta, num_resamples=RESAMPLES)["by_location"]
    ref = _seed_mean(per["best_of_n"]["frenet_random"], -1)
    for loc, sl, below in (("A", slice(0, 30), True), ("B", slice(30, None), False)):
        e = out[loc]["sample_efficiency"]["frenet_random@1024"]
        d = _seed_mean(per["best_of_n"]["flowplan"], 1)[sl] - ref[sl]
        assert e["paired_diff"][1] == pytest.approx(d.mean(), abs=1e-12)
        assert e["reference"]["cost"] == pytest.approx(ref[sl].mean())
        assert e["paired_below"][1] is below
        assert out[loc]["num_scenes"] == len(d)
