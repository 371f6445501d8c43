"""highway-env adapter: action mapping against the env's own dynamics, clock, scenes, episodes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

try:
    import highway_env  # noqa: F401
except ImportError as err:  # fail, never skip: the sim extra is part of the tested install
    raise ImportError(
        "highway-env is not installed: the tests need the sim extra, "
        "pip install -c constraints.txt -e '.[dev,sim]'"
    ) from err

from flowplan_jax.sim import highway_env as HW
from flowplan_jax.sim.replay import Decision


def test_acceleration_maps_linearly_and_clips():
    env_default = HW.HighwayConfig(acceleration_range=(-5.0, 5.0))
    np.testing.assert_allclose(HW.controls_to_action(np.array([2.5, 0.0]), env_default),
                               [0.5, 0.0])
    np.testing.assert_allclose(HW.controls_to_action(np.array([-8.0, 0.0]), env_default),
                               [-1.0, 0.0])
    cfg = HW.HighwayConfig()  # our bounds (-8, 4): a = 2 (a + 8) / 12 - 1
    np.testing.assert_allclose(HW.controls_to_action(np.array([-2.0, 0.0]), cfg), [0.0, 0.0],
                               atol=1e-7)
    np.testing.assert_allclose(HW.controls_to_action(np.array([4.0, 0.0]), cfg), [1.0, 0.0])
    np.testing.assert_allclose(HW.controls_to_action(np.array([-9.0, 0.0]), cfg), [-1.0, 0.0])
    # Braking at 0.2 m/s stops within the 0.1 s step: a = -2 m/s^2, not -8 (no reversing).
    np.testing.assert_allclose(
        HW.controls_to_action(np.array([-8.0, 0.0]), cfg, speed=0.2), [0.0, 0.0], atol=1e-6
    )


def test_steering_conversion_reproduces_our_path_curvature():
    """Drive highway-env's own Vehicle.step with the converted steering: its centre must
    trace a circle of our model's curvature tan(delta) / wheelbase."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    cfg = HW.HighwayConfig()
    delta = 0.08
    kappa = math.tan(delta) / cfg.bicycle.wheelbase
    act = HW.controls_to_action(np.array([0.0, delta]), cfg)
    steer_env = act[1] * math.pi / 4  # lmap([-1, 1] -> [-pi/4, pi/4])
    road = Road(RoadNetwork.straight_road_network(1))
    veh = Vehicle(road, np.array([0.0, 0.0]), heading=0.0, speed=10.0)
    veh.act({"acceleration": 0.0, "steering": float(steer_env)})
    pts = []
    for _ in range(40):  # 2 s at 20 Hz
        veh.step(0.05)
        pts.append(np.array(veh.position, float))
    pts = np.array(pts)
    # Circumscribed circle of three points of the path: radius 1 / kappa.
    a, b, c = pts[0], pts[19], pts[39]
    area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    radius = np.linalg.norm(b - a) * np.linalg.norm(c - b) * np.linalg.norm(c - a) / (2 * area2)
    np.testing.assert_allclose(1.0 / radius, kappa, rtol=2e-3)


@pytest.fixture(scope="module")
def highway():
    cfg = HW.HighwayConfig(env_id="highway-v0", env_overrides=(("vehicles_count", 15),))
    env = HW.make_env(cfg)
    env.reset(seed=3)
    return cfg, env


def test_clock_runs_at_policy_rate(highway):
    cfg, env = highway
    base = env.unwrapped
    assert base.config["simulation_frequency"] == 20 and base.config["policy_frequency"] == 10
    x0, v0 = float(base.vehicle.position[0]), float(base.vehicle.speed)
    env.step(HW.controls_to_action(np.zeros(2), cfg))
    # Zero action: constant speed, 0.1 s of travel (a 15 Hz world would give 2/3 of it).
    np.testing.assert_allclose(float(base.vehicle.position[0]) - x0, 0.1 * v0, rtol=1e-6)
    with pytest.raises(ValueError, match="multiple of policy_frequency"):
        HW.HighwayConfig(simulation_frequency=15)


def test_max_braking_stops_without_reversing():
    cfg = HW.HighwayConfig(env_overrides=(("vehicles_count", 1),))
    env = HW.make_env(cfg)
    env.reset(seed=0)
    base = env.unwrapped
    speeds = []
    for _ in range(40):  # 25 m/s at -8 m/s^2 stops after ~3.1 s
        env.step(HW.controls_to_action(np.array([-8.0, 0.0]), cfg, speed=base.vehicle.speed))
        speeds.append(float(base.vehicle.speed))
    assert min(speeds) >= -1e-9
    assert speeds[-1] == pytest.approx(0.0, abs=1e-9)
    env.close()


