"""Figures of a trained sigma-VAE (paper appendix "sigma-VAE Latent Space").

    python -m flowplan_jax.models.vae_figures --model RUN/model --out DIR [--data DIR]

writes
- `vae_gaussian_samples.png`: decoded z ~ N(0, I) samples for a few real scenes, rolled out
  with the bicycle model from the expert's current state and coloured by planner cost
  (`costs.batched_planner_cost`), with the route centerline, the actors at t0 and the
  expert's logged future;
- `vae_interpolation.png`: linear interpolation between the latents of two dataset
  trajectories (both encoded and decoded with the first snippet's context), trajectories in
  x-y, heading and speed over time, red (first) to blue (second).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.costs import batched_planner_cost
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.models.vae import VAEModel, decode, encode, load_vae, vae_context
from flowplan_jax.types import DT, Scene

__all__ = ["gaussian_samples_figure", "interpolation_figure", "main", "pick_scenes"]


def _scene(batch: Any, i: int) -> Scene:
    scenes = getattr(batch, "scenes", batch)
    return jax.tree.map(lambda a: np.asarray(a)[i], scenes)


def pick_scenes(batch: Any, num: int, seed: int = 0) -> list[int]:
    """`num` scene indices spread over the ego speed range (so the panels differ)."""
    scenes = getattr(batch, "scenes", batch)
    speed = np.asarray(scenes.history.speed)[:, -1]
    order = np.argsort(speed)
    rng = np.random.default_rng(seed)
    qs = np.linspace(0.15, 0.9, num)
    picks = [int(order[min(len(order) - 1, int(q * len(order)) + rng.integers(0, 3))])
             for q in qs]
    return list(dict.fromkeys(picks))


def _actor_boxes(ax, scene: Scene) -> None:
    from matplotlib.patches import Polygon

    for a in range(np.shape(scene.actor_mask)[0]):
        if not bool(scene.actor_mask[a]):
            continue
        x, y, th, _ = np.asarray(scene.actor_state[a], np.float64)
        length, width = np.asarray(scene.actor_size[a], np.float64)
        c, s = np.cos(th), np.sin(th)
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
        ax.add_patch(Polygon(pts, closed=True, fc="0.75", ec="0.3", lw=0.6, zorder=1))


def gaussian_samples_figure(
    model: VAEModel, batch: Any, indices: list[int], path: str | Path, *,
    num_samples: int = 256, key: jax.Array, bicycle: BicycleConfig | None = None,
) -> list[dict[str, float]]:
    """Decode N(0, I) samples per scene, colour by planner cost; save a PNG.

    Returns per-scene stats (min / median / max cost, fraction of samples within 0.5 m of
    the expert at 2 s) for the caller's log.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    bicycle = BicycleConfig() if bicycle is None else bicycle
    fig, axes = plt.subplots(len(indices), 1, figsize=(11, 3.2 * len(indices)), squeeze=False)
    stats = []
    keys = jax.random.split(key, len(indices))
    for ax, i, k in zip(axes[:, 0], indices, keys, strict=True):
        scene = _scene(batch, i)
        ctx = vae_context(scene)
        z = jax.random.normal(k, (num_samples, model.config.latent_dim))
        controls = decode(model, z, jnp.broadcast_to(ctx, (num_samples, *ctx.shape)))
        s0 = initial_state_from(scene.expert, 0)
        trajs = rollout_bicycle(jnp.broadcast_to(s0, (num_samples, 6)), controls, bicycle)
        cost, _ = batched_planner_cost(trajs, scene)
        cost = np.asarray(cost)
        xy = np.asarray(trajs.xy)
        order = np.argsort(-cost)  # cheapest drawn last (on top)
        lo, hi = np.percentile(cost, [2, 98])
        lc = LineCollection(xy[order], array=np.clip(cost[order], lo, hi), cmap="coolwarm",
                            linewidths=0.8, alpha=0.7, zorder=2)
        ax.add_collection(lc)
        cl = np.asarray(scene.centerline)[np.asarray(scene.centerline_mask)]
        ax.plot(cl[:, 0], cl[:, 1], "--", color="0.4", lw=1.0, label="route centerline",
                zorder=1)
        _actor_boxes(ax, scene)
        exp = np.asarray(scene.expert.xy)
        ax.plot(exp[:, 0], exp[:, 1], "k-", lw=2.0, label="expert (logged)", zorder=3)
        hist = np.asarray(scene.history.xy)
        ax.plot(hist[:, 0], hist[:, 1], color="0.2", lw=1.5, ls=":", label="history",
                zorder=3)
        allx = np.concatenate([xy[..., 0].ravel(), exp[:, 0], hist[:, 0]])
        ally = np.concatenate([xy[..., 1].ravel(), exp[:, 1], hist[:, 1]])
        ax.set_xlim(allx.min() - 3, allx.max() + 3)
        ax.set_ylim(min(ally.min(), -4) - 2, max(ally.max(), 4) + 2)
        ax.set_aspect("equal")
        v0 = float(np.asarray(scene.history.speed)[-1])
        meta = getattr(batch, "meta", None)
        name = meta[i].get("file", "") if meta else ""
        ax.set_title(f"{name} #{i}: v0 = {v0:.1f} m/s, {num_samples} samples z ~ N(0, I)",
                     fontsize=9)
        ax.set_xlabel("x (m, ego frame)")
        ax.set_ylabel("y (m)")
        fig.colorbar(lc, ax=ax, label="planner cost", fraction=0.03, pad=0.01)
        ax.legend(loc="upper left", fontsize=7)
        err = np.linalg.norm(xy[:, -1] - exp[-1], axis=-1)
        stats.append({"index": int(i), "cost_min": float(cost.min()),
                      "cost_median": float(np.median(cost)), "cost_max": float(cost.max()),
                      "frac_within_0.5m_of_expert_2s": float(np.mean(err < 0.5))})
    fig.suptitle("sigma-VAE: decoded N(0, I) samples coloured by planner cost")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return stats


