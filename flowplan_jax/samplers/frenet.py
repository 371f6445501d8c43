"""Polynomial Frenet trajectory sampler (Werling et al. 2010), the paper's baseline.

It reads only the planner's `Observation` (a `Scene` is accepted and reduced to it). Each
sample is a triple (d_target, speed_offset, duration) = (D, dV, tau), with D measured from
the current lane (the route centerline) in its Frenet frame:

- lateral, quintic in time: d(t) from the current (d0, d'0, d''0) to (D, 0, 0) at t = tau,
  then held at D;
- longitudinal, quartic in time: s(t) from (s0, s'0, s''0) to speed V = max(v0 + dV, 0)
  and zero acceleration at t = tau, then constant speed V.

Both polynomials have closed-form coefficients (the 3x3 / 2x2 boundary systems are solved
explicitly). For t > tau the held continuation matches the polynomial's value, first and
second derivative at tau, so evaluating the polynomial at min(t, tau) (plus V (t - tau) for
s) is exact.

Frenet <-> Cartesian (reference point r(s), heading theta_r, curvature kappa_r of the
centerline at s from `geometry.frenet_to_cartesian`; kappa_r' = 0 there (piecewise-constant
curvature); q = 1 - kappa_r d, clamped >= 0.1 as a guard inside tight bends). The offset is
applied along the normal n of the smoothed (interpolated) heading theta_r rather than the
polyline segment's, so samples stay continuous across polyline vertices; the current
position's (s, d) from `geometry.project_to_centerline` is refined by a few fixed-point steps
to this frame. Up to the polyline's discretisation (t vs the segment direction):

    p = r(s) + d n(s),           p' = s' q t + d' n
    v = |p'| = sqrt((s' q)^2 + d'^2),   heading = theta_r + atan2(d', s' q)
    p'' = A_t t + A_n n,   A_t = s'' q - 2 kappa_r s' d',   A_n = kappa_r s'^2 q + d''
    acceleration = A_t cos(dth) + A_n sin(dth),   curvature = (A_n cos(dth) - A_t sin(dth)) / v^2

with dth = heading - theta_r; the initial Frenet state solves the same equations for the
current ego state (x, y, heading, v, a, kappa) of `scene.history` (its last step). Step 0 of
every sample is therefore the current state (up to float32 round-off). Samples are taken at
t_k = k dt, k = 0..T: acceleration and curvature are the instantaneous values at t_k (not
clipped to the bicycle's bounds: the planner's costs judge them). Below 0.1 m/s heading is
undefined: it holds the last moving step's (or the current) heading, and curvature is 0.
The sampler never reverses (s' is clamped at 0 for the velocity-derived fields).

Low-speed mode (the low-speed lateral mode of Werling et al. 2010): when the current speed is below
`FrenetConfig.low_speed`, a time-based lateral quintic would move a (nearly) standing car
sideways. The lateral quintic is then a function of the arc length sigma = s - s0 instead,
from the current (d, dd/ds, d^2d/ds^2) (`initial_arc_lateral_state`) to (D, 0, 0) after
max(s(tau) - s0, `min_lateral_distance`) metres; heading = theta_r + atan2(dd/ds, q) and
curvature follow from the path, so both stay defined at rest, and a car that stays put
keeps its pose. The boundary conditions in time (d, d', d'' at 0 and at tau) are the same
whenever the car covers at least `min_lateral_distance` within tau.

Lane options (as in Werling et al. and fiss-planner, which sample end offsets per lane):
the observation carries up to 3 lane options (current, left, right). The lateral target of
a sample in lane l is D = offset_l + delta, offset_l the lateral offset of lane l's centre
from the current lane's at the ego's station (`frenet_lane_offsets`) and delta a small
in-lane offset (the grid's `lateral_offsets`, or uniform in `lateral_range`). The grid has
a fixed shape: lanes x offsets x speeds x durations, a missing lane's samples being copies
of the current lane's (flagged `valid = False` by `frenet_candidates`); the random mode
picks a valid lane uniformly per sample.

Same dynamics as every sampler: `frenet_candidates` recovers each sample's bicycle controls
(`dynamics.invert_bicycle`, clipped to the bounds) and re-rolls them (`rollout_bicycle`);
the planner costs the re-rolled trajectories and counts the samples whose re-roll leaves
the polynomial by more than `feasibility_tolerance` (infeasible: beyond the bicycle's
acceleration or steering bounds).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax import geometry
from flowplan_jax.dynamics import (
    BicycleConfig,
    InverseConfig,
    initial_state_from,
    invert_bicycle,
    rollout_bicycle,
)
from flowplan_jax.types import DT, HORIZON_STEPS, Observation, Scene, Trajectory, observation_of

_BICYCLE = BicycleConfig()
_FRAME_ITERATIONS = 3
_MOVING_SPEED = 0.1  # m/s, below which heading and curvature are held / zero
_INVERSE = InverseConfig()
# The inverse used to recover the controls of every candidate before it is costed
# (`frenet_candidates`); see FrenetConfig.inverse for how its iteration count was chosen.
FRENET_INVERSE = InverseConfig(num_iterations=0)
NUM_LANE_OPTIONS = 3  # current, left, right (`Observation.lanes`)

__all__ = [
    "FRENET_INVERSE",
    "FrenetCandidates",
    "FrenetConfig",
    "frenet_candidates",
    "frenet_controls",
    "frenet_grid",
    "frenet_grid_config_for",
    "frenet_grid_lanes",
    "frenet_grid_params",
    "frenet_lane_offsets",
    "frenet_random",
    "frenet_random_params",
    "frenet_trajectories",
    "initial_arc_lateral_state",
    "initial_frenet_state",
]


@dataclasses.dataclass(frozen=True)
class FrenetConfig:
    """Static sampler parameters.

    Attributes:
      lateral_offsets: grid of lateral end offsets (m, left > 0) RELATIVE to the centre of
        each lane option: the target is D = offset(lane) + delta (see `frenet_lane_offsets`).
        The default (-0.5, 0, 0.5) keeps every target inside the lane of a 1.9 m wide car in
        a 3.7 m lane (whose in-lane slack is +-0.9 m); lane changes come from the lane
        options, not from large offsets.
      speed_offsets: grid of target speeds RELATIVE to the current speed v0 (m/s):
        V = max(v0 + dV, 0).
      durations: grid of manoeuvre durations tau (s); tau beyond the horizon is allowed
        (the manoeuvre is then still under way at the horizon's end).
      lateral_range, speed_offset_range, duration_range: (low, high) uniform ranges of the
        random mode (same units; `lateral_range` relative to the lane option's centre, by
        default the in-lane slack +-0.9 m).
      lane_options: how many of the observation's lane options (current, left, right, in
        `Observation.lanes` order) are sampled: 1 = the current lane only, 3 = all.
      min_lane_offset: a side lane whose centre is less than this far (m) from the current
        lane's at the ego's station, or on the wrong side, is not an option.
      low_speed: current speed (m/s) below which the lateral quintic is a function of the
        arc length travelled instead of time (Werling's low-speed mode, see the module
        docstring); 0 disables it.
      min_lateral_distance: in the low-speed mode, the lateral target is reached after
        max(distance travelled in tau, this) metres (m), so a car that (almost) stays put
        (almost) keeps its lateral offset.
      feasibility_tolerance: a candidate is feasible when the bicycle re-roll of its
        recovered controls stays within this distance (m) of the polynomial at every step
        (`frenet_candidates`); 0.5 m is a quarter of a car's width, well below the lane's
        in-lane slack, and far above the inverse's error on drivable samples (~1 cm).
      inverse: the `InverseConfig` of the control recovery in `frenet_candidates`. The
        default is the inverse's closed-form guess alone (0 LM iterations): measured at
        N = 1024 on synthetic scenes (2-core CPU), 0 / 1 / 20 iterations cost 1.3 / ~390 /
        ~7600 ms (one LM iteration is a (2T x 2T) Jacobian and solve per candidate), with a
        re-roll error on feasible samples of median 5.6 / 1.0 / 0.9 mm (p95 5.8 / 5.8 /
        6.3 cm) and 7.3 / 7.2 / 0.6 % of the samples infeasible: LM finds in-bound controls
        for brief bound violations, the guess clips them and drifts. Planning cannot afford
        LM; the re-rolled trajectory is what is costed either way.
      horizon: T, steps after the current one; dt: step (s).

    The grid has N = lane_options * len(lateral_offsets) * len(speed_offsets) *
    len(durations) samples (180 for the defaults), ordered lane-major, duration-minor.
    """

    lateral_offsets: tuple[float, ...] = (-0.5, 0.0, 0.5)
    speed_offsets: tuple[float, ...] = (-4.0, -2.0, 0.0, 2.0, 4.0)
    durations: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0)
    lateral_range: tuple[float, float] = (-0.9, 0.9)
    speed_offset_range: tuple[float, float] = (-6.0, 4.0)
    duration_range: tuple[float, float] = (0.8, 3.0)
    lane_options: int = NUM_LANE_OPTIONS
    min_lane_offset: float = 1.0
    low_speed: float = 3.0
    min_lateral_distance: float = 5.0
    feasibility_tolerance: float = 0.5
    inverse: InverseConfig = FRENET_INVERSE
    horizon: int = HORIZON_STEPS
    dt: float = DT

    def __post_init__(self) -> None:
        for name in ("lateral_offsets", "speed_offsets", "durations"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) == 0:
                raise ValueError(f"FrenetConfig.{name}: expected a non-empty tuple, got {value}")
        if min(self.durations) <= 0:
            raise ValueError(f"FrenetConfig.durations: must be positive, got {self.durations}")
        for name in ("lateral_range", "speed_offset_range", "duration_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"FrenetConfig.{name}: need low <= high, got {(lo, hi)}")
        if self.duration_range[0] <= 0:
            raise ValueError(
                f"FrenetConfig.duration_range: must be positive, got {self.duration_range}"
            )
        if not 1 <= self.lane_options <= NUM_LANE_OPTIONS:
            raise ValueError(
                f"FrenetConfig.lane_options: expected 1..{NUM_LANE_OPTIONS}, got "
                f"{self.lane_options}"
            )
        if self.low_speed < 0 or self.min_lateral_distance <= 0:
            raise ValueError(
                "FrenetConfig: need low_speed >= 0 and min_lateral_distance > 0, got "
                f"{self.low_speed}, {self.min_lateral_distance}"
            )
        if self.feasibility_tolerance <= 0 or self.min_lane_offset < 0:
            raise ValueError(
                "FrenetConfig: need feasibility_tolerance > 0 and min_lane_offset >= 0, got "
                f"{self.feasibility_tolerance}, {self.min_lane_offset}"
            )
        if self.horizon < 1 or self.dt <= 0:
            raise ValueError(
                f"FrenetConfig: need horizon >= 1 and dt > 0, got {self.horizon}, {self.dt}"
            )

    @property
    def grid_size(self) -> int:
        return (
            self.lane_options
            * len(self.lateral_offsets)
            * len(self.speed_offsets)
            * len(self.durations)
        )


def frenet_grid_config_for(n: int, base: FrenetConfig = FrenetConfig()) -> FrenetConfig:
    """The Frenet grid with at most `n` samples spanning the random mode's ranges.

    The grid a user would pick for a budget of `n` samples: all 3 lane options when n >= 3
    (else the current lane alone); per lane 1-3 durations (1 below 8 samples per lane, 2
    below 64), then as many lateral offsets (odd, so the lane centre is included: about the
    square root of what is left) and target speeds as fit, evenly over the random mode's
    ranges. `grid_size <= n`, and at least n / 2 for n >= 64.
    """
    if n < 1:
        raise ValueError(f"frenet_grid_config_for: n must be >= 1, got {n}")
    lanes = NUM_LANE_OPTIONS if n >= NUM_LANE_OPTIONS else 1
    per_lane = n // lanes
    num_dur = 1 if per_lane < 8 else 2 if per_lane < 64 else 3
    per = max(1, per_lane // num_dur)
    num_lat = max(1, int(math.sqrt(per)))
    if num_lat % 2 == 0:
        num_lat -= 1
    num_lat = max(num_lat, 1)
    num_speed = max(1, per // num_lat)

    def span(lo: float, hi: float, k: int) -> tuple[float, ...]:
        if k == 1:
            return (0.5 * (lo + hi),) if lo > 0 else (0.0,)
        return tuple(float(v) for v in np.linspace(lo, hi, k))

    lat = (0.0,) if num_lat == 1 else span(*base.lateral_range, num_lat)
    lat = tuple(0.0 if abs(v) < 1e-9 else v for v in lat)  # the lane centre exactly
    speed = (0.0,) if num_speed == 1 else span(*base.speed_offset_range, num_speed)
    dur = span(*base.duration_range, num_dur) if num_dur > 1 else (2.0,)
    return dataclasses.replace(
        base, lateral_offsets=lat, speed_offsets=speed, durations=dur, lane_options=lanes
    )


def frenet_lane_offsets(
    scene: Scene | Observation, config: FrenetConfig = FrenetConfig(),
    lookup: geometry.CenterlineLookup | None = None,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Lateral offsets `(L,)` (m, left > 0) of the lane options' centres from the current
    lane's, and which exist `(L,)` bool, L = `config.lane_options` (current lane first:
    offset 0, always valid).

    Measured at the ego's station: the foot of the ego on the current lane (the route
    centerline) is projected onto each side lane; the offset is minus that point's signed
    distance to the side lane (exact for parallel lanes; for diverging lanes it is the
    separation beside the ego). A side lane is an option when it has >= 2 valid points and
    its offset is on its own side (left > 0, right < 0) by at least `min_lane_offset`.
    `lookup`: the route centerline's `geometry.CenterlineLookup`, if already built.
    """
    obs = observation_of(scene)
    num = config.lane_options
    cl, cmask = obs.centerline, obs.centerline_mask
    lookup = _lookup_of(obs, lookup)
    ego = jnp.stack([obs.history.x[..., -1], obs.history.y[..., -1]], -1)
    s_ego, _ = lookup.project(ego)
    foot, _, _ = lookup.to_cartesian(s_ego, jnp.zeros_like(s_ego))
    offsets, valid = [jnp.zeros((), jnp.float32)], [jnp.ones((), bool)]
    for i in range(num - 1):
        lmask = obs.side_lanes_mask[i]
        present = jnp.sum(lmask.astype(jnp.int32)) >= 2
        # A missing lane is replaced by the centerline (finite projection, masked below).
        lane = jnp.where(present, obs.side_lanes[i], cl)
        _, d = geometry.project_to_centerline(foot, lane, jnp.where(present, lmask, cmask))
        off = -d
        side = 1.0 if i == 0 else -1.0  # side_lanes order: left, right
        ok = present & (side * off >= config.min_lane_offset) & jnp.isfinite(off)
        offsets.append(jnp.where(ok, off, 0.0))
        valid.append(ok)
    return jnp.stack(offsets), jnp.stack(valid)


