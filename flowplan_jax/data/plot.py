"""Draw scenes in the ego frame: lane bounds, route centerline, ego history / future, actors
(boxes, logged futures dotted, predictions thin with opacity by probability)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flowplan_jax.data.commonroad import Recording, read_recording
from flowplan_jax.data.scenes import SceneBatch
from flowplan_jax.types import Scene

__all__ = ["draw_scene", "lane_bounds_in_ego_frame", "plot_scenes", "scene_lane_bounds"]


def lane_bounds_in_ego_frame(recording: Recording, vehicle_id: int, t0: int) -> list[np.ndarray]:
    """Every lanelet bound `(N, 2)` of `recording` in the ego frame of (vehicle, t0)."""
    track = recording.vehicles[vehicle_id]
    k0 = int(np.flatnonzero(track.time == t0)[0])
    ox, oy, th = float(track.x[k0]), float(track.y[k0]), float(track.orientation[k0])
    c, s = math.cos(th), math.sin(th)
    out = []
    for lanelet in recording.lanelets.values():
        for bound in (lanelet.left, lanelet.right):
            dx, dy = bound[:, 0] - ox, bound[:, 1] - oy
            out.append(np.stack([c * dx + s * dy, -s * dx + c * dy], -1))
    return out


def _box(ax, x: float, y: float, heading: float, length: float, width: float, **kw) -> None:
    from matplotlib.patches import Polygon

    c, s = math.cos(heading), math.sin(heading)
    corners = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * [length, width]
    rot = corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.add_patch(Polygon(rot, closed=True, **kw))


def draw_scene(ax, scene: Scene, meta: dict, bounds: list[np.ndarray] | None) -> None:
    """One scene on a matplotlib axis in the ego frame (metres): lane `bounds` (or none),
    route centerline, actors with predictions and logged futures, ego history and the
    expert's future (labels, drawn for the reader), title from `meta`."""
    for b in bounds or []:
        ax.plot(b[:, 0], b[:, 1], color="0.65", lw=0.8, zorder=1)
    cm = np.asarray(scene.centerline_mask)
    cl = np.asarray(scene.centerline)[cm]
    ax.plot(cl[:, 0], cl[:, 1], "--", color="tab:blue", lw=1.2, label="route centerline", zorder=2)
    amask = np.asarray(scene.actor_mask)
    for i in np.flatnonzero(amask):
        st = scene.actor_state[i]
        _box(ax, st[0], st[1], st[2], *scene.actor_size[i], fc="tab:orange", ec="k", lw=0.5,
             alpha=0.8, zorder=4)
        for k in range(scene.predictions.shape[1]):
            pr = scene.predictions[i, k]
            ax.plot(pr[:, 0], pr[:, 1], color="tab:red", lw=0.8,
                    alpha=0.3 + 0.7 * float(scene.prediction_probs[i, k]), zorder=3)
        fm = np.asarray(scene.actor_future_mask[i])
        fut = np.asarray(scene.actor_future[i])[fm]
        ax.plot(fut[:, 0], fut[:, 1], ":", color="k", lw=0.8, zorder=3)
    hist, exp = scene.history, scene.expert
    ax.plot(hist.x, hist.y, "-", color="0.2", lw=2.0, label="ego history", zorder=5)
    ax.plot(exp.x, exp.y, "-", color="tab:green", lw=2.0, label="expert future", zorder=5)
    _box(ax, 0.0, 0.0, 0.0, *scene.ego_size, fc="tab:green", ec="k", lw=0.8, zorder=6)
    xmax = max(40.0, float(np.max(cl[:, 0])) + 5.0)
    ax.set_xlim(-25.0, xmax)
    half = 0.5 * (xmax + 25.0) * 0.6
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    title = (f"{meta.get('benchmark_id', meta.get('file'))} veh {meta.get('vehicle_id')} "
             f"t0={meta.get('t0')}\nv0={meta.get('ego_speed', 0.0):.1f} m/s, "
             f"{int(amask.sum())} actors" + (", lane change" if meta.get("lane_change") else ""))
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=7)


def scene_lane_bounds(meta: dict, data_dir: str | Path | None,
                      cache: dict[str, Recording] | None = None) -> list[np.ndarray] | None:
    """The lanelet bounds of a snippet's file in its ego frame (`lane_bounds_in_ego_frame`),
    None for a synthetic snippet or without `data_dir`; `cache` keeps read recordings."""
    if data_dir is None or meta.get("file", "synthetic") == "synthetic":
        return None
    cache = {} if cache is None else cache
    name = meta["file"]
    if name not in cache:
        cache[name] = read_recording(Path(data_dir) / name)
    return lane_bounds_in_ego_frame(cache[name], meta["vehicle_id"], meta["t0"])


def plot_scenes(
    batch: SceneBatch,
    indices: list[int],
    out: str | Path,
    *,
    data_dir: str | Path | None = None,
    columns: int = 3,
) -> Path:
    """Draw `batch.scene(i)` for `i` in `indices` into a PNG at `out` (returned).

    With `data_dir`, the lanelet bounds of each scene's file are drawn too.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = max(1, math.ceil(len(indices) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(5.2 * columns, 3.6 * rows), squeeze=False)
    recordings: dict[str, Recording] = {}
    for ax, i in zip(axes.ravel(), indices, strict=False):
        meta = batch.meta[i]
        bounds = scene_lane_bounds(meta, data_dir, recordings)
        draw_scene(ax, batch.scene(i), meta, bounds)
    for ax in axes.ravel()[len(indices):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
