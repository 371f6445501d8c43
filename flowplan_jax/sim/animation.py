"""Top-down GIF of one simulated log-replay episode (matplotlib + pillow).

Per frame (a simulated step, at most `max_frames`, evenly subsampled): the lane options
(route lane thick grey, side lanes thin), the other vehicles as boxes (the simulated ones:
reactive agents move), the ego box (red), its candidate paths (thin, when the rollout has
them) and its chosen plan (red line), in a window that follows the ego. Written with
`matplotlib.animation.PillowWriter`; small figure and dpi keep a 60-frame GIF near 1 MB.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flowplan_jax.sim.replay import YAW_STEPS, Episode, Rollout

__all__ = ["write_gif"]


def _box(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    pts = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5], [0.5, 0.5]])
    pts = pts * [length, width]
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], -1)


def write_gif(
    path: Path,
    episode: Episode,
    rollout: Rollout,
    *,
    title: str = "",
    max_frames: int = 60,
    max_candidates: int = 48,
    dpi: int = 60,
    window: tuple[float, float] = (-30.0, 70.0),
    fps: int = 10,
) -> int:
    """Write the GIF of one unbatched episode / rollout (numpy); returns the frame count.

    `window`: metres behind / ahead of the ego along the episode x axis shown.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    ep = episode
    n = int(np.sum(np.asarray(ep.step_valid)))
    steps = np.unique(np.linspace(0, n, min(max_frames, n + 1)).round().astype(int))
    states = np.asarray(rollout.states)
    xyh = np.asarray(rollout.actor_xyh if rollout.actor_xyh is not None else ep.actor_xyh)
    present = np.asarray(
        rollout.actor_present if rollout.actor_present is not None else ep.actor_present
    )
    size = np.asarray(ep.actor_size)
    lanes = [np.asarray(ep.route)[np.asarray(ep.route_mask)]]
    if ep.side_routes is not None:
        for i in range(2):
            m = np.asarray(ep.side_routes_mask)[i]
            if m.sum() >= 2:
                lanes.append(np.asarray(ep.side_routes)[i][m])
    plans = np.asarray(rollout.plans)
    cands = None if rollout.candidates is None else np.asarray(rollout.candidates)
    fig, ax = plt.subplots(figsize=(7.0, 2.6))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for k in steps:
            ax.clear()
            ex, ey, eh = states[k, 0], states[k, 1], states[k, 2]
            for j, line in enumerate(lanes):
                ax.plot(line[:, 0], line[:, 1], color="0.75", lw=5 if j == 0 else 2,
                        alpha=0.6, zorder=0)
            col = YAW_STEPS - 1 + k
            for i in np.flatnonzero(present[:, col]):
                b = _box(*xyh[i, col], *size[i])
                ax.fill(b[:, 0], b[:, 1], color="tab:blue", alpha=0.7, zorder=2)
            ks = min(k, plans.shape[0] - 1)
            if cands is not None:
                sub = cands[ks][:: max(1, cands.shape[1] // max_candidates)]
                for c in sub:
                    ax.plot(c[:, 0], c[:, 1], color="0.4", lw=0.4, alpha=0.5, zorder=1)
            ax.plot(plans[ks, :, 0], plans[ks, :, 1], color="tab:red", lw=1.5, zorder=3)
            b = _box(ex, ey, eh, *np.asarray(ep.ego_size))
            ax.fill(b[:, 0], b[:, 1], color="tab:red", zorder=4)
            ax.set_xlim(ex + window[0], ex + window[1])
            half = 0.5 * (window[1] - window[0]) * 2.6 / 7.0
            ax.set_ylim(ey - half, ey + half)
            ax.set_aspect("equal", adjustable="box")
            ax.set_title(f"{title}  t = {k * 0.1:.1f} s  v = {states[k, 3]:.1f} m/s",
                         fontsize=8)
            ax.tick_params(labelsize=6)
            writer.grab_frame()
    plt.close(fig)
    return len(steps)
