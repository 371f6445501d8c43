"""Hand-built scenes for unit tests (importable from tests: pytest puts tests/ on sys.path)."""

from __future__ import annotations

import numpy as np

from flowplan_jax.types import (
    HISTORY_STEPS,
    HORIZON_STEPS,
    MAX_ACTORS,
    NUM_CENTERLINE_POINTS,
    NUM_MODES,
    Scene,
    Trajectory,
)


def straight_history(speed: float, y0: float = 0.0, heading: float = 0.0) -> Trajectory:
    """H+1 steps at constant speed ending at (0, y0) with the given heading."""
    h = HISTORY_STEPS
    t = np.arange(-h, 1, dtype=np.float32) * 0.1
    return Trajectory(
        x=(speed * t * np.cos(heading)).astype(np.float32),
        y=(y0 + speed * t * np.sin(heading)).astype(np.float32),
        heading=np.full(h + 1, heading, np.float32),
        speed=np.full(h + 1, speed, np.float32),
        acceleration=np.zeros(h + 1, np.float32),
        curvature=np.zeros(h + 1, np.float32),
    )


def make_scene(
    num_actors: int = 2,
    speed: float = 0.0,
    y0: float = 0.0,
    actor_xy: tuple[tuple[float, float], ...] | None = None,
) -> Scene:
    """A straight road along +x (centerline y = 0 from x = -10 to 90 m).

    Actors (the first `num_actors`) stand still at `actor_xy` (default far away), with all
    K prediction modes equal to their position and uniform probabilities.
    """
    a, k, t, p = MAX_ACTORS, NUM_MODES, HORIZON_STEPS, NUM_CENTERLINE_POINTS
    amask = np.zeros(a, bool)
    amask[:num_actors] = True
    if actor_xy is None:
        actor_xy = tuple((200.0 + 10 * i, 50.0) for i in range(num_actors))
    state = np.zeros((a, 4), np.float32)
    if num_actors:
        state[:num_actors, :2] = np.asarray(actor_xy, np.float32)[:num_actors]
    probs = np.zeros((a, k), np.float32)
    probs[amask] = 1.0 / k
    predictions = np.zeros((a, k, t, 3), np.float32)
    predictions[:, :, :, :2] = state[:, None, None, :2]
    future = np.zeros((a, t, 3), np.float32)
    future[:, :, :2] = state[:, None, :2]
    centerline = np.stack([np.linspace(-10, 90, p), np.zeros(p)], -1).astype(np.float32)
    sizes = np.zeros((a, 2), np.float32)
    sizes[amask] = (4.5, 1.8)
    fmask = np.zeros((a, t), bool)
    fmask[amask] = True
    hist = straight_history(speed, y0)
    expert_t = np.arange(t + 1, dtype=np.float32) * 0.1
    expert = Trajectory(
        x=(speed * expert_t).astype(np.float32),
        y=np.full(t + 1, y0, np.float32),
        heading=np.zeros(t + 1, np.float32),
        speed=np.full(t + 1, speed, np.float32),
        acceleration=np.zeros(t + 1, np.float32),
        curvature=np.zeros(t + 1, np.float32),
    )
    return Scene.from_fields(
        history=hist,
        history_controls=np.zeros((HISTORY_STEPS, 2), np.float32),
        ego_size=np.array([4.8, 1.9], np.float32),
        centerline=centerline,
        centerline_mask=np.ones(p, bool),
        actor_state=state,
        actor_size=sizes,
        actor_mask=amask,
        predictions=predictions,
        prediction_probs=probs,
        actor_future=future,
        actor_future_mask=fmask,
        expert=expert,
        expert_controls=np.zeros((t, 2), np.float32),
    )
