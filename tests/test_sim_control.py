"""Receding horizon: the executed control of a plan on a straight empty road (30 s)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax import fallbacks
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.sim import metrics as M
from flowplan_jax.sim import replay as R
from flowplan_jax.sim.control import ControlConfig, executed_control
from flowplan_jax.sim.synthetic import straight_episode

V = 15.0
BIAS = -0.005  # rad: the first-step steering bias measured on learned samplers (issue 13)
LONG = R.SimConfig(max_steps=300, min_steps=10, max_candidates=1, route_points=640)
TRACK = ControlConfig(mode="track")


def biased(plan_fn: R.PlanFn, bias: float = BIAS) -> R.PlanFn:
    """Planner wrapper hook: every plan steers `bias` rad more (a learned sampler's bias)."""

    def fn(scene, key, step):
        dec = plan_fn(scene, key, step)
        return dec._replace(controls=dec.controls.at[:, 1].add(bias))

    return fn


def drive(plan_fn: R.PlanFn, control: ControlConfig, config: R.SimConfig = LONG,
          side_lanes: tuple[bool, bool] = (False, False)):
    """Drive the straight road (one lane unless `side_lanes`) for `config.max_steps`."""
    cfg = dataclasses.replace(config, control=control)
    ep = straight_episode(cfg, ego_speed=V, side_lanes=side_lanes)
    eps = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], ep)
    out = R.make_simulator(plan_fn, cfg)(eps, jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out), M.batch_metrics(out, eps)


@pytest.fixture(scope="module")
def frenet():
    return R.planner_fn(None, PlannerConfig(sampler="frenet_grid"))


def test_biased_plans_drift_when_the_first_control_is_executed_as_is(frenet):
    out, _ = drive(biased(frenet), ControlConfig(mode="plan"))
    steer = out.controls[:, 1]
    assert abs(steer[0] - BIAS) < 2e-3  # the bias is executed ...
    assert np.abs(out.states[:, 1]).max() > 0.05  # ... and moves the car sideways


@pytest.mark.parametrize("bias", [BIAS, -BIAS])
def test_tracking_removes_the_bias_on_a_straight_empty_road(frenet, bias):
    out, m = drive(biased(frenet, bias), TRACK)
    steer = out.controls[:, 1]
    y = out.states[:, 1]
    assert np.abs(steer).max() < 1e-3, np.abs(steer).max()
    # The lateral offset does not grow over the 30 s (and stays in the lane centre).
    assert np.abs(y[200:]).max() <= np.abs(y[:100]).max() + 1e-3
    assert np.abs(y).max() < 0.05
    np.testing.assert_allclose(np.abs(out.states[:, 2]).max(), 0.0, atol=2e-3)
    assert int(m["lane_changes"][0]) == 0 and not bool(m["off_route"][0])
    # (On a one-lane road: with lane options, the Frenet grid under the paper's cost changes
    # lanes on an empty road by its own choice, which is not what this test is about.)
    assert out.states[-1, 0] > 0.9 * V * 30.0  # it kept driving


def test_tracking_keeps_a_planned_lane_change():
    """A plan that moves to the left lane (the keep-lane law on the left lane) is still
    executed as a lane change: the left lane becomes the tracked target."""

    def to_left(scene, key, step):
        del key, step
        left = scene.replace(centerline=scene.side_lanes[0],
                             centerline_mask=scene.side_lanes_mask[0])
        u = fallbacks.fallback_controls(left)[1]
        return R.Decision(u, jnp.asarray(False), jnp.float32(0.0))

    short = dataclasses.replace(LONG, max_steps=80, route_points=256)
    for control in (ControlConfig(mode="plan"), TRACK):
        out, m = drive(to_left, control, short, side_lanes=(True, True))
        np.testing.assert_allclose(out.states[-1, 1], 3.7, atol=0.2)
        assert int(m["lane_changes"][0]) == 1
        assert not bool(m["off_route"][0])


def test_executed_control_is_bounded_by_the_correction():
    cfg = dataclasses.replace(LONG, max_steps=20, route_points=128)
    ep = straight_episode(cfg, ego_speed=V)
    scene = jax.jit(R.scene_at, static_argnames="config")(
        ep, *R.initial_buffers(ep, cfg), jnp.int32(0), config=cfg)
    t = cfg.scene.horizon_steps
    hard = jnp.zeros((t, 2)).at[:, 1].set(0.2)  # a hard swerve stays a swerve
    u = executed_control(scene, hard, TRACK)
    np.testing.assert_allclose(np.asarray(u), [0.0, 0.2 - TRACK.max_correction], atol=1e-6)
    u = executed_control(scene, hard, ControlConfig(mode="plan"))
    np.testing.assert_allclose(np.asarray(u), [0.0, 0.2])
    with pytest.raises(ValueError, match="mode"):
        ControlConfig(mode="inverse")