def frenet_grid_lanes(config: FrenetConfig = FrenetConfig()) -> np.ndarray:
    """`(N,)` int lane option of each grid sample (0 current, 1 left, 2 right), lane-major."""
    per = config.grid_size // config.lane_options
    return np.repeat(np.arange(config.lane_options), per)


def _lanes_or_current(config: FrenetConfig, lane_offsets, lane_valid):
    if lane_offsets is None:
        lane_offsets = jnp.zeros((config.lane_options,), jnp.float32)
        lane_valid = jnp.arange(config.lane_options) == 0
    lane_offsets = jnp.asarray(lane_offsets, jnp.float32)
    lane_valid = jnp.asarray(lane_valid, bool)
    if lane_offsets.shape != (config.lane_options,) or lane_valid.shape != lane_offsets.shape:
        raise ValueError(
            f"lane_offsets/lane_valid: expected shape ({config.lane_options},), got "
            f"{lane_offsets.shape} and {lane_valid.shape}"
        )
    return jnp.where(lane_valid, lane_offsets, 0.0), lane_valid.at[0].set(True)


def frenet_grid_params(
    config: FrenetConfig = FrenetConfig(), lane_offsets=None, lane_valid=None
) -> jnp.ndarray:
    """The grid's `(N, 3)` samples (D m, dV m/s, tau s), lane-major, duration-minor.

    D = lane_offsets[lane] + lateral offset; the samples of a lane that is not valid are
    the current lane's (offset 0), so the shape is fixed whatever lanes exist. Without
    `lane_offsets` / `lane_valid` (`(L,)`, from `frenet_lane_offsets`) only the current
    lane is an option.
    """
    offsets, _ = _lanes_or_current(config, lane_offsets, lane_valid)
    rows = itertools.product(config.lateral_offsets, config.speed_offsets, config.durations)
    base = jnp.asarray(np.array(list(rows), np.float32))
    lanes = jnp.asarray(frenet_grid_lanes(config))
    params = jnp.tile(base, (config.lane_options, 1))
    return params.at[:, 0].add(offsets[lanes])


