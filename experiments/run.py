"""The paper end to end: data -> sigma-VAE -> FlowPlan / NAF / IL -> evaluation -> report.

    python -m experiments.run                                   # synthetic scenes, quick
    python -m experiments.run --data ../shared/data/ngsim-commonroad --profile paper \\
        --out outputs/paper

Stages (each reused when OUT/models holds its model with a `provenance.json` recording the
same config hash, upstream model hash and data hash, retrained otherwise with one log line
saying why; resumed from its last epoch checkpoint when it was interrupted under the same
hashes; results.json["provenance"] says per stage whether it was trained or reused):

1. data      `data.dataset.load_dataset` (cached), split by file
2. vae       sigma-VAE, D = 5                      -> OUT/models/vae
3. flowplan  reverse-KL flow in the VAE latent      -> OUT/models/flowplan
4. naf       reverse-KL flow over the 40 controls   -> OUT/models/naf
5. il        maximum-likelihood flow on expert z    -> OUT/models/il
6. sweep     sigma-VAE + FlowPlan for each latent size -> OUT/models/sweep/D<d>
7. evaluate  `experiments.evaluate.evaluate_models` on the test split
8. report    OUT/results.json, OUT/report.md, OUT/figures/*.png

Seeds come from the profile and are recorded, with the package versions, the whole config
and the data hash, in results.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax

from experiments.evaluate import (
    SECTIONS_DIR,
    data_summary,
    evaluate_models,
    load_split,
    sweep_cost,
)
from experiments.profiles import PROFILES, Profile
from flowplan_jax import distributed
from flowplan_jax import provenance as prov
from flowplan_jax.checkpoints import model_dir
from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.models.flow import load_flow_model
from flowplan_jax.models.vae import load_vae
from flowplan_jax.paths import atomic_write_json
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.train.flow import train_flow
from flowplan_jax.train.vae import train_vae


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for pkg in ("jax", "jaxlib", "flax", "optax", "chex", "numpy", "orbax-checkpoint"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "missing"
    return out


class Stages:
    """Trains or reuses the training stages of one run folder; records wall time and
    provenance.

    A stage is reused only when its model folder's `provenance.json` (see
    `flowplan_jax.provenance`) records the same config hash, the same upstream model hash
    (the VAE a flow is trained on) and the same data hash; otherwise it is retrained from
    scratch, with one log line saying why. An interrupted stage resumes from its checkpoints
    only when it was started with the same hashes (`provenance_pending.json`).
    `self.provenance[name]` = {"action": "trained" | "reused", "config_hash",
    "upstream_hash", "model_hash", "reason" (why it was trained)}.
    """

    def __init__(self, models: Path, dataset: Any, example: Any, resume: bool,
                 data_hash: str | None = None):
        self.models = models
        self.dataset = dataset
        self.example = example
        self.resume = resume
        self.data_hash = data_hash
        self.timing: dict[str, float] = {}
        self.skipped: list[str] = []
        self.provenance: dict[str, dict[str, Any]] = {}

    def _timed(self, name: str, fn):
        start = time.perf_counter()
        out = fn()
        self.timing[name] = round(time.perf_counter() - start, 1)
        print(f"[run] {name}: {self.timing[name]:.1f} s", flush=True)
        return out

    def _stage(self, name: str, folder: Path, config, upstream: Path | None, marker: str,
               load, train) -> Any:
        # Several processes (flowplan_jax.distributed): all train, process 0 writes. The
        # barrier (host-side, no time limit) holds the others while process 0 evaluates
        # between stages, and lets every process read the same files before any write.
        distributed.barrier("stage-start")
        primary = distributed.is_primary()
        cfg_hash = prov.config_hash(config)
        up_hash = prov.model_hash(upstream) if upstream is not None else None
        decision = prov.decide(folder / "model", cfg_hash, up_hash, self.data_hash,
                               marker=marker)
        entry = {"config_hash": cfg_hash, "upstream_hash": up_hash}
        if decision.reuse:
            self.skipped.append(name)
            self.provenance[name] = {"action": "reused", **entry,
                                     "model_hash": decision.record["model_hash"]}
            print(f"[run] {name}: reused (config {cfg_hash}, upstream {up_hash})", flush=True)
            return load()
        if (folder / "model" / marker).is_file():
            print(f"[run] {name}: retraining: {decision.reason}", flush=True)
        pending = folder / prov.PENDING_FILE
        intent = {"config_hash": cfg_hash, "upstream_hash": up_hash, "data_hash": self.data_hash}
        try:
            same_run = json.loads(pending.read_text()) == intent
        except (OSError, ValueError):
            same_run = False
        distributed.barrier("stage-read")
        if primary:
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_json(pending, intent)
        model = self._timed(name, lambda: train(self.resume and same_run))
        distributed.barrier("stage-trained")  # process 0 wrote the model folder
        if primary:
            rec = prov.write(folder / "model", name, cfg_hash, up_hash, self.data_hash)
            pending.unlink(missing_ok=True)
        distributed.barrier("stage-recorded")  # no reader while process 0 writes the record
        if not primary:
            rec = prov.read(folder / "model") or {"model_hash": None}
        self.provenance[name] = {"action": "trained", **entry, "model_hash": rec["model_hash"],
                                 "reason": decision.reason}
        return model

    def vae(self, name: str, folder: Path, config) -> Any:
        return self._stage(
            name, folder, config, None, "vae_config.json",
            lambda: load_vae(folder / "model"),
            lambda resume: train_vae(self.dataset, config, folder, resume=resume)[0],
        )

    def flow(self, name: str, folder: Path, config, vae: Any,
             vae_folder: Path | None = None) -> Any:
        """A flow stage; `vae_folder` is the stage folder of the VAE it is trained on (its
        model hash is the upstream hash)."""
        upstream = vae_folder / "model" if vae_folder is not None else None
        return self._stage(
            name, folder, config, upstream, "flow_config.json",
            lambda: load_flow_model(folder / "model", self.example),
            lambda resume: train_flow(self.dataset, config, folder, vae=vae, resume=resume)[0],
        )


def train_models(
    stages: Stages, profile: Profile, variants: tuple[str, ...] = ("flowplan", "naf", "il")
) -> SamplerParams:
    """The main training stages of a profile: sigma-VAE, then the flows `variants` on it."""
    vae_folder = model_dir(stages.models, "vae").parent
    vae = stages.vae("vae", vae_folder, profile.vae)
    flows = {}
    for variant in variants:
        cfg = getattr(profile, variant)
        flows[variant] = stages.flow(variant, model_dir(stages.models, variant).parent, cfg,
                                     vae, vae_folder)
    return SamplerParams(vae=vae, **flows)


def run(
    data: Path | None, out: Path, profile: Profile, *, resume: bool = True, strict: bool = False
) -> dict:
    """Train (or reuse) every model, evaluate on the test split, write the report.

    The evaluation keeps its finished sections in `out/eval-sections` and reuses them
    after an interruption (`experiments.evaluate.Sections`; `resume=False` recomputes
    them). Unreadable data files are skipped (`results["data"]["skipped"]`) unless
    `strict`."""
    from experiments.report import write_outputs

    primary = distributed.is_primary()
    if primary:
        out.mkdir(parents=True, exist_ok=True)
    marker = out / "run_profile.json"
    if marker.is_file():
        previous = json.loads(marker.read_text())
        if previous.get("profile") != profile.name or previous.get("data") != str(data):
            raise ValueError(
                f"{out} holds a run of profile {previous.get('profile')!r} on "
                f"{previous.get('data')!r}; use another --out for profile {profile.name!r} "
                f"on {str(data)!r}"
            )
    distributed.barrier("run-start")
    if primary:
        marker.write_text(json.dumps({"profile": profile.name, "data": str(data)}))

    start = time.perf_counter()
    dataset, test = load_split(data, profile, "test", strict=strict)
    if len(dataset.train) == 0 or len(dataset.test) == 0:
        raise ValueError(
            f"the data at {data} gives no train or test snippets: {data_summary(dataset)}"
        )
    example = jax.tree_util.tree_map(lambda a: a[0], test)
    models = out / "models"
    stages = Stages(models, dataset, example, resume, data_hash=dataset.data_hash)
    stages.timing["data"] = round(time.perf_counter() - start, 1)

    params = train_models(stages, profile)
    vae = params.vae

    sweep: dict[str, Any] = {"latent_dim": [], "flowplan_cost": [], "vae_cost": [],
                             "vae_pos_err_2s_median": []}
    for d in profile.latent_sweep:
        if d == profile.vae.latent_dim:
            p_d = params
        else:
            folder = models / "sweep" / f"D{d}"
            vcfg = dataclasses.replace(profile.vae, latent_dim=d, epochs=profile.sweep_vae_epochs)
            fcfg = dataclasses.replace(profile.flowplan, epochs=profile.sweep_flow_epochs)
            v_d = stages.vae(f"sweep/D{d}/vae", folder / "vae", vcfg)
            f_d = stages.flow(f"sweep/D{d}/flowplan", folder / "flowplan", fcfg, v_d,
                              folder / "vae")
            p_d = SamplerParams(vae=v_d, flowplan=f_d)
        if not primary:  # evaluation runs on process 0 only
            continue
        costs = sweep_cost(p_d, test, profile, dataset.test.meta)
        sweep["latent_dim"].append(d)
        sweep["flowplan_cost"].append(costs["flowplan"])
        sweep["vae_cost"].append(costs["vae"])
        sweep["vae_pos_err_2s_median"].append(_vae_val_metric(models, d, profile))

    if not primary:  # trained its share; evaluation and report are process 0's
        distributed.barrier("run-end")
        return {}
    eval_start = time.perf_counter()
    sections = out / SECTIONS_DIR
    if not resume:
        for old in sections.glob("*.json"):
            old.unlink()
    results = evaluate_models(params, test, profile, meta=dataset.test.meta,
                              sections_dir=sections)
    # issue 12: sample coverage per speed bin and density vs cost (flowplan_jax.coverage)
    from experiments.evaluation import select_scenes
    from flowplan_jax.coverage import results_sections

    cov_scenes, cov_meta, _ = select_scenes(test, dataset.test.meta, profile.eval_scenes,
                                            profile.seed)
    results.update(results_sections(
        params, cov_scenes, cov_meta, key=jax.random.PRNGKey(profile.seed + 12),
        num_samples=profile.table_samples, density_scenes=min(64, profile.eval_scenes),
        temperature=profile.flowplan.temperature,
        temperature_mode=profile.flowplan.temperature_mode,
        min_cost_spread=profile.flowplan.min_cost_spread,
        cem_iterations=profile.cem_density_iterations, cem_samples=profile.cem_samples,
        cem_elites=profile.cem_elites))
    stages.timing["evaluate"] = round(time.perf_counter() - eval_start, 1)
    results["latent_sweep"] = sweep
    results["vae"] = _vae_summary(model_dir(models, "vae").parent)
    results["training"] = {
        v: _flow_summary(model_dir(models, v).parent) for v in ("flowplan", "naf", "il")
    }
    results["config"] = {"profile": profile.to_dict(), "seed": profile.seed,
                         "data_dir": str(data) if data else None}
    results["data"] = data_summary(dataset) | {"split": "test"}
    results["versions"] = versions()
    results["timing_s"] = stages.timing | {"total": round(time.perf_counter() - start, 1)}
    results["skipped_stages"] = stages.skipped
    results["provenance"] = stages.provenance
    write_outputs(results, out, vae=vae, scenes=test)
    distributed.barrier("run-end")
    return results


def _last_metrics(folder: Path) -> dict[str, Any]:
    path = folder / "metrics.jsonl"
    if not path.is_file():
        return {}
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return lines[-1] if lines else {}


def _vae_summary(folder: Path) -> dict[str, Any]:
    last = _last_metrics(folder)
    keys = ("epoch", "val_pos_err_1s_median", "val_pos_err_1s_p95", "val_pos_err_2s_median",
            "val_pos_err_2s_p95", "val_mse", "val_kl", "val_kl_per_dim", "val_sigma")
    return {k: last[k] for k in keys if k in last}


def _vae_val_metric(models: Path, d: int, profile: Profile) -> float | None:
    folder = (
        model_dir(models, "vae").parent
        if d == profile.vae.latent_dim
        else models / "sweep" / f"D{d}" / "vae"
    )
    return _last_metrics(folder).get("val_pos_err_2s_median")


def _flow_summary(folder: Path) -> dict[str, Any]:
    last = _last_metrics(folder)
    return {k: v for k, v in last.items() if isinstance(v, int | float)}


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.run", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--data", type=Path, default=None,
                        help="CommonRoad folder (default: the built-in synthetic scenes)")
    parser.add_argument("--out", type=Path, default=None, help="default outputs/run-PROFILE")
    parser.add_argument("--profile", choices=tuple(PROFILES), default="quick")
    parser.add_argument("--no-resume", action="store_true",
                        help="retrain interrupted stages and recompute evaluation sections")
    parser.add_argument("--strict", action="store_true",
                        help="refuse a data folder with an unreadable file (default: skip it)")
    distributed.add_distributed_flags(parser)
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    distributed.initialize_from_args(args)  # before any JAX computation; no-op if single
    out = args.out or Path("outputs") / f"run-{args.profile}"
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data: no folder {args.data}")
    results = run(args.data, out, PROFILES[args.profile], resume=not args.no_resume,
                  strict=args.strict)  # user errors: one `error:` line, exit 2 (main_guard)
    if not distributed.is_primary():
        return 0
    print(f"wrote {out / 'results.json'} and {out / 'report.md'} "
          f"({results['timing_s']['total']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
