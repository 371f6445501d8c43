"""Drive the ego of highway-env (`highway-v0`, `merge-v0`) with `plan()` (optional `[sim]` extra).

Unlike the log replay, traffic here reacts (IDM / MOBIL). Each policy step (0.1 s) the
environment's state becomes a `Scene` in the ego frame: the ego history (our own buffer of
the states after each step, constant-velocity backwards before the first), the current
lane's centerline (continued into the next lane where it ends), the lane options beside it
(`side_lanes`: the lanes of the same road segment with index +-1 that exist, each sampled
like the centerline from the ego's own lane coordinate and assigned to left / right by the
side it lies on in the ego frame), the nearest vehicles and static road objects
(merge-v0's obstacle at the end of its ramp lane) within `actor_radius` with
`predict.predict_actors` hypotheses (no heading history: the turn-rate mode equals
constant velocity), no logged futures (masks False) and no expert (the current
state repeated). The first control of the plan is applied as a `ContinuousAction`
(`HighwayConfig.control`: as is, or with the bounded lane-tracking correction of
`sim.control`).

Facts of highway-env 1.12.1 (read from its source) and how they are converted here:

- `ContinuousAction` maps [-1, 1]^2 linearly (`utils.lmap`) to acceleration in
  `acceleration_range` (default (-5, 5) m/s^2; we configure our planner's (-8, 4)) and
  steering in `steering_range` (-pi/4, pi/4) rad, clipped; `controls_to_action` inverts
  that map.
- Its `Vehicle.step` is a kinematic bicycle about the body centre with slip angle
  beta = atan(tan(delta) / 2): the centre moves at speed v along heading + beta and
  heading' = v sin(beta) / (LENGTH / 2), LENGTH = 5 m. The centre's path curvature is
  therefore 2 sin(beta) / LENGTH. Our planner's model has curvature kappa = tan(delta_ours) /
  wheelbase, so the environment steering that drives the same path curvature is
  beta = asin(kappa LENGTH / 2), delta_env = atan(2 tan(beta)). The ego frame's heading
  is the centre's direction of travel, heading + beta (equal to our model's heading, which
  is the direction of travel of its reference point).
- `simulation_frequency` 20 with `policy_frequency` 10: the environment runs
  `simulation_frequency // policy_frequency` sub-steps of 1 / simulation_frequency s per
  action, so the default 15 Hz with a 10 Hz policy advances 1/15 s per 0.1 s step (the world
  at 2/3 speed); 20 / 10 advances exactly 0.1 s.
- `merge-v0`'s `_rewards` does `action in [0, 2]` (a discrete lane-change action), which
  raises on a continuous action array (already inside `reset`); `make_env` builds a
  subclass whose `_rewards` passes `action=None`.

Metrics per episode (`run_episode`): collision (`vehicle.crashed`), steps driven, mean
speed (m/s), progress (m, the ego's longitudinal displacement along +x, the road direction
of both environments), and the minimum time gap to the vehicle ahead in the ego's lane:
bumper-to-bumper gap / ego speed (s), over steps with a leader within `gap_range` m while
the ego is settled in its lane (|offset| <= `settled_offset`), after `gap_warmup` s
(`min_time_gap_all`: from the first step); completed lane changes (the
ego's lane index, highway-env's nearest lane, changes and the new lane is held for 1 s);
off-road (`vehicle.on_road` False at some step).

Baseline (`run_episode(None, ...)`, `IDM_BASELINE`): highway-env's own `IDMVehicle` (IDM
longitudinal control, MOBIL lane changes, its own steering controller) replaces the ego
after the seeded reset, at the same position, heading and speed, with target speed
`idm_target_speed` (default: the driving cost's desired speed on these roads,
min(`CostConfig.default_speed_limit`, `desired_speed`) = 29 m/s, below the roads' 30 m/s
limit); the metrics are measured exactly as for a planner.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from flowplan_jax.data.polylines import frame_points
from flowplan_jax.dynamics import BicycleConfig
from flowplan_jax.predict import predict_actors
from flowplan_jax.sim.control import ControlConfig, executed_control
from flowplan_jax.sim.replay import Decision
from flowplan_jax.types import (
    HISTORY_STEPS,
    HORIZON_STEPS,
    MAX_ACTORS,
    NUM_CENTERLINE_POINTS,
    Scene,
    Trajectory,
)

__all__ = [
    "ENV_IDS",
    "IDM_TARGET_SPEED",
    "HighwayConfig",
    "controls_to_action",
    "evaluate",
    "jitted_plan_step",
    "make_env",
    "run_episode",
    "scene_from_env",
]

ENV_IDS = ("highway-v0", "merge-v0")
ENV_LENGTH = 5.0  # m, highway-env Vehicle.LENGTH (the slip-angle model's length)
IDM_TARGET_SPEED = 29.0  # m/s, the driving cost's v_des where the map gives no limit


def _require() -> Any:
    try:
        import gymnasium
        import highway_env  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            "flowplan_jax.sim.highway_env needs the optional extra: pip install '.[sim]' "
            "(highway-env==1.12.1, gymnasium)"
        ) from err
    return gymnasium


@dataclasses.dataclass(frozen=True)
class HighwayConfig:
    """Static adapter parameters (units: m, s, rad).

    Attributes:
      env_id: one of `ENV_IDS`.
      duration: episode length (s of simulated time); merge-v0 also ends past its road end.
      simulation_frequency, policy_frequency: Hz; the policy step must equal `dt`.
      env_overrides: extra highway-env config entries as (key, value) pairs.
      acceleration_range, steering_range: the ContinuousAction ranges. The acceleration
        range defaults to our planner's bounds (`BicycleConfig` min / max_accel, -8 / 4
        m/s^2) instead of highway-env's +-5, so that a planned hard brake is executed as
        planned; the steering range stays highway-env's +-pi/4 (curvature up to
        2 sin(atan(tan(pi/4) / 2)) / 5 = 0.179 1/m; tighter planned turns are clipped).
      history_steps, horizon_steps, num_centerline_points, max_actors: H, T, P, A.
      actor_radius: vehicles within this centre distance are actors.
      route_behind, route_ahead_min, route_ahead_time: centerline window as in the data
        scenes: behind + max(ahead_min, ahead_time * v) metres, P points.
      gap_range: a leader farther than this does not count for the time gap.
      settled_offset: the time gap counts while the ego is within this lateral distance
        of its lane centre (not mid lane change).
      bicycle: our planner's dynamics (wheelbase for the curvature conversion).
      control: how a plan's first control is executed (`sim.control`).
      lane_change_hold: a new lane counts as a completed lane change once held this long (s).
      gap_warmup: the time gap counts from this time on (s; one planning horizon): the
        spawn spacing of highway-env is not the policy's (seed 100 of highway-v0 starts
        0.55 s behind its leader whatever drives the ego); `min_time_gap_all` keeps every
        step.
    """

    env_id: str = "highway-v0"
    duration: float = 20.0
    simulation_frequency: int = 20
    policy_frequency: int = 10
    env_overrides: tuple[tuple[str, Any], ...] = ()
    acceleration_range: tuple[float, float] = (-8.0, 4.0)
    steering_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)
    history_steps: int = HISTORY_STEPS
    horizon_steps: int = HORIZON_STEPS
    num_centerline_points: int = NUM_CENTERLINE_POINTS
    max_actors: int = MAX_ACTORS
    actor_radius: float = 50.0
    route_behind: float = 10.0
    route_ahead_min: float = 60.0
    route_ahead_time: float = 3.0
    gap_range: float = 100.0
    settled_offset: float = 1.0
    bicycle: BicycleConfig = BicycleConfig()
    control: ControlConfig = ControlConfig()
    lane_change_hold: float = 1.0
    gap_warmup: float = 2.0

    def __post_init__(self) -> None:
        if self.env_id not in ENV_IDS:
            raise ValueError(
                f"HighwayConfig.env_id: expected one of {ENV_IDS}, got {self.env_id!r}"
            )
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(
                "HighwayConfig: simulation_frequency must be a multiple of policy_frequency "
                f"(got {self.simulation_frequency} / {self.policy_frequency}); otherwise the "
                "world runs slower than the policy clock"
            )
        if abs(1.0 / self.policy_frequency - self.bicycle.dt) > 1e-9:
            raise ValueError(
                f"HighwayConfig.policy_frequency {self.policy_frequency} Hz does not match the "
                f"planner step {self.bicycle.dt} s"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_frequency


def _continuous_merge_class() -> type:
    """merge-v0 whose `_rewards` ignores the action (it tests `action in [0, 2]`, a discrete
    lane-change action, which raises on a continuous action array; `reset` already calls it,
    so the fix must be on the class, before construction)."""
    from highway_env.envs.merge_env import MergeEnv

    class ContinuousMergeEnv(MergeEnv):
        def _rewards(self, action: Any) -> dict[str, float]:
            return super()._rewards(None)

    return ContinuousMergeEnv


def make_env(config: HighwayConfig = HighwayConfig()) -> Any:
    """A gymnasium env with continuous actions at `policy_frequency` and an exact clock."""
    gymnasium = _require()
    env_config = {
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": list(config.acceleration_range),
            "steering_range": list(config.steering_range),
            "clip": True,
        },
        "simulation_frequency": config.simulation_frequency,
        "policy_frequency": config.policy_frequency,
        "duration": config.duration,
        "offscreen_rendering": True,
    }
    env_config.update(dict(config.env_overrides))
    if config.env_id == "merge-v0":
        return _continuous_merge_class()(config=env_config)
    return gymnasium.make(config.env_id, config=env_config)


def controls_to_action(
    control: np.ndarray, config: HighwayConfig = HighwayConfig(), speed: float | None = None
) -> np.ndarray:
    """Our control (acceleration m/s^2, steering rad of the rear-axle model) -> env action.

    Acceleration maps linearly into [-1, 1] over `acceleration_range`. highway-env does not
    stop a braking car at 0 (its speed goes negative, down to -40 m/s: the car reverses),
    while our model clamps v >= 0; with the current `speed` given, the acceleration is
    limited to -speed / dt so that the car stops at the end of the step instead. The steering is
    converted to the environment's body-centre steering with the same path curvature:
    kappa = tan(delta) / wheelbase, beta = asin(clip(kappa * 5 / 2, -1, 1)),
    delta_env = atan(2 tan(beta)), then mapped over `steering_range`. Both clipped.

    Returns:
      `(2,)` float32 action in [-1, 1]^2.
    """
    a, delta = float(control[0]), float(control[1])
    if speed is not None:
        a = max(a, -max(float(speed), 0.0) / config.dt)
    kappa = math.tan(delta) / config.bicycle.wheelbase
    beta = math.asin(max(-1.0, min(1.0, kappa * ENV_LENGTH / 2.0)))
    delta_env = math.atan(2.0 * math.tan(beta))
    lo_a, hi_a = config.acceleration_range
    lo_s, hi_s = config.steering_range
    act = np.array(
        [2.0 * (a - lo_a) / (hi_a - lo_a) - 1.0, 2.0 * (delta_env - lo_s) / (hi_s - lo_s) - 1.0]
    )
    return np.clip(act, -1.0, 1.0).astype(np.float32)


def _travel_heading(vehicle: Any) -> float:
    """Direction of travel of the body centre: heading + beta(current steering)."""
    action = getattr(vehicle, "action", None)  # static road objects have none
    delta = float(action.get("steering", 0.0)) if isinstance(action, dict) else 0.0
    return float(vehicle.heading) + math.atan(0.5 * math.tan(delta))


def _lane_points(network: Any, lane_index: Any, position: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points `(P, 2)` at lane coordinates `s` along the lane, continued into next lanes."""
    lane = network.get_lane(lane_index)
    out = np.zeros((len(s), 2))
    offset, index, cur = 0.0, lane_index, lane
    remaining = np.ones(len(s), bool)
    for _ in range(6):
        local = s - offset
        try:
            nxt = tuple(network.next_lane(index, position=cur.position(cur.length, 0.0)))
        except (KeyError, ValueError):
            nxt = tuple(index)
        last = nxt == tuple(index)
        take = remaining & (last | (local <= cur.length))
        for i in np.flatnonzero(take):
            out[i] = cur.position(float(local[i]), 0.0)
        remaining &= ~take
        if not remaining.any():
            break
        offset += cur.length
        index, cur = nxt, network.get_lane(nxt)
    for i in np.flatnonzero(remaining):  # pragma: no cover - very long windows only
        out[i] = cur.position(float(s[i] - offset), 0.0)
    return out


