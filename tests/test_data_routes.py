"""Planner inputs come from the map and the past only (issue 11).

Real NGSIM files are copied with every recorded position after a chosen t0 moved 3.5 m
sideways (to the left of the vehicle's logged heading) in the XML itself; every scene at
that t0 must have a bit-identical observation (history, lanes, speed limit, actors,
predictions), while its labels (expert future, actors' logged futures) move.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import numpy as np
import pytest

from flowplan_jax.data.commonroad import read_recording
from flowplan_jax.data.scenes import (
    SceneConfig,
    SceneError,
    finish_scenes,
    prepare_recording,
    raw_scene,
)

CFG = SceneConfig()
SHIFT = 3.5  # m, one lane
# (file, t0): a US-101 step with lane changes in the 2 s ahead, a Lankershim step with turns.
CASES = (("USA_US101-24_1_T-1.xml", 40), ("USA_Lanker-2_1_T-1.xml", 50))


def _shift_future(src: Path, dst: Path, t0: int) -> None:
    """Copy `src` to `dst` with every dynamic obstacle state after step `t0` moved SHIFT m
    along the left normal of its own orientation."""
    tree = ET.parse(src)
    for obstacle in tree.getroot().iter("dynamicObstacle"):
        for state in obstacle.iter("state"):
            if int(float(state.findtext("time/exact"))) <= t0:
                continue
            theta = float(state.findtext("orientation/exact"))
            x, y = state.find("position/point/x"), state.find("position/point/y")
            x.text = repr(float(x.text) - SHIFT * math.sin(theta))
            y.text = repr(float(y.text) + SHIFT * math.cos(theta))
    tree.write(dst)


def _scenes_at(path: Path, t0: int):
    prep = prepare_recording(read_recording(path), CFG)
    raws, metas = [], []
    for vid in sorted(prep.recording.vehicles):
        try:
            raw, meta = raw_scene(prep, vid, t0)
        except SceneError:
            continue
        raws.append(raw)
        metas.append(meta)
    return finish_scenes(raws, CFG), metas


@pytest.fixture(scope="module")
def pairs(data_dir, tmp_path_factory):
    out = []
    for name, t0 in CASES:
        moved = tmp_path_factory.mktemp("moved") / name
        _shift_future(data_dir / name, moved, t0)
        out.append((_scenes_at(data_dir / name, t0), _scenes_at(moved, t0)))
    return out


def test_moving_every_logged_future_changes_no_observation(pairs):
    num, lane_changes, turns = 0, 0, 0
    for (orig, meta_a), (moved, meta_b) in pairs:
        assert [m["vehicle_id"] for m in meta_a] == [m["vehicle_id"] for m in meta_b]
        flat_a = jax.tree_util.tree_flatten_with_path(orig.observation)[0]
        flat_b = jax.tree_util.tree_flatten_with_path(moved.observation)[0]
        for (path, x), (_, y) in zip(flat_a, flat_b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))
        # The labels did move: the experts' futures by about a lane.
        shift = np.hypot(orig.expert.x[:, 1:] - moved.expert.x[:, 1:],
                         orig.expert.y[:, 1:] - moved.expert.y[:, 1:])
        np.testing.assert_allclose(shift, SHIFT, atol=0.05)
        future = orig.actor_future_mask
        assert np.abs(orig.actor_future - moved.actor_future)[future].max() > 3.0
        num += len(meta_a)
        lane_changes += sum(m["lane_change"] for m in meta_a)
        for i, m in enumerate(meta_a):
            pts = orig.centerline[i][orig.centerline_mask[i]]
            heading = np.arctan2(*(pts[-1] - pts[-2])[::-1])
            turns += m["location"] == "Lanker" and abs(heading) > 0.7
    assert num >= 20 and lane_changes >= 1 and turns >= 1, (num, lane_changes, turns)


def test_real_lanes_are_beside_the_route(pairs):
    """Near the ego, a left (right) lane runs about one lane width (2.5-5.5 m) to the left
    (right) of the current lane."""
    def nearest(pts):
        return pts[np.argmin(np.hypot(pts[:, 0], pts[:, 1]))]

    for (orig, _), _ in pairs:
        for i in range(len(orig.centerline)):
            centre = nearest(orig.centerline[i][orig.centerline_mask[i]])
            for side, sign in ((0, 1.0), (1, -1.0)):
                mask = orig.side_lanes_mask[i, side]
                if mask.any():
                    gap = sign * (nearest(orig.side_lanes[i, side][mask])[1] - centre[1])
                    assert 2.5 < gap < 5.5, (i, side, gap)


def test_scene_cli_writes_observation_and_labels(data_dir, tmp_path):
    from flowplan_jax.data.__main__ import main
    from flowplan_jax.data.scenes import build_scene

    out = tmp_path / "scene.json"
    spec = f"{data_dir / 'USA_Lanker-2_1_T-1.xml'}:227:50"
    assert main(["scene", spec, "--json", str(out)]) == 0
    import json

    doc = json.loads(out.read_text())
    scene, meta = build_scene(read_recording(data_dir / "USA_Lanker-2_1_T-1.xml"), 227, 50)
    assert set(doc["observation"]) >= {"history.x", "centerline", "side_lanes", "speed_limit",
                                       "predictions"}
    assert set(doc["labels"]) == {"expert.x", "expert.y", "expert.heading", "expert.speed",
                                  "expert.acceleration", "expert.curvature", "expert_controls",
                                  "actor_future", "actor_future_mask"}
    np.testing.assert_array_equal(np.asarray(doc["observation"]["side_lanes"], np.float32),
                                  scene.side_lanes)
    assert doc["observation"]["speed_limit"] == pytest.approx(13.4112, rel=1e-6)
    assert doc["meta"]["vehicle_id"] == 227 and doc["meta"]["t0"] == meta["t0"] == 50
    assert main(["scene", "nope.xml:1:2", "--json", str(out)]) == 2