def interpolation_figure(
    model: VAEModel, batch: Any, pairs: list[tuple[int, int]], path: str | Path, *,
    num_steps: int = 9, bicycle: BicycleConfig | None = None,
) -> None:
    """Linear interpolation z = (1 - a) z_i + a z_j between the encoder means of two dataset
    trajectories (x_i and x_j, both encoded and decoded with snippet i's context, so the
    ends reconstruct the two experts from i's state); one row per pair (x-y, heading,
    speed), dashed: the experts' own controls rolled out from i's state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bicycle = BicycleConfig() if bicycle is None else bicycle
    fig, axes = plt.subplots(len(pairs), 3, figsize=(14, 3.4 * len(pairs)), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1, 1]})
    cmap = plt.get_cmap("coolwarm_r")  # red (a = 0) -> blue (a = 1)
    for row, (i, j) in zip(axes, pairs, strict=True):
        si, sj = _scene(batch, i), _scene(batch, j)
        ci = vae_context(si)
        zi, _ = encode(model, si.expert_controls, ci)
        zj, _ = encode(model, sj.expert_controls, ci)  # both latents under context i
        alphas = jnp.linspace(0.0, 1.0, num_steps)
        z = (1 - alphas[:, None]) * zi + alphas[:, None] * zj
        controls = decode(model, z, jnp.broadcast_to(ci, (num_steps, *ci.shape)))
        s0 = initial_state_from(si.expert, 0)
        trajs = rollout_bicycle(jnp.broadcast_to(s0, (num_steps, 6)), controls, bicycle)
        t = np.arange(trajs.num_steps) * DT
        refs = rollout_bicycle(jnp.stack([s0, s0]),
                               jnp.stack([si.expert_controls, sj.expert_controls]), bicycle)
        for n, col in ((0, "darkred"), (1, "navy")):
            row[0].plot(refs.x[n], refs.y[n], ls="--", color=col, lw=1.0)
            row[1].plot(t, np.degrees(np.asarray(refs.heading[n])), ls="--", color=col, lw=1.0)
            row[2].plot(t, refs.speed[n], ls="--", color=col, lw=1.0)
        for n in range(num_steps):
            col = cmap(n / max(1, num_steps - 1))
            row[0].plot(trajs.x[n], trajs.y[n], color=col, lw=1.6)
            row[1].plot(t, np.degrees(np.asarray(trajs.heading[n])), color=col, lw=1.4)
            row[2].plot(t, trajs.speed[n], color=col, lw=1.4)
        row[0].set_title(f"z = enc(x_{i}) (red) -> enc(x_{j}) (blue), both with the context "
                         f"of {i}; dashed: the two experts' controls rolled out", fontsize=9)
        row[0].set_xlabel("x (m)")
        row[0].set_ylabel("y (m)")
        row[1].set_title("heading theta (deg)", fontsize=9)
        row[2].set_title("speed (m/s)", fontsize=9)
        for ax in row[1:]:
            ax.set_xlabel("t (s)")
        row[0].grid(alpha=0.3)
    fig.suptitle("sigma-VAE latent interpolation (decoded and rolled out)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _interp_pairs(model: VAEModel, batch: Any, num: int) -> list[tuple[int, int]]:
    """Pairs of snippets with similar speed that differ visibly: the first pair by the
    lateral end offset of the expert (e.g. lane keeping vs a lane change), the others by
    the distance of their latents."""
    scenes = getattr(batch, "scenes", batch)
    ctx = vae_context(scenes)
    z, _ = encode(model, jnp.asarray(scenes.expert_controls), ctx)
    z = np.asarray(z)
    speed = np.asarray(scenes.history.speed)[:, -1]
    y_end = np.asarray(scenes.expert.y)[:, -1]
    # Skip tracking glitches (implausible heading swings) when picking partners.
    plausible = (np.abs(np.asarray(scenes.expert.heading)).max(-1) < np.radians(15.0)) & (
        np.abs(y_end) < 4.0)
    pairs = []
    for n, q in enumerate(np.linspace(0.3, 0.8, num)):
        i = int(np.argsort(speed)[int(q * (len(speed) - 1))])
        near = (np.abs(speed - speed[i]) < 2.0) & plausible
        score = np.abs(y_end - y_end[i]) if n == 0 else np.linalg.norm(z - z[i], axis=-1)
        pairs.append((i, int(np.argmax(np.where(near, score, -1.0)))))
    return pairs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowplan_jax.models.vae_figures",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="folder written by models.vae.save_vae")
    p.add_argument("--data", default=None, help="NGSIM folder (default: paths)")
    p.add_argument("--out", required=True, help="output folder for the PNGs")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--num-scenes", type=int, default=3)
    p.add_argument("--num-samples", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from flowplan_jax.data.dataset import load_cli_dataset

    model = load_vae(args.model)
    batch = getattr(load_cli_dataset(args.data), args.split)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    idx = pick_scenes(batch, args.num_scenes, args.seed)
    stats = gaussian_samples_figure(model, batch, idx, out / "vae_gaussian_samples.png",
                                    num_samples=args.num_samples,
                                    key=jax.random.PRNGKey(args.seed))
    interpolation_figure(model, batch, _interp_pairs(model, batch, 2),
                         out / "vae_interpolation.png")
    for s in stats:
        print(s)
    print(f"wrote {out / 'vae_gaussian_samples.png'} and {out / 'vae_interpolation.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