def _random_draw(n, key, config, lane_offsets, lane_valid):
    offsets, valid = _lanes_or_current(config, lane_offsets, lane_valid)
    k_lane, k_u = jax.random.split(key)
    lo = jnp.array(
        [config.lateral_range[0], config.speed_offset_range[0], config.duration_range[0]],
        jnp.float32,
    )
    hi = jnp.array(
        [config.lateral_range[1], config.speed_offset_range[1], config.duration_range[1]],
        jnp.float32,
    )
    params = lo[None] + (hi - lo)[None] * jax.random.uniform(k_u, (n, 3), jnp.float32)
    lanes = jax.random.categorical(k_lane, jnp.where(valid, 0.0, -jnp.inf), shape=(n,))
    return params.at[:, 0].add(offsets[lanes]), lanes.astype(jnp.int32)


def frenet_random_params(
    n: int,
    *,
    key: jax.Array,
    config: FrenetConfig = FrenetConfig(),
    lane_offsets=None,
    lane_valid=None,
) -> jnp.ndarray:
    """`(n, 3)` samples (D, dV, tau): a valid lane option uniformly per sample, then the
    offset from its centre, dV and tau uniform in the config's random-mode ranges.

    Without `lane_offsets` / `lane_valid` (`(L,)`, from `frenet_lane_offsets`) only the
    current lane is an option.
    """
    return _random_draw(n, key, config, lane_offsets, lane_valid)[0]