def _straight_history(ego, h: int) -> np.ndarray:
    """States `(H+1, 6)` of a constant-speed straight drive along +x ending at the ego now."""
    states = np.zeros((h + 1, 6))
    states[:, 0] = ego.position[0] - ego.speed * 0.1 * np.arange(h, -1, -1)
    states[:, 1] = ego.position[1]
    states[:, 2] = ego.heading
    states[:, 3] = ego.speed
    return states


def _scene_now(highway):
    """The env's current scene from a straight history (validated): (cfg, env, base, ego,
    states, scene)."""
    cfg, env = highway
    base = env.unwrapped
    ego = base.vehicle
    states = _straight_history(ego, cfg.history_steps)
    scene = HW.scene_from_env(env, states, np.zeros((cfg.history_steps, 2)), cfg)
    scene.validate()
    return cfg, env, base, ego, states, scene


def test_scene_from_env_is_valid(highway):
    cfg, env, base, ego, states, scene = _scene_now(highway)
    h = cfg.history_steps
    assert scene.history.x[-1] == 0.0 and scene.history.x[0] < 0.0
    # Straight lanes along +x: the centerline is the lane centre, behind and ahead.
    lane = base.road.network.get_lane(ego.lane_index)
    _, d = lane.local_coordinates(ego.position)
    np.testing.assert_allclose(scene.centerline[:, 1], -d, atol=1e-4)
    np.testing.assert_allclose(scene.centerline[0, 0], -cfg.route_behind, atol=1e-4)
    # Actors: the nearest vehicles within the radius, nearest first, in the ego frame.
    others = [v for v in base.road.vehicles if v is not ego]
    dist = sorted(np.hypot(*(np.asarray(v.position) - ego.position)) for v in others)
    dist = [x for x in dist if x <= cfg.actor_radius][: cfg.max_actors]
    n = int(scene.actor_mask.sum())
    assert n == len(dist) > 0
    np.testing.assert_allclose(np.hypot(*scene.actor_state[:n, :2].T), dist, rtol=1e-5)
    with pytest.raises(ValueError, match="history"):
        HW.scene_from_env(env, states[1:], np.zeros((h, 2)), cfg)


def test_short_episodes_run_on_highway_and_merge():
    def keep_speed(scene, key):
        del key
        return Decision(jnp.zeros((scene.expert_controls.shape[0], 2)), jnp.asarray(False),
                        jnp.float32(0.0))

    for env_id in HW.ENV_IDS:
        cfg = HW.HighwayConfig(env_id=env_id, env_overrides=(("vehicles_count", 5),))
        out = HW.evaluate(keep_speed, cfg, seeds=[0, 1], key=jax.random.PRNGKey(0),
                          max_steps=5)
        agg = out["aggregate"]
        assert agg["episodes"] == 2
        for r in out["runs"]:
            assert 1 <= r["steps"] <= 5
            # Zero action keeps the initial speed: progress = speed * time.
            np.testing.assert_allclose(r["progress"], r["mean_speed"] * r["duration"], rtol=1e-6)
        assert 0.0 <= agg["collision_rate"] <= 1.0


def test_scene_carries_the_adjacent_lanes(highway):
    cfg, _, base, ego, _, scene = _scene_now(highway)
    network = base.road.network
    sides = HW.side_lane_indices(network, ego.lane_index)
    assert len(sides) == int(scene.side_lanes_mask.any(-1).sum()) >= 1
    _, d = network.get_lane(ego.lane_index).local_coordinates(ego.position)
    width = 4.0  # highway-env's StraightLane.DEFAULT_WIDTH
    for slot, sign in ((0, 1.0), (1, -1.0)):  # left lane at +y in the ego frame
        if scene.side_lanes_mask[slot].any():
            np.testing.assert_allclose(scene.side_lanes[slot, :, 1], -d + sign * width,
                                       atol=1e-3)


def test_lane_changes_count_held_lanes():
    assert HW.count_lane_changes([1] * 5 + [2] * 10, 10) == 1
    assert HW.count_lane_changes([1] * 5 + [2] * 9, 10) == 0
    assert HW.count_lane_changes([1] * 5 + [2] * 10 + [1] * 10, 10) == 2
    assert HW.count_lane_changes([], 10) == 0


