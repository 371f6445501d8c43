"""Evaluate trained models on any folder of CommonRoad files, without retraining.

    python -m experiments.evaluate --checkpoint OUT/models --data DIR --out DIR [--profile paper]
        [--split test|val|train|all]

Writes `results.json` (the layout of `experiments.run`), `report.md` and the figures.
`experiments.run` calls the same `evaluate_models`, so on the same checkpoint, data and
profile the numbers are identical.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import evaluation as ev
from experiments.profiles import PROFILES, Profile
from flowplan_jax.cem import CEMConfig
from flowplan_jax.checkpoints import load_planner_params
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.types import Scene

EVAL_SEED_OFFSET = 1000  # evaluation keys are independent of the training keys


def available_rows(params: SamplerParams) -> dict[str, str]:
    """Table rows whose sampler has trained weights (Frenet rows always)."""
    need = {"naf": "naf", "vae": "vae", "flowplan": "flowplan", "il": "il"}
    rows = {}
    for name, sampler in ev.TABLE_ROWS.items():
        field = need.get(sampler)
        if field is None or getattr(params, field) is not None:
            if sampler in ("flowplan", "il") and params.vae is None:
                continue
            rows[name] = sampler
    return rows


def evaluate_models(
    params: SamplerParams, scenes: Scene, profile: Profile, *, progress: bool = True
) -> dict[str, Any]:
    """Every evaluation of the report on `scenes` (the first `profile.eval_scenes`)."""
    scenes = ev.take(scenes, profile.eval_scenes)
    key = jax.random.key(profile.seed + EVAL_SEED_OFFSET)
    base = PlannerConfig()
    temperature = profile.flowplan.temperature
    timing: dict[str, float] = {}

    def timed(name: str, fn, *args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        timing[name] = round(time.perf_counter() - start, 2)
        if progress:
            print(f"[evaluate] {name}: {timing[name]:.1f} s", flush=True)
        return out

    rows = available_rows(params)
    results: dict[str, Any] = {"num_eval_scenes": ev.num_scenes(scenes)}
    results["table"] = timed(
        "table", ev.motion_planning_table, params, scenes, num_samples=profile.table_samples,
        key=key, rows=rows, base=base,
    )
    results["best_of_n"] = {}
    for sampler in rows.values():
        results["best_of_n"][sampler] = timed(
            f"best_of_n/{sampler}", ev.best_of_n, params, scenes, sampler,
            profile.best_of_ns, key=key, base=base,
        )
    if params.flowplan is not None and params.vae is not None:
        cem = CEMConfig(
            iterations=profile.cem_density_iterations, num_samples=profile.cem_samples,
            num_elites=profile.cem_elites,
        )
        results["cem_density"] = timed(
            "cem_density", ev.cem_on_density, params, scenes, key=key, cem=cem, base=base
        )
        results["cem_cost"] = timed(
            "cem_cost", ev.cem_on_cost, params, scenes, key=key,
            iterations=profile.cem_cost_iterations, initial_samples=profile.cem_samples,
            cem_samples=profile.cem_samples, num_elites=profile.cem_elites, base=base,
        )
    results["partition"] = timed(
        "partition", ev.partition_estimates, params, scenes, key=key,
        samplers=tuple(s for s in ("flowplan", "vae", "il", "naf") if s in rows.values()),
        n=profile.diag_samples, temperature=temperature, base=base,
    )
    results["timing_eval_s"] = timing
    return results


def sweep_cost(params: SamplerParams, scenes: Scene, profile: Profile) -> dict[str, float]:
    """The latent-size sweep's figure: FlowPlan (and sigma-VAE) plan cost at table N."""
    scenes = ev.take(scenes, profile.eval_scenes)
    key = jax.random.key(profile.seed + EVAL_SEED_OFFSET)
    out = {}
    for sampler in ("flowplan", "vae"):
        cfg = dataclasses.replace(PlannerConfig(), sampler=sampler,
                                  num_samples=profile.table_samples)
        out[sampler] = ev.planner_row(params, scenes, cfg, key=key)["cost"]
    return out


def load_split(data: Path | None, profile: Profile, split: str) -> tuple[Any, Scene]:
    """(dataset, scenes of `split`) for a data folder (None: the synthetic scenes)."""
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset

    cfg = DatasetConfig(
        max_files=profile.max_files if data is not None else None,
        synthetic_sizes=profile.synthetic_sizes, seed=profile.seed,
    )
    dataset = load_dataset(data, cfg)
    if split == "all":
        batches = [dataset.train, dataset.val, dataset.test]
        scenes = jax.tree_util.tree_map(
            lambda *a: np.concatenate(a, 0), *[b.scenes for b in batches if len(b)]
        )
        return dataset, scenes
    return dataset, getattr(dataset, split).scenes


def data_summary(dataset: Any) -> dict[str, Any]:
    return {
        "source": str(dataset.source) if dataset.source is not None else "synthetic",
        "hash": dataset.data_hash,
        "files": len(dataset.split_of) if dataset.split_of else 0,
        "snippets": {s: len(getattr(dataset, s)) for s in ("train", "val", "test")},
        "filtered": dataset.filtered,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="OUT/models of a run")
    parser.add_argument("--data", type=Path, default=None, help="CommonRoad folder")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--profile", choices=tuple(PROFILES), default="paper")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="test")
    args = parser.parse_args(argv)
    from experiments.report import write_outputs

    profile = PROFILES[args.profile]
    dataset, scenes = load_split(args.data, profile, args.split)
    if ev.num_scenes(scenes) == 0:
        print(f"error: the {args.split} split of {args.data} holds no snippets", file=sys.stderr)
        return 2
    example = jax.tree_util.tree_map(lambda a: a[0], scenes)
    params = load_planner_params(args.checkpoint, example)
    results = evaluate_models(params, scenes, profile)
    results["data"] = data_summary(dataset) | {"split": args.split}
    results["config"] = {"profile": profile.to_dict(), "checkpoint": str(args.checkpoint)}
    write_outputs(results, args.out, vae=params.vae, scenes=scenes)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
