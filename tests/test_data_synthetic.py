"""Synthetic scenes: valid Scene format, deterministic by seed, plausible expert."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from flowplan_jax.data.dataset import snippet_metrics
from flowplan_jax.data.synthetic import LANE_WIDTH, _cartesian, synthetic_scenes
from flowplan_jax.geometry import box_corners, boxes_overlap

N = 24


@pytest.fixture(scope="module")
def batch():
    return synthetic_scenes(N, seed=7)


def test_every_scene_validates(batch):
    assert len(batch) == N and len(batch.meta) == N
    for i in range(N):
        batch.scene(i).validate()
    sc = batch.scenes
    np.testing.assert_array_equal(sc.history.x[:, -1], 0)
    np.testing.assert_array_equal(sc.history.heading[:, -1], 0)
    np.testing.assert_array_equal(sc.expert.y[:, 0], 0)
    assert np.all(sc.actor_mask.sum(1) >= 1)


def test_deterministic_by_seed(batch):
    same = synthetic_scenes(N, seed=7)
    for a, b in zip(jax.tree_util.tree_leaves(batch.scenes), jax.tree_util.tree_leaves(same.scenes),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    other = synthetic_scenes(N, seed=8)
    assert not np.array_equal(other.scenes.centerline, batch.scenes.centerline)


def test_mix_of_roads_and_manoeuvres(batch):
    curv = np.array([m["curvature"] for m in batch.meta])
    assert np.any(curv == 0) and np.any(curv != 0)
    assert np.all(np.abs(curv[curv != 0]) <= 1 / 80 + 1e-9)
    assert {m["num_lanes"] for m in batch.meta} <= {2, 3, 4}


def test_expert_follows_route_and_reconstructs(batch):
    err, off, _ = snippet_metrics(batch)
    assert np.median(err) < 0.02 and np.max(err) < 0.2
    keep = np.array([not m["lane_change"] for m in batch.meta])
    # Lane keeping: the expert stays within 0.5 m of its lane centre line.
    assert np.all(off[keep] < 0.5)
    # Speeds are positive and below the 30 m/s ceiling of the desired speeds (+ slack).
    assert np.all(batch.scenes.expert.speed > 0) and np.all(batch.scenes.expert.speed < 32)


def test_expert_never_touches_an_actor(batch):
    sc = batch.scenes
    ego = box_corners(sc.expert.xy[:, None], sc.expert.heading[:, None],
                      sc.ego_size[:, None, None, 0], sc.ego_size[:, None, None, 1])
    states = np.concatenate([sc.actor_state[:, :, None, :3], sc.actor_future], axis=2)
    mask = np.concatenate([sc.actor_mask[..., None], sc.actor_future_mask], axis=2)
    actors = box_corners(states[..., :2], states[..., 2], sc.actor_size[..., None, 0],
                         sc.actor_size[..., None, 1])
    assert not np.any(np.asarray(boxes_overlap(ego, actors)) & mask)


def test_lanes_are_the_map_lanes_and_a_lane_change_ends_in_a_side_lane():
    big = synthetic_scenes(96, seed=1)
    changes = np.array([m["lane_change"] for m in big.meta])
    assert changes.any() and not changes.all()
    _, off, lane_off = snippet_metrics(big)
    sc = big.scenes
    # The current lane is the lane the ego is in at t0: it never bends into the target lane,
    # so a lane change leaves it by about a lane width; the expert stays near a lane option.
    assert np.all(off[changes] > 1.0)
    assert np.all(lane_off[changes] < 0.5 * LANE_WIDTH + 0.2)
    # Side lanes exist where the road has them, one lane width beside the current lane.
    for i, m in enumerate(big.meta):
        num_sides = int(sc.side_lanes_mask[i].any(-1).sum())
        assert 1 <= num_sides <= min(m["num_lanes"] - 1, 2)
        for side, sign in ((0, 1.0), (1, -1.0)):
            if sc.side_lanes_mask[i, side].any():
                delta = sc.side_lanes[i, side, 0] - sc.centerline[i, 0]
                np.testing.assert_allclose(np.hypot(*delta), LANE_WIDTH, rtol=1e-3)
                assert sign * delta[1] > 0  # left is +y in the ego frame, right is -y


def test_reference_arc_geometry():
    # A point on the reference arc of radius R keeps distance R - d from the centre.
    s = np.linspace(0, 100, 11)
    kappa = 1 / 120.0
    x, y, theta = _cartesian(s, LANE_WIDTH, kappa)
    np.testing.assert_allclose(np.hypot(x, y - 120.0), 120.0 - LANE_WIDTH, rtol=1e-9)
    np.testing.assert_allclose(theta, kappa * s)
    xs, ys, _ = _cartesian(s, 1.0, 0.0)  # straight: x = s, y = d
    np.testing.assert_allclose(xs, s)
    np.testing.assert_allclose(ys, 1.0)


def test_bad_count_raises():
    with pytest.raises(ValueError, match="num_scenes"):
        synthetic_scenes(0, seed=0)


def test_the_synthetic_dataset_is_built_once_per_process_and_each_caller_gets_a_copy():
    from flowplan_jax.data.dataset import DatasetConfig, load_dataset

    cfg = DatasetConfig(synthetic_sizes=(3, 2, 2), seed=5)
    first = load_dataset(None, cfg)
    first.train.scenes.centerline[...] = 99.0  # a caller writing into its arrays
    first.train.meta[0]["file"] = "changed"
    again = load_dataset(None, cfg)
    assert not np.any(again.train.scenes.centerline == 99.0)
    assert again.train.meta[0]["file"] == "synthetic"
    # the same scenes as building them directly (seed * 1000 + split index)
    direct = synthetic_scenes(3, seed=5000, config=cfg.scene)
    np.testing.assert_array_equal(again.train.scenes.centerline, direct.scenes.centerline)
    assert again.data_hash == first.data_hash
