"""Actor predictions: K = 3 hand-made motion hypotheses per actor with fixed probabilities.

The paper uses a learned multimodal predictor; ours is a documented, replaceable stand-in
that feeds the obstacle cost. For an actor at (x, y, heading theta, speed v) at t0:

- mode 0, constant velocity (p = 0.6): straight along theta at speed v.
- mode 1, braking (p = 0.2): straight along theta, decelerating at `BRAKE_DECEL` m/s^2
  until it stops (distance v t - b t^2 / 2 up to v^2 / (2 b)).
- mode 2, constant turn rate (p = 0.2): speed v, yaw rate omega estimated from the
  recent heading history (the heading change over the last `yaw_window` steps divided by
  the elapsed time), clipped to |omega| <= min(MAX_YAW_RATE, MAX_LATERAL_ACCEL / v). The
  arc is integrated exactly: x = x0 + v/omega (sin(theta + omega t) - sin theta), etc.
  Without a history omega = 0 and mode 2 equals mode 0.

Everything is pure `jnp` (jit / vmap / scan friendly), fixed shapes, padded actors get
zeros (predictions and probabilities).
"""

from __future__ import annotations

import jax.numpy as jnp

from flowplan_jax.geometry import safe_sinc, wrap_angle
from flowplan_jax.types import DT, HORIZON_STEPS

__all__ = [
    "BRAKE_DECEL",
    "MAX_LATERAL_ACCEL",
    "MAX_YAW_RATE",
    "MODE_PROBS",
    "estimate_yaw_rate",
    "predict_actors",
]

MODE_PROBS = (0.6, 0.2, 0.2)  # constant velocity, braking, constant turn rate
BRAKE_DECEL = 3.0  # m/s^2
MAX_YAW_RATE = 0.6  # rad/s
MAX_LATERAL_ACCEL = 4.0  # m/s^2


def estimate_yaw_rate(
    heading_history: jnp.ndarray,
    history_mask: jnp.ndarray | None = None,
    *,
    dt: float = DT,
    yaw_window: int = 10,
) -> jnp.ndarray:
    """Recent yaw rate (rad/s) from headings `(A, M)` (rad), the last entry at t0.

    Uses the earliest valid entry among the last `yaw_window + 1`: omega = wrap(theta[-1] -
    theta[j]) / ((M - 1 - j) dt). `history_mask` `(A, M)` bool marks recorded entries (all
    True if None); the last entry is assumed valid. Returns `(A,)`, 0 when fewer than two
    entries are recorded.
    """
    heading_history = jnp.asarray(heading_history, jnp.float32)
    num = heading_history.shape[-1]
    window = min(yaw_window, num - 1)
    if window < 1:
        return jnp.zeros(heading_history.shape[:-1], jnp.float32)
    recent = heading_history[..., num - 1 - window :]  # (A, window + 1)
    if history_mask is None:
        valid = jnp.ones(recent.shape, bool)
    else:
        valid = jnp.asarray(history_mask, bool)[..., num - 1 - window :]
    lag = jnp.arange(window, -1, -1, dtype=jnp.float32)  # steps before t0
    # Earliest valid entry = the one with the largest lag.
    best_lag = jnp.max(jnp.where(valid, lag, 0.0), axis=-1)
    idx = (window - best_lag).astype(jnp.int32)
    earliest = jnp.take_along_axis(recent, idx[..., None], axis=-1)[..., 0]
    change = wrap_angle(recent[..., -1] - earliest)
    return jnp.where(best_lag > 0, change / (jnp.maximum(best_lag, 1.0) * dt), 0.0)


