"""Scene/Trajectory validation: each kind of bad input raises a ValueError naming the field."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from scene_factory import make_scene

from flowplan_jax.types import Trajectory


def test_valid_scene_passes_and_is_a_pytree():
    scene = make_scene()
    scene.validate()
    leaves = jax.tree_util.tree_leaves(scene)
    # 12 observation + 3 label arrays beside the two trajectories (6 fields each)
    assert len(leaves) == 15 + 2 * 6
    doubled = jax.tree_util.tree_map(lambda x: x, scene)
    doubled.validate()
    make_scene(num_actors=0).validate()


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("centerline", np.zeros((64, 3), np.float32), "Scene.centerline"),
        ("history_controls", np.zeros((20, 2), np.float64), "float32"),
        ("actor_state", np.zeros((15, 4), np.float32), "Scene.actor_state"),
        ("predictions", np.zeros((16, 3, 20, 2), np.float32), "Scene.predictions"),
        ("ego_size", np.array([0.0, 1.9], np.float32), "Scene.ego_size"),
        ("centerline_mask", np.ones(64, np.float32), "Scene.centerline_mask"),
        ("side_lanes", np.zeros((3, 64, 2), np.float32), "Scene.side_lanes"),
        ("side_lanes_mask", np.ones((2, 64, 1), bool), "Scene.side_lanes_mask"),
        ("speed_limit", np.float32(-1.0), "Scene.speed_limit"),
    ],
)
def test_wrong_shapes_and_dtypes_name_the_field(field, value, match):
    scene = make_scene().replace(**{field: value})
    with pytest.raises(ValueError, match=match):
        scene.validate()


def test_non_finite_value_names_field_and_index():
    scene = make_scene()
    bad = scene.actor_state.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"Scene.actor_state: non-finite value at index \(1, 2\)"):
        scene.replace(actor_state=bad).validate()
    traj = scene.expert
    speed = traj.speed.copy()
    speed[3] = np.inf
    with pytest.raises(ValueError, match="Scene.expert.speed"):
        scene.replace(expert=dataclasses.replace(traj, speed=speed)).validate()


def test_masks_must_match_the_data():
    scene = make_scene(num_actors=2)
    probs = scene.prediction_probs.copy()
    probs[5] = 1.0 / 3  # padded actor with probability mass
    with pytest.raises(ValueError, match="padded actor"):
        scene.replace(prediction_probs=probs).validate()
    probs = scene.prediction_probs.copy()
    probs[0] = 0.1  # valid actor whose modes do not sum to 1
    with pytest.raises(ValueError, match="sum to 1"):
        scene.replace(prediction_probs=probs).validate()
    fmask = scene.actor_future_mask.copy()
    fmask[7, 0] = True
    with pytest.raises(ValueError, match="actor_future_mask"):
        scene.replace(actor_future_mask=fmask).validate()
    cmask = scene.centerline_mask.copy()
    cmask[10] = False  # a hole, not a prefix
    with pytest.raises(ValueError, match="prefix"):
        scene.replace(centerline_mask=cmask).validate()
    sizes = scene.actor_size.copy()
    sizes[1] = 0.0
    with pytest.raises(ValueError, match="actor_size"):
        scene.replace(actor_size=sizes).validate()


def test_trajectory_stack_round_trip_and_indexing():
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(3, 21, 6)).astype(np.float32)
    traj = Trajectory.from_stacked(arr)
    np.testing.assert_array_equal(np.asarray(traj.stack()), arr)
    np.testing.assert_array_equal(np.asarray(traj[1].xy), arr[1, :, :2])
    assert traj.batch_shape == (3,)
    with pytest.raises(ValueError, match="expected 20 steps"):
        traj.validate(num_steps=20)


def test_observation_and_labels_are_separate_and_forwarded():
    scene = make_scene(num_actors=2)
    obs_leaves = jax.tree_util.tree_leaves(scene.observation)
    label_leaves = jax.tree_util.tree_leaves(scene.labels)
    assert len(obs_leaves) == 12 + 6 and len(label_leaves) == 3 + 6
    assert scene.centerline is scene.observation.centerline
    assert scene.expert is scene.labels.expert
    moved = scene.replace(actor_future=scene.actor_future + 1.0)
    assert moved.observation is scene.observation  # a label edit leaves the observation
    with pytest.raises(ValueError, match="unknown fields"):
        scene.replace(centreline=scene.centerline)
    assert scene.lanes.shape == (3, 64, 2) and scene.lanes_mask.shape == (3, 64)


def test_side_lane_with_one_point_is_rejected():
    scene = make_scene()
    smask = np.zeros((2, 64), bool)
    smask[1, 0] = True
    with pytest.raises(ValueError, match=r"side_lanes_mask\[1\] \(right\)"):
        scene.replace(side_lanes_mask=smask).validate()