def test_tracking_control_runs_an_episode():
    def biased_keep(scene, key):
        del key
        u = jnp.zeros((scene.expert_controls.shape[0], 2)).at[:, 1].set(-0.005)
        return Decision(u, jnp.asarray(False), jnp.float32(0.0))

    from flowplan_jax.sim.control import ControlConfig

    cfg = HW.HighwayConfig(env_overrides=(("vehicles_count", 1),),
                           control=ControlConfig(mode="track"))
    out = HW.evaluate(biased_keep, cfg, seeds=[0], key=jax.random.PRNGKey(0), max_steps=30)
    run = out["runs"][0]
    assert run["off_road"] == 0.0 and run["lane_changes"] == 0.0
    assert "lane_changes_mean" in out["aggregate"] and "off_road_rate" in out["aggregate"]


def test_idm_baseline_follows_the_idm_law_on_an_empty_road():
    """`run_episode(None)`: highway-env's IDMVehicle drives the ego. On an empty road its
    speed follows the free-road IDM law v' = a_max (1 - (v / v0)^delta), integrated here
    with the environment's 20 Hz Euler step (an independent reference)."""
    from highway_env.vehicle.behavior import IDMVehicle

    cfg = HW.HighwayConfig(env_overrides=(("vehicles_count", 0),))
    steps = 40
    run = HW.run_episode(None, cfg, seed=0, key=jax.random.PRNGKey(0), max_steps=steps,
                         idm_target_speed=29.0)
    assert run["collision"] == 0.0 and run["steps"] == steps and run["fallback_fraction"] == 0
    env = HW.make_env(cfg)
    env.reset(seed=0)
    v = float(env.unwrapped.vehicle.speed)
    env.close()
    speeds = [v]
    for _ in range(steps):
        for _ in range(2):  # two 0.05 s sub-steps per policy step
            v += 0.05 * IDMVehicle.COMFORT_ACC_MAX * (1.0 - (v / 29.0) ** IDMVehicle.DELTA)
        speeds.append(v)
    np.testing.assert_allclose(run["mean_speed"], np.mean(speeds), rtol=1e-6)
    assert run["mean_speed"] > speeds[0] + 0.5  # it did accelerate towards 29 m/s
    # The planner row on the same road keeps its own ego (no IDM swap).
    keep = HW.run_episode(lambda s, k: Decision(jnp.zeros((s.expert_controls.shape[0], 2)),
                                                jnp.asarray(False), jnp.float32(0.0)),
                          cfg, seed=0, key=jax.random.PRNGKey(0), max_steps=5)
    np.testing.assert_allclose(keep["mean_speed"], speeds[0], rtol=1e-6)


def test_static_road_objects_are_actors_and_the_planner_brakes_for_them():
    """merge-v0 ends its ramp lane with a static Obstacle (in `road.objects`, not
    `road.vehicles`): the scene must carry it, or the planner drives into it."""
    from highway_env.vehicle.objects import Obstacle

    from flowplan_jax import costs
    from flowplan_jax.planner import PlannerConfig

    cfg = HW.HighwayConfig(env_overrides=(("vehicles_count", 0),))
    env = HW.make_env(cfg)
    env.reset(seed=0)
    base = env.unwrapped
    ego = base.vehicle
    lane = base.road.network.get_lane(ego.lane_index)
    s_ego, _ = lane.local_coordinates(ego.position)
    base.road.objects.append(Obstacle(base.road, lane.position(s_ego + 30.0, 0.0)))
    h = cfg.history_steps
    scene = HW.scene_from_env(env, _straight_history(ego, h), np.zeros((h, 2)), cfg)
    assert int(scene.actor_mask.sum()) == 1
    np.testing.assert_allclose(scene.actor_state[0, :2], [30.0, -lane.local_coordinates(
        ego.position)[1]], atol=0.05)
    assert scene.actor_state[0, 3] == 0.0
    np.testing.assert_allclose(scene.actor_size[0], [Obstacle.LENGTH, Obstacle.WIDTH])
    # 30 m ahead at 25 m/s: the fallback-only planner with the driving cost brakes.
    step = HW.jitted_plan_step(None, PlannerConfig(sampler="fallback", num_samples=1,
                                                   cost=costs.DRIVING_COST))
    dec = step(scene, jax.random.PRNGKey(0))
    assert float(dec.controls[0, 0]) < -5.0
    env.close()
