"""`make_scene`: the planner's Observation from plain world-frame arrays (issue 15, item 1).

The reference is the dataset's own builder (`data.scenes.build_scene`), fed the same raw
map-frame arrays: the ego's logged track, the map's lane lines from `data.routes` and the
other vehicles recorded at t0 (shuffled: make_scene must sort them itself).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flowplan_jax import Observation, make_scene
from flowplan_jax.data.commonroad import read_recording
from flowplan_jax.data.routes import lane_options, navigation_roads
from flowplan_jax.data.scenes import (
    SceneConfig,
    SceneError,
    build_scene,
    current_lanelet,
    prepare_recording,
    track_at,
)
from flowplan_jax.observation import _observation
from flowplan_jax.planner import PlannerConfig, plan_jit

CFG = SceneConfig()
CASES = (("USA_US101-24_1_T-1.xml", 40), ("USA_Lanker-2_1_T-1.xml", 50))
PER_FILE = 4  # scenes per file


def _raw_inputs(prep, vid: int, t0: int, rng: np.random.Generator) -> dict:
    """What a user of make_scene has: map-frame arrays of the ego, its route, the actors."""
    rec = prep.recording
    track, k0 = track_at(rec, vid, t0)
    h = CFG.history_steps
    hist = np.stack([track.x, track.y, track.orientation, track.velocity], -1)[k0 - h : k0 + 1]
    origin = np.array([track.x[k0], track.y[k0]])
    ahead = max(CFG.route_ahead_min, CFG.route_ahead_time * float(track.velocity[k0]))
    lanelet = current_lanelet(prep, vid, k0)
    opts = lane_options(
        prep, lanelet, origin, CFG.route_behind, ahead, navigation_roads(prep, vid, k0)
    )
    col = t0 - int(prep.times[0])
    present = prep.present[:, col].copy()
    present[prep.vehicle_row[vid]] = False
    rows = rng.permutation(np.flatnonzero(present))
    actors = np.stack(
        [prep.x[rows, col], prep.y[rows, col], prep.heading[rows, col], prep.speed[rows, col]],
        -1,
    )
    lanes = [line for line in (opts.right, opts.left) if line is not None]  # order: any
    return {
        "ego_history": hist,
        "route": opts.current,
        "actors": actors,
        "actor_sizes": prep.sizes[rows],
        "lanes": lanes,
        "ego_size": (track.length, track.width),
        "speed_limit": float(prep.speed_limit[lanelet]),
    }


@pytest.fixture(scope="module")
def real_cases(data_dir):
    """[(raw inputs, dataset observation)] for PER_FILE scenes of each file in CASES."""
    rng = np.random.default_rng(0)
    out = []
    for name, t0 in CASES:
        prep = prepare_recording(read_recording(data_dir / name), CFG)
        found = 0
        for vid in sorted(prep.recording.vehicles):
            try:
                scene, _ = build_scene(prep, vid, t0, CFG)
            except SceneError:
                continue
            out.append((_raw_inputs(prep, vid, t0, rng), scene.observation))
            found += 1
            if found == PER_FILE:
                break
        assert found == PER_FILE, name
    return out


def _close(a, b, atol: float, what: str) -> None:
    np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                               atol=atol, rtol=0, err_msg=what)


def test_reproduces_dataset_observation(real_cases):
    lanes_seen = actors_seen = 0
    for raw, ref in real_cases:
        obs = make_scene(**raw, config=CFG)
        assert isinstance(obs, Observation)
        for f in ("x", "y", "heading", "speed"):
            _close(getattr(obs.history, f), getattr(ref.history, f), 1e-4, f"history.{f}")
        # The control inverse runs in float32 (here unbatched, there in chunks of 64):
        # Levenberg-Marquardt ends within ~1e-3 of the same controls.
        _close(obs.history_controls, ref.history_controls, 1e-2, "history_controls")
        _close(obs.history.acceleration, ref.history.acceleration, 1e-2, "acceleration")
        np.testing.assert_array_equal(obs.centerline_mask, ref.centerline_mask)
        _close(obs.centerline, ref.centerline, 0.05, "centerline")
        np.testing.assert_array_equal(obs.side_lanes_mask, ref.side_lanes_mask)
        _close(obs.side_lanes, ref.side_lanes, 0.05, "side_lanes")
        np.testing.assert_array_equal(obs.actor_mask, ref.actor_mask)  # same order
        _close(obs.actor_state, ref.actor_state, 1e-4, "actor_state")
        _close(obs.actor_size, ref.actor_size, 1e-6, "actor_size")
        _close(obs.ego_size, ref.ego_size, 1e-6, "ego_size")
        _close(obs.speed_limit, ref.speed_limit, 1e-6, "speed_limit")
        # Predictions: the same modes except the turn rate (no heading history here).
        _close(obs.predictions[:, :2], ref.predictions[:, :2], 1e-3, "predictions cv/brake")
        _close(obs.prediction_probs, ref.prediction_probs, 1e-6, "prediction_probs")
        lanes_seen += int(np.asarray(ref.side_lanes_mask).any(-1).sum())
        actors_seen += int(np.asarray(ref.actor_mask).sum())
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(obs))
    assert lanes_seen > 0 and actors_seen > 10  # the cases exercise both


def _move(raw: dict, angle: float, shift: tuple[float, float]) -> dict:
    """The same inputs in another world frame: rotated by `angle`, then translated."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def pts(xy):
        return np.asarray(xy, np.float64) @ rot.T + np.asarray(shift)

    def states(a):
        a = np.array(a, np.float64)
        a[:, :2] = pts(a[:, :2])
        a[:, 2] = a[:, 2] + angle
        return a

    out = dict(raw)
    out["ego_history"] = states(raw["ego_history"])
    out["route"] = pts(raw["route"])
    out["actors"] = states(raw["actors"])
    out["lanes"] = [pts(line) for line in raw["lanes"]]
    return out


