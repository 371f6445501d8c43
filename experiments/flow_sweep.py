"""Choose a FlowPlan setting on the VALIDATION split (issue 12): several trained flows, each
against the sample-efficiency references of the report (random Frenet's best-of-1024 and
the sigma-VAE's best-of-64), by the report's protocol on val scenes instead of test ones.

    python -m experiments.flow_sweep --data DIR --vae RUN/models/vae \\
        --flows T1=FLOW_RUN_1,T0.5=FLOW_RUN_2 [--scenes 256] [--seeds 3] [--ns 1,4,16,64] \\
        [--references frenet_random=1024,vae=64] [--profile fast] \\
        [--vae-decode steer_freeze_speeds=1,3] [--oracle-samples 4096 \\
        --oracle-accel-offsets 0,2] [--references frenet_random=1024,vae=64,vae_offset=64 \\
        --prior-accel-offset 1] [--json outputs/sweep/flow_sweep.json]

The protocol is `experiments.evaluate`'s: a seeded sample of `--scenes` val scenes spread
over (location, file) (`evaluation.select_scenes`), no fallbacks, the same keys for every
sampler, `--seeds` seeds averaged per scene, 95 % paired-bootstrap intervals over scenes
(`evaluation.summarise_protocol`). Per flow it writes the best-of-N curve, the
`sample_efficiency` entries (paired difference FlowPlan@n minus each reference, and
whether its interval lies below 0), the density-cost Spearman / slope over the common
broad proposal (`coverage.density_cost`, at the flow's own training temperature) and the
per-speed-bin lateral spread of its samples (`coverage.spread_stats`). Settings are
chosen on val, the default; `--split test` re-measures already chosen models on test
(every test snippet with a `--scenes` above the split's size), and nothing should be chosen
from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import evaluation as ev
from experiments.evaluate import EVAL_SEED_OFFSET, load_split
from experiments.profiles import PROFILES
from flowplan_jax import coverage, stats
from flowplan_jax.checkpoints import flow_model_folder, load_flow_checkpoint, load_vae_checkpoint
from flowplan_jax.cli import main_guard
from flowplan_jax.models.vae import VAEConfig
from flowplan_jax.paths import atomic_write_json
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.samplers.learned import SamplerParams
from flowplan_jax.train.flow import FlowTrainConfig

SPLITS = ("val", "test")
REFERENCES = (("frenet_random", 1024), ("vae", 64))  # add vae_offset=64 for the ablation
# "vae_offset": the sigma-VAE prior with FlowPlan's acceleration-offset coordinate
# (`PlannerConfig.prior_accel_offset`, scale `--prior-accel-offset`), the offset's ablation
REFERENCE_SAMPLERS = ("frenet_random", "frenet_grid", "vae", "vae_offset")


def parse_references(spec: str) -> tuple[tuple[str, int], ...]:
    """"SAMPLER=N,..." -> ((sampler, n), ...), samplers of `REFERENCE_SAMPLERS`."""
    out = []
    for item in spec.split(","):
        name, _, n = item.partition("=")
        if name not in REFERENCE_SAMPLERS or not n.isdigit() or int(n) < 1:
            raise ValueError(f"--references: expected SAMPLER=N with SAMPLER one of "
                             f"{REFERENCE_SAMPLERS} and N >= 1, got {item!r}")
        out.append((name, int(n)))
    return tuple(out)


def parse_flows(spec: str) -> list[tuple[str, Path]]:
    """"NAME=FLOW_RUN,..." -> [(name, run folder)]; every folder must hold a flow model."""
    out = []
    for item in spec.split(","):
        name, _, folder = item.partition("=")
        if not name or not folder:
            raise ValueError(f"--flows: expected NAME=FLOW_RUN, got {item!r}")
        if not (flow_model_folder(folder) / "flow_config.json").is_file():
            raise ValueError(f"--flows: {folder} (of {name!r}) holds no flow model "
                             "(flow_config.json)")
        out.append((name, Path(folder)))
    if len({n for n, _ in out}) != len(out):
        raise ValueError(f"--flows: names must be unique, got {[n for n, _ in out]}")
    return out


# VAEConfig fields that act only when decoding (training never reads them back), so a
# trained sigma-VAE can be evaluated with another setting
VAE_DECODE_FIELDS = ("steer_hold_speeds", "steer_freeze_speeds")


def parse_vae_decode(specs: list[str]) -> dict[str, tuple[float, float] | None]:
    """["steer_freeze_speeds=1,3", "steer_hold_speeds=none"] -> {field: (lo, hi) or None}
    for fields of `VAE_DECODE_FIELDS`; the values are checked by `VAEConfig`."""
    out: dict[str, tuple[float, float] | None] = {}
    for spec in specs:
        name, _, value = spec.partition("=")
        if name not in VAE_DECODE_FIELDS or not value:
            raise ValueError(f"--vae-decode: expected FIELD=LO,HI or FIELD=none with FIELD "
                             f"one of {VAE_DECODE_FIELDS}, got {spec!r}")
        if value.lower() == "none":
            out[name] = None
            continue
        try:
            lo, hi = (float(v) for v in value.split(","))
        except ValueError:
            raise ValueError(f"--vae-decode: {name} expects two speeds LO,HI (m/s) or none, "
                             f"got {value!r}") from None
        out[name] = (lo, hi)
    VAEConfig(**out)  # raises ValueError naming the field for an invalid pair
    return out


def parse_offsets(spec: str) -> tuple[float, ...]:
    """"0,2" -> (0.0, 2.0): distinct accel offset ranges >= 0 (m/s^2)."""
    try:
        offs = tuple(float(v) for v in spec.split(","))
    except ValueError:
        raise ValueError(f"--oracle-accel-offsets: expected comma-separated numbers, got "
                         f"{spec!r}") from None
    if min(offs) < 0 or len(set(offs)) != len(offs):
        raise ValueError(f"--oracle-accel-offsets: expected distinct values >= 0, got {spec!r}")
    return offs


def parse_ns(spec: str) -> tuple[int, ...]:
    """"1,4,16" -> (1, 4, 16): ascending positive sample counts."""
    try:
        ns = tuple(int(v) for v in spec.split(","))
    except ValueError:
        raise ValueError(f"--ns: expected comma-separated integers, got {spec!r}") from None
    if not ns or min(ns) < 1 or list(ns) != sorted(set(ns)):
        raise ValueError(f"--ns: expected ascending distinct counts >= 1, got {spec!r}")
    return ns


def _train_temperature(folder: Path) -> tuple[float, str, float]:
    """(temperature, temperature_mode, min_cost_spread) a flow run was trained at, from its
    train_config.json; without the file `FlowTrainConfig`'s defaults, and "fixed" for a
    config written before temperature modes existed."""
    cfg_file = folder / "train_config.json"
    floor = FlowTrainConfig.min_cost_spread
    if cfg_file.is_file():
        cfg = json.loads(cfg_file.read_text())
        return (float(cfg.get("temperature", FlowTrainConfig.temperature)),
                str(cfg.get("temperature_mode", "fixed")),
                float(cfg.get("min_cost_spread", floor)))
    return FlowTrainConfig.temperature, FlowTrainConfig.temperature_mode, floor


def sweep(
    vae_run: Path, flows: list[tuple[str, Path]], data: Path | None, *, num_scenes: int,
    num_seeds: int, ns: tuple[int, ...], density_scenes: int, spread_samples: int,
    references: tuple[tuple[str, int], ...] = REFERENCES, profile: str = "fast",
    seed: int = 0, resamples: int = 2000, vae_decode: dict[str, Any] | None = None,
    oracle_samples: int = 0, oracle_offsets: tuple[float, ...] = (0.0,),
    prior_accel_offset: float = 0.0, split: str = "val",
) -> dict[str, Any]:
    """The sweep's JSON: {"protocol", "references": {sampler: best-of-N}, "flows": {name:
    {"best_of_n", "sample_efficiency", "density_cost", "spread", "temperature",
    "per_scene_cost", "by_location", ...}}, "per_scene_reference_cost", "scenes"} (the
    per-scene costs are seeds x scenes x ns, in the order of "scenes"). `vae_decode`
    (`parse_vae_decode`) replaces decode-time fields of the sigma-VAE's config for every
    sampler of the sweep (the references' sigma-VAE and every flow's decoder). With
    `oracle_samples` > 0, "latent_oracle" (`_oracle_section`) and each flow's
    "minus_oracle" (its best-of-16 minus the first oracle, all scenes and per location).
    A "vae_offset" reference is the sigma-VAE prior drawn in FlowPlan's variable (latent
    plus the offset coordinate at `prior_accel_offset` m/s^2 per unit, > 0 required)."""
    names = [s for s, _ in references]
    if "vae_offset" in names and prior_accel_offset <= 0:
        raise ValueError("--references: 'vae_offset' needs --prior-accel-offset > 0 (m/s^2 "
                         f"per unit of the offset coordinate), got {prior_accel_offset}")
    if split not in SPLITS:
        raise ValueError(f"split: one of {SPLITS}, got {split!r}")
    dataset, scenes = load_split(data, PROFILES[profile], split)
    scenes, meta, chosen = ev.select_scenes(scenes, ev.split_meta(dataset, split), num_scenes,
                                            seed)
    keys = ev.seed_keys(jax.random.key(seed + EVAL_SEED_OFFSET), num_seeds)
    vae = load_vae_checkpoint(vae_run)
    if vae_decode:
        vae = vae.replace(config=dataclasses.replace(vae.config, **vae_decode))
    base = SamplerParams(vae=vae)
    refs = {s: _reference_best_of_n(base, scenes, s, n, keys, prior_accel_offset)
            for s, n in references}
    out: dict[str, Any] = {
        "protocol": {"split": split, "num_scenes": ev.num_scenes(scenes), "num_seeds": num_seeds,
                     "ns": list(ns), "fallbacks": False, "seed": seed, "profile": profile,
                     "references": [list(r) for r in references],
                     "prior_accel_offset": prior_accel_offset,
                     "vae_decode": {k: (list(v) if v is not None else None)
                                    for k, v in (vae_decode or {}).items()}},
        "references": ev.summarise_protocol({"best_of_n": refs}, num_resamples=resamples,
                                            seed=seed)["best_of_n"],
        "per_scene_reference_cost": {s: refs[s]["cost"] for s in refs},
        "scenes": ev.scene_labels(meta, chosen),
        "flows": {},
    }
    speed = np.asarray(scenes.history.speed)[:, -1]
    locations = np.array([str(m.get("location", "?")) for m in meta] if meta else
                         ["?"] * len(speed))
    iqr = coverage.prior_cost_spread(vae, scenes, key=jax.random.key(seed + 3))
    out["prior_cost_spread"] = {
        "statistic": "IQR of the costs of 16 decoded N(0, I) samples per scene",
        "speed_bins": [list(b) for b in coverage.SPEED_BINS],
        "all": coverage.binned_percentiles(iqr, speed, qs=(10, 50, 90)),
        "by_location": {loc: coverage.binned_percentiles(iqr[locations == loc],
                                                         speed[locations == loc],
                                                         qs=(10, 50, 90))
                        for loc in sorted(set(locations))},
    }
    if oracle_samples > 0:
        out["latent_oracle"] = _oracle_section(vae, scenes, locations, refs, oracle_samples,
                                               oracle_offsets, seed, resamples)
    for name, folder in flows:
        params = SamplerParams(vae=vae, flowplan=load_flow_checkpoint(folder))
        per = {"best_of_n": {"flowplan": ev.best_of_n_per_scene(params, scenes, "flowplan", ns,
                                                                keys=keys), **refs}}
        summary = ev.summarise_protocol(per, meta, num_resamples=resamples, seed=seed,
                                        references=references)
        temperature, mode, floor = _train_temperature(folder)
        sub = jax.tree.map(lambda a: np.asarray(a)[:density_scenes], scenes)
        dens = coverage.density_cost(params, sub, key=jax.random.key(seed + 1),
                                     densities=("flowplan",), temperature=temperature,
                                     temperature_mode=mode,
                                     min_cost_spread=floor)["flowplan"]
        roll = coverage.sampler_rollouts("flowplan", params, scenes, spread_samples,
                                         key=jax.random.key(seed + 2))
        stopping = folder / "stopping.json"
        out["flows"][name] = {
            "folder": str(folder), "temperature": temperature, "temperature_mode": mode,
            "min_cost_spread": floor,
            "prior_spread_below_floor": float(np.mean(iqr < floor)),
            "stopping": json.loads(stopping.read_text()) if stopping.is_file() else None,
            "best_of_n": summary["best_of_n"]["flowplan"],
            "sample_efficiency": summary["sample_efficiency"],
            "by_location": {loc: {"num_scenes": g["num_scenes"],
                                  "sample_efficiency": g["sample_efficiency"]}
                            for loc, g in summary.get("by_location", {}).items()},
            "density_cost": {k: dens[k] for k in ("spearman", "slope")},
            "spread": coverage.spread_stats(roll["xy_T"], speed) | {
                "speed_bins": [list(b) for b in coverage.SPEED_BINS]},
            "per_scene_cost": per["best_of_n"]["flowplan"]["cost"],  # seeds x scenes x ns
        }
        if "latent_oracle" in out:
            best16 = np.asarray(per["best_of_n"]["flowplan"]["cost"], np.float64).mean(0)[
                :, list(ns).index(16)]
            oracle = np.asarray(out["latent_oracle"]["per_scene_cost"][0], np.float64)
            out["flows"][name]["minus_oracle"] = _by_location_diff(
                best16, oracle, locations, resamples, seed)
        _print_flow(name, out["flows"][name])
    return out


def _reference_best_of_n(params: SamplerParams, scenes, sampler: str, n: int, keys,
                         prior_accel_offset: float) -> dict[str, Any]:
    """`evaluation.best_of_n_per_scene` of one reference; "vae_offset" is sampler "vae"
    with `PlannerConfig.prior_accel_offset`."""
    name, base = ev.row_sampler(sampler, PlannerConfig(), prior_accel_offset)
    return ev.best_of_n_per_scene(params, scenes, name, (n,), keys=keys, base=base)


def _by_location_diff(a: np.ndarray, b: np.ndarray, locations: np.ndarray, resamples: int,
                      seed: int) -> dict[str, Any]:
    """Mean of the per-scene a - b `(N,)` with its paired 95 % interval, over all scenes and
    per location."""
    out = {}
    for loc in ["all", *sorted(set(locations))]:
        m = np.ones(len(a), bool) if loc == "all" else locations == loc
        out[loc] = {"num_scenes": int(m.sum()), "diff": float(np.mean(a[m] - b[m])),
                    "ci95": stats.paired_difference_ci(a[m], b[m], resamples, seed).tolist()}
    return out


def _oracle_section(vae, scenes, locations: np.ndarray, refs: dict[str, Any], num: int,
                    offsets: tuple[float, ...], seed: int, resamples: int) -> dict[str, Any]:
    """`coverage.latent_oracle` per scene (one per accel offset) and its difference from
    each reference's best-of-N (seed means), all scenes and per location."""
    sec: dict[str, Any] = {"num_samples": num, "box": 3.0, "accel_offsets": list(offsets),
                           "per_scene_cost": [], "minus_reference": []}
    for j, off in enumerate(offsets):
        c = coverage.latent_oracle(vae, scenes, key=jax.random.key(seed + 4 + j),
                                   num_samples=num, accel_offset=off)
        sec["per_scene_cost"].append(c.astype(float).tolist())
        sec["minus_reference"].append({
            s: _by_location_diff(c, np.asarray(r["cost"], np.float64).mean(0)[:, -1],
                                 locations, resamples, seed)
            for s, r in refs.items()})
    for off, row in zip(offsets, sec["minus_reference"], strict=True):
        for ref, d in row.items():
            print(f"latent oracle (accel offset {off:g}) - {ref}: " + "  ".join(
                f"{loc} {v['diff']:.2f} [{v['ci95'][0]:.2f}, {v['ci95'][1]:.2f}]"
                for loc, v in d.items()), flush=True)
    return sec


