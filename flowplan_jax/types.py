"""Core pytrees: `Trajectory`, `Scene` and `Plan`.

Conventions (see DESIGN.md): SI units, angles in radians, the ego frame at t0 (ego at
the origin, heading +x), dt = 0.1 s, history H = 20 steps, horizon T = 20 steps.
Every array is float32 (masks are bool) with a fixed shape; ragged data is padded and
masked. `validate()` is explicit and host-side (it is never called under jit).
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax.numpy as jnp
import numpy as np

DT = 0.1  # s, the recording and planning step
HISTORY_STEPS = 20  # H: 2 s of history before t0
HORIZON_STEPS = 20  # T: 2 s plan after t0
NUM_CENTERLINE_POINTS = 64  # P
MAX_ACTORS = 16  # A
NUM_MODES = 3  # K prediction hypotheses per actor
EGO_LENGTH = 4.8  # m, default ego box when the data gives none
EGO_WIDTH = 1.9  # m

TRAJECTORY_FIELDS = ("x", "y", "heading", "speed", "acceleration", "curvature")


@flax.struct.dataclass
class Trajectory:
    """A state sequence, struct-of-arrays. Every field has shape `(..., T+1)`.

    Step 0 is the current state. Fields: x, y (m), heading (rad), speed (m/s),
    acceleration (m/s^2, longitudinal), curvature (1/m, tan(steer) / wheelbase).
    """

    x: Any
    y: Any
    heading: Any
    speed: Any
    acceleration: Any
    curvature: Any

    @property
    def xy(self) -> jnp.ndarray:
        """Positions, shape `(..., T+1, 2)`."""
        return jnp.stack([self.x, self.y], axis=-1)

    @property
    def num_steps(self) -> int:
        return self.x.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.x.shape[:-1])

    def stack(self) -> jnp.ndarray:
        """All fields stacked last, shape `(..., T+1, 6)` in `TRAJECTORY_FIELDS` order."""
        return jnp.stack([getattr(self, f) for f in TRAJECTORY_FIELDS], axis=-1)

    @classmethod
    def from_stacked(cls, arr: jnp.ndarray) -> Trajectory:
        """Inverse of `stack`: `arr` has shape `(..., T+1, 6)`."""
        return cls(**{f: arr[..., i] for i, f in enumerate(TRAJECTORY_FIELDS)})

    def __getitem__(self, idx: Any) -> Trajectory:
        """Index the batch dimensions (never the time axis)."""
        return Trajectory(**{f: getattr(self, f)[idx] for f in TRAJECTORY_FIELDS})

    def validate(self, name: str = "Trajectory", num_steps: int | None = None) -> None:
        """Raise `ValueError` naming the field on a shape mismatch or a non-finite value."""
        shape = np.shape(self.x)
        if len(shape) < 1:
            raise ValueError(f"{name}.x: expected shape (..., T+1), got {shape}")
        if num_steps is not None and shape[-1] != num_steps:
            raise ValueError(f"{name}.x: expected {num_steps} steps on the last axis, got {shape}")
        for f in TRAJECTORY_FIELDS:
            _check_array(f"{name}.{f}", getattr(self, f), shape)


@flax.struct.dataclass
class Scene:
    """One planning problem in the ego frame at t0 (ego at the origin, heading +x).

    Shapes (H history steps, T horizon steps, P centerline points, A actors,
    K prediction modes):

    - `history`: Trajectory with H+1 steps, t0-H*dt .. t0; the last step is the
      current ego state (x = y = heading = 0).
    - `history_controls`: `(H, 2)` (acceleration m/s^2, steering rad) that carried the
      ego from step i to i+1 of `history` (recovered by the dynamics inverse).
    - `ego_size`: `(2,)` length, width (m).
    - `centerline`: `(P, 2)` route centerline points (m), ordered along the driving
      direction; `centerline_mask`: `(P,)` bool, valid points first (a prefix).
    - `actor_state`: `(A, 4)` x, y (m), heading (rad), speed (m/s) at t0.
    - `actor_size`: `(A, 2)` length, width (m); `actor_mask`: `(A,)` bool.
    - `predictions`: `(A, K, T, 3)` predicted x, y, heading for steps 1..T;
      `prediction_probs`: `(A, K)`, summing to 1 over K for a valid actor, 0 for padding.
    - `actor_future`: `(A, T, 3)` logged x, y, heading for steps 1..T (metrics only);
      `actor_future_mask`: `(A, T)` bool, False where the actor is not recorded.
    - `expert`: Trajectory with T+1 steps, the logged ego future (step 0 = now).
    - `expert_controls`: `(T, 2)` controls recovered from the logged future.

    Padded entries hold zeros (never NaN) so every computation stays finite.
    """

    history: Trajectory
    history_controls: Any
    ego_size: Any
    centerline: Any
    centerline_mask: Any
    actor_state: Any
    actor_size: Any
    actor_mask: Any
    predictions: Any
    prediction_probs: Any
    actor_future: Any
    actor_future_mask: Any
    expert: Trajectory
    expert_controls: Any

    @property
    def num_actors(self) -> int:
        return self.actor_mask.shape[-1]

    @property
    def horizon(self) -> int:
        return self.expert_controls.shape[-2]

    def validate(self) -> None:
        """Check shapes, dtypes, finiteness and mask consistency of one unbatched scene.

        Raises `ValueError` naming the offending field.
        """
        h = np.shape(self.history_controls)
        if len(h) != 2 or h[1] != 2:
            raise ValueError(f"Scene.history_controls: expected shape (H, 2), got {h}")
        num_hist = h[0]
        self.history.validate("Scene.history", num_steps=num_hist + 1)
        _check_array("Scene.history_controls", self.history_controls, (num_hist, 2))
        _check_array("Scene.ego_size", self.ego_size, (2,))
        if np.any(np.asarray(self.ego_size) <= 0):
            raise ValueError("Scene.ego_size: length and width must be positive")

        p = np.shape(self.centerline)
        if len(p) != 2 or p[1] != 2:
            raise ValueError(f"Scene.centerline: expected shape (P, 2), got {p}")
        _check_array("Scene.centerline", self.centerline, (p[0], 2))
        cmask = _check_mask("Scene.centerline_mask", self.centerline_mask, (p[0],))
        n_valid = int(cmask.sum())
        if n_valid < 2:
            raise ValueError("Scene.centerline_mask: a centerline needs at least 2 valid points")
        if not np.all(cmask[:n_valid]):
            raise ValueError("Scene.centerline_mask: valid points must form a prefix")

        a = np.shape(self.actor_mask)
        if len(a) != 1:
            raise ValueError(f"Scene.actor_mask: expected shape (A,), got {a}")
        num_act = a[0]
        amask = _check_mask("Scene.actor_mask", self.actor_mask, (num_act,))
        _check_array("Scene.actor_state", self.actor_state, (num_act, 4))
        _check_array("Scene.actor_size", self.actor_size, (num_act, 2))
        if np.any(np.asarray(self.actor_size)[amask] <= 0):
            raise ValueError("Scene.actor_size: a valid actor has a non-positive length or width")

        pr = np.shape(self.predictions)
        if len(pr) != 4 or pr[0] != num_act or pr[3] != 3:
            raise ValueError(f"Scene.predictions: expected shape ({num_act}, K, T, 3), got {pr}")
        num_modes, horizon = pr[1], pr[2]
        _check_array("Scene.predictions", self.predictions, (num_act, num_modes, horizon, 3))
        probs = _check_array("Scene.prediction_probs", self.prediction_probs, (num_act, num_modes))
        if np.any(probs < 0):
            raise ValueError("Scene.prediction_probs: negative probability")
        sums = probs.sum(-1)
        if np.any(np.abs(sums[amask] - 1.0) > 1e-3):
            raise ValueError("Scene.prediction_probs: a valid actor's probabilities must sum to 1")
        if np.any(np.abs(sums[~amask]) > 1e-6):
            raise ValueError("Scene.prediction_probs: a padded actor (mask False) must have 0")

        _check_array("Scene.actor_future", self.actor_future, (num_act, horizon, 3))
        fmask = _check_mask("Scene.actor_future_mask", self.actor_future_mask, (num_act, horizon))
        if np.any(fmask[~amask]):
            raise ValueError("Scene.actor_future_mask: True for a padded actor (actor_mask False)")

        self.expert.validate("Scene.expert", num_steps=horizon + 1)
        _check_array("Scene.expert_controls", self.expert_controls, (horizon, 2))


@flax.struct.dataclass
class Plan:
    """The planner's answer for one scene.

    - `trajectory`: Trajectory, T+1 steps, the chosen plan.
    - `controls`: `(T, 2)` acceleration (m/s^2), steering (rad).
    - `cost`: scalar total planner cost; `cost_terms`: dict of scalar per-term costs.
    - `log_prob`: scalar sampler log-density of the chosen sample (nan-free; 0 where the
      sampler has no density, e.g. Frenet or a fallback).
    - `index`: int32 index of the chosen candidate; `is_fallback`: bool.
    - `candidates`: optional Trajectory `(N, T+1)` of all candidates;
      `candidate_costs`: optional `(N,)`.
    - `num_samples`: int, samples costed in total (CEM iterations summed).
    """

    trajectory: Trajectory
    controls: Any
    cost: Any
    cost_terms: Any
    log_prob: Any
    index: Any
    is_fallback: Any
    candidates: Any = None
    candidate_costs: Any = None
    num_samples: int = flax.struct.field(pytree_node=False, default=0)


def _check_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype != np.float32:
        raise ValueError(f"{name}: expected float32, got {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")
    return arr


def _check_mask(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype != np.bool_:
        raise ValueError(f"{name}: expected bool, got {arr.dtype}")
    return arr
