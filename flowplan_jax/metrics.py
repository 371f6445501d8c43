"""Motion-planning metrics of the paper's table "Motion Planning Metrics".

Every metric takes a `Trajectory` with batch shape `(...)` (e.g. `(N,)` candidates or none)
and, where needed, ONE unbatched `Scene`; vmap over scenes (`jax.vmap(f, in_axes=(0, 0))`).
Pure `jax.numpy`, jit-compatible, finite for finite input.

Conventions (see `dynamics`): step 0 of a trajectory is the current state; for t >= 1,
`acceleration[t]` is the control over step t-1 -> t and `curvature[t] = tan(steer) / L`.
Positions x, y are the centre of the vehicle box (the same point as the actors' logged
positions), so boxes are centred on them.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

from flowplan_jax import geometry
from flowplan_jax.types import DT, Scene, Trajectory

__all__ = [
    "DEFAULT_COLLISION_TIMES",
    "average_jerk",
    "average_lateral_acceleration",
    "best_of_n_curve",
    "collision_at",
    "planning_metrics",
    "progress",
]

DEFAULT_COLLISION_TIMES = (0.5, 1.0, 1.5, 2.0)  # s


def _check_traj(traj: Trajectory, name: str = "traj") -> None:
    if not isinstance(traj, Trajectory):
        raise ValueError(f"{name}: expected a Trajectory, got {type(traj).__name__}")
    if jnp.ndim(traj.x) < 1 or jnp.shape(traj.x)[-1] < 2:
        shape = jnp.shape(traj.x)
        raise ValueError(f"{name}.x: expected shape (..., T+1) with T >= 1, got {shape}")


def average_jerk(traj: Trajectory, dt: float = DT) -> jnp.ndarray:
    """Mean absolute jerk (m/s^3): `mean_t |a[t+1] - a[t]| / dt` over the T differences.

    Includes the step from the current (measured) acceleration to the first control.

    Args:
      traj: Trajectory `(..., T+1)`.
      dt: step (s).

    Returns:
      `(...)` m/s^3.
    """
    _check_traj(traj)
    return jnp.mean(jnp.abs(jnp.diff(traj.acceleration, axis=-1)), axis=-1) / dt


def average_lateral_acceleration(traj: Trajectory) -> jnp.ndarray:
    """Mean absolute lateral acceleration (m/s^2): `mean_{t=1..T} |v[t]^2 * kappa[t]|`.

    Averaged over the planned steps 1..T (step 0 is the same for every sampler).

    Args:
      traj: Trajectory `(..., T+1)`.

    Returns:
      `(...)` m/s^2.
    """
    _check_traj(traj)
    v = traj.speed[..., 1:]
    return jnp.mean(jnp.abs(v * v * traj.curvature[..., 1:]), axis=-1)


def progress(traj: Trajectory, scene: Scene) -> jnp.ndarray:
    """Progress along the route (m): `s(x_T, y_T) - s(x_0, y_0)` on `scene.centerline`.

    `s` is the arc length of the closest centerline point (`geometry.project_to_centerline`,
    ends extrapolated), so driving backwards along the route gives a negative value.

    Args:
      traj: Trajectory `(..., T+1)`; scene: one unbatched Scene.

    Returns:
      `(...)` m.
    """
    _check_traj(traj)
    ends = jnp.stack([traj.xy[..., 0, :], traj.xy[..., -1, :]], axis=-2)  # (..., 2, 2)
    s, _ = geometry.project_to_centerline(ends, scene.centerline, scene.centerline_mask)
    return s[..., 1] - s[..., 0]


def _time_steps(times: Sequence[float], horizon: int, dt: float) -> tuple[int, ...]:
    steps = []
    for t in times:
        k = round(float(t) / dt)
        if abs(k * dt - float(t)) > 1e-6 or not 1 <= k <= horizon:
            raise ValueError(
                f"collision_at: time {t} s is not a step k * {dt} s with 1 <= k <= {horizon}"
            )
        steps.append(k)
    return tuple(steps)


def collision_at(
    traj: Trajectory,
    scene: Scene,
    times: Sequence[float] = DEFAULT_COLLISION_TIMES,
    dt: float = DT,
) -> jnp.ndarray:
    """Whether the plan has collided with a logged actor by each time in `times`.

    The ego box (`scene.ego_size`, centred on x, y, along `heading`) at step k is tested
    against every valid actor box (`actor_size`) at its logged pose `actor_future[:, k-1]`
    (valid where `actor_mask & actor_future_mask`) with `geometry.boxes_overlap`; the result
    for time t is True if an overlap occurs at any step 1..t/dt (step 0, the recorded
    present, is not counted).

    Args:
      traj: Trajectory `(..., T'+1)` with T' >= the scene horizon T (steps past T unused).
      scene: one unbatched Scene.
      times: static, each a multiple k * dt (s) with 1 <= k <= T.
      dt: step (s).

    Returns:
      `(..., len(times))` bool.
    """
    _check_traj(traj)
    horizon = scene.actor_future.shape[-2]
    if traj.num_steps < horizon + 1:
        raise ValueError(
            f"collision_at: traj has {traj.num_steps} steps, the scene needs {horizon + 1}"
        )
    steps = _time_steps(times, horizon, dt)
    heading = traj.heading[..., 1 : horizon + 1]
    ego = geometry.box_corners(
        traj.xy[..., 1 : horizon + 1, :],
        heading,
        jnp.broadcast_to(scene.ego_size[0], heading.shape),
        jnp.broadcast_to(scene.ego_size[1], heading.shape),
    )  # (..., T, 4, 2)
    fut = scene.actor_future  # (A, T, 3)
    size = jnp.broadcast_to(scene.actor_size[:, None, :], fut.shape[:-1] + (2,))
    actors = geometry.box_corners(fut[..., :2], fut[..., 2], size[..., 0], size[..., 1])
    # (A, T, 4, 2)
    batch = ego.shape[:-3]
    actors = jnp.broadcast_to(actors, batch + actors.shape)
    overlap = geometry.boxes_overlap(ego[..., None, :, :, :], actors)  # (..., A, T)
    valid = scene.actor_mask[:, None] & scene.actor_future_mask  # (A, T)
    hit = jnp.any(overlap & jnp.broadcast_to(valid, overlap.shape), axis=-2)  # (..., T)
    hit_by = jax.lax.cummax(hit.astype(jnp.int32), axis=hit.ndim - 1) > 0
    return hit_by[..., jnp.asarray([k - 1 for k in steps])]


def best_of_n_curve(costs: jnp.ndarray, ns: Sequence[int]) -> jnp.ndarray:
    """Best (lowest) cost among the first n samples, for each n in `ns`.

    Args:
      costs: `(..., N)` per-sample costs, in sampling order.
      ns: static sample counts, each 1 <= n <= N.

    Returns:
      `(..., len(ns))`, non-increasing along the last axis when `ns` is increasing.
    """
    costs = jnp.asarray(costs)
    if costs.ndim < 1:
        raise ValueError(f"best_of_n_curve: costs must have shape (..., N), got {costs.shape}")
    num = costs.shape[-1]
    ns = tuple(int(n) for n in ns)
    if not ns or any(not 1 <= n <= num for n in ns):
        raise ValueError(f"best_of_n_curve: every n must be in [1, {num}], got {ns}")
    running = jax.lax.cummin(costs, axis=costs.ndim - 1)
    return running[..., jnp.asarray([n - 1 for n in ns])]


def planning_metrics(
    traj: Trajectory,
    scene: Scene,
    times: Sequence[float] = DEFAULT_COLLISION_TIMES,
    dt: float = DT,
) -> dict[str, jnp.ndarray]:
    """All table metrics of one plan (or a batch of plans) in one scene.

    Returns:
      dict with "jerk" (m/s^3), "lateral_acceleration" (m/s^2), "progress" (m), each `(...)`,
      and "collision_<t>s" (bool `(...)`) for each t in `times` ("collision_1.0s").
    """
    out = {
        "jerk": average_jerk(traj, dt),
        "lateral_acceleration": average_lateral_acceleration(traj),
        "progress": progress(traj, scene),
    }
    hits = collision_at(traj, scene, times, dt)
    for i, t in enumerate(times):
        out[f"collision_{float(t):.1f}s"] = hits[..., i]
    return out
