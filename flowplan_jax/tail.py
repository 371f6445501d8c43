"""A cost-to-go for closed loop: each candidate's 2 s plan continued by a lane-following
IDM tail and costed over the tail too (issue 13, item 4).

Why: over the 2 s horizon a lane change out from behind a slow leader is still half done
when the plan ends, so its cost sees the lateral manoeuvre (centerline, jerk, twist) but
not the free lane it buys, and keep-lane wins; on highway-v0 FlowPlan and the Frenet grid
followed slow leaders for whole episodes while highway-env's IDM/MOBIL vehicles overtook.
The tail gives every candidate (samples and fallbacks alike) the same simple continuation
from its final state, so the ranking sees where each plan leaves the car. Measured on
highway-env val seeds 100-109 (`costs.CostConfig`, DRIVING_COST): with the cut-in weight
0.005 the tail adds 0.2 m/s (23.51 -> 23.73) and raises the min settled time gaps
(highway-v0 1.15 -> 1.28 s, merge-v0 0.51 -> 0.73 s); the larger part of the speed came
from the cut-in weight (0.02 -> 0.005), not from the tail.

- lane: the lane option nearest to the candidate's final position (the current lane always
  counts, a side lane where the point lies inside its valid extent, as in the cost);
- steering: the fallbacks' lane-tracking law towards that lane (`fallbacks.
  lane_tracking_steer`);
- acceleration: the Intelligent Driver Model (Treiber et al. 2000) behind the nearest
  actor ahead in that lane (centre within `lane_half_width` of the lane, its most likely
  prediction mode), towards `v_des` of the cost (`costs.desired_speed`):

      a = a_max (1 - (v / v_des)^delta - (s* / gap)^2),
      s* = s_0 + max(0, v T_h + v (v - v_lead) / (2 sqrt(a_max b))),

  clipped to the bicycle's bounds: braking-capable, so a fast plan that ends close behind
  a leader pays for the braking it forces, not for driving through it;
- the actors' predictions are continued at the velocity of their last predicted step
  (`extend_predictions`), and lanes that run to the end of the observation's window are
  continued along their last segment (`extend_lanes`; a lane that ends inside the window,
  e.g. a merge lane, is not);
- cost: `batched_planner_cost` of the tail (its first state is the candidate's last) with
  the planner's gains except jerk, twist and bounds (the tail is a model of what follows,
  not a plan to smooth) and the headway's cut-in hypothesis for cars in the next lane
  (`headway_adjacent_weight`: a hedge of the plan; the tail's IDM follows its own lane's
  leader; at a traced step of highway-v0 val seed 103 the hypothesis charged the tails
  15-57 of headway, the most to those that pass the car in the next lane, so the ego kept
  that car's pace), times `weight`. Its
  progress term continues the plan's along the same current-lane centerline, so plan +
  tail is the progress over T + tail steps.

The tail is only for ranking: the executed plan is the chosen candidate's own 2 s
controls; the learned samplers are trained and the paper's tables are costed without it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from flowplan_jax.costs import CostConfig, batched_planner_cost, desired_speed, lane_options
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, step_bicycle
from flowplan_jax.fallbacks import FallbackConfig, lane_tracking_steer
from flowplan_jax.geometry import CenterlineLookup, project_to_lanes, safe_norm
from flowplan_jax.types import Observation, Trajectory


@dataclasses.dataclass(frozen=True)
class TailConfig:
    """Static tail settings (hashable). `steps = 0` turns the tail off.

    Attributes:
      steps: tail length (steps of the cost's dt; 20 = 2 s).
      weight: factor on the tail's cost (1: plan and tail count alike).
      idm_max_accel: a_max (m/s^2); idm_comfort_decel: b (m/s^2, > 0);
      idm_time_headway: T_h (s); idm_min_gap: s_0 (m); idm_delta: the free-road exponent.
      lane_half_width: (m) an actor whose predicted centre is within this of the tail's
        lane is in it (a leader candidate).
      lane_extension: (m) how far a lane that reaches the end of the observation's window
        is continued along its last segment.
      tracking: the lane-tracking gains (the fallbacks' law).
    """

    steps: int = 0
    weight: float = 1.0
    idm_max_accel: float = 1.5
    idm_comfort_decel: float = 3.0
    idm_time_headway: float = 1.0
    idm_min_gap: float = 2.0
    idm_delta: float = 4.0
    lane_half_width: float = 1.8
    lane_extension: float = 200.0
    tracking: FallbackConfig = FallbackConfig()

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"TailConfig.steps must be >= 0, got {self.steps}")
        if not self.weight >= 0.0:
            raise ValueError(f"TailConfig.weight must be >= 0, got {self.weight}")
        for name in ("idm_max_accel", "idm_comfort_decel", "idm_delta", "lane_half_width"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"TailConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("idm_time_headway", "idm_min_gap", "lane_extension"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"TailConfig.{name} must be >= 0, got {getattr(self, name)}")


def extend_predictions(obs: Observation, steps: int) -> jnp.ndarray:
    """The actors' predictions continued for `steps` more steps `(A, K, steps, 3)`: each
    mode at the velocity of its last predicted step (its last position difference; the
    current state's position before step 1 when T = 1), heading held."""
    pred = jnp.asarray(obs.predictions, jnp.float32)  # (A, K, T, 3)
    last = pred[:, :, -1, :2]
    if pred.shape[2] >= 2:
        prev = pred[:, :, -2, :2]
    else:
        prev = jnp.broadcast_to(obs.actor_state[:, None, :2], last.shape)
    j = jnp.arange(1, steps + 1, dtype=jnp.float32)[None, None, :, None]
    xy = last[:, :, None] + j * (last - prev)[:, :, None]
    heading = jnp.broadcast_to(pred[:, :, -1:, 2:], xy.shape[:-1] + (1,))
    keep = (obs.prediction_probs > 0.0)[:, :, None, None]
    return jnp.where(keep, jnp.concatenate([xy, heading], -1), 0.0)


def extend_lanes(
    lanes: jnp.ndarray, masks: jnp.ndarray, length: float
) -> jnp.ndarray:
    """Lanes `(L, P, 2)` whose last point is valid (they leave the observation's window)
    with that point moved `length` m further along their last segment; others unchanged.
    Points before the last keep their arc length, so s and d there are unchanged."""
    last, prev = lanes[:, -1], lanes[:, -2]
    step = last - prev
    norm = safe_norm(step)[:, None]
    grow = masks[:, -1] & masks[:, -2] & (norm[:, 0] > 1e-6)
    moved = last + jnp.where(grow[:, None], step / jnp.maximum(norm, 1e-6) * length, 0.0)
    return lanes.at[:, -1].set(moved)


def tail_observation(obs: Observation, config: TailConfig) -> Observation:
    """The observation the tail is costed against: predictions for the tail's steps,
    lanes continued (`extend_predictions`, `extend_lanes`)."""
    lanes = extend_lanes(obs.lanes, obs.lanes_mask, config.lane_extension)
    return obs.replace(
        centerline=lanes[0],
        side_lanes=lanes[1:],
        predictions=extend_predictions(obs, config.steps),
    )


def rollout_tail(
    final_states: jnp.ndarray,
    obs: Observation,
    cost: CostConfig,
    config: TailConfig,
    bicycle: BicycleConfig = BicycleConfig(),
) -> Trajectory:
    """The tail of each candidate, `Trajectory` `(N, steps+1)` (step 0 = `final_states`).

    Args:
      final_states: `(N, 6)` the candidates' last states (TRAJECTORY_FIELDS order, ego
        frame of `obs`).
      obs: the TAIL observation (`tail_observation`: its predictions cover the tail's
        steps; the step before the tail is the original observation's last prediction,
        read here from `obs.predictions` extrapolated backwards by one step).
      cost: for `v_des` (`costs.desired_speed`).
    """
    steps = config.steps
    lanes, masks = obs.lanes, obs.lanes_mask
    lookups = [CenterlineLookup(lanes[i], masks[i]) for i in range(lanes.shape[0])]

    # Leaders: each actor's most likely mode, its position at the tail's steps 0..steps
    # (step 0 = one step before the tail's first prediction), on every lane.
    pred = obs.predictions  # (A, K, steps, 3)
    main = jnp.argmax(obs.prediction_probs, axis=1)
    xy = jnp.take_along_axis(pred[..., :2], main[:, None, None, None], axis=1)[:, 0]
    first_step = xy[:, 1:2] - xy[:, 0:1] if steps >= 2 else jnp.zeros_like(xy[:, :1])
    xy = jnp.concatenate([xy[:, :1] - first_step, xy], axis=1)  # (A, steps+1, 2)
    proj = [lk.project(xy) for lk in lookups]
    s_act = jnp.stack([p[0] for p in proj])  # (L, A, steps+1)
    d_act = jnp.stack([p[1] for p in proj])
    in_lane = (jnp.abs(d_act) < config.lane_half_width) & obs.actor_mask[None, :, None]
    half_len = 0.5 * (obs.ego_size[0] + obs.actor_size[:, 0])  # (A,)

    # The nearest lane option at the final position, as the cost's centerline term sees it.
    s0, d0, length, valid = project_to_lanes(final_states[:, :2], lanes, masks)  # (L, N)
    option = lane_options(s0, length, valid)
    lane = jnp.argmin(jnp.where(option, jnp.abs(d0), jnp.inf), axis=0)  # (N,)
    pick = jax.nn.one_hot(lane, lanes.shape[0], dtype=jnp.float32).T  # (L, N)
    v_des = desired_speed(obs, cost)
    root_ab = 2.0 * jnp.sqrt(config.idm_max_accel * config.idm_comfort_decel)

    def body(state: jnp.ndarray, j: jnp.ndarray):
        sd = [lk.project(state[:, :2]) for lk in lookups]
        refs = [lk.to_cartesian(s, jnp.zeros_like(s)) for lk, (s, _) in zip(lookups, sd,
                                                                          strict=True)]
        sel = lambda vals: jnp.sum(pick * jnp.stack(vals), 0)  # noqa: E731
        s_ego = sel([p[0] for p in sd])
        d_ego = sel([p[1] for p in sd])
        heading_ref = sel([r[1] for r in refs])
        kappa_ref = sel([r[2] for r in refs])
        steer = lane_tracking_steer(state, d_ego, heading_ref, kappa_ref, bicycle,
                                    config.tracking)

        s_a = jnp.einsum("ln,la->na", pick, s_act[:, :, j])  # (N, A)
        s_next = jnp.einsum("ln,la->na", pick, s_act[:, :, j + 1])
        inl = jnp.einsum("ln,la->na", pick, in_lane[:, :, j].astype(jnp.float32)) > 0.5
        ahead = inl & (s_a > s_ego[:, None])
        gap = jnp.where(ahead, s_a - s_ego[:, None] - half_len[None], jnp.inf)
        lead = jnp.argmin(gap, axis=1)
        gap_lead = jnp.take_along_axis(gap, lead[:, None], 1)[:, 0]
        v_lead = jnp.take_along_axis((s_next - s_a) / cost.dt, lead[:, None], 1)[:, 0]
        v = jnp.maximum(state[:, 3], 0.0)
        s_star = config.idm_min_gap + jnp.maximum(
            0.0, v * config.idm_time_headway + v * (v - v_lead) / root_ab
        )
        has_lead = jnp.isfinite(gap_lead)
        interaction = jnp.where(
            has_lead, (s_star / jnp.maximum(jnp.where(has_lead, gap_lead, 1.0), 0.1)) ** 2, 0.0
        )
        accel = config.idm_max_accel * (1.0 - (v / v_des) ** config.idm_delta - interaction)
        new = step_bicycle(state, jnp.stack([accel, steer], -1), bicycle)
        return new, new

    _, states = jax.lax.scan(body, final_states, jnp.arange(steps))  # (steps, N, 6)
    stacked = jnp.concatenate([final_states[None], states], 0).swapaxes(0, 1)
    return Trajectory.from_stacked(stacked)


def tail_cost(
    trajectories: Trajectory,
    obs: Observation,
    cost: CostConfig,
    config: TailConfig,
    bicycle: BicycleConfig = BicycleConfig(),
) -> jnp.ndarray:
    """`weight *` the cost of each candidate's tail `(N,)` (module docstring); 0 when
    `config.steps == 0`. `trajectories`: the candidates `(N, T+1)` in `obs`'s ego frame."""
    if config.steps == 0:
        return jnp.zeros(trajectories.x.shape[:1], jnp.float32)
    tail_obs = tail_observation(obs, config)
    final = initial_state_from(trajectories, -1)
    tails = rollout_tail(final, tail_obs, cost, config, bicycle)
    tail_gains = dataclasses.replace(cost, w_jerk=0.0, w_twist=0.0, w_bounds=0.0,
                                     headway_adjacent_weight=0.0)
    costs, _ = batched_planner_cost(tails, tail_obs, tail_gains)
    return config.weight * costs