def test_world_frame_invariance(real_cases):
    raw, _ = real_cases[0]
    base = make_scene(**raw, config=CFG)
    for angle, shift in ((2.5, (3.0e5, -4.2e6)), (-1.0, (-850.0, 12.0))):  # UTM-sized too
        moved = make_scene(**_move(raw, angle, shift), config=CFG)
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(base)[0],
                                jax.tree_util.tree_leaves(moved), strict=True):
            name = jax.tree_util.keystr(path)
            if np.asarray(a).dtype == bool:
                np.testing.assert_array_equal(a, b, err_msg=name)
            else:
                _close(a, b, 1e-3, name)


def _straight_world(angle: float = 0.7, origin=(100.0, -50.0), num_actors: int = 5):
    """A straight road along `angle` through `origin`; the ego on it at 10 m/s."""
    d = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-d[1], d[0]])  # left normal
    o = np.asarray(origin)
    t = np.arange(-20, 1) * 1.0  # 1 m per step = 10 m/s
    hist = np.stack([o[0] + t * d[0], o[1] + t * d[1], np.full(21, angle), np.full(21, 10.0)], -1)
    route = o + np.linspace(-30, 150, 7)[:, None] * d
    along = np.linspace(5, 5 + 1.5 * (num_actors - 1), num_actors)[::-1]
    actors = np.stack([o[0] + along * d[0] + 3.5 * n[0], o[1] + along * d[1] + 3.5 * n[1],
                       np.full(num_actors, angle), np.full(num_actors, 8.0)], -1)
    sizes = np.tile([4.5, 1.8], (num_actors, 1))
    return hist, route, actors, sizes, d, n, o


def test_lanes_sides_actor_order_and_padding():
    hist, route, actors, sizes, d, n, o = _straight_world(num_actors=30)
    left = o + np.linspace(-40, 160, 5)[:, None] * d + 3.5 * n
    right = o + np.linspace(-40, 160, 9)[:, None] * d - 3.6 * n
    obs = make_scene(hist, route, actors, sizes, lanes=[right, left], config=CFG)
    side = np.asarray(obs.side_lanes)
    mask = np.asarray(obs.side_lanes_mask)
    assert mask[0].sum() > 10 and mask[1].sum() > 10
    _close(side[0][mask[0], 1], 3.5, 1e-3, "left lane at y = +3.5")
    _close(side[1][mask[1], 1], -3.6, 1e-3, "right lane at y = -3.6")
    # Route: 10 m behind to max(60, 3 * 10) = 60 m ahead, 64 points, all on the road.
    cl = np.asarray(obs.centerline)
    assert np.asarray(obs.centerline_mask).all()
    _close(cl[[0, -1], 0], [-10.0, 60.0], 1e-3, "route from -10 to +60 m")
    _close(cl[:, 1], 0.0, 1e-3, "route along +x")
    # 30 actors -> the 16 nearest, nearest first.
    amask = np.asarray(obs.actor_mask)
    assert amask.sum() == CFG.max_actors
    dist = np.hypot(*np.asarray(obs.actor_state)[:, :2].T)
    assert np.all(np.diff(dist) >= 0)
    _close(np.asarray(obs.actor_state)[:, 2], 0.0, 1e-5, "actor headings in the ego frame")
    # Two lanes on one side: the nearer is kept; no lanes, no actors: masked.
    far_left = left + 3.5 * n
    obs2 = make_scene(hist, route, lanes=[far_left, left], config=CFG)
    m2 = np.asarray(obs2.side_lanes_mask)
    assert m2[0].any() and not m2[1].any()
    _close(np.asarray(obs2.side_lanes)[0][m2[0], 1], 3.5, 1e-3, "nearer left lane")
    assert not np.asarray(obs2.actor_mask).any()
    assert float(np.abs(np.asarray(obs2.prediction_probs)).sum()) == 0.0
    # A route ending 20 m ahead: the points past its end are masked (a prefix).
    short = o + np.linspace(-30, 20, 3)[:, None] * d
    m3 = np.asarray(make_scene(hist, short, config=CFG).centerline_mask)
    assert 20 < m3.sum() < 64 and m3[: m3.sum()].all()