def scene_from_env(
    env: Any, history: np.ndarray, history_controls: np.ndarray, config: HighwayConfig
) -> Scene:
    """The ego-frame `Scene` of the environment's current state (numpy float32 / bool).

    Args:
      env: a `make_env` environment after `reset`.
      history: `(H+1, 6)` ego states in world coordinates (TRAJECTORY_FIELDS order), the
        last one the current state; history_controls: `(H, 2)` controls between them.
      config: static.
    """
    base = env.unwrapped
    ego = base.vehicle
    h, horizon = config.history_steps, config.horizon_steps
    p, a = config.num_centerline_points, config.max_actors
    if history.shape != (h + 1, 6) or history_controls.shape != (h, 2):
        raise ValueError(
            f"scene_from_env: history must be ({h + 1}, 6) and history_controls ({h}, 2), got "
            f"{history.shape} and {history_controls.shape}"
        )
    origin = np.asarray(history[-1, :2], np.float64)
    theta = float(history[-1, 2])
    hxy = frame_points(history[:, :2], origin, theta)
    hist = Trajectory(
        x=hxy[:, 0], y=hxy[:, 1], heading=history[:, 2] - theta, speed=history[:, 3],
        acceleration=history[:, 4], curvature=history[:, 5],
    )
    hist = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float32), hist)
    hist.x[-1] = hist.y[-1] = hist.heading[-1] = 0.0

    speed = max(float(history[-1, 3]), 0.0)
    ahead = max(config.route_ahead_min, config.route_ahead_time * speed)
    network = base.road.network
    lane = network.get_lane(ego.lane_index)
    s_ego, _ = lane.local_coordinates(ego.position)
    s = s_ego - config.route_behind + np.arange(p) * (config.route_behind + ahead) / (p - 1)
    centerline = frame_points(_lane_points(network, ego.lane_index, ego.position, s), origin, theta)
    side_lanes = np.zeros((2, p, 2), np.float32)
    side_mask = np.zeros((2, p), bool)
    for index in side_lane_indices(network, ego.lane_index):
        side = network.get_lane(index)
        s_side, _ = side.local_coordinates(ego.position)
        ss = s_side - config.route_behind + np.arange(p) * (config.route_behind + ahead) / (p - 1)
        pts = frame_points(_lane_points(network, index, ego.position, ss), origin, theta)
        slot = 0 if float(np.mean(pts[:, 1])) > 0.0 else 1  # left of the ego frame: +y
        side_lanes[slot] = pts
        side_mask[slot] = True

    # Vehicles and static road objects (merge-v0's obstacle at the end of the ramp lane):
    # both collide with the ego, so both are actors.
    others = [v for v in list(base.road.vehicles) + list(base.road.objects) if v is not ego]
    dist = np.array([np.hypot(*(np.asarray(v.position) - origin)) for v in others])
    order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= config.actor_radius][:a]
    state = np.zeros((a, 4), np.float32)
    size = np.zeros((a, 2), np.float32)
    mask = np.zeros((a,), bool)
    for slot, i in enumerate(order):
        v = others[i]
        xy = frame_points(np.asarray(v.position), origin, theta)
        hd = math.atan2(math.sin(_travel_heading(v) - theta), math.cos(_travel_heading(v) - theta))
        state[slot] = (xy[0], xy[1], hd, max(float(v.speed), 0.0))
        size[slot] = (float(v.LENGTH), float(v.WIDTH))
        mask[slot] = True
    preds, probs = predict_actors(state, mask, horizon=horizon, dt=config.dt)
    zeros_t = np.zeros(horizon + 1, np.float32)
    cur = np.asarray([0.0, 0.0, 0.0, speed], np.float32)
    expert = Trajectory(
        x=zeros_t, y=zeros_t.copy(), heading=zeros_t.copy(), speed=np.full(horizon + 1, cur[3]),
        acceleration=zeros_t.copy(), curvature=zeros_t.copy(),
    )
    return Scene.from_fields(
        history=hist,
        history_controls=np.asarray(history_controls, np.float32),
        ego_size=np.array([ego.LENGTH, ego.WIDTH], np.float32),
        centerline=centerline.astype(np.float32),
        centerline_mask=np.ones((p,), bool),
        side_lanes=side_lanes.astype(np.float32),
        side_lanes_mask=side_mask,
        actor_state=state,
        actor_size=size,
        actor_mask=mask,
        predictions=np.asarray(preds, np.float32),
        prediction_probs=np.asarray(probs, np.float32),
        actor_future=np.zeros((a, horizon, 3), np.float32),
        actor_future_mask=np.zeros((a, horizon), bool),
        expert=expert,
        expert_controls=np.zeros((horizon, 2), np.float32),
    )


