"""Evaluate trained models on any folder of CommonRoad files, without retraining.

    python -m experiments.evaluate --checkpoint OUT/models --data DIR --out DIR [--profile paper]
        [--split test|val|train|all] [--strict] [--no-resume] [--debug]

Writes `results.json` (the layout of `experiments.run`), `report.md` and the figures.
`experiments.run` calls the same `evaluate_models`, so on the same checkpoint, data and
profile the numbers are identical.

Resume: every finished section of the evaluation (the table, each best-of-N curve, CEM on
density / cost, the partition estimates) is written at once to
`OUT/eval-sections/SECTION.json` (atomically), keyed by a hash of what produced it: the
model weights, the evaluated scenes, the profile and the section's name. A rerun after an
interruption reuses the sections whose key matches and computes only the rest; a section
written for other weights, data or settings is recomputed. `--no-resume` recomputes all.

Data: a scene file that cannot be read is skipped with one warning line and listed in
`results.json["data"]["skipped"]`; `--strict` refuses instead. User errors print one
`error:` line and exit 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import evaluation as ev
from experiments.profiles import PROFILES, Profile
from flowplan_jax import distributed
from flowplan_jax.cem import CEMConfig
from flowplan_jax.checkpoints import load_planner_params
from flowplan_jax.cli import add_debug_flag, main_guard, warn
from flowplan_jax.paths import atomic_write_json
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.types import Scene

EVAL_SEED_OFFSET = 1000  # evaluation keys are independent of the training keys
SECTIONS_DIR = "eval-sections"
SECTION_VERSION = 1  # bump when a section's computation changes


def evaluation_key(params: SamplerParams, scenes: Scene, profile: Profile) -> str:
    """sha256 (16 hex) of everything an evaluation section depends on: every weight of
    `params`, every array of `scenes`, the profile and `SECTION_VERSION`."""
    h = hashlib.sha256(f"v{SECTION_VERSION}|{EVAL_SEED_OFFSET}|".encode())
    h.update(json.dumps(profile.to_dict(), sort_keys=True, default=str).encode())
    for part, tree in (("params", params), ("scenes", scenes)):
        leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
        h.update(f"|{part}:{len(leaves)}|{treedef}".encode())  # static configs too
        for path, leaf in leaves:
            arr = np.ascontiguousarray(jax.device_get(leaf))
            h.update(f"{jax.tree_util.keystr(path)}|{arr.dtype}|{arr.shape}|".encode())
            h.update(arr.tobytes())
    return h.hexdigest()[:16]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray | jax.Array):
        return np.asarray(obj).tolist()
    raise TypeError(f"evaluation section: {type(obj).__name__} is not JSON-able")


class Sections:
    """Finished evaluation sections on disk (`folder/NAME.json`), keyed by `key`.

    `run(name, fn)` returns the saved value of `name` when its file holds the same key,
    else computes `fn()`, writes it atomically and returns it (as its JSON round trip, so
    a fresh and a resumed run give identical results). `folder=None`: nothing is saved.
    `reused` lists the sections read back; `timing` the seconds each took when computed.
    """

    def __init__(self, folder: Path | None, key: str, *, progress: bool = True):
        self.folder = Path(folder) if folder is not None else None
        self.key = key
        self.progress = progress
        self.timing: dict[str, float] = {}
        self.reused: list[str] = []

    def path(self, name: str) -> Path:
        assert self.folder is not None
        return self.folder / (name.replace("/", "__") + ".json")

    def _saved(self, name: str) -> dict[str, Any] | None:
        if self.folder is None or not self.path(name).is_file():
            return None
        try:
            record = json.loads(self.path(name).read_text())
        except (OSError, ValueError) as err:
            warn(f"{self.path(name)}: unreadable evaluation section ({err}); recomputing")
            return None
        if not isinstance(record, dict) or record.get("key") != self.key:
            return None  # written for other weights, data or settings
        return record

    def run(self, name: str, fn, *args, **kwargs) -> Any:
        saved = self._saved(name)
        if saved is not None:
            self.reused.append(name)
            self.timing[name] = saved.get("seconds", 0.0)
            if self.progress:
                print(f"[evaluate] {name}: reused {self.path(name)}", flush=True)
            return saved["value"]
        start = time.perf_counter()
        value = json.loads(json.dumps(fn(*args, **kwargs), default=_jsonable))
        self.timing[name] = round(time.perf_counter() - start, 2)
        if self.folder is not None:
            record = {"key": self.key, "section": name, "seconds": self.timing[name],
                      "value": value}
            atomic_write_json(self.path(name), record, indent=None)
        if self.progress:
            print(f"[evaluate] {name}: {self.timing[name]:.1f} s", flush=True)
        return value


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
    params: SamplerParams,
    scenes: Scene,
    profile: Profile,
    *,
    progress: bool = True,
    sections_dir: Path | None = None,
    meta: list[dict] | None = None,
) -> dict[str, Any]:
    """Every evaluation of the report on `profile.eval_scenes` of `scenes`: a seeded sample
    spread over locations and files when `meta` (the split's meta dicts) is given
    (`evaluation.sample_scenes`), else the first ones. The meta's labels (location,
    lane_change) only group the reported results.

    The paper's protocol (`evaluation.table_per_scene` / `best_of_n_per_scene`): no
    fallbacks, the same N for every sampler, `profile.num_seeds` seeds, 95 % paired-bootstrap
    intervals; `results["per_scene"]` keeps the per-scene values (written to per_scene.json).

    With `sections_dir`, each finished section is saved there and reused by a later call
    on the same weights, scenes and profile (see `Sections`); `results["resumed_sections"]`
    lists the reused ones.
    """
    scenes, meta, chosen = ev.select_scenes(scenes, meta, profile.eval_scenes, profile.seed)
    key = jax.random.key(profile.seed + EVAL_SEED_OFFSET)
    base = PlannerConfig()
    temperature = profile.flowplan.temperature
    run_key = evaluation_key(params, scenes, profile) if sections_dir is not None else ""
    sections = Sections(sections_dir, run_key, progress=progress)
    timed = sections.run
    timing = sections.timing

    rows = available_rows(params)
    results: dict[str, Any] = {"num_eval_scenes": ev.num_scenes(scenes)}
    keys = ev.seed_keys(key, profile.num_seeds)
    per: dict[str, Any] = {"scenes": ev.scene_labels(meta, chosen)}
    per["table"] = timed(
        "table", ev.table_per_scene, params, scenes, num_samples=profile.table_samples,
        keys=keys, rows=rows, base=base,
    )
    # today's deployed setting, for comparison: fallbacks in, the default grid, one seed
    # (derived from the table's seed 0 and one fallback-only pass)
    per["table_with_fallbacks"] = timed(
        "table_with_fallbacks", ev.table_with_fallbacks_per_scene, params, scenes,
        per["table"], key=keys[0], base=base,
    )
    per["best_of_n"] = {}
    for sampler in rows.values():
        per["best_of_n"][sampler] = timed(
            f"best_of_n/{sampler}", ev.best_of_n_per_scene, params, scenes, sampler,
            profile.best_of_ns, keys=keys, base=base,
        )
    offset = flowplan_accel_offset(params)
    if offset > 0 and "vae" in rows.values():
        # the ablation of FlowPlan's offset coordinate: the sigma-VAE prior in the flow's
        # variable (latent + offset coordinate, same scale), sampled without the flow
        sampler, offset_base = ev.row_sampler(ev.OFFSET_ABLATION, base, offset)
        per["best_of_n"][ev.OFFSET_ABLATION] = timed(
            f"best_of_n/{ev.OFFSET_ABLATION}", ev.best_of_n_per_scene, params, scenes, sampler,
            profile.best_of_ns, keys=keys, base=offset_base,
        )
    results |= ev.summarise_protocol(per, meta, num_resamples=profile.bootstrap_resamples,
                                     seed=profile.seed)
    results["num_seeds"] = profile.num_seeds
    results["scene_selection"] = (
        "stratified over (location, file), seeded" if meta is not None else "first scenes")
    results["per_scene"] = per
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
        n=profile.diag_samples, temperature=temperature,
        temperature_mode=profile.flowplan.temperature_mode,
        temperature_samples=profile.flowplan.temperature_samples,
        min_cost_spread=profile.flowplan.min_cost_spread,
        boundary=profile.flowplan.boundary, boundary_weight=profile.flowplan.boundary_weight,
        base=base,
    )
    results["timing_eval_s"] = timing
    if sections_dir is not None:
        results["resumed_sections"] = sections.reused
    return results


def flowplan_accel_offset(params: Any) -> float:
    """FlowPlan's acceleration-offset scale (`FlowConfig.accel_offset`, m/s^2 per unit), 0
    without a FlowPlan or without the coordinate."""
    config = getattr(getattr(params, "flowplan", None), "flow_config", None)
    return float(getattr(config, "accel_offset", 0.0) or 0.0)


def sweep_cost(
    params: SamplerParams, scenes: Scene, profile: Profile, meta: list[dict] | None = None
) -> dict[str, float]:
    """The latent-size sweep's figure: FlowPlan (and sigma-VAE) plan cost at table N, on
    the scenes `evaluate_models` evaluates."""
    scenes = ev.select_scenes(scenes, meta, profile.eval_scenes, profile.seed)[0]
    key = jax.random.key(profile.seed + EVAL_SEED_OFFSET)
    out = {}
    for sampler in ("flowplan", "vae"):
        cfg = dataclasses.replace(PlannerConfig(), sampler=sampler,
                                  num_samples=profile.table_samples)
        out[sampler] = ev.planner_row(params, scenes, cfg, key=key)["cost"]
    return out


def load_split(
    data: Path | None, profile: Profile, split: str, *, strict: bool = False
) -> tuple[Any, Scene]:
    """(dataset, scenes of `split`) for a data folder (None: the synthetic scenes).

    Unreadable files are skipped (`dataset.skipped`) unless `strict`."""
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset

    cfg = DatasetConfig(
        max_files=profile.max_files if data is not None else None,
        synthetic_sizes=profile.synthetic_sizes, seed=profile.seed,
    )
    dataset = load_dataset(data, cfg, strict=strict)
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
        "skipped": list(getattr(dataset, "skipped", [])),
    }


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="OUT/models of a run")
    parser.add_argument("--data", type=Path, default=None, help="CommonRoad folder")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--profile", choices=tuple(PROFILES), default="paper")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="test")
    parser.add_argument("--strict", action="store_true",
                        help="refuse a data folder with an unreadable file (default: skip it)")
    parser.add_argument("--no-resume", action="store_true",
                        help="recompute every section (default: reuse OUT/eval-sections)")
    distributed.add_distributed_flags(parser)
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    distributed.initialize_from_args(args)  # before any JAX computation; no-op if single
    if not distributed.is_primary():  # the evaluation runs on process 0 (README: Scale out)
        distributed.barrier("evaluate-end")
        return 0
    from experiments.report import write_outputs

    profile = PROFILES[args.profile]
    if not args.checkpoint.is_dir():
        raise ValueError(f"--checkpoint: no folder {args.checkpoint} (the OUT/models of "
                         "`python -m experiments.run --out OUT`)")
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data: no folder {args.data}")
    dataset, scenes = load_split(args.data, profile, args.split, strict=args.strict)
    if ev.num_scenes(scenes) == 0:
        print(f"error: the {args.split} split of {args.data} holds no snippets", file=sys.stderr)
        return 2
    example = jax.tree_util.tree_map(lambda a: a[0], scenes)
    params = load_planner_params(args.checkpoint, example)
    sections = args.out / SECTIONS_DIR
    if args.no_resume:
        for old in sections.glob("*.json"):
            old.unlink()
    results = evaluate_models(params, scenes, profile, sections_dir=sections,
                              meta=ev.split_meta(dataset, args.split))
    results["data"] = data_summary(dataset) | {"split": args.split}
    results["config"] = {"profile": profile.to_dict(), "checkpoint": str(args.checkpoint)}
    write_outputs(results, args.out, vae=params.vae, scenes=scenes)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'report.md'}")
    distributed.barrier("evaluate-end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
