"""Closed-loop planner options: extra lane-keeping fallbacks (`FallbackConfig.lane_accels`)
and the closed-loop planner rows of `experiments.closed_loop` (their fallbacks and cost)."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
from scene_factory import make_scene

from flowplan_jax import costs
from flowplan_jax.fallbacks import FALLBACK_NAMES, FallbackConfig, fallback_trajectories
from flowplan_jax.planner import PlannerConfig, plan_jit

T = 20


def test_lane_accel_fallbacks_keep_the_lane_at_their_acceleration():
    scene = make_scene(speed=10.0, y0=1.0)
    cfg = FallbackConfig(lane_accels=(-3.0, 1.5))
    trajs, controls = fallback_trajectories(scene, config=cfg)
    base, base_controls = fallback_trajectories(scene)
    assert controls.shape == (len(FALLBACK_NAMES) + 2, T, 2)
    # The first two are the default fallbacks, unchanged.
    np.testing.assert_allclose(np.asarray(controls[:2]), np.asarray(base_controls), atol=1e-7)
    t = np.arange(T + 1) * 0.1
    for row, a in ((2, -3.0), (3, 1.5)):
        np.testing.assert_allclose(np.asarray(controls[row, :, 0]), a)
        np.testing.assert_allclose(np.asarray(trajs.speed[row]), np.maximum(10.0 + a * t, 0.0),
                                   atol=1e-4)
        y = np.abs(np.asarray(trajs.y[row]))
        assert y[-1] < 0.5 * y[0]  # it tracks the lane like keep-lane
        assert np.all(np.diff(y) <= 1e-5)


def test_planner_counts_and_chooses_the_extra_fallbacks():
    cfg = PlannerConfig(sampler="fallback", num_samples=1, cost=costs.DRIVING_COST,
                        fallback=FallbackConfig(lane_accels=(-3.0, -1.0, 1.5)))
    assert cfg.num_fallbacks == 5
    assert PlannerConfig().num_fallbacks == 2
    # Empty straight road at 20 m/s, desired speed 29 m/s: the gentle acceleration wins
    # (more progress, no speed excess); with the two default fallbacks constant speed wins.
    scene = make_scene(speed=20.0)
    p = plan_jit(None, scene, jax.random.PRNGKey(0), cfg)
    np.testing.assert_allclose(np.asarray(p.controls[:, 0]), 1.5)
    assert bool(p.is_fallback)
    p2 = plan_jit(None, scene, jax.random.PRNGKey(0),
                  PlannerConfig(sampler="fallback", num_samples=1, cost=costs.DRIVING_COST))
    np.testing.assert_allclose(np.asarray(p2.controls[:, 0]), 0.0)


def test_closed_loop_rows_use_the_driving_cost_and_the_extra_fallbacks(monkeypatch):
    import argparse
    import sys

    import flowplan_jax.sim as sim_pkg
    from experiments import closed_loop as cl

    assert cl.cost_config("driving") is costs.DRIVING_COST
    # --cut-in-weight overrides only the cut-in weight (the validation sweep of CostConfig)
    swept = cl.planner_config(argparse.Namespace(cost="driving", cut_in_weight=0.01),
                              sampler="fallback", num_samples=1).cost
    assert swept == dataclasses.replace(costs.DRIVING_COST, headway_adjacent_weight=0.01)
    assert swept != costs.DRIVING_COST
    assert cl.cost_config("paper") == costs.CostConfig()
    assert cl.FALLBACK.lane_accels  # closed loop plans with the extra fallbacks
    steps = []

    class FakeHW:  # records the highway rows without driving highway-env
        ENV_IDS = ("highway-v0",)

        @staticmethod
        def jitted_plan_step(params, pcfg):
            assert pcfg.fallback == cl.FALLBACK and pcfg.cost is costs.DRIVING_COST
            assert pcfg.tail.steps == cl.TAIL_STEPS > 0  # closed loop ranks with the tail
            return pcfg

        @staticmethod
        def evaluate(step, cfg, seeds, **kw):
            steps.append(step)
            keys = ("collision_rate", "mean_speed", "progress_mean", "min_time_gap_min",
                    "lane_changes_mean", "off_road_rate")
            return {"aggregate": dict.fromkeys(keys, 0.0), "seeds": list(seeds)}

        @staticmethod
        def HighwayConfig(**kw):  # noqa: N802 (stands in for the class)
            return kw

    monkeypatch.setitem(sys.modules, "flowplan_jax.sim.highway_env", FakeHW)
    monkeypatch.setattr(sim_pkg, "highway_env", FakeHW, raising=False)
    args = argparse.Namespace(cost="driving", control="track", highway_seeds=3,
                              highway_first_seed=100, highway_steps=5, seed=0, planners="",
                              highway_envs="highway-v0")
    out = cl.run_highway(args, None, 8)
    assert out["seeds"] == [100, 101, 102]
    assert list(out["results"]["highway-v0"]) == ["Frenet (grid)", "fallback only", cl.IDM_ROW]
    assert steps[-1] is None  # the IDM row: highway-env's own IDMVehicle drives the ego
    assert "IDMVehicle" in out["results"]["highway-v0"][cl.IDM_ROW]["planner"]
    args.planners = "IDM"
    steps.clear()
    assert list(cl.run_highway(args, None, 8)["results"]["highway-v0"]) == [cl.IDM_ROW]


def test_closed_loop_cli_end_to_end_records_the_tail(tmp_path):
    # The whole CLI on a tiny budget: one 3-step highway-v0 episode, the fallback planner
    # and the IDM row (one small compile), report and JSON.
    from experiments import closed_loop as cl

    code = cl.main(["--no-replay", "--out", str(tmp_path), "--planners", "fallback only,IDM",
                    "--highway-seeds", "1", "--highway-steps", "3", "--highway-envs",
                    "highway-v0"])
    assert code == 0
    hw = json.loads((tmp_path / "highway_env.json").read_text())
    assert hw["tail_steps"] == cl.TAIL_STEPS
    assert set(hw["results"]["highway-v0"]) == {"fallback only", cl.IDM_ROW}
    assert hw["results"]["highway-v0"]["fallback only"]["runs"][0]["steps"] == 3.0
    report = (tmp_path / "report.md").read_text()
    assert f"tail {cl.TAIL_STEPS} steps" in report and "## highway-env" in report
