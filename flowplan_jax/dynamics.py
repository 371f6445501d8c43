"""Kinematic bicycle model: controls -> states (`rollout_bicycle`) and back (`invert_bicycle`).

Model (rear-axle reference point, wheelbase L, step dt, controls held constant per step):

    v'        = a                      (speed clamped at v >= 0: no reversing)
    theta'    = v * tan(delta) / L     (curvature kappa = tan(delta) / L)
    (x, y)'   = v * (cos theta, sin theta)

Within one step the steering, hence the curvature, is constant, so the path is an exact
circular arc whatever the speed profile. With the arc length `ds` travelled in the step
(the integral of the clamped speed) and `dtheta = kappa * ds`, the exact update is

    (x, y) += ds * sinc(dtheta / 2) * (cos, sin)(theta + dtheta / 2)   (sinc(u) = sin(u) / u)
    theta  += dtheta
    v       = max(v + a * dt, 0)
    ds      = (v + v_next) / 2 * dt      if v + a * dt >= 0
            = v^2 / (2 |a|)              otherwise (the car stops inside the step)

so a constant turn lies exactly on a circle of radius L / tan(delta).

Trajectory semantics (shared by the whole project): step 0 is the initial state copied as
given; for t >= 1, `acceleration[t]` is the (clipped) acceleration control applied over step
t-1 -> t and `curvature[t] = tan(steer[t-1]) / L`. Headings are not wrapped (continuous).

States are passed as `(..., 6)` vectors in `types.TRAJECTORY_FIELDS` order
(x, y, heading, speed, acceleration, curvature); `initial_state_from` cuts one from a
`Trajectory`. Controls are `(..., T, 2)`: acceleration (m/s^2), steering angle (rad).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from flowplan_jax.geometry import safe_sinc, wrap_angle
from flowplan_jax.types import DT, Trajectory

__all__ = [
    "BicycleConfig",
    "InverseConfig",
    "TRACKED_INVERSE",
    "clip_controls",
    "initial_state_from",
    "invert_bicycle",
    "rollout_bicycle",
    "step_bicycle",
]


@dataclasses.dataclass(frozen=True)
class BicycleConfig:
    """Static parameters of the kinematic bicycle.

    Attributes:
      wheelbase: L, distance rear axle -> front axle (m).
      dt: integration step (s), equal to the recording step `types.DT`.
      min_accel: lower acceleration bound (m/s^2), hard braking.
      max_accel: upper acceleration bound (m/s^2).
      max_steer: steering-angle bound |delta| <= max_steer (rad); the curvature bound is
        tan(max_steer) / L (about 0.245 1/m, a 4.1 m turning radius, for the defaults).
    """

    wheelbase: float = 2.8
    dt: float = DT
    min_accel: float = -8.0
    max_accel: float = 4.0
    max_steer: float = 0.6

    def __post_init__(self) -> None:
        if not self.wheelbase > 0:
            raise ValueError(f"BicycleConfig.wheelbase must be positive, got {self.wheelbase}")
        if not self.dt > 0:
            raise ValueError(f"BicycleConfig.dt must be positive, got {self.dt}")
        if not self.min_accel < 0 < self.max_accel:
            raise ValueError(
                "BicycleConfig: need min_accel < 0 < max_accel, got "
                f"{self.min_accel}, {self.max_accel}"
            )
        if not 0 < self.max_steer < 1.5:
            raise ValueError(
                f"BicycleConfig.max_steer must be in (0, 1.5) rad, got {self.max_steer}"
            )


@dataclasses.dataclass(frozen=True)
class InverseConfig:
    """Static parameters of `invert_bicycle` (Levenberg-Marquardt on the re-roll error).

    The residual of a control sequence u is the re-rolled states minus the logged states for
    steps 1..T, weighted: `position_weight * (x, y)` (per m), `heading_weight * theta`
    (per rad), `speed_weight * v` (per m/s); plus two priors in units of the control bounds
    (scale = (max_accel, max_steer)): `smoothness_weight * diff(u) / scale`, which damps the
    frame-to-frame jitter that noisy video-tracked positions put into the controls, and
    `control_weight * u / scale`, a weak pull of poorly observed controls towards 0, plus
    `standstill_weight * (1 - v / standstill_speed)_+ * steer / max_steer` (v the logged
    speed averaged over the step), which keeps a standing car from steering to chase
    position and heading noise. Set a weight to 0 to disable its term; with all three at 0
    the inverse is exact (re-roll error ~1e-6 m) on noise-free rollouts.

    Attributes:
      num_iterations: LM iterations after the closed-form initial guess.
      damping: initial LM damping (relative to the normal-equation diagonal); multiplied by
        10 after a rejected step and by 0.3 after an accepted one.
      position_weight, heading_weight, speed_weight: state residual weights.
      smoothness_weight, control_weight, standstill_weight: prior weights (dimensionless).
      standstill_speed: speed (m/s) below which the standstill steering prior fades in.
      min_distance: arc length (m) below which the steering of a step is unobservable: the
        initial guess fades its curvature to 0 (ds / (ds^2 + min_distance^2)).
    """

    num_iterations: int = 20
    damping: float = 1e-3
    position_weight: float = 1.0
    heading_weight: float = 2.0
    speed_weight: float = 0.3
    smoothness_weight: float = 0.0
    control_weight: float = 1e-3
    standstill_weight: float = 1.0
    standstill_speed: float = 1.0
    min_distance: float = 0.05


# The inverse for video-tracked states (NGSIM; what `data.scenes`, `observation` and
# `sim.replay` recover the history and expert controls with). Below a few m/s a 0.1 s step
# moves the car 0.1-0.3 m, comparable to the tracking noise, and matching the logged
# heading jitter drives the steering to its bound. `python -m flowplan_jax.data stats`
# ("initial_curvature", all 12541 NGSIM snippets) with the standstill prior fading out at
# 1 m/s (`--standstill-speed 1`): p90 |kappa_0| 0.244 1/m at 1-3 m/s (13.6 % of those
# snippets at the steering bound) and 0.122 at 3-5 m/s, and every planner paid that noise
# as twist; fading it out at 5 m/s (here): 0.010 and 0.046 (0 % and 0.5 % at the bound),
# the bins above 5 m/s unchanged, and the expert's 2 s re-roll error ("reconstruction_
# error_m") median / p95 0.0071 / 0.110 -> 0.0072 / 0.113 m. See
# `tests/test_dynamics.py::test_tracked_inverse_*` for what it must and must not do.
TRACKED_INVERSE = InverseConfig(standstill_speed=5.0)


def _check_controls(controls: jnp.ndarray, name: str = "controls") -> None:
    shape = jnp.shape(controls)
    if len(shape) < 2 or shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., T, 2) (accel, steer), got {shape}")


def clip_controls(controls: jnp.ndarray, config: BicycleConfig = BicycleConfig()) -> jnp.ndarray:
    """Clip controls `(..., T, 2)` to [min_accel, max_accel] x [-max_steer, max_steer].

    `rollout_bicycle` applies exactly this clip, so out-of-bound controls act as the bound
    (with zero gradient beyond it). Learned decoders should squash to the bounds themselves
    (e.g. tanh) so that gradients keep flowing.
    """
    _check_controls(controls)
    lo = jnp.array([config.min_accel, -config.max_steer], dtype=jnp.float32)
    hi = jnp.array([config.max_accel, config.max_steer], dtype=jnp.float32)
    shape = jnp.shape(controls)
    return jnp.clip(controls, jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape))


def initial_state_from(traj: Trajectory, step: int = -1) -> jnp.ndarray:
    """The state of `traj` at `step` as a `(..., 6)` vector (TRAJECTORY_FIELDS order)."""
    return traj.stack()[..., step, :]


def _step(
    x: jnp.ndarray,
    y: jnp.ndarray,
    theta: jnp.ndarray,
    v: jnp.ndarray,
    a: jnp.ndarray,
    kappa: jnp.ndarray,
    dt: float,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """One exact step, elementwise over any shape: pose (m, m, rad), speed (m/s),
    acceleration (m/s^2) and curvature tan(delta) / L (1/m) -> the next pose and speed."""
    v = jnp.maximum(v, 0.0)
    v_free = v + a * dt
    stops = v_free < 0.0
    v_next = jnp.maximum(v_free, 0.0)
    # Double-where keeps both branches (and their gradients) finite.
    decel = jnp.where(stops, -a, 1.0)
    ds = jnp.where(stops, v * v / (2.0 * decel), 0.5 * (v + v_next) * dt)
    dtheta = kappa * ds
    chord = ds * safe_sinc(dtheta / (2.0 * jnp.pi))  # safe_sinc(u) = sin(pi u) / (pi u)
    mid = theta + 0.5 * dtheta
    return x + chord * jnp.cos(mid), y + chord * jnp.sin(mid), theta + dtheta, v_next


def _rollout_states(
    state4: jnp.ndarray, controls: jnp.ndarray, config: BicycleConfig
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Unclipped rollout of M trajectories: `state4 (M, 4)`, `controls (M, T, 2)` ->
    states `(M, T, 4)`, curvatures `(M, T)`.

    The scan carries x, y, theta, v as separate `(M,)` rows (structure of arrays) and
    takes the controls time-major: on XLA:CPU this is 4-8x faster at M = 1024 than a
    vmapped scan over `(4,)` state vectors, whose per-step stack/slice defeats fusion.
    """
    kappas = jnp.tan(controls[..., 1]) / config.wheelbase  # (M, T)

    def body(carry, inputs):
        new = _step(*carry, *inputs, config.dt)
        return new, new

    init = tuple(state4[:, i] for i in range(4))
    _, states = jax.lax.scan(body, init, (controls[..., 0].T, kappas.T))
    return jnp.stack(states, axis=-1).swapaxes(0, 1), kappas