def _lookup_of(obs: Scene | Observation,
               lookup: geometry.CenterlineLookup | None = None) -> geometry.CenterlineLookup:
    # One segment table per scene for every centerline query of a sampler call: each
    # rebuilt table is another copy in the compiled program.
    if lookup is None:
        lookup = geometry.CenterlineLookup(obs.centerline, obs.centerline_mask)
    return lookup


def _frame(s: jnp.ndarray, d: jnp.ndarray, lookup: geometry.CenterlineLookup):
    """Smooth Frenet frame: position r(s) + d n(theta_r(s)), theta_r, kappa_r, q."""
    r, theta_r, kappa_r = lookup.to_cartesian(s, jnp.zeros_like(s))
    normal = jnp.stack([-jnp.sin(theta_r), jnp.cos(theta_r)], axis=-1)
    xy = r + d[..., None] * normal
    q = jnp.maximum(1.0 - kappa_r * d, 0.1)
    return xy, theta_r, kappa_r, q


def _current_frame(scene: Scene | Observation,
                   lookup: geometry.CenterlineLookup | None = None):
    """Current ego state and its smooth-frame (s, d, theta_r, kappa_r, q)."""
    lookup = _lookup_of(scene, lookup)
    h = scene.history
    x, y, th, v, a, k = (h.stack()[..., -1, i] for i in range(6))
    v = jnp.maximum(v, 0.0)
    p = jnp.stack([x, y], -1)
    s, d = lookup.project(p)
    # Refine (s, d) in the smooth frame (its normal is the interpolated one, not the
    # segment's), so that the sample's step 0 maps back exactly onto the current position.
    # A fori_loop, not a Python loop: one copy of the frame map (a centerline search) in
    # the compiled program instead of one per iteration.
    def refine(_, sd):
        s, d = sd
        xy, theta_r, _, q = _frame(s, d, lookup)
        err = p - xy
        tangent = jnp.stack([jnp.cos(theta_r), jnp.sin(theta_r)], -1)
        normal = jnp.stack([-jnp.sin(theta_r), jnp.cos(theta_r)], -1)
        return s + jnp.sum(err * tangent, -1) / q, d + jnp.sum(err * normal, -1)

    s, d = jax.lax.fori_loop(0, _FRAME_ITERATIONS, refine, (s, d))
    _, theta_r, kappa_r, q = _frame(s, d, lookup)
    return s, d, th, v, a, k, theta_r, kappa_r, q