def side_lane_indices(network: Any, lane_index: Any) -> list[tuple]:
    """The lane indices beside `lane_index` on its road segment (id -1 and +1 that exist)."""
    a, b, i = lane_index
    n = len(network.graph[a][b])
    return [(a, b, j) for j in (i - 1, i + 1) if 0 <= j < n]


def _ego_state(vehicle: Any) -> np.ndarray:
    return np.array(
        [vehicle.position[0], vehicle.position[1], _travel_heading(vehicle), vehicle.speed], float
    )


def _time_gap(base: Any, config: HighwayConfig) -> float:
    """Bumper-to-bumper gap to the leader in the ego's lane / ego speed (s), inf if none.

    Counted only while the ego is settled in its lane (|lateral offset| <= `settled_offset`):
    mid lane change, highway-env's lane index flips to the target lane and its "leader" can
    be a car still alongside (a negative gap that is not tailgating)."""
    ego = base.vehicle
    front, _ = base.road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return math.inf
    lane = base.road.network.get_lane(ego.lane_index)
    s_ego, d_ego = lane.local_coordinates(ego.position)
    if abs(d_ego) > config.settled_offset:
        return math.inf
    gap = lane.local_coordinates(front.position)[0] - s_ego - 0.5 * (front.LENGTH + ego.LENGTH)
    if gap > config.gap_range:
        return math.inf
    return max(gap, 0.0) / max(float(ego.speed), 0.1)


