"""Samples of each sampler drawn on a few lane-change snippets (issue 12's figure).

    python -m experiments.sample_figure --checkpoint RUN/models --data DIR [--split val] \\
        [--scenes 4] [--samples 16] [--seed 0] \\
        [--out outputs/figures/samples_lane_change_val.png]

One row per snippet (lane-change snippets of the split, taken in turn from each location,
seeded), one column per sampler: FlowPlan, the sigma-VAE prior, the prior in FlowPlan's
variable when FlowPlan has the acceleration-offset coordinate ("vae_offset", its ablation)
and random Frenet. Each panel shows the scene in the ego frame (lane bounds, route, actors
and their predictions, the ego's history; the expert's future in green is a label, drawn
for the reader only) and the sampler's `--samples` plans from the protocol's planner (no
fallbacks), the cheapest thick. Next to the PNG a JSON holds per panel the best cost, the
lateral spread (std of y_T, m) and the mean pairwise endpoint distance (m).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import evaluation as ev
from experiments.evaluate import flowplan_accel_offset, load_split
from experiments.profiles import PROFILES
from experiments.report import SAMPLER_LABELS
from flowplan_jax.checkpoints import load_planner_params
from flowplan_jax.cli import main_guard
from flowplan_jax.coverage import spread_stats
from flowplan_jax.data.plot import draw_scene, scene_lane_bounds
from flowplan_jax.paths import atomic_write_json
from flowplan_jax.planner import PlannerConfig, plan
from flowplan_jax.types import Scene

COLOURS = {"flowplan": "tab:purple", "vae": "tab:cyan", "vae_offset": "tab:olive",
           "frenet_random": "tab:brown"}


def pick_lane_change(meta: list[dict] | None, k: int, seed: int) -> list[int]:
    """Indices of `k` lane-change snippets (`meta["lane_change"]`), taken in turn from each
    location (sorted names) in a seeded order; fewer when the split has fewer."""
    if meta is None:
        raise ValueError("sample_figure: the split has no meta (lane-change labels)")
    rng = np.random.default_rng(seed)
    by_loc: dict[str, list[int]] = {}
    for i, m in enumerate(meta):
        if m.get("lane_change"):
            by_loc.setdefault(str(m.get("location", "?")), []).append(i)
    if not by_loc:
        raise ValueError("sample_figure: the split holds no lane-change snippets")
    queues = {loc: list(rng.permutation(ids)) for loc, ids in sorted(by_loc.items())}
    out: list[int] = []
    while len(out) < k and any(queues.values()):
        for loc in sorted(queues):
            if queues[loc] and len(out) < k:
                out.append(int(queues[loc].pop(0)))
    return out


def samplers_of(params: Any) -> list[str]:
    """The columns: FlowPlan and the sigma-VAE prior when their models are there, the
    offset ablation when FlowPlan has the coordinate, and random Frenet."""
    cols = []
    if params.vae is not None:
        cols += ["flowplan"] if params.flowplan is not None else []
        cols.append("vae")
        cols += ["vae_offset"] if flowplan_accel_offset(params) > 0 else []
    return [*cols, "frenet_random"]


def sampler_plans(params: Any, scene: Scene, sampler: str, n: int, key: jax.Array,
                  offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(xy `(n, T+1, 2)` m, cost `(n,)`) of `n` plans of `sampler` for one scene, no
    fallbacks; "vae_offset" is sampler "vae" with `prior_accel_offset` = `offset`."""
    name, base = ev.row_sampler(sampler, PlannerConfig(), offset)
    cfg = dataclasses.replace(base, sampler=name, num_samples=n, include_fallbacks=False,
                              return_candidates=True)
    p = plan(params, scene, key, cfg)
    xy = np.stack([np.asarray(p.candidates.x), np.asarray(p.candidates.y)], -1)
    return xy, np.asarray(p.candidate_costs)


def panel_stats(xy: np.ndarray, cost: np.ndarray) -> dict[str, float]:
    """Best cost, lateral spread (std of the endpoints' y, m) and mean pairwise endpoint
    distance (m, i != j) of one panel's plans."""
    spread = spread_stats(xy[None, :, -1], np.zeros(1), bins=((-math.inf, math.inf),))
    finite = cost[np.isfinite(cost)]
    return {"best_cost": float(finite.min()) if finite.size else math.inf,
            "lateral_spread": spread["lateral_spread"][0],
            "endpoint_spread": spread["endpoint_spread"][0]}