def _print_flow(name: str, row: dict[str, Any]) -> None:
    bon = row["best_of_n"]
    parts = [f"{name}: T={row['temperature']:g}"]
    for n, c in zip(bon["requested_n"], bon["cost"], strict=True):
        parts.append(f"N={n} {c:.2f}")
    for ref, se in row["sample_efficiency"].items():
        for n, d, ci in zip(se["flowplan_n"], se["paired_diff"], se["paired_ci95"], strict=True):
            if n == 16:
                parts.append(f"@16 - {ref} {d:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]")
    parts.append(f"spearman {row['density_cost']['spearman']:.3f}")
    print("  ".join(parts), flush=True)


@main_guard
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.flow_sweep",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=None,
                   help="NGSIM CommonRoad folder (default: the synthetic scenes)")
    p.add_argument("--vae", type=Path, required=True, help="sigma-VAE run or model folder")
    p.add_argument("--flows", required=True, help="NAME=FLOW_RUN,... (flowplan variant)")
    p.add_argument("--scenes", type=int, default=256)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--ns", default="1,4,16,64")
    p.add_argument("--references", default=",".join(f"{s}={n}" for s, n in REFERENCES),
                   help="SAMPLER=N,...: the best-of-N each flow is compared with")
    p.add_argument("--profile", default="fast", choices=tuple(PROFILES),
                   help="whose data settings build the val split (synthetic sizes, files)")
    p.add_argument("--density-scenes", type=int, default=64)
    p.add_argument("--spread-samples", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vae-decode", action="append", default=[], metavar="FIELD=LO,HI|none",
                   help=f"evaluate the sigma-VAE with another decode-time setting, one of "
                        f"{VAE_DECODE_FIELDS} (repeatable)")
    p.add_argument("--oracle-samples", type=int, default=0,
                   help="> 0: the latent oracle, the best of this many decoded latents in "
                        "the |z| <= 3 box per scene (coverage.latent_oracle)")
    p.add_argument("--oracle-accel-offsets", default="0",
                   help="comma-separated accel offset ranges (m/s^2) of the oracle, 0 = none")
    p.add_argument("--prior-accel-offset", type=float, default=0.0,
                   help="m/s^2 per unit of the 'vae_offset' reference's offset coordinate "
                        "(use the flows' --accel-offset)")
    p.add_argument("--split", default="val", choices=SPLITS,
                   help="val (default) to choose settings; test only to re-measure chosen "
                        "models")
    p.add_argument("--json", type=Path, default=Path("outputs/sweep/flow_sweep.json"))
    args = p.parse_args(argv)
    try:
        flows = parse_flows(args.flows)
        ns = parse_ns(args.ns)
        references = parse_references(args.references)
        vae_decode = parse_vae_decode(args.vae_decode)
        offsets = parse_offsets(args.oracle_accel_offsets)
        if args.prior_accel_offset < 0:
            raise ValueError(f"--prior-accel-offset: must be >= 0, got "
                             f"{args.prior_accel_offset}")
        if ("vae_offset" in {s for s, _ in references}) != (args.prior_accel_offset > 0):
            raise ValueError("--references 'vae_offset' and --prior-accel-offset > 0 go "
                             "together (the offset coordinate's scale, m/s^2)")
        if args.oracle_samples < 0:
            raise ValueError(f"--oracle-samples: must be >= 0, got {args.oracle_samples}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if 16 not in ns:
        print("error: --ns must include 16 (the issue's best-of-16)", file=sys.stderr)
        return 2
    result = sweep(args.vae, flows, args.data, num_scenes=args.scenes, num_seeds=args.seeds,
                   ns=ns, density_scenes=args.density_scenes,
                   spread_samples=args.spread_samples, references=references,
                   profile=args.profile, seed=args.seed, vae_decode=vae_decode,
                   oracle_samples=args.oracle_samples, oracle_offsets=offsets,
                   prior_accel_offset=args.prior_accel_offset, split=args.split)
    atomic_write_json(args.json, result)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
