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


NUM_SIDE_LANES = 2  # the lane options beside the current lane: left, right
SIDE_LANE_NAMES = ("left", "right")

OBSERVATION_FIELDS = (
    "history", "history_controls", "ego_size", "centerline", "centerline_mask", "side_lanes",
    "side_lanes_mask", "speed_limit", "actor_state", "actor_size", "actor_mask", "predictions",
    "prediction_probs",
)
LABEL_FIELDS = ("expert", "expert_controls", "actor_future", "actor_future_mask")


@flax.struct.dataclass
class Observation:
    """What a planner on the car may read at t0, in the ego frame (ego at the origin, +x).

    Every field is a function of the map and of the recording up to and including t0:
    nothing here is derived from the ego's or the actors' logged future. Shapes (H history
    steps, T horizon steps, P lane points, A actors, K prediction modes):

    - `history`: Trajectory with H+1 steps, t0-H*dt .. t0; the last step is the
      current ego state (x = y = heading = 0).
    - `history_controls`: `(H, 2)` (acceleration m/s^2, steering rad) that carried the
      ego from step i to i+1 of `history` (recovered by the dynamics inverse).
    - `ego_size`: `(2,)` length, width (m).
    - `centerline`: `(P, 2)` the reference line of the lane the ego occupies at t0,
      continued through its successors (the route), ordered along the driving direction;
      `centerline_mask`: `(P,)` bool, valid points first (a prefix).
    - `side_lanes`: `(2, P, 2)` the reference lines of the adjacent same-direction lanes
      (left, right; the lane options), sampled like `centerline`; `side_lanes_mask`:
      `(2, P)` bool, a prefix per lane, all False where there is no such lane.
    - `speed_limit`: `()` m/s from the map at the ego's lanelet, 0 where the map gives none.
    - `actor_state`: `(A, 4)` x, y (m), heading (rad), speed (m/s) at t0.
    - `actor_size`: `(A, 2)` length, width (m); `actor_mask`: `(A,)` bool.
    - `predictions`: `(A, K, T, 3)` predicted x, y, heading for steps 1..T;
      `prediction_probs`: `(A, K)`, summing to 1 over K for a valid actor, 0 for padding.

    Padded entries hold zeros (never NaN) so every computation stays finite.
    """

    history: Trajectory
    history_controls: Any
    ego_size: Any
    centerline: Any
    centerline_mask: Any
    side_lanes: Any
    side_lanes_mask: Any
    speed_limit: Any
    actor_state: Any
    actor_size: Any
    actor_mask: Any
    predictions: Any
    prediction_probs: Any

    @property
    def num_actors(self) -> int:
        return self.actor_mask.shape[-1]

    @property
    def horizon(self) -> int:
        """T, the prediction horizon (steps)."""
        return self.predictions.shape[-2]

    @property
    def lanes(self) -> jnp.ndarray:
        """All lane options `(..., 3, P, 2)`: current (the route), left, right."""
        return jnp.concatenate([self.centerline[..., None, :, :], self.side_lanes], axis=-3)

    @property
    def lanes_mask(self) -> jnp.ndarray:
        """Masks of `lanes`, `(..., 3, P)` bool."""
        return jnp.concatenate([self.centerline_mask[..., None, :], self.side_lanes_mask], -2)

    def validate(self) -> None:
        """Check shapes, dtypes, finiteness and mask consistency of one unbatched observation.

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
        _check_prefix("Scene.centerline_mask", cmask, required=True)
        _check_array("Scene.side_lanes", self.side_lanes, (NUM_SIDE_LANES, p[0], 2))
        smask = _check_mask("Scene.side_lanes_mask", self.side_lanes_mask, (NUM_SIDE_LANES, p[0]))
        for i, name in enumerate(SIDE_LANE_NAMES):
            _check_prefix(f"Scene.side_lanes_mask[{i}] ({name})", smask[i], required=False)
        limit = _check_array("Scene.speed_limit", self.speed_limit, ())
        if limit < 0:
            raise ValueError(f"Scene.speed_limit: must be >= 0 (0 = unknown), got {limit}")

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


@flax.struct.dataclass
class Labels:
    """What happened after t0: training targets and metrics only, never planner inputs.

    - `expert`: Trajectory with T+1 steps, the logged ego future (step 0 = now).
    - `expert_controls`: `(T, 2)` controls recovered from the logged future.
    - `actor_future`: `(A, T, 3)` logged x, y, heading for steps 1..T;
      `actor_future_mask`: `(A, T)` bool, False where the actor is not recorded.
    """

    expert: Trajectory
    expert_controls: Any
    actor_future: Any
    actor_future_mask: Any

    def validate(self, observation: Observation) -> None:
        """Check shapes against `observation` (A, T); raise `ValueError` naming the field."""
        num_act = np.shape(observation.actor_mask)[0]
        horizon = np.shape(observation.predictions)[2]
        amask = np.asarray(observation.actor_mask)
        _check_array("Scene.actor_future", self.actor_future, (num_act, horizon, 3))
        fmask = _check_mask("Scene.actor_future_mask", self.actor_future_mask, (num_act, horizon))
        if np.any(fmask[~amask]):
            raise ValueError("Scene.actor_future_mask: True for a padded actor (actor_mask False)")
        self.expert.validate("Scene.expert", num_steps=horizon + 1)
        _check_array("Scene.expert_controls", self.expert_controls, (horizon, 2))


def _forward(part: str, name: str) -> property:
    return property(lambda self: getattr(getattr(self, part), name), doc=f"`{part}.{name}`")


@flax.struct.dataclass
class Scene:
    """One planning problem: the planner's `observation` and the `labels` of what followed.

    The planner (`planner.plan`, the samplers, the scene encoder, the fallbacks) reads only
    `observation`; metrics and training targets read `labels`. Every field of either part
    is also readable on the Scene itself (`scene.centerline`, `scene.expert`), and
    `scene.replace(field=value)` routes each field to its part. See `Observation` and
    `Labels` for shapes and units.
    """

    observation: Observation
    labels: Labels

    @property
    def num_actors(self) -> int:
        return self.observation.num_actors

    @property
    def horizon(self) -> int:
        return self.observation.horizon

    @property
    def lanes(self) -> jnp.ndarray:
        return self.observation.lanes

    @property
    def lanes_mask(self) -> jnp.ndarray:
        return self.observation.lanes_mask

    @classmethod
    def from_fields(cls, **fields: Any) -> Scene:
        """A Scene from its observation and label fields given by name (see the two parts).

        `side_lanes`, `side_lanes_mask` default to "no side lanes" and `speed_limit` to 0
        (unknown), shaped after `centerline` (batch axes included); every other field is
        required. Raises `ValueError` naming missing or unknown fields.
        """
        fields = dict(fields)
        centerline = fields.get("centerline")
        if centerline is not None:
            lead = tuple(np.shape(centerline)[:-2])
            num_pts = np.shape(centerline)[-2]
            xp = np if isinstance(centerline, np.ndarray) else jnp
            defaults = {
                "side_lanes": xp.zeros((*lead, NUM_SIDE_LANES, num_pts, 2), np.float32),
                "side_lanes_mask": xp.zeros((*lead, NUM_SIDE_LANES, num_pts), bool),
                "speed_limit": xp.zeros(lead, np.float32),
            }
            for name, value in defaults.items():
                if fields.get(name) is None:
                    fields[name] = value
        missing = [f for f in OBSERVATION_FIELDS + LABEL_FIELDS if f not in fields]
        unknown = sorted(set(fields) - set(OBSERVATION_FIELDS) - set(LABEL_FIELDS))
        if missing or unknown:
            raise ValueError(f"Scene.from_fields: missing {missing}, unknown {unknown}")
        return cls(
            observation=Observation(**{f: fields[f] for f in OBSERVATION_FIELDS}),
            labels=Labels(**{f: fields[f] for f in LABEL_FIELDS}),
        )

    def replace_fields(self, **updates: Any) -> Scene:
        """A copy with the given fields replaced (observation and label fields by name).

        Also bound as `Scene.replace` (flax's generated `replace` knows only the two parts).
        """
        obs = {k: v for k, v in updates.items() if k in OBSERVATION_FIELDS}
        lab = {k: v for k, v in updates.items() if k in LABEL_FIELDS}
        parts = {k: v for k, v in updates.items() if k in ("observation", "labels")}
        unknown = set(updates) - set(obs) - set(lab) - set(parts)
        if unknown:
            raise ValueError(f"Scene.replace: unknown fields {sorted(unknown)}")
        observation = parts.get("observation", self.observation)
        labels = parts.get("labels", self.labels)
        return Scene(
            observation=observation.replace(**obs) if obs else observation,
            labels=labels.replace(**lab) if lab else labels,
        )

    def validate(self) -> None:
        """Check shapes, dtypes, finiteness and mask consistency of one unbatched scene.

        Raises `ValueError` naming the offending field.
        """
        self.observation.validate()
        self.labels.validate(self.observation)


Scene.replace = Scene.replace_fields
for _name in OBSERVATION_FIELDS:
    setattr(Scene, _name, _forward("observation", _name))
for _name in LABEL_FIELDS:
    setattr(Scene, _name, _forward("labels", _name))
del _name


def observation_of(scene: Scene | Observation) -> Observation:
    """The planner's view of a scene: `scene.observation`, or the argument if it already is
    an `Observation`. Raises `TypeError` for anything else."""
    if isinstance(scene, Observation):
        return scene
    if isinstance(scene, Scene):
        return scene.observation
    raise TypeError(f"expected a Scene or an Observation, got {type(scene).__name__}")


@flax.struct.dataclass
class Plan:
    """The planner's answer for one scene.

    - `trajectory`: Trajectory, T+1 steps, the chosen plan.
    - `controls`: `(T, 2)` acceleration (m/s^2), steering (rad).
    - `cost`: scalar total planner cost (plus the tail's cost when `PlannerConfig.tail` is
      on); `cost_terms`: dict of scalar per-term costs of the plan itself (no tail).
    - `log_prob`: scalar sampler log-density of the chosen sample (nan-free; 0 where the
      sampler has no density, e.g. Frenet or a fallback).
    - `index`: int32 index of the chosen candidate; `is_fallback`: bool.
    - `candidates`: optional Trajectory `(N, T+1)` of all candidates;
      `candidate_costs`: optional `(N,)`.
    - `num_samples`: int, samples costed in total (CEM iterations summed).
    - `num_infeasible`: int32 scalar, the Frenet samples whose bicycle re-roll left the
      polynomial by more than `FrenetConfig.feasibility_tolerance` (costed as re-rolled,
      i.e. as the car would drive them); 0 for the latent samplers and the fallbacks.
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
    num_infeasible: Any = 0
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


def _check_prefix(name: str, mask: np.ndarray, required: bool) -> None:
    n_valid = int(mask.sum())
    if required and n_valid < 2:
        raise ValueError(f"{name}: a lane needs at least 2 valid points")
    if not required and n_valid == 1:
        raise ValueError(f"{name}: a lane needs at least 2 valid points (or none)")
    if not np.all(mask[:n_valid]):
        raise ValueError(f"{name}: valid points must form a prefix")


def _check_mask(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype != np.bool_:
        raise ValueError(f"{name}: expected bool, got {arr.dtype}")
    return arr