def predict_actors(
    actor_state: jnp.ndarray,
    actor_mask: jnp.ndarray,
    *,
    horizon: int = HORIZON_STEPS,
    dt: float = DT,
    history: jnp.ndarray | None = None,
    history_mask: jnp.ndarray | None = None,
    yaw_window: int = 10,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """K = 3 predicted futures per actor.

    Args:
      actor_state: `(A, 4)` x, y (m), heading (rad), speed (m/s) at t0 (any frame).
      actor_mask: `(A,)` bool, False for padding.
      horizon: T, number of predicted steps (1..T after t0).
      dt: step (s).
      history: optional `(A, M, 3)` past x, y, heading in the same frame, the last entry
        at t0; only the headings are used (for the turn rate of mode 2).
      history_mask: optional `(A, M)` bool, True where `history` is recorded.
      yaw_window: steps over which the yaw rate is estimated.

    Returns:
      predictions `(A, 3, T, 3)` x, y, heading for steps 1..T (modes: constant velocity,
      braking, constant turn rate) and probs `(A, 3)` = MODE_PROBS for a valid actor, zeros
      for padding.
    """
    actor_state = jnp.asarray(actor_state, jnp.float32)
    actor_mask = jnp.asarray(actor_mask, bool)
    if actor_state.ndim != 2 or actor_state.shape[-1] != 4:
        raise ValueError(f"actor_state: expected shape (A, 4), got {actor_state.shape}")
    if actor_mask.shape != actor_state.shape[:1]:
        raise ValueError(
            f"actor_mask: expected shape {actor_state.shape[:1]}, got {actor_mask.shape}"
        )
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if history is not None:
        hshape = jnp.shape(history)
        if len(hshape) != 3 or hshape[0] != actor_state.shape[0] or hshape[2] != 3:
            num = actor_state.shape[0]
            raise ValueError(f"history: expected shape ({num}, M, 3), got {hshape}")
        if history_mask is not None and jnp.shape(history_mask) != hshape[:2]:
            raise ValueError(
                f"history_mask: expected shape {hshape[:2]}, got {jnp.shape(history_mask)}"
            )
    x0, y0, th0 = actor_state[:, 0:1], actor_state[:, 1:2], actor_state[:, 2:3]
    v0 = jnp.maximum(actor_state[:, 3:4], 0.0)  # (A, 1)
    t = jnp.arange(1, horizon + 1, dtype=jnp.float32)[None, :] * dt  # (1, T)
    cos0, sin0 = jnp.cos(th0), jnp.sin(th0)

    # Mode 0: constant velocity.
    dist_cv = v0 * t
    cv = jnp.stack([x0 + dist_cv * cos0, y0 + dist_cv * sin0, th0 * jnp.ones_like(dist_cv)], -1)

    # Mode 1: braking to a stop.
    t_stop = v0 / BRAKE_DECEL
    tb = jnp.minimum(t, t_stop)
    dist_br = v0 * tb - 0.5 * BRAKE_DECEL * tb * tb
    br = jnp.stack([x0 + dist_br * cos0, y0 + dist_br * sin0, th0 * jnp.ones_like(dist_br)], -1)

    # Mode 2: constant turn rate (exact arc, finite at omega -> 0).
    if history is None:
        omega = jnp.zeros_like(v0)
    else:
        history = jnp.asarray(history, jnp.float32)
        omega = estimate_yaw_rate(history[..., 2], history_mask, dt=dt, yaw_window=yaw_window)
        omega = omega[:, None]
    limit = jnp.minimum(MAX_YAW_RATE, MAX_LATERAL_ACCEL / jnp.maximum(v0, 1e-3))
    omega = jnp.clip(omega, -limit, limit)
    dth = omega * t  # (A, T)
    # x displacement = v t sinc(dth/2) cos(th0 + dth/2): the chord of the arc.
    chord = dist_cv * safe_sinc(dth / (2.0 * jnp.pi))
    mid = th0 + 0.5 * dth
    ct = jnp.stack([x0 + chord * jnp.cos(mid), y0 + chord * jnp.sin(mid), th0 + dth], -1)

    preds = jnp.stack([cv, br, ct], axis=1)  # (A, 3, T, 3)
    preds = jnp.where(actor_mask[:, None, None, None], preds, 0.0)
    probs = jnp.where(actor_mask[:, None], jnp.asarray(MODE_PROBS, jnp.float32)[None, :], 0.0)
    return preds, probs