def initial_frenet_state(scene: Scene) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Frenet state of the current ego state (last step of `scene.history`).

    Returns:
      `(3,)` (s, s', s'') and `(3,)` (d, d', d'') in m, m/s, m/s^2 (time derivatives).
    """
    return _frenet_state_of(_current_frame(scene))


def _frenet_state_of(frame) -> tuple[jnp.ndarray, jnp.ndarray]:
    s, d, th, v, a, k, theta_r, kappa_r, q = frame
    dth = th - theta_r
    c, sn = jnp.cos(dth), jnp.sin(dth)
    s_dot = v * c / q
    d_dot = v * sn
    a_t = a * c - v * v * k * sn  # world acceleration on the centerline tangent / normal
    a_n = a * sn + v * v * k * c
    s_ddot = (a_t + 2.0 * kappa_r * s_dot * d_dot) / q
    d_ddot = a_n - kappa_r * s_dot * s_dot * q
    return jnp.stack([s, s_dot, s_ddot]), jnp.stack([d, d_dot, d_ddot])


def initial_arc_lateral_state(scene: Scene) -> jnp.ndarray:
    """`(3,)` (d, dd/ds, d^2d/ds^2) of the current ego state (m, 1, 1/m), low-speed mode.

    dd/ds = q tan(dth), d^2d/ds^2 = -kappa_r dd/ds tan(dth) + q / cos^2(dth) *
    (kappa q / cos(dth) - kappa_r) (Werling et al. 2010, kappa_r' = 0), with the heading
    offset dth clipped to +-1.2 rad. Defined at rest (it is geometry, not motion).
    """
    return _arc_lateral_state_of(_current_frame(scene))


def _arc_lateral_state_of(frame) -> jnp.ndarray:
    _, d, th, _, _, k, theta_r, kappa_r, q = frame
    dth = jnp.clip(geometry.wrap_angle(th - theta_r), -1.2, 1.2)
    c, tan = jnp.cos(dth), jnp.tan(dth)
    d1 = q * tan
    d2 = -kappa_r * d1 * tan + q / (c * c) * (k * q / c - kappa_r)
    return jnp.stack([d, d1, d2])


def _quintic(d0: jnp.ndarray, target: jnp.ndarray, tau: jnp.ndarray, t: jnp.ndarray):
    """d(t), d'(t), d''(t) `(T+1,)` of the quintic (d0 (3,)) -> (target, 0, 0) at tau."""
    p0, v0, a0 = d0[0], d0[1], d0[2]
    c0, c1, c2 = p0, v0, 0.5 * a0
    # Residuals the cubic-quintic part must absorb at tau (value, slope, curvature).
    h = target - (c0 + c1 * tau + c2 * tau**2)
    g = -(c1 + 2.0 * c2 * tau)
    f = -2.0 * c2
    c3 = (10.0 * h - 4.0 * g * tau + 0.5 * f * tau**2) / tau**3
    c4 = (-15.0 * h + 7.0 * g * tau - f * tau**2) / tau**4
    c5 = (6.0 * h - 3.0 * g * tau + 0.5 * f * tau**2) / tau**5
    u = jnp.minimum(t, tau)
    pos = c0 + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5))))
    vel = c1 + u * (2 * c2 + u * (3 * c3 + u * (4 * c4 + u * 5 * c5)))
    acc = 2 * c2 + u * (6 * c3 + u * (12 * c4 + u * 20 * c5))
    return pos, vel, acc


