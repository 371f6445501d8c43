"""An interrupted evaluation resumes from its finished sections (and never reuses stale ones).

The evaluation functions are replaced by counting fakes (the real ones are covered by
`test_experiments`): what is tested is the section bookkeeping of `evaluate_models`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import evaluate as E
from experiments import evaluation as ev
from experiments.profiles import PROFILES
from flowplan_jax.samplers.learned import SamplerParams


class Interrupted(Exception):
    pass


SECTION_FNS = ("table_per_scene", "table_with_fallbacks_per_scene", "best_of_n_per_scene",
               "cem_on_density", "cem_on_cost", "partition_estimates")


@pytest.fixture()
def fakes(monkeypatch: pytest.MonkeyPatch):
    calls: list[str] = []
    fail_at: set[str] = set()

    def fake(name):
        def fn(*args, **kwargs):
            label = name if name != "best_of_n_per_scene" else f"best_of_n/{args[2]}"
            calls.append(label)
            if label in fail_at:
                raise Interrupted(label)
            return {"value": np.float32(len(calls)), "per": np.arange(2)}
        return fn

    for name in SECTION_FNS:
        monkeypatch.setattr(ev, name, fake(name))
    return calls, fail_at


def _inputs(weight: float = 1.0, scene_value: float = 0.0):
    params = SamplerParams(vae=np.full(3, weight, np.float32),
                           flowplan=np.zeros(2, np.float32))
    scenes = {"actor_mask": np.zeros((4, 2), bool), "x": np.full((4, 3), scene_value)}
    return params, scenes


@pytest.fixture()
def scenes_api(monkeypatch: pytest.MonkeyPatch):
    # The fake scenes are dicts; scene selection and the protocol summary are not under test.
    monkeypatch.setattr(ev, "num_scenes", lambda s: int(s["actor_mask"].shape[0]))
    monkeypatch.setattr(ev, "select_scenes", lambda s, meta, n, seed: (s, meta, None))
    monkeypatch.setattr(ev, "scene_labels", lambda meta, chosen: None)
    monkeypatch.setattr(ev, "summarise_protocol", lambda per, meta, **kw: {})


def test_interrupted_evaluation_resumes_from_finished_sections(fakes, scenes_api, tmp_path):
    calls, fail_at = fakes
    profile = PROFILES["quick"]
    params, scenes = _inputs()
    folder = tmp_path / E.SECTIONS_DIR
    fail_at.add("cem_on_density")
    with pytest.raises(Interrupted):
        E.evaluate_models(params, scenes, profile, progress=False, sections_dir=folder)
    first = list(calls)
    assert first[0] == "table_per_scene" and first[-1] == "cem_on_density"
    done = {p.stem for p in folder.glob("*.json")}
    assert "table" in done and "cem_density" not in done

    fail_at.clear()
    calls.clear()
    results = E.evaluate_models(params, scenes, profile, progress=False, sections_dir=folder)
    assert calls == ["cem_on_density", "cem_on_cost", "partition_estimates"]  # only the rest
    assert "table" in results["resumed_sections"]
    saved = json.loads((folder / "table.json").read_text())["value"]
    assert results["per_scene"]["table"] == saved

    calls.clear()
    again = E.evaluate_models(params, scenes, profile, progress=False, sections_dir=folder)
    assert calls == [] and {k: again[k] for k in results if k != "resumed_sections"} == {
        k: results[k] for k in results if k != "resumed_sections"}


@pytest.mark.parametrize("change", ["weights", "scenes", "profile"])
def test_stale_sections_are_recomputed(fakes, scenes_api, tmp_path, change):
    calls, _ = fakes
    profile = PROFILES["quick"]
    params, scenes = _inputs()
    folder = tmp_path / E.SECTIONS_DIR
    E.evaluate_models(params, scenes, profile, progress=False, sections_dir=folder)
    n_sections = len(calls)
    calls.clear()
    if change == "weights":
        params, _ = _inputs(weight=2.0)
    elif change == "scenes":
        _, scenes = _inputs(scene_value=1.0)
    else:
        import dataclasses

        profile = dataclasses.replace(profile, seed=profile.seed + 1)
    results = E.evaluate_models(params, scenes, profile, progress=False, sections_dir=folder)
    assert len(calls) == n_sections and results["resumed_sections"] == []


def test_damaged_section_file_is_recomputed(fakes, scenes_api, tmp_path, capsys):
    calls, _ = fakes
    params, scenes = _inputs()
    folder = tmp_path / E.SECTIONS_DIR
    E.evaluate_models(params, scenes, PROFILES["quick"], progress=False, sections_dir=folder)
    (folder / "table.json").write_text('{"key": "tru')
    calls.clear()
    E.evaluate_models(params, scenes, PROFILES["quick"], progress=False, sections_dir=folder)
    assert calls == ["table_per_scene"]
    assert "table.json" in capsys.readouterr().err


def test_an_offset_flowplan_adds_the_prior_offset_ablation(fakes, scenes_api, monkeypatch):
    """With FlowPlan's offset coordinate (FlowConfig.accel_offset > 0) the evaluation adds
    "vae_offset": sampler "vae" with PlannerConfig.prior_accel_offset at the same scale;
    without it, no such row."""
    bases = {}
    orig = ev.best_of_n_per_scene

    def spy(*args, **kwargs):
        out = orig(*args, **kwargs)
        bases.setdefault(args[2], []).append(kwargs["base"].prior_accel_offset)
        return out

    monkeypatch.setattr(ev, "best_of_n_per_scene", spy)
    captured = {}
    monkeypatch.setattr(ev, "summarise_protocol",
                        lambda per, meta, **kw: captured.update(per) or {})
    _, scenes = _inputs()
    flow = type("Flow", (), {"flow_config": type("Cfg", (), {"accel_offset": 1.5})()})()
    params = SamplerParams(vae=np.ones(3, np.float32), flowplan=flow)
    E.evaluate_models(params, scenes, PROFILES["quick"], progress=False)
    assert bases["vae"] == [0.0, 1.5]
    assert "vae_offset" in captured["best_of_n"] and "vae" in captured["best_of_n"]
    assert E.flowplan_accel_offset(params) == 1.5

    bases.clear()
    captured.clear()
    plain, _ = _inputs()
    E.evaluate_models(plain, scenes, PROFILES["quick"], progress=False)
    assert bases["vae"] == [0.0] and "vae_offset" not in captured["best_of_n"]
    assert E.flowplan_accel_offset(plain) == 0.0


def test_row_sampler_maps_the_offset_ablation_to_the_vae_sampler():
    from flowplan_jax.planner import PlannerConfig

    base = PlannerConfig(num_samples=7)
    name, cfg = ev.row_sampler(ev.OFFSET_ABLATION, base, 2.0)
    assert name == "vae" and cfg.sampler == "vae" and cfg.prior_accel_offset == 2.0
    assert cfg.num_samples == 7
    assert ev.row_sampler("frenet_random", base, 2.0) == ("frenet_random", base)
    with pytest.raises(ValueError, match="offset scale > 0"):
        ev.row_sampler(ev.OFFSET_ABLATION, base, 0.0)
