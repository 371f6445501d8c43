"""Plan one real scene from the command line and draw it.

    python -m flowplan_jax.plan --checkpoint OUT/models --data DIR \\
        --scene USA_US101-24_1_T-1.xml:VEHICLE_ID:T0 --out plan.png [--sampler flowplan]

Loads the trained models of a run, builds the ego-frame scene of (file, vehicle, t0),
plans it with `planner.plan` (jitted), prints the plan and its cost terms, and draws the
candidates coloured by cost with the chosen plan, the expert's logged future, the route
and the actors. Without `--checkpoint` only the Frenet and fallback samplers run.
A user error (bad scene id, missing file, missing or damaged model) prints one `error:`
line and exits 2 (`--debug` shows the traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.planner import SAMPLERS, PlannerConfig, plan_jit
from flowplan_jax.types import Plan, Scene


def draw_plan(scene: Scene, result: Plan, path: Path, title: str = "") -> None:
    """Candidates coloured by cost, the plan, the expert, route and actors, ego frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(10, 5))
    cl = np.asarray(scene.centerline)[np.asarray(scene.centerline_mask)]
    ax.plot(cl[:, 0], cl[:, 1], "--", color="0.6", lw=1, label="route centerline")
    if result.candidates is not None:
        xy = np.stack([np.asarray(result.candidates.x), np.asarray(result.candidates.y)], -1)
        costs = np.asarray(result.candidate_costs)
        finite = np.isfinite(costs)
        lo, hi = np.percentile(costs[finite], [2, 90]) if finite.any() else (0.0, 1.0)
        lc = LineCollection(list(xy[finite]), cmap="viridis_r", lw=0.7, alpha=0.6)
        lc.set_array(np.clip(costs[finite], lo, hi))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="planner cost (clipped to 2-90 %)")
    ex = scene.expert
    ax.plot(np.asarray(ex.x), np.asarray(ex.y), "k-", lw=2, label="expert (logged)")
    tr = result.trajectory
    ax.plot(np.asarray(tr.x), np.asarray(tr.y), "r-", lw=2.5, label="plan")
    for i in np.flatnonzero(np.asarray(scene.actor_mask)):
        x, y, h = np.asarray(scene.actor_state)[i, :3]
        length, width = np.asarray(scene.actor_size)[i]
        c, s = np.cos(h), np.sin(h)
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
        pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
        ax.fill(pts[:, 0], pts[:, 1], color="0.75", ec="0.3")
        fut = np.asarray(scene.actor_future)[i][np.asarray(scene.actor_future_mask)[i]]
        if len(fut):
            ax.plot(fut[:, 0], fut[:, 1], ":", color="0.3", lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m flowplan_jax.plan", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--checkpoint", type=Path, default=None, help="OUT/models of a run")
    parser.add_argument("--data", type=Path, default=None, help="CommonRoad folder")
    parser.add_argument("--scene", required=True, help="FILE:VEHICLE:T0")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--sampler", choices=SAMPLERS, default=None,
                        help="default: flowplan with a checkpoint, frenet_grid without")
    parser.add_argument("--num-samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    add_debug_flag(parser)
    args = parser.parse_args(argv)

    from flowplan_jax.checkpoints import load_planner_params
    from flowplan_jax.data.commonroad import read_recording
    from flowplan_jax.data.scenes import build_scene, parse_scene_id
    from flowplan_jax.paths import default_data_dir

    name, vehicle, t0 = parse_scene_id(args.scene)  # user errors: one line (main_guard)
    data = args.data or default_data_dir()
    path = data / name
    if not path.is_file():
        raise ValueError(f"--scene: no file {path}")
    scene, meta = build_scene(read_recording(path), vehicle, t0)
    scene.validate()
    sampler = args.sampler or ("flowplan" if args.checkpoint else "frenet_grid")
    params = load_planner_params(args.checkpoint, scene) if args.checkpoint else None
    config = PlannerConfig(sampler=sampler, num_samples=args.num_samples,
                           return_candidates=True)
    result = plan_jit(params, scene, jax.random.key(args.seed), config)
    print(f"scene {name} vehicle {vehicle} t0 {t0} ({meta.get('location', '?')}), "
          f"sampler {sampler}, {result.num_samples} samples + fallbacks")
    print(f"plan: candidate {int(result.index)}{' (safety fallback)' if result.is_fallback else ''}"
          f", total cost {float(result.cost):.3f}, log q {float(result.log_prob):.3f}")
    for term, value in result.cost_terms.items():
        print(f"  {term:11s} {float(value):9.3f}")
    tr = result.trajectory
    print(f"  end of plan: x {float(tr.x[-1]):.2f} m, y {float(tr.y[-1]):.2f} m, "
          f"speed {float(tr.speed[-1]):.2f} m/s (now {float(tr.speed[0]):.2f} m/s)")
    draw_plan(scene, result, args.out, f"{name} vehicle {vehicle} t0 {t0}: {sampler}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