def _quartic(s0: jnp.ndarray, speed: jnp.ndarray, tau: jnp.ndarray, t: jnp.ndarray):
    """s(t), s'(t), s''(t) `(T+1,)` of the quartic (s0 (3,)) -> speed, 0 accel at tau."""
    p0, v0, a0 = s0[0], s0[1], s0[2]
    c0, c1, c2 = p0, v0, 0.5 * a0
    g = speed - (c1 + 2.0 * c2 * tau)
    f = -2.0 * c2
    # 3 c3 tau^2 + 4 c4 tau^3 = g and 6 c3 tau + 12 c4 tau^2 = f:
    c4 = (f * tau - 2.0 * g) / (4.0 * tau**3)
    c3 = (3.0 * g - f * tau) / (3.0 * tau**2)
    u = jnp.minimum(t, tau)
    pos = c0 + u * (c1 + u * (c2 + u * (c3 + u * c4))) + speed * (t - u)
    vel = c1 + u * (2 * c2 + u * (3 * c3 + u * 4 * c4))
    acc = 2 * c2 + u * (6 * c3 + u * 12 * c4)
    return pos, vel, acc


def frenet_trajectories(
    scene: Scene | Observation, params: jnp.ndarray, config: FrenetConfig = FrenetConfig(),
    lookup: geometry.CenterlineLookup | None = None,
) -> Trajectory:
    """Trajectories `(N, T+1)` for samples `params (N, 3)` = (D m, dV m/s, tau s).

    `scene` is one unbatched Observation or Scene (vmap over scenes); D is the lateral
    offset from the current lane (the route centerline). See the module docstring for the
    polynomials and the Frenet -> Cartesian map. `lookup`: the route centerline's
    `geometry.CenterlineLookup`, if already built.
    """
    scene = observation_of(scene)
    lookup = _lookup_of(scene, lookup)
    params = jnp.asarray(params, jnp.float32)
    if params.ndim != 2 or params.shape[-1] != 3:
        raise ValueError(f"params: expected shape (N, 3) (D, dV, tau), got {params.shape}")
    frame = _current_frame(scene, lookup)  # once for both initial states
    s_init, d_init = _frenet_state_of(frame)
    arc_init = _arc_lateral_state_of(frame)
    v0 = jnp.maximum(scene.history.speed[..., -1], 0.0)
    current_heading = scene.history.heading[..., -1]
    arc_mode = v0 < config.low_speed
    t = jnp.arange(config.horizon + 1, dtype=jnp.float32) * config.dt

    def one(p: jnp.ndarray) -> Trajectory:
        target_d, dv, tau = p[0], p[1], jnp.maximum(p[2], 1e-3)
        speed = jnp.maximum(v0 + dv, 0.0)
        s, s_dot, s_ddot = _quartic(s_init, speed, tau, t)
        # Lateral, time mode: a quintic in t.
        d_t, d1_t, d2_t = _quintic(d_init, target_d, tau, t)
        # Lateral, low-speed mode: a quintic f in the arc length sigma = s - s0, reaching
        # the target after the distance the longitudinal profile covers in tau; time
        # derivatives by the chain rule.
        s_tau = _quartic(s_init, speed, tau, tau[None])[0][0]
        length = jnp.maximum(s_tau - s_init[0], config.min_lateral_distance)
        sigma = jnp.maximum(s - s_init[0], 0.0)
        f, f1, f2 = _quintic(arc_init, target_d, length, sigma)
        fwd = jnp.maximum(s_dot, 0.0)
        d = jnp.where(arc_mode, f, d_t)
        d_dot = jnp.where(arc_mode, f1 * fwd, d1_t)
        d_ddot = jnp.where(arc_mode, f2 * fwd * fwd + f1 * s_ddot, d2_t)

        xy, theta_r, kappa_r, q = _frame(s, d, lookup)
        # A quartic that brakes to V = 0 may undershoot to s' < 0 by round-off or a
        # strong initial deceleration: the sampler never reverses (headings stay within
        # +-pi/2 of the centerline's).
        long_v = jnp.maximum(s_dot * q, 0.0)
        v2 = long_v * long_v + d_dot * d_dot
        moving = v2 > _MOVING_SPEED**2
        a_t = s_ddot * q - 2.0 * kappa_r * s_dot * d_dot
        a_n = kappa_r * s_dot * s_dot * q + d_ddot
        # Time mode: heading from the velocity, undefined at rest: step 0 keeps the current
        # heading, a standing step the heading of the last moving (or the current) step.
        dth_time = jnp.arctan2(d_dot, long_v)
        c, sn = jnp.cos(dth_time), jnp.sin(dth_time)
        curv_time = jnp.where(moving, (a_n * c - a_t * sn) / jnp.where(moving, v2, 1.0), 0.0)
        head_time = (theta_r + dth_time).at[0].set(current_heading)
        last = jax.lax.cummax(jnp.where(moving, jnp.arange(t.shape[0]), 0), axis=0)
        head_time = jnp.where(moving, head_time, head_time[last])
        # Low-speed mode: heading and curvature from the path d(sigma), defined at rest.
        dth_arc = jnp.arctan2(f1, q)
        ca, ta = jnp.cos(dth_arc), jnp.tan(dth_arc)
        curv_arc = ((f2 + kappa_r * f1 * ta) * ca * ca / q + kappa_r) * ca / q
        dth = jnp.where(arc_mode, dth_arc, dth_time)
        v = jnp.sqrt(jnp.where(v2 > 1e-12, v2, 1.0))
        return Trajectory(
            x=xy[:, 0],
            y=xy[:, 1],
            heading=jnp.where(arc_mode, theta_r + dth_arc, head_time),
            speed=jnp.where(v2 > 1e-12, v, 0.0),
            acceleration=a_t * jnp.cos(dth) + a_n * jnp.sin(dth),
            curvature=jnp.where(arc_mode, curv_arc, curv_time),
        )

    return jax.vmap(one)(params)


