"""Headway options of the driving cost (issue 13 closed loop): the gate stays on while a
leader overlaps the ego (no escape by driving through it), the closing-speed term and the
cut-in (adjacent lane) hypothesis; hand cases computed here, batched == reference."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from test_costs import _traj
from test_costs_options import (  # noqa: F401  (drive_case: a fixture)
    LANE,
    T,
    _ego_plans,
    _leader_scene,
    cost_many,
    drive_case,  # noqa: F811
    raw_many,
    raw_one,
)

from flowplan_jax import costs

HALF = 0.5 * (4.8 + 4.5)  # ego + actor half lengths of the test scenes (m)
BASE = costs.CostConfig(w_headway=1.0, min_gap=2.0, time_headway=1.0)


def _moving(x0: float, v: float, ego_speed: float, y0: float = 0.0):
    """Ego at x = v_ego t along y = 0, leader at x0 + v t (exactly as the fixture scene)."""
    scene = _leader_scene(x0=x0, y0=y0, v=v, ego_speed=ego_speed)
    t = np.arange(T + 1) * 0.1
    return scene, _traj(x=ego_speed * t, speed=ego_speed)


def _by_hand(x0, v, ego_speed, closing=0.0, weight=1.0):
    """sum_t weight * relu(v_e h + g0 [+ relu(v_e^2 - v^2) / 2b] - gap_t)^2, gate 1."""
    t = np.arange(1, T + 1) * 0.1
    gap = (x0 + v * t) - ego_speed * t - HALF
    want = ego_speed * 1.0 + 2.0
    if closing:
        want += max(ego_speed**2 - v**2, 0.0) / (2 * closing)
    return weight * float(np.sum(np.maximum(want - gap, 0.0) ** 2))


def test_overlapping_leader_keeps_paying():
    # Actor centre 2 m ahead of the ego centre (boxes overlap): the old gate (actor centre
    # ahead) was half on; an actor alongside (lon = 0) paid nothing. Both pay now.
    for x0 in (2.0, 0.0, -2.0):
        scene, traj = _moving(x0, 10.0, 10.0)
        got = float(raw_one(traj, scene, BASE)["headway"])
        np.testing.assert_allclose(got, _by_hand(x0, 10.0, 10.0), rtol=1e-4, err_msg=str(x0))
        assert got > T * 100.0
    # Fully behind (rear beyond the ego's rear): nothing.
    scene, traj = _moving(-HALF - 1.0, 10.0, 10.0)
    np.testing.assert_allclose(raw_one(traj, scene, BASE)["headway"], 0.0, atol=1e-6)


def test_driving_through_a_leader_costs_more_than_braking_behind_it():
    # A leader at 5 m/s, 12 m ahead of an ego at 15 m/s: accelerating through it ends
    # with the leader behind; with the gate on until the rears pass, it still pays more.
    names, trajs = _ego_plans(v0=15.0)
    scene = _leader_scene(x0=12.0, v=5.0)
    h = dict(zip(names, np.asarray(raw_many(trajs, scene, costs.DRIVING_COST)["headway"]),
                 strict=True))
    assert h["brake"] < h["keep"] < h["accelerate"]


def test_closing_speed_term_by_hand():
    cfg = dataclasses.replace(BASE, headway_closing_decel=4.0)
    for x0, v, ve in ((40.0, 5.0, 15.0), (30.0, 12.0, 10.0), (60.0, 0.0, 20.0)):
        scene, traj = _moving(x0, v, ve)
        np.testing.assert_allclose(raw_one(traj, scene, cfg)["headway"],
                                   _by_hand(x0, v, ve, closing=4.0), rtol=1e-3,
                                   err_msg=str((x0, v, ve)))
    # A faster leader adds nothing; a slower one far beyond the time headway now pays.
    # (60 m ahead at 5 m/s, ego at 15 m/s: the gap stays above 15 * 1 + 2 m for 2 s.)
    scene, traj = _moving(60.0, 5.0, 15.0)
    assert float(raw_one(traj, scene, BASE)["headway"]) == 0.0
    assert float(raw_one(traj, scene, cfg)["headway"]) > 100.0


def test_adjacent_lane_leader_pays_its_weight():
    cfg = dataclasses.replace(BASE, headway_adjacent_weight=0.1, headway_closing_decel=4.0)
    # 25 m ahead at 5 m/s, ego at 15 m/s: still ahead of the ego's rear after 2 s.
    scene, traj = _moving(25.0, 5.0, 15.0, y0=LANE)
    np.testing.assert_allclose(raw_one(traj, scene, cfg)["headway"],
                               _by_hand(25.0, 5.0, 15.0, closing=4.0, weight=0.1), rtol=1e-3)
    assert float(raw_one(traj, scene, BASE)["headway"]) == 0.0
    # Two lanes away: outside the reach.
    scene, traj = _moving(15.0, 5.0, 15.0, y0=2 * LANE + 1.0)
    np.testing.assert_allclose(raw_one(traj, scene, cfg)["headway"], 0.0, atol=1e-6)


def test_headway_options_batched_equals_reference(drive_case):  # noqa: F811
    obs, trajs = drive_case
    cfg = dataclasses.replace(costs.DRIVING_COST, headway_closing_decel=3.0,
                              headway_adjacent_weight=0.2)
    batched = raw_many(trajs, obs, cfg)
    ref = jax.jit(jax.vmap(costs.cost_terms_raw, in_axes=(0, None, None)), static_argnums=2)(
        trajs, obs, cfg)
    for k in costs.RAW_TERMS:
        np.testing.assert_allclose(batched[k], ref[k], rtol=1e-4, atol=1e-3, err_msg=k)
    assert float(np.max(ref["headway"])) > float(np.max(
        raw_many(trajs, obs, dataclasses.replace(cfg, headway_closing_decel=0.0,
                                                 headway_adjacent_weight=0.0))["headway"]))
    total, _ = cost_many(trajs, obs, cfg)
    assert np.all(np.isfinite(np.asarray(total)))


def test_headway_gradient_matches_finite_differences():
    cfg = dataclasses.replace(BASE, headway_closing_decel=4.0, headway_adjacent_weight=0.1)
    scene = _leader_scene(x0=14.0, v=6.0, y0=1.5)
    t = np.arange(T + 1) * 0.1
    traj = _traj(x=12.0 * t, y=0.3 * t, heading=0.03, speed=12.0 + t)
    fn = jax.jit(lambda tr: costs.cost_terms_raw(tr, scene, cfg)["headway"])
    grad = jax.grad(fn)(traj)
    assert np.all(np.isfinite(np.asarray(grad.y))) and np.all(np.isfinite(np.asarray(grad.heading)))
    # The headway value here is ~1.7e4 (m^2), which float32 holds in steps of ~2e-3: a
    # central difference needs a step large enough to see through that. y uses 0.1 m; in
    # float64 the same check agrees to 1e-7 for steps from 1e-1 to 1e-3 (the term is smooth
    # here), while in float32 a 1e-2 m step is off by 7 % from quantisation alone.
    for field, eps in (("x", 1e-2), ("speed", 1e-2), ("y", 1e-1)):
        v = np.random.default_rng(1).normal(size=T + 1).astype(np.float32)
        g = float(np.sum(np.asarray(getattr(grad, field)) * v))
        up = traj.replace(**{field: getattr(traj, field) + eps * v})
        dn = traj.replace(**{field: getattr(traj, field) - eps * v})
        num = (float(fn(up)) - float(fn(dn))) / (2 * eps)
        np.testing.assert_allclose(g, num, rtol=3e-2, atol=1e-2, err_msg=field)