def sample_figure(checkpoint: Path, data: Path | None, out: Path, *, split: str = "val",
                  num_scenes: int = 4, num_samples: int = 16, seed: int = 0,
                  profile: str = "fast") -> dict[str, Any]:
    """Draw the figure into `out` (PNG) and return (and write next to it, `.json`) the
    panel statistics: {"split", "samplers", "scenes": [{meta..., sampler: stats}]}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dataset, _ = load_split(data, PROFILES[profile], split)
    meta = ev.split_meta(dataset, split)
    idx = pick_lane_change(meta, num_scenes, seed)
    batch = getattr(dataset, split)
    example = batch.scene(idx[0])
    params = load_planner_params(checkpoint, "all", example_scene=example)
    cols = samplers_of(params)
    offset = flowplan_accel_offset(params)
    fig, axes = plt.subplots(len(idx), len(cols), figsize=(4.4 * len(cols), 3.3 * len(idx)),
                             squeeze=False)
    cache: dict = {}
    rows = []
    for r, i in enumerate(idx):
        scene = batch.scene(i)
        bounds = scene_lane_bounds(batch.meta[i], data, cache)
        row: dict[str, Any] = {k: batch.meta[i].get(k) for k in
                               ("file", "location", "vehicle_id", "t0", "ego_speed")}
        for c, sampler in enumerate(cols):
            ax = axes[r, c]
            draw_scene(ax, scene, batch.meta[i], bounds)
            key = jax.random.fold_in(jax.random.key(seed), i)
            xy, cost = sampler_plans(params, scene, sampler, num_samples, key, offset)
            colour = COLOURS[sampler]
            for traj in xy:
                ax.plot(traj[:, 0], traj[:, 1], color=colour, lw=0.7, alpha=0.6, zorder=7)
            best = int(np.argmin(np.where(np.isfinite(cost), cost, np.inf)))
            ax.plot(xy[best, :, 0], xy[best, :, 1], color=colour, lw=2.2, zorder=8)
            stats = panel_stats(xy, cost)
            row[sampler] = stats
            ax.set_title(f"{SAMPLER_LABELS.get(sampler, sampler)}: best {stats['best_cost']:.1f}"
                         f", lateral std {stats['lateral_spread']:.2f} m\n"
                         + ax.get_title(), fontsize=7)
        rows.append(row)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    result = {"split": split, "samplers": cols, "num_samples": num_samples, "seed": seed,
              "checkpoint": str(checkpoint), "figure": str(out), "scenes": rows}
    atomic_write_json(out.with_suffix(".json"), result)
    return result


@main_guard
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.sample_figure",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="RUN/models")
    p.add_argument("--data", type=Path, default=None,
                   help="NGSIM CommonRoad folder (default: the synthetic scenes)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default="fast", choices=tuple(PROFILES),
                   help="whose data settings build the split")
    p.add_argument("--out", type=Path, default=None,
                   help="PNG (default outputs/figures/samples_lane_change_SPLIT.png)")
    args = p.parse_args(argv)
    if args.scenes < 1:
        raise ValueError(f"--scenes: must be >= 1, got {args.scenes}")
    if args.samples < 2:
        raise ValueError(f"--samples: must be >= 2 (a spread needs two), got {args.samples}")
    if not args.checkpoint.is_dir():
        raise ValueError(f"--checkpoint: no folder {args.checkpoint} (the OUT/models of "
                         "`python -m experiments.run --out OUT`)")
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data: no folder {args.data}")
    out = args.out or Path(f"outputs/figures/samples_lane_change_{args.split}.png")
    res = sample_figure(args.checkpoint, args.data, out, split=args.split,
                        num_scenes=args.scenes, num_samples=args.samples, seed=args.seed,
                        profile=args.profile)
    for row in res["scenes"]:
        print(f"{row['location']} {row['file']} veh {row['vehicle_id']} t0 {row['t0']}: " +
              "  ".join(f"{s} best {row[s]['best_cost']:.2f} lat {row[s]['lateral_spread']:.2f}"
                        for s in res["samplers"]))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