def frenet_grid(scene: Scene | Observation, config: FrenetConfig = FrenetConfig()) -> Trajectory:
    """The grid's trajectories `(N, T+1)`, N = `config.grid_size`, in `frenet_grid_params`
    order, over the observation's lane options (`frenet_lane_offsets`)."""
    obs = observation_of(scene)
    lookup = _lookup_of(obs)
    offsets, valid = frenet_lane_offsets(obs, config, lookup)
    return frenet_trajectories(obs, frenet_grid_params(config, offsets, valid), config,
                               lookup)


def frenet_random(
    scene: Scene | Observation, n: int, *, key: jax.Array, config: FrenetConfig = FrenetConfig()
) -> Trajectory:
    """`n` trajectories `(n, T+1)`: per sample a valid lane option uniformly, then (offset
    from its centre, dV, tau) uniform in the config's ranges.

    jit with `jax.jit(frenet_random, static_argnums=1, static_argnames="config")`.
    """
    obs = observation_of(scene)
    lookup = _lookup_of(obs)
    offsets, valid = frenet_lane_offsets(obs, config, lookup)
    params = frenet_random_params(n, key=key, config=config, lane_offsets=offsets,
                                  lane_valid=valid)
    return frenet_trajectories(obs, params, config, lookup)


def frenet_controls(
    traj: Trajectory,
    bicycle: BicycleConfig = _BICYCLE,
    inverse: InverseConfig = _INVERSE,
) -> jnp.ndarray:
    """Bicycle controls `(N, T, 2)` (accel m/s^2, steer rad) that re-roll the samples.

    `dynamics.invert_bicycle` on x, y, heading, speed; the controls are clipped to the
    bicycle's bounds, so a sample beyond them re-rolls only approximately.
    `rollout_bicycle(initial_state_from(traj, 0), frenet_controls(traj))` is a dynamically
    feasible version of the samples.
    """
    return invert_bicycle(traj, bicycle, inverse)