def test_jit_compiles_once_and_matches_eager():
    hist, route, actors, sizes, d, n, o = _straight_world(origin=(3.0, 4.0))
    f = jax.jit(lambda h, r, a, s, lanes, esize: make_scene(
        h, r, a, s, lanes=lanes, ego_size=esize, config=CFG))
    lanes = [route + 3.5 * n]
    out1 = f(hist, route, actors, sizes, lanes, (4.0, 1.8))
    eager = make_scene(hist, route, actors, sizes, lanes=lanes, ego_size=(4.0, 1.8), config=CFG)
    for a, b in zip(jax.tree_util.tree_leaves(out1), jax.tree_util.tree_leaves(eager),
                    strict=True):
        _close(a, b, 2e-3, "jit vs eager")
    out2 = f(hist + [1.0, -2.0, 0.0, 0.5], route + [1.0, -2.0], actors * 1.01, sizes, lanes,
             (4.1, 1.9))
    assert f._cache_size() == 1
    assert np.all(np.isfinite(np.asarray(out2.history_controls)))
    # Eager calls with other polyline / actor counts in the same size bucket reuse the
    # compiled core too.
    before = _observation._cache_size()
    make_scene(hist, np.concatenate([route, route[-1:] + 10 * d]), actors[:3], sizes[:3],
               lanes=lanes, config=CFG)
    assert _observation._cache_size() == before
    # Under jit, unchecked bad values stay finite: a NaN actor row is masked.
    bad = actors.copy()
    bad[0, 1] = np.nan
    out3 = f(hist, route, bad, sizes, lanes, (4.0, 1.8))
    assert int(np.asarray(out3.actor_mask).sum()) == len(actors) - 1
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(out3))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"ego_history": np.zeros((21, 3))}, r"ego_history: expected shape \(N, 4\)"),
        ({"ego_history": np.zeros((5, 4))}, r"ego_history: expected \(H\+1, 4\) = \(21, 4\)"),
        ({"route": np.zeros((10,))}, r"route: expected shape \(N, 2\)"),
        ({"route": np.zeros((1, 2))}, r"route: expected \(M, 2\) with M >= 2"),
        ({"route": "short"}, "route: too short"),
        ({"route": "far"}, "route: the ego is"),
        ({"route": "nan"}, "route: non-finite"),
        ({"ego_history": "nan"}, "ego_history: non-finite"),
        ({"actors": "nan"}, "actors: non-finite"),
        ({"actor_sizes": np.ones((4, 2))}, r"actor_sizes: expected shape \(5, 2\)"),
        ({"actor_sizes": None}, "actor_sizes: required"),
        ({"actor_sizes": "zero"}, "actor_sizes: a length or width is not positive"),
        ({"lanes": [np.zeros((4, 3))]}, r"lanes\[0\]: expected shape \(N, 2\)"),
        ({"lanes": "nan"}, r"lanes\[1\]: non-finite"),
        ({"ego_size": (4.0, -1.0)}, "ego_size: length and width must be positive"),
        ({"ego_size": (4.0, 1.0, 2.0)}, r"ego_size: expected shape \(2,\)"),
        ({"speed_limit": -3.0}, "speed_limit: must be >= 0"),
        ({"actor_mask": np.ones(3, bool)}, r"actor_mask: expected shape \(5,\)"),
    ],
)
def test_bad_inputs_raise(change, match):
    hist, route, actors, sizes, d, n, o = _straight_world()
    kw = {"ego_history": hist, "route": route, "actors": actors, "actor_sizes": sizes,
          "lanes": [route + 3.5 * n]}
    for k, v in change.items():
        if isinstance(v, str):
            if v == "nan":
                v = np.array(kw[k] if k != "lanes" else kw["lanes"][0], np.float64)
                v[1, 1] = np.nan
                v = [None, v] if k == "lanes" else v
            elif v == "short":
                v = np.stack([o, o + 0.5 * d])
            elif v == "far":
                v = route + 50.0 * n
            elif v == "zero":
                v = sizes.copy()
                v[2, 0] = 0.0
        kw[k] = v
    with pytest.raises(ValueError, match=match):
        make_scene(**kw, config=CFG)


def test_padding_rows_may_hold_nan():
    hist, route, actors, sizes, d, n, o = _straight_world()
    actors = np.concatenate([actors, np.full((3, 4), np.nan)])
    sizes = np.concatenate([sizes, np.full((3, 2), np.nan)])
    mask = np.arange(len(actors)) < 5
    obs = make_scene(hist, route, actors, sizes, actor_mask=mask, config=CFG)
    assert int(np.asarray(obs.actor_mask).sum()) == 5
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(obs))


def test_plan_reads_make_scene_output():
    hist, route, actors, sizes, d, n, o = _straight_world()
    obs = make_scene(hist, route, actors, sizes, lanes=[route + 3.5 * n], config=CFG)
    obs.validate()
    result = plan_jit(None, obs, jax.random.key(0), PlannerConfig(sampler="frenet_random",
                                                                  num_samples=32))
    traj = np.asarray(result.trajectory.xy)
    assert np.all(np.isfinite(traj)) and np.isfinite(float(result.cost))
    assert traj[-1, 0] > 5.0  # drives forward along the route (+x in the ego frame)
    assert jnp.shape(result.controls) == (CFG.horizon_steps, 2)