def _rollout_core(
    state4: jnp.ndarray, controls: jnp.ndarray, config: BicycleConfig
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Unclipped, unbatched rollout: `state4 (4,)`, `controls (T, 2)` -> `(T, 4)`, `(T,)`."""
    states, kappas = _rollout_states(state4[None], controls[None], config)
    return states[0], kappas[0]


def rollout_bicycle(
    initial_state: jnp.ndarray,
    controls: jnp.ndarray,
    config: BicycleConfig = BicycleConfig(),
) -> Trajectory:
    """Roll the kinematic bicycle forward from `initial_state` under `controls`.

    Args:
      initial_state: `(..., 6)` x, y (m), heading (rad), speed (m/s), acceleration (m/s^2),
        curvature (1/m); see `initial_state_from`. A negative speed is treated as 0.
      controls: `(..., T, 2)` acceleration (m/s^2), steering angle (rad); clipped to the
        bounds of `config` (see `clip_controls`). Batch shapes must match `initial_state`'s.
      config: static model parameters.

    Returns:
      Trajectory with fields `(..., T+1)`: step 0 is `initial_state` verbatim; for t >= 1,
      acceleration[t] = clipped a_{t-1}, curvature[t] = tan(clipped delta_{t-1}) / L.
      jit/vmap/grad compatible; finite values and gradients for finite inputs.
    """
    initial_state = jnp.asarray(initial_state, dtype=jnp.float32)
    controls = jnp.asarray(controls, dtype=jnp.float32)
    if initial_state.ndim < 1 or initial_state.shape[-1] != 6:
        raise ValueError(
            "initial_state: expected shape (..., 6) in TRAJECTORY_FIELDS order, "
            f"got {initial_state.shape}"
        )
    _check_controls(controls)
    if controls.shape[:-2] != initial_state.shape[:-1]:
        raise ValueError(
            f"controls batch shape {controls.shape[:-2]} does not match initial_state batch "
            f"shape {initial_state.shape[:-1]}"
        )
    clipped = clip_controls(controls, config)
    batch = initial_state.shape[:-1]
    num_steps = controls.shape[-2]
    flat_state = initial_state.reshape(-1, 6)
    flat_controls = clipped.reshape(-1, num_steps, 2)
    states, kappas = _rollout_states(flat_state[:, :4], flat_controls, config)
    states = states.reshape(*batch, num_steps, 4)
    kappas = kappas.reshape(*batch, num_steps)
    s0 = initial_state[..., None, :]
    cat = lambda first, rest: jnp.concatenate([first, rest], axis=-1)  # noqa: E731
    return Trajectory(
        x=cat(s0[..., 0], states[..., 0]),
        y=cat(s0[..., 1], states[..., 1]),
        heading=cat(s0[..., 2], states[..., 2]),
        speed=cat(s0[..., 3], states[..., 3]),
        acceleration=cat(s0[..., 4], clipped[..., 0]),
        curvature=cat(s0[..., 5], kappas),
    )


def step_bicycle(
    state: jnp.ndarray, control: jnp.ndarray, config: BicycleConfig = BicycleConfig()
) -> jnp.ndarray:
    """One step of `rollout_bicycle` without the scan: `state` `(..., 6)` (TRAJECTORY_FIELDS
    order), `control` `(..., 2)` (m/s^2, rad; clipped like `clip_controls`) -> the next
    state `(..., 6)`, equal to `initial_state_from(rollout_bicycle(state, control[..., None,
    :]), -1)`. For closed-loop controllers that roll one step per iteration of their own
    `lax.scan` (a nested length-1 scan per step costs kernel launches on a CPU)."""
    state = jnp.asarray(state, jnp.float32)
    control = jnp.asarray(control, jnp.float32)
    accel = jnp.clip(control[..., 0], config.min_accel, config.max_accel)
    steer = jnp.clip(control[..., 1], -config.max_steer, config.max_steer)
    kappa = jnp.tan(steer) / config.wheelbase
    x, y, theta, v = _step(
        state[..., 0], state[..., 1], state[..., 2], state[..., 3], accel, kappa, config.dt
    )
    return jnp.stack([x, y, theta, v, accel, kappa], axis=-1)


def _initial_guess(
    pos: jnp.ndarray, theta: jnp.ndarray, speed: jnp.ndarray, bic: BicycleConfig, inv: InverseConfig
) -> jnp.ndarray:
    """Closed-form controls `(T, 2)` from one logged sequence (`(T+1, 2)`, `(T+1,)`, `(T+1,)`)."""
    chord = pos[1:] - pos[:-1]
    chord_len = jnp.sqrt(jnp.sum(chord * chord, axis=-1) + 1e-12)
    dtheta = wrap_angle(theta[1:] - theta[:-1])
    ds = chord_len / safe_sinc(dtheta / (2.0 * jnp.pi))
    kappa = dtheta * ds / (ds * ds + inv.min_distance**2)
    steer = jnp.arctan(kappa * bic.wheelbase)
    v = jnp.maximum(speed, 0.0)
    accel = (v[1:] - v[:-1]) / bic.dt
    return clip_controls(jnp.stack([accel, steer], axis=-1), bic)


def _invert_one(
    state0: jnp.ndarray,
    target: jnp.ndarray,
    guess: jnp.ndarray,
    bic: BicycleConfig,
    inv: InverseConfig,
) -> jnp.ndarray:
    """Levenberg-Marquardt for one sequence: `state0 (4,)`, `target (T, 4)`, `guess (T, 2)`."""
    num_steps = guess.shape[0]
    w = jnp.array(
        [inv.position_weight, inv.position_weight, inv.heading_weight, inv.speed_weight],
        dtype=jnp.float32,
    )[None]  # (1, 4)
    scale = jnp.array([bic.max_accel, bic.max_steer], dtype=jnp.float32)[None]  # (1, 2)
    lo = jnp.array([bic.min_accel, -bic.max_steer], dtype=jnp.float32)[None]
    hi = scale

    # Prior weights (T, 2): control_weight on both, plus standstill_weight on the steering
    # where the logged speed (mean over the step) is below standstill_speed.
    v_log = jnp.maximum(jnp.concatenate([state0[3:4], target[:, 3]]), 0.0)
    slow = jnp.clip(1.0 - 0.5 * (v_log[1:] + v_log[:-1]) / inv.standstill_speed, 0.0, 1.0)
    prior_w = inv.control_weight + jnp.stack(
        [jnp.zeros_like(slow), inv.standstill_weight * slow], axis=-1
    )

    def residual(flat_u: jnp.ndarray) -> jnp.ndarray:
        u = flat_u.reshape(num_steps, 2)
        states, _ = _rollout_core(state0, u, bic)
        err = states - target
        err = err.at[:, 2].set(wrap_angle(err[:, 2]))
        parts = [(err * w).reshape(-1)]
        if inv.smoothness_weight > 0:
            parts.append((inv.smoothness_weight * jnp.diff(u, axis=0) / scale).reshape(-1))
        if inv.control_weight > 0 or inv.standstill_weight > 0:
            parts.append((u / scale * prior_w).reshape(-1))
        return jnp.concatenate(parts)

    def iteration(carry, _):
        flat_u, lam = carry
        r = residual(flat_u)
        jac = jax.jacfwd(residual)(flat_u)
        jtj = jac.T @ jac
        damp = lam * (jnp.diag(jtj) + 1e-6)
        delta = jnp.linalg.solve(jtj + jnp.diag(damp), -(jac.T @ r))
        new = jnp.clip((flat_u + delta).reshape(num_steps, 2), lo, hi).reshape(-1)
        # Accept only improvements (keeps the iteration monotone on badly noisy tracks).
        better = (jnp.sum(residual(new) ** 2) <= jnp.sum(r**2)) & jnp.all(jnp.isfinite(new))
        new = jnp.where(better, new, flat_u)
        lam = jnp.clip(jnp.where(better, lam * 0.3, lam * 10.0), 1e-7, 1e7)
        return (new, lam), None

    init = (guess.reshape(-1), jnp.asarray(inv.damping, jnp.float32))
    (flat, _), _ = jax.lax.scan(iteration, init, None, length=inv.num_iterations)
    return flat.reshape(num_steps, 2)


def invert_bicycle(
    states: Trajectory,
    config: BicycleConfig = BicycleConfig(),
    inverse: InverseConfig = InverseConfig(),
) -> jnp.ndarray:
    """Recover controls `(..., T, 2)` from a logged state sequence `(..., T+1)`.

    Uses x, y, heading and speed of `states` (acceleration/curvature are ignored). A
    closed-form guess (accel = dv/dt; steer = arctan(L * dtheta / ds) with the arc length ds
    from the chord and the heading change, faded to 0 when ds < `inverse.min_distance`) is
    refined by `inverse.num_iterations` Levenberg-Marquardt steps on the weighted re-roll error
    of `rollout_bicycle(initial_state_from(states, 0), controls)` against steps 1..T, with
    the controls projected on the bounds after each step. Finite for stopped cars (the
    steering of a car that does not move is left at the guess, 0). Cost: one (2T x 2T) solve
    per iteration per sequence, fine for T up to a few hundred.
    """
    if not isinstance(states, Trajectory):
        raise ValueError(f"states: expected a Trajectory, got {type(states).__name__}")
    shape = jnp.shape(states.x)
    if len(shape) < 1 or shape[-1] < 2:
        raise ValueError(f"states.x: expected shape (..., T+1) with T >= 1, got {shape}")
    for f in ("y", "heading", "speed"):
        if jnp.shape(getattr(states, f)) != shape:
            raise ValueError(
                f"states.{f}: expected shape {shape}, got {jnp.shape(getattr(states, f))}"
            )
    batch, n = shape[:-1], shape[-1]
    s4 = jnp.stack([states.x, states.y, states.heading, states.speed], axis=-1).astype(jnp.float32)
    # Make the logged heading continuous so that the re-roll (unwrapped) can match it.
    s4 = s4.at[..., 2].set(
        s4[..., :1, 2] + jnp.concatenate(
            [jnp.zeros_like(s4[..., :1, 2]), jnp.cumsum(wrap_angle(jnp.diff(s4[..., 2])), -1)], -1
        )
    )
    flat = s4.reshape(-1, n, 4)

    def one(seq: jnp.ndarray) -> jnp.ndarray:
        guess = _initial_guess(seq[:, :2], seq[:, 2], seq[:, 3], config, inverse)
        return _invert_one(seq[0], seq[1:], guess, config, inverse)

    controls = jax.vmap(one)(flat)
    return controls.reshape(*batch, n - 1, 2)