PlanStep = Callable[[Scene, jax.Array], Decision]


def _idm_ego(base: Any, target_speed: float) -> Any:
    """Replace the ego by highway-env's `IDMVehicle` in the same state (the baseline)."""
    from highway_env.vehicle.behavior import IDMVehicle

    ego = base.vehicle
    idm = IDMVehicle(base.road, ego.position, heading=ego.heading, speed=ego.speed,
                     target_speed=target_speed)
    base.road.vehicles[base.road.vehicles.index(ego)] = idm
    base.vehicle = idm  # controlled_vehicles = [idm]; ContinuousAction acts on it (ignored)
    return idm


def run_episode(
    plan_step: PlanStep | None,
    config: HighwayConfig = HighwayConfig(),
    *,
    seed: int,
    key: jax.Array,
    max_steps: int | None = None,
    env: Any = None,
    idm_target_speed: float = IDM_TARGET_SPEED,
) -> dict[str, float]:
    """Drive one episode (seeded reset) with `plan_step(scene, key) -> Decision` (jit it);
    `plan_step=None`: highway-env's IDMVehicle drives the ego (the baseline, module doc).

    Returns:
      dict: collision (0/1), steps, duration (s), mean_speed (m/s), progress (m),
      min_time_gap (s; inf without a leader), fallback_fraction, lane_changes (completed),
      off_road (0/1).
    """
    env = env if env is not None else make_env(config)
    env.reset(seed=seed)
    base = env.unwrapped
    if plan_step is None:
        _idm_ego(base, idm_target_speed)
    h, wb = config.history_steps, config.bicycle.wheelbase
    s0 = _ego_state(base.vehicle)
    t = np.arange(-h, 1) * config.dt
    states = np.zeros((h + 1, 6))
    states[:, 0] = s0[0] + s0[3] * t * math.cos(s0[2])
    states[:, 1] = s0[1] + s0[3] * t * math.sin(s0[2])
    states[:, 2], states[:, 3] = s0[2], s0[3]
    controls = np.zeros((h, 2))
    limit = max_steps if max_steps is not None else int(round(config.duration / config.dt))
    speeds, gaps, fallbacks = [s0[3]], [], 0
    x_start = float(base.vehicle.position[0])
    steps = 0
    crashed = off_road = False
    lanes = [base.vehicle.lane_index]
    for step in range(limit):
        if plan_step is None:  # the IDM ego ignores the action
            u = np.zeros(2)
            action = np.zeros(2, np.float32)
        else:
            scene = scene_from_env(env, states[-(h + 1):], controls[-h:], config)
            dec = plan_step(scene, jax.random.fold_in(key, step))
            if config.control.mode == "plan":
                u = np.asarray(dec.controls, np.float64)[0]
            else:
                u = np.asarray(_executed(scene, dec.controls, config.control), np.float64)
            fallbacks += int(bool(dec.is_fallback))
            action = controls_to_action(u, config, speed=float(base.vehicle.speed))
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        s = _ego_state(base.vehicle)
        new = np.array([s[0], s[1], s[2], s[3], u[0], math.tan(u[1]) / wb])
        states = np.concatenate([states, new[None]])[-(h + 1):]
        controls = np.concatenate([controls, u[None]])[-h:]
        speeds.append(s[3])
        gaps.append(_time_gap(base, config))
        crashed = crashed or bool(base.vehicle.crashed)
        off_road = off_road or not bool(base.vehicle.on_road)
        lanes.append(base.vehicle.lane_index)
        if terminated or truncated or crashed:
            break
    warm = int(round(config.gap_warmup / config.dt))
    settled = gaps[warm:]
    return {
        "collision": float(crashed),
        "steps": float(steps),
        "duration": steps * config.dt,
        "mean_speed": float(np.mean(speeds)),
        "progress": float(base.vehicle.position[0]) - x_start,
        "min_time_gap": float(min(settled)) if settled else math.inf,
        "min_time_gap_all": float(min(gaps)) if gaps else math.inf,
        "fallback_fraction": fallbacks / max(steps, 1),
        "lane_changes": float(count_lane_changes(
            [ln[2] for ln in lanes], max(1, int(round(config.lane_change_hold / config.dt))))),
        "off_road": float(off_road),
    }