class FrenetCandidates(NamedTuple):
    """What `frenet_candidates` returns for N samples of one scene.

    - `trajectories`: Trajectory `(N, T+1)`, the bicycle re-roll of `controls` from the
      current ego state: what the car would drive, and what the planner costs.
    - `controls`: `(N, T, 2)` the recovered controls (inside the bicycle's bounds).
    - `feasible`: `(N,)` bool, the re-roll stays within `feasibility_tolerance` of the
      polynomial sample at every step.
    - `valid`: `(N,)` bool, the sample's lane option exists (grid samples of a missing lane
      are copies of the current lane's: False; always True in the random mode).
    - `lanes`: `(N,)` int32 lane option of each sample (0 current, 1 left, 2 right).
    - `polynomial`: Trajectory `(N, T+1)`, the polynomial samples themselves.
    """

    trajectories: Trajectory
    controls: jnp.ndarray
    feasible: jnp.ndarray
    valid: jnp.ndarray
    lanes: jnp.ndarray
    polynomial: Trajectory


def frenet_candidates(
    scene: Scene | Observation,
    key: jax.Array | None,
    n: int,
    config: FrenetConfig = FrenetConfig(),
    bicycle: BicycleConfig = _BICYCLE,
    *,
    grid: bool = False,
) -> FrenetCandidates:
    """Frenet candidates held to the bicycle's dynamics, as every sampler is.

    Samples `n` random (or, with `grid=True`, the config's grid; `n` and `key` unused)
    polynomial trajectories over the lane options, recovers their controls with
    `dynamics.invert_bicycle` (`config.inverse`; the controls are clipped to the bounds)
    and re-rolls them with `dynamics.rollout_bicycle` from the current ego state. A sample
    beyond the bicycle's bounds (acceleration, steering) re-rolls away from its
    polynomial: it is returned as re-rolled (that is what the car would drive) and flagged
    `feasible = False` when it leaves `config.feasibility_tolerance` (m) at some step.
    jit with `n`, `config`, `bicycle`, `grid` static.
    """
    obs = observation_of(scene)
    lookup = _lookup_of(obs)
    offsets, lane_valid = frenet_lane_offsets(obs, config, lookup)
    if grid:
        params = frenet_grid_params(config, offsets, lane_valid)
        lanes = jnp.asarray(frenet_grid_lanes(config), jnp.int32)
        valid = lane_valid[lanes]
    else:
        if key is None:
            raise ValueError("frenet_candidates: the random mode needs a key")
        params, lanes = _random_draw(n, key, config, offsets, lane_valid)
        valid = jnp.ones(lanes.shape, bool)
    poly = frenet_trajectories(obs, params, config, lookup)
    controls = invert_bicycle(poly, bicycle, config.inverse)
    state = initial_state_from(obs.history, -1)
    states = jnp.broadcast_to(state, (controls.shape[0], state.shape[-1]))
    rolled = rollout_bicycle(states, controls, bicycle)
    err = jnp.hypot(rolled.x - poly.x, rolled.y - poly.y)
    feasible = jnp.max(err, axis=-1) <= config.feasibility_tolerance
    return FrenetCandidates(rolled, controls, feasible, valid, lanes, poly)
