"""The observation sizes a model was built for, stored with it so loading needs no scene.

A scene-conditioned model's weights depend on the shapes of the `types.Observation` it
reads (H history steps, T horizon steps, P lane points, A actors, K prediction modes).
`ObservationSizes` records them (`of(observation)` when a model is built, a JSON dict
beside its weights), and `template()` gives back an abstract Observation of those shapes
(`jax.ShapeDtypeStruct` leaves) from which `jax.eval_shape` builds the parameter template
that the saved arrays are read into: no example scene and no initialiser run.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.types import (
    HISTORY_STEPS,
    HORIZON_STEPS,
    MAX_ACTORS,
    NUM_CENTERLINE_POINTS,
    NUM_MODES,
    NUM_SIDE_LANES,
    Observation,
    Trajectory,
    observation_of,
)

__all__ = ["ObservationSizes"]


@dataclasses.dataclass(frozen=True)
class ObservationSizes:
    """Shapes of one unbatched `Observation` (the defaults are the package's constants).

    - `history_steps` H, `horizon_steps` T (of the predictions), `num_centerline_points` P,
      `max_actors` A, `num_modes` K.
    """

    history_steps: int = HISTORY_STEPS
    horizon_steps: int = HORIZON_STEPS
    num_centerline_points: int = NUM_CENTERLINE_POINTS
    max_actors: int = MAX_ACTORS
    num_modes: int = NUM_MODES

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ObservationSizes.{f.name}: expected an int >= 1, got {value!r}")

    @classmethod
    def of(cls, scene: Any) -> ObservationSizes:
        """The sizes of one unbatched `Observation` or `Scene` (arrays or abstract)."""
        obs = observation_of(scene)
        num_act, num_modes, horizon = np.shape(obs.predictions)[:3]
        return cls(
            history_steps=int(np.shape(obs.history_controls)[-2]),
            horizon_steps=int(horizon),
            num_centerline_points=int(np.shape(obs.centerline)[-2]),
            max_actors=int(num_act),
            num_modes=int(num_modes),
        )

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> ObservationSizes:
        """Inverse of `to_dict`; ValueError naming unknown or bad entries."""
        if not isinstance(data, dict):
            raise ValueError(f"ObservationSizes: expected a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"ObservationSizes: unknown entries {unknown}")
        return cls(**data)

    def template(self) -> Observation:
        """An abstract Observation of these sizes (`jax.ShapeDtypeStruct` leaves, float32 /
        bool), for `jax.eval_shape`."""
        return jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), self._build(np.zeros)
        )

    def zeros(self) -> Observation:
        """An all-zero (all masks False) Observation of these sizes (jnp arrays)."""
        return self._build(jnp.zeros)

    def _build(self, zeros: Any) -> Observation:
        h, t, p = self.history_steps, self.horizon_steps, self.num_centerline_points
        a, k = self.max_actors, self.num_modes
        f = lambda *shape: zeros(shape, np.float32)  # noqa: E731
        b = lambda *shape: zeros(shape, bool)  # noqa: E731
        return Observation(
            history=Trajectory(*(f(h + 1) for _ in range(6))),
            history_controls=f(h, 2),
            ego_size=f(2),
            centerline=f(p, 2),
            centerline_mask=b(p),
            side_lanes=f(NUM_SIDE_LANES, p, 2),
            side_lanes_mask=b(NUM_SIDE_LANES, p),
            speed_limit=f(),
            actor_state=f(a, 4),
            actor_size=f(a, 2),
            actor_mask=b(a),
            predictions=f(a, k, t, 3),
            prediction_probs=f(a, k),
        )
