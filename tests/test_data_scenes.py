"""Scene building: a hand-made two-lane recording (lane change, actors) and real files."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from flowplan_jax.data.commonroad import Lanelet, Recording, Track, read_recording
from flowplan_jax.data.scenes import (
    SceneBatch,
    SceneConfig,
    SceneError,
    build_scene,
    finish_scenes,
    prepare_recording,
    raw_scene,
    window_starts,
)
from flowplan_jax.geometry import project_to_centerline

CFG = SceneConfig()
H, T = CFG.history_steps, CFG.horizon_steps


def _lanelet(lid, x0, x1, y_center, succ=(), pred=(), left=None, right=None):
    xs = np.linspace(x0, x1, 11)
    left_b = np.stack([xs, np.full_like(xs, y_center + 1.75)], -1)
    right_b = np.stack([xs, np.full_like(xs, y_center - 1.75)], -1)
    return Lanelet(
        id=lid, left=left_b, right=right_b,
        centerline=np.stack([xs, np.full_like(xs, y_center)], -1),
        predecessors=tuple(pred), successors=tuple(succ),
        adjacent_left=left, adjacent_left_same_dir=left is not None,
        adjacent_right=right, adjacent_right_same_dir=right is not None,
    )


def _track(vid, t, x, y, heading, v, length=4.5, width=1.8):
    n = len(t)
    return Track(id=vid, type="car", length=length, width=width, time=np.asarray(t, np.int64),
                 x=np.asarray(x, float), y=np.asarray(y, float),
                 orientation=np.broadcast_to(np.asarray(heading, float), (n,)).copy(),
                 velocity=np.broadcast_to(np.asarray(v, float), (n,)).copy(),
                 acceleration=np.zeros(n))


def _smoothstep(u):
    u = np.clip(u, 0, 1)
    return u * u * (3 - 2 * u)


def two_lane_recording() -> Recording:
    """Lanes A1 -> A2 (y = 0) and B1 -> B2 (y = 3.5, left of A); ego 1 changes A -> B."""
    lanelets = {
        1: _lanelet(1, 0, 150, 0.0, succ=(2,), left=3),
        2: _lanelet(2, 150, 300, 0.0, pred=(1,), left=4),
        3: _lanelet(3, 0, 150, 3.5, succ=(4,), right=1),
        4: _lanelet(4, 150, 300, 3.5, pred=(3,), right=2),
    }
    steps = np.arange(100)
    x = 10.0 + 1.0 * steps  # 10 m/s
    y = 3.5 * _smoothstep((steps - 40.3) / 30.0)  # crosses y = 1.75 between steps 55, 56
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    speed = np.hypot(np.gradient(x), np.gradient(y)) / 0.1
    vehicles = {
        1: _track(1, steps, x, y, heading, speed),
        # actor 7: 20 m ahead in lane A, 8 m/s, recorded only up to step 60.
        7: _track(7, steps[:61], 80.0 + 0.8 * (steps[:61] - 50), np.zeros(61), 0.0, 8.0, 5.0, 2.0),
        # actor 8: 10 m behind in lane B, recorded throughout.
        8: _track(8, steps, 50.0 + 1.0 * (steps - 50), np.full(100, 3.5), 0.0, 10.0),
        # actor 9: 80 m ahead, outside the 50 m radius.
        9: _track(9, steps, 140.0 + 1.0 * (steps - 50), np.zeros(100), 0.0, 10.0),
        # actor 10: not recorded at t0 = 50.
        10: _track(10, steps[60:], 70.0 + steps[60:] * 0.0, np.zeros(40), 0.0, 0.0),
    }
    return Recording(path=Path("ZAM_Test-1_1_T-1.xml"), benchmark_id="ZAM_Test-1_1_T-1",
                     map_id="Test-1", location="Test", dt=0.1, lanelets=lanelets,
                     vehicles=vehicles)


@pytest.fixture(scope="module")
def two_lane() -> Recording:
    return two_lane_recording()


@pytest.fixture(scope="module")
def lane_change_scene(two_lane):
    prep = prepare_recording(two_lane, CFG)
    raw, meta = raw_scene(prep, 1, 50)
    other, other_meta = raw_scene(prep, 8, 50)
    batch = SceneBatch(finish_scenes([raw, other], CFG), [meta, other_meta])
    return prep, batch, meta


def test_viterbi_matches_lanes_with_one_change(lane_change_scene, two_lane):
    prep, _, meta = lane_change_scene
    lanes = [prep.ids[i] for i in prep.lanes[1]]
    y = two_lane.vehicles[1].y
    # Lane A while clearly below the shared bound (y = 1.75), lane B once clearly above it.
    assert all(lane == 1 for lane, yy in zip(lanes, y, strict=True) if yy < 1.2)
    assert all(lane in (3, 4) for lane, yy in zip(lanes, y, strict=True) if yy > 2.3)
    switches = sum(a != b for a, b in zip(lanes[:-1], lanes[1:], strict=True))
    assert switches == 1  # A1 -> B1 only (the track ends before x = 150)
    # The route is the lane the ego is in at t0 (A1: y(50) = 0.86 m), never where it goes;
    # the change into B is a label (the expert ends nearest the left lane).
    assert prep.causal_lanes[1][50] == 0  # lanelet index 0 = id 1
    assert meta["route_lanelets"] == [1] and meta["num_lanes"] == 2
    assert meta["lane_change"] and meta["expert_lane"] == "left"


def test_ego_frame_and_actors_hand_derived(lane_change_scene, two_lane):
    _, batch, meta = lane_change_scene
    scene = batch.scene(0)
    scene.validate()
    ego = two_lane.vehicles[1]
    x0, y0, th0 = ego.x[50], ego.y[50], ego.orientation[50]
    c, s = math.cos(th0), math.sin(th0)

    def frame(px, py):
        return c * (px - x0) + s * (py - y0), -s * (px - x0) + c * (py - y0)

    assert scene.history.x[-1] == 0 and scene.history.y[-1] == 0
    assert scene.history.heading[-1] == 0 and scene.expert.heading[0] == 0
    ex, ey = frame(ego.x[50:71], ego.y[50:71])
    np.testing.assert_allclose(scene.expert.x, ex, atol=1e-4)
    np.testing.assert_allclose(scene.expert.y, ey, atol=1e-4)
    np.testing.assert_allclose(scene.expert.heading, ego.orientation[50:71] - th0, atol=1e-5)
    hx, hy = frame(ego.x[30:51], ego.y[30:51])
    np.testing.assert_allclose(scene.history.x, hx, atol=1e-4)
    np.testing.assert_allclose(scene.history.y, hy, atol=1e-4)
    # Actors: 8 (10 m behind) is nearer than 7 (~20 m ahead); 9 too far; 10 absent.
    assert meta["num_actors"] == 2 and scene.actor_mask.tolist() == [True, True] + [False] * 14
    a8 = two_lane.vehicles[8]
    np.testing.assert_allclose(scene.actor_state[0, :2], frame(a8.x[50], a8.y[50]), atol=1e-4)
    np.testing.assert_allclose(scene.actor_state[0, 2], -th0, atol=1e-6)
    np.testing.assert_allclose(scene.actor_size[1], [5.0, 2.0])
    # Actor 7 is recorded up to step 60: 10 future steps.
    assert scene.actor_future_mask[1].tolist() == [True] * 10 + [False] * 10
    a7 = two_lane.vehicles[7]
    np.testing.assert_allclose(scene.actor_future[1, :10, :2],
                               np.stack(frame(a7.x[51:61], a7.y[51:61]), -1), atol=1e-4)
    assert np.all(scene.actor_future[1, 10:] == 0) and np.all(scene.predictions[2:] == 0)
    np.testing.assert_allclose(scene.prediction_probs[:2].sum(-1), 1.0, rtol=1e-6)


def test_lanes_are_the_map_lanes_in_the_ego_frame(lane_change_scene, two_lane):
    _, batch, meta = lane_change_scene
    scene = batch.scene(0)
    n = int(scene.centerline_mask.sum())
    assert n == CFG.num_centerline_points  # the map is long enough both ways
    pts = scene.centerline[:n].astype(np.float64)
    spacing = np.hypot(*np.diff(pts, axis=0).T)
    expected = (CFG.route_behind + CFG.route_ahead_min) / (CFG.num_centerline_points - 1)
    np.testing.assert_allclose(spacing, expected, rtol=2e-3)
    # Hand-derived: lane A is y = 0 and lane B y = 3.5 in the map; the ego frame has its
    # origin at the ego (x0, y0) and +x along th0, and the lines run from 10 m behind the
    # ego's projection (x0) to 60 m ahead of it.
    ego = two_lane.vehicles[1]
    x0, y0, th0 = ego.x[50], ego.y[50], ego.orientation[50]
    c, s = math.cos(th0), math.sin(th0)
    xs = np.linspace(x0 - CFG.route_behind, x0 + CFG.route_ahead_min, n)
    for lane_y, line, mask in (
        (0.0, scene.centerline, scene.centerline_mask),
        (3.5, scene.side_lanes[0], scene.side_lanes_mask[0]),
    ):
        assert mask.all()
        want = np.stack([c * (xs - x0) + s * (lane_y - y0), -s * (xs - x0) + c * (lane_y - y0)], -1)
        np.testing.assert_allclose(line, want, atol=2e-3)
    assert not scene.side_lanes_mask[1].any()  # no lane right of A
    assert meta["route_offset_m"] == pytest.approx(y0, abs=1e-6)
    # The logged future ends in lane B: its offset from the route grows to ~3.5 m.
    _, d = jax.jit(project_to_centerline)(scene.expert.xy, scene.centerline, scene.centerline_mask)
    assert float(d[-1]) == pytest.approx(ego.y[70], abs=0.05)


def test_moving_the_future_changes_no_observation(two_lane):
    """The ego's logged positions after t0 moved 3.5 m sideways: every observation array is
    bit-identical, the labels move."""
    ego = two_lane.vehicles[1]
    y = ego.y.copy()
    y[51:] -= 3.5
    moved = dataclasses.replace(ego, y=y)
    rec = dataclasses.replace(two_lane, vehicles={**two_lane.vehicles, 1: moved})
    a, _ = build_scene(two_lane, 1, 50, CFG)
    b, _ = build_scene(rec, 1, 50, CFG)
    for (path, x), (_, z) in zip(
        jax.tree_util.tree_flatten_with_path(a.observation)[0],
        jax.tree_util.tree_flatten_with_path(b.observation)[0],
        strict=True,
    ):
        np.testing.assert_array_equal(x, z, err_msg=jax.tree_util.keystr(path))
    assert np.abs(np.asarray(a.expert.y) - np.asarray(b.expert.y)).max() > 3.0


def test_controls_and_trajectory_semantics(lane_change_scene):
    _, batch, _ = lane_change_scene
    sc = batch.scene(0)
    wheelbase = CFG.bicycle.wheelbase
    np.testing.assert_array_equal(sc.expert.acceleration[1:], sc.expert_controls[:, 0])
    np.testing.assert_allclose(
        sc.expert.curvature[1:], np.tan(sc.expert_controls[:, 1]) / wheelbase, rtol=1e-5, atol=1e-7
    )
    assert sc.expert.acceleration[0] == sc.history_controls[-1, 0]
    np.testing.assert_array_equal(sc.history.acceleration[1:], sc.history_controls[:, 0])
    # Constant 10 m/s: the recovered acceleration is ~0, the steering follows the S-curve.
    assert np.max(np.abs(sc.expert_controls[:, 0])) < 0.3
    assert sc.expert_controls[:, 1].max() > 0.005 or sc.expert_controls[:, 1].min() < -0.005


def test_scene_errors(two_lane):
    prep = prepare_recording(two_lane, CFG)
    with pytest.raises(SceneError, match="does not cover"):
        raw_scene(prep, 1, 5)
    with pytest.raises(SceneError, match="not recorded at step"):
        raw_scene(prep, 1, 500)
    with pytest.raises(SceneError, match="no dynamicObstacle with id 42"):
        raw_scene(prep, 42, 50)
    np.testing.assert_array_equal(window_starts(41, CFG, 10), [20])
    np.testing.assert_array_equal(window_starts(62, CFG, 10), [20, 30, 40])
    assert window_starts(40, CFG, 10).size == 0


@pytest.fixture(scope="module")
def real_batch(data_dir):
    raws, metas = [], []
    for name in ("USA_US101-3_1_T-1.xml", "USA_Lanker-2_10_T-1.xml"):
        prep = prepare_recording(read_recording(data_dir / name), CFG)
        for vid, tr in list(prep.recording.vehicles.items())[:12]:
            for k0 in window_starts(tr.num_steps, CFG, 10)[:3]:
                raw, meta = raw_scene(prep, vid, int(tr.time[k0]))
                raws.append(raw)
                metas.append(meta)
    return finish_scenes(raws, CFG), metas, prep


def test_real_scenes_valid_and_in_ego_frame(real_batch):
    batch, metas, _ = real_batch
    assert len(metas) > 20 and {m["location"] for m in metas} == {"US101", "Lanker"}
    for i in range(len(metas)):
        jax.tree_util.tree_map(lambda a, i=i: a[i], batch).validate()
    np.testing.assert_array_equal(batch.history.x[:, -1], 0)
    np.testing.assert_array_equal(batch.history.heading[:, -1], 0)
    np.testing.assert_array_equal(batch.expert.x[:, 0], 0)
    np.testing.assert_array_equal(batch.expert.y[:, 0], 0)
    # The ego moves forward (+x) in its own frame.
    moving = batch.expert.speed[:, 0] > 2.0
    assert np.all(batch.expert.x[moving, -1] > 0)
    # Actors within the radius, nearest first.
    d = np.hypot(batch.actor_state[..., 0], batch.actor_state[..., 1])
    assert np.all(d[batch.actor_mask] <= CFG.actor_radius + 1e-3)
    assert np.all(np.diff(d, axis=1)[batch.actor_mask[:, 1:]] >= -1e-4)
    # The mask is a prefix (nearest first, padding last).
    count = batch.actor_mask.sum(1)
    prefix = np.arange(CFG.max_actors)[None] < count[:, None]
    np.testing.assert_array_equal(batch.actor_mask, prefix)


def test_history_and_expert_controls_use_the_scene_configs_inverse(data_dir):
    """`finish_scenes` recovers the controls with `SceneConfig.inverse` (default
    `dynamics.TRACKED_INVERSE`): its history / expert controls equal a direct
    `invert_bicycle` of the logged states with that config, and the slow cars of a
    Lankershim file (queues at signals) start with less steering than with the 1 m/s
    standstill prior of `InverseConfig()`."""
    import jax.numpy as jnp

    from flowplan_jax.dynamics import TRACKED_INVERSE, InverseConfig, invert_bicycle
    from flowplan_jax.types import Trajectory

    assert CFG.inverse == TRACKED_INVERSE
    prep = prepare_recording(read_recording(data_dir / "USA_Lanker-2_10_T-1.xml"), CFG)
    raws = []
    for vid, tr in prep.recording.vehicles.items():
        for k0 in window_starts(tr.num_steps, CFG, 10):
            raw, _ = raw_scene(prep, vid, int(tr.time[k0]))
            if 1.0 <= raw["history_states"][-1, 3] <= 4.0:
                raws.append(raw)
        if len(raws) >= 24:
            break
    assert len(raws) >= 8
    old_cfg = dataclasses.replace(CFG, inverse=InverseConfig())
    new, old = finish_scenes(raws, CFG), finish_scenes(raws, old_cfg)
    for field, states in (("history_controls", "history_states"),
                          ("expert_controls", "expert_states")):
        logged = np.stack([r[states] for r in raws]).astype(np.float32)
        zeros = np.zeros(logged.shape[:2], np.float32)
        traj = Trajectory(*(jnp.asarray(logged[..., i]) for i in range(4)), zeros, zeros)
        direct = np.asarray(invert_bicycle(traj, CFG.bicycle, TRACKED_INVERSE))
        # (jitted in padded chunks vs one batch: float32 LM paths differ by a few 1e-3)
        np.testing.assert_allclose(getattr(new, field), direct, atol=1e-2, err_msg=field)
    steer_new = np.abs(np.asarray(new.history_controls)[:, -1, 1])
    steer_old = np.abs(np.asarray(old.history_controls)[:, -1, 1])
    assert np.mean(steer_new) < 0.5 * np.mean(steer_old)
    np.testing.assert_allclose(new.history.curvature[:, -1],
                               np.tan(new.history_controls[:, -1, 1]) / CFG.bicycle.wheelbase,
                               rtol=1e-5, atol=1e-7)