_executed = jax.jit(executed_control, static_argnames="config")


def count_lane_changes(lane_ids: Sequence[int], hold: int) -> int:
    """Completed lane changes in a sequence of lane ids: the settled lane switches to a new
    one once held for `hold` consecutive steps (as `metrics.lane_changes`). highway-env
    numbers the lanes of a road across its segments, so driving on into the next segment in
    the same lane keeps the id; merge-v0's ramp joining lane 2 counts once held."""
    if not lane_ids:
        return 0
    settled, cand, run, count = lane_ids[0], lane_ids[0], 0, 0
    for ln in lane_ids:
        run = run + 1 if ln == cand else 1
        cand = ln
        if run >= hold and cand != settled:
            count += 1
            settled = cand
    return count


def evaluate(
    plan_step: PlanStep | None,
    config: HighwayConfig,
    seeds: Sequence[int],
    *,
    key: jax.Array,
    max_steps: int | None = None,
    idm_target_speed: float = IDM_TARGET_SPEED,
) -> dict[str, Any]:
    """`run_episode` over fixed seeds (`plan_step=None`: the IDM baseline); returns per-seed
    results and their aggregate (collision rate, mean speed, mean progress, min and median
    of the min time gaps)."""
    env = make_env(config)
    runs = [run_episode(plan_step, config, seed=s, key=jax.random.fold_in(key, s),
                        max_steps=max_steps, env=env, idm_target_speed=idm_target_speed)
            for s in seeds]
    env.close()
    gaps = np.array([r["min_time_gap"] for r in runs])
    finite = gaps[np.isfinite(gaps)]
    gaps_all = np.array([r["min_time_gap_all"] for r in runs])
    finite_all = gaps_all[np.isfinite(gaps_all)]
    agg = {
        "episodes": len(runs),
        "collision_rate": float(np.mean([r["collision"] for r in runs])),
        "mean_speed": float(np.mean([r["mean_speed"] for r in runs])),
        "progress_mean": float(np.mean([r["progress"] for r in runs])),
        "duration_mean": float(np.mean([r["duration"] for r in runs])),
        "min_time_gap_min": float(finite.min()) if finite.size else math.inf,
        "min_time_gap_median": float(np.median(finite)) if finite.size else math.inf,
        "min_time_gap_all_min": float(finite_all.min()) if finite_all.size else math.inf,
        "fallback_fraction_mean": float(np.mean([r["fallback_fraction"] for r in runs])),
        "lane_changes_mean": float(np.mean([r["lane_changes"] for r in runs])),
        "off_road_rate": float(np.mean([r["off_road"] for r in runs])),
    }
    return {"seeds": list(seeds), "aggregate": agg, "runs": runs}


def jitted_plan_step(params: Any, planner_config: Any) -> PlanStep:
    """`plan_step(scene, key)` = `planner.plan` jitted (one compile per config and shapes)."""
    from flowplan_jax.planner import plan

    @jax.jit
    def step(scene: Scene, key: jax.Array) -> Decision:
        p = plan(params, scene, key, planner_config)
        return Decision(p.controls, p.is_fallback, p.cost)

    return step

