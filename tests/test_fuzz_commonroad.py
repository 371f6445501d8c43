"""Fuzzed readers: mutated real CommonRoad XML and corrupted scenes never crash or NaN.

Property (hypothesis, fixed seed): reading a mutated copy of a real NGSIM file
(`read_recording`) either raises `CommonRoadError` naming the file, or returns a recording
with only finite values whose scenes (`build_scene`) either raise `SceneError` or pass
`Scene.validate()` with only finite values. Never another exception, a hang or a NaN.

Mutations (1-3 per input): truncation at a random offset, a deleted or duplicated element,
a non-numeric / NaN / inf / huge / empty value, a bad attribute (id, ref, drivingDir,
timeStepSize), duplicate lanelet or obstacle ids, references to missing lanelets,
zero-length lanelet bounds, a vehicle cut to one state, shifted time steps.

Second property: a real scene with one leaf set to NaN / inf or given a wrong shape fails
`Scene.validate()` with a `ValueError`.

Budget: `FLOWPLAN_FUZZ_EXAMPLES` inputs per property (default 60, ~20 s on 2 cores);
`FLOWPLAN_FUZZ_EXAMPLES=2000 python -m pytest -q tests/test_fuzz_commonroad.py` for a long
run. `derandomize=True`: the same inputs on every run.
"""

from __future__ import annotations

import copy
import math
import os
import signal
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from flowplan_jax.data.commonroad import CommonRoadError, Recording, read_recording
from flowplan_jax.data.scenes import SceneError, build_scene

BASE_FILE = "USA_US101-1_1_T-1.xml"  # the smallest file of the folder: 7 lanelets, 2 cars
EXAMPLES = int(os.environ.get("FLOWPLAN_FUZZ_EXAMPLES", "60"))
HANG_SECONDS = 120  # a safety net against hangs, far above the ~0.3 s an input takes
TRIED = {"inputs": 0, "commonroad_error": 0, "scene_error": 0, "scenes": 0}

FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

ELEMENT_TAGS = (
    "lanelet", "leftBound", "rightBound", "point", "x", "y", "predecessor", "successor",
    "adjacentLeft", "adjacentRight", "dynamicObstacle", "type", "shape", "rectangle",
    "length", "width", "initialState", "trajectory", "state", "position", "orientation",
    "velocity", "acceleration", "time", "exact",
)
NUMBER_TAGS = ("x", "y", "length", "width", "exact")
BAD_NUMBERS = (
    "abc", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308", "-1e308", "1e400",
    "1e30", "-1e30", "1e12", "", "   ", "1,5", "0x1F", "9" * 400, "0", "-0", "1e-320",
    "3.5e+38", "-1", "2.5", "1e9",
)
ATTRS = (
    ("lanelet", "id"), ("dynamicObstacle", "id"), ("commonRoad", "timeStepSize"),
    ("adjacentLeft", "drivingDir"), ("adjacentRight", "drivingDir"), ("successor", "ref"),
    ("predecessor", "ref"), ("adjacentLeft", "ref"),
)
BAD_ATTRS = ("", "x", "nan", "inf", "-1", "0", "1e400", "99999999999999999999", "opposite",
             "same", "sideways", "0.05", "1.5")


def _mutation():
    index = st.integers(0, 10**6)
    return st.one_of(
        st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
        st.tuples(st.just("delete"), st.sampled_from(ELEMENT_TAGS), index),
        st.tuples(st.just("duplicate"), st.sampled_from(ELEMENT_TAGS), index),
        st.tuples(st.just("value"), st.sampled_from(NUMBER_TAGS), index,
                  st.sampled_from(BAD_NUMBERS)),
        st.tuples(st.just("attr"), st.sampled_from(ATTRS), index, st.sampled_from(BAD_ATTRS)),
        st.tuples(st.just("duplicate_id"), st.sampled_from(("lanelet", "dynamicObstacle")),
                  index, index),
        st.tuples(st.just("missing_ref"),
                  st.sampled_from(("predecessor", "successor", "adjacentLeft", "adjacentRight")),
                  index),
        st.tuples(st.just("zero_length"), index, st.sampled_from(("leftBound", "rightBound",
                                                                  "both"))),
        st.tuples(st.just("one_state"), index),
        st.tuples(st.just("shift_time"), index, st.sampled_from((-100, -1, 1, 10**7))),
    )


TOP_LEVEL = ("lanelet", "dynamicObstacle")  # (a goal region has <lanelet ref> too)


def _nth(root: ET.Element, tag: str, index: int) -> ET.Element | None:
    found = root.findall(tag) if tag in TOP_LEVEL else list(root.iter(tag))
    return found[index % len(found)] if found else None


def _parent_map(root: ET.Element) -> dict[ET.Element, ET.Element]:
    return {child: parent for parent in root.iter() for child in parent}


def _apply(root: ET.Element, mutation: tuple) -> None:
    """Apply one (non-truncation) mutation to `root` in place."""
    kind = mutation[0]
    if kind in ("delete", "duplicate"):
        elem = _nth(root, mutation[1], mutation[2])
        if elem is None:
            return
        parent = _parent_map(root)[elem]
        if kind == "delete":
            parent.remove(elem)
        else:
            parent.insert(list(parent).index(elem), copy.deepcopy(elem))
    elif kind == "value":
        elem = _nth(root, mutation[1], mutation[2])
        if elem is not None:
            elem.text = mutation[3]
    elif kind == "attr":
        (tag, attr), index, value = mutation[1], mutation[2], mutation[3]
        elem = root if tag == "commonRoad" else _nth(root, tag, index)
        if elem is not None:
            elem.set(attr, value)
    elif kind == "duplicate_id":
        elems = root.findall(mutation[1])
        elems[mutation[2] % len(elems)].set("id", elems[mutation[3] % len(elems)].get("id"))
    elif kind == "missing_ref":
        elem = _nth(root, mutation[1], mutation[2])
        if elem is not None:
            elem.set("ref", "987654321")
    elif kind == "zero_length":
        lanelet = _nth(root, "lanelet", mutation[1])
        sides = ("leftBound", "rightBound") if mutation[2] == "both" else (mutation[2],)
        for side in sides:
            bound = lanelet.find(side)
            points = [] if bound is None else bound.findall("point")
            for p in points[1:]:
                for axis in ("x", "y"):
                    if p.find(axis) is not None:
                        p.find(axis).text = points[0].findtext(axis)
    elif kind == "one_state":
        obstacle = _nth(root, "dynamicObstacle", mutation[1])
        traj = obstacle.find("trajectory")
        if traj is not None:
            obstacle.remove(traj)
    elif kind == "shift_time":
        obstacle = _nth(root, "dynamicObstacle", mutation[1])
        for time in obstacle.iter("time"):
            exact = time.find("exact")
            if exact is not None:
                try:
                    exact.text = str(int(float(exact.text)) + mutation[2])
                except (TypeError, ValueError, OverflowError):
                    pass


@pytest.fixture(scope="module")
def base_root(data_dir: Path) -> ET.Element:
    return ET.parse(data_dir / BASE_FILE).getroot()


@pytest.fixture(scope="module")
def workdir():
    with tempfile.TemporaryDirectory(prefix="fuzz-commonroad-") as d:
        yield Path(d)
    print(f"\nfuzzed CommonRoad inputs: {TRIED}")


def _finite_recording(rec: Recording) -> None:
    for lanelet in rec.lanelets.values():
        for name in ("left", "right", "centerline"):
            arr = getattr(lanelet, name)
            assert arr.ndim == 2 and arr.shape[1] == 2 and len(arr) >= 2, (lanelet.id, name)
            assert np.all(np.isfinite(arr)), (lanelet.id, name)
    assert math.isfinite(rec.dt) and rec.dt > 0
    for track in rec.vehicles.values():
        assert track.num_steps >= 1 and np.all(np.diff(track.time) > 0)
        assert math.isfinite(track.length) and math.isfinite(track.width)
        for name in ("x", "y", "orientation", "velocity", "acceleration"):
            arr = getattr(track, name)
            assert arr.shape == track.time.shape and np.all(np.isfinite(arr)), (track.id, name)


def _finite_scene(scene) -> None:
    scene.validate()
    for path, leaf in jax.tree_util.tree_flatten_with_path(scene)[0]:
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f":
            assert np.all(np.isfinite(arr)), jax.tree_util.keystr(path)


def _on_alarm(signum, frame):
    raise AssertionError(f"an input took over {HANG_SECONDS} s (a hang)")


def check_mutated(path: Path) -> str:
    """The property for one file on disk; returns the outcome's name."""
    old = signal.signal(signal.SIGALRM, _on_alarm)
    signal.alarm(HANG_SECONDS)
    try:
        try:
            rec = read_recording(path)
        except CommonRoadError as err:
            assert str(path) in str(err), f"CommonRoadError does not name the file: {err}"
            return "commonroad_error"
        _finite_recording(rec)
        outcome = "scene_error"
        for vid in sorted(rec.vehicles)[:2]:
            track = rec.vehicles[vid]
            t0 = int(track.time[min(20, track.num_steps - 1)])
            try:
                scene, _ = build_scene(rec, vid, t0)
            except SceneError:
                continue
            _finite_scene(scene)
            outcome = "scenes"
        return outcome
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# Inputs that broke the reader before it was fixed (kept as fixed regression cases), and
# one of each mutation kind.
REGRESSIONS = (
    [("value", "x", 0, "1e308")],  # overflow in the bound length (norm of 1e308)
    [("value", "width", 0, "1e-320")],  # subnormal size: 0 in float32, an invalid scene
    [("value", "length", 2, "1e-320")],
    [("shift_time", 0, 10**7)],  # dense per-step tables of 10^7 steps (memory / hang)
    [("duplicate_id", "lanelet", 0, 1)],  # silently replaced a lanelet
    [("duplicate_id", "dynamicObstacle", 0, 1)],
    [("truncate", 0.5)],
    [("one_state", 0)],
    [("zero_length", 0, "both")],
    [("missing_ref", "successor", 0), ("missing_ref", "adjacentLeft", 3)],
    [("value", "exact", 40, "nan")],
    [("attr", ("commonRoad", "timeStepSize"), 0, "inf")],
)


def _with_regressions(test):
    for case in reversed(REGRESSIONS):
        test = example(mutations=case)(test)
    return test


@FUZZ
@given(mutations=st.lists(_mutation(), min_size=1, max_size=3))
@_with_regressions
def test_mutated_scene_files_fail_cleanly_or_read_finite(base_root, workdir, mutations):
    root = copy.deepcopy(base_root)
    cuts = [m[1] for m in mutations if m[0] == "truncate"]
    for m in mutations:
        if m[0] != "truncate":
            _apply(root, m)
    data = ET.tostring(root)
    if cuts:
        data = data[: int(cuts[0] * len(data))]
    path = workdir / BASE_FILE
    path.write_bytes(data)
    TRIED["inputs"] += 1
    TRIED[check_mutated(path)] += 1


def test_unmutated_base_file_gives_scenes(base_root, workdir):
    path = workdir / "base.xml"
    path.write_bytes(ET.tostring(base_root))
    assert check_mutated(path) == "scenes"  # the property is not vacuous


@pytest.fixture(scope="module")
def real_scene(data_dir: Path):
    rec = read_recording(data_dir / BASE_FILE)
    vid = sorted(rec.vehicles)[0]
    scene, _ = build_scene(rec, vid, int(rec.vehicles[vid].time[20]))
    scene.validate()
    return scene


@FUZZ
@given(leaf=st.integers(0, 10**6), where=st.integers(0, 10**9),
       how=st.sampled_from(("nan", "inf", "-inf", "grow", "shrink", "rank")))
def test_corrupted_scene_fails_validate(real_scene, leaf, where, how):
    leaves, treedef = jax.tree_util.tree_flatten_with_path(real_scene)
    floats = [i for i, (_, v) in enumerate(leaves) if np.asarray(v).dtype.kind == "f"]
    if how in ("nan", "inf", "-inf"):
        i = floats[leaf % len(floats)]
        arr = np.array(leaves[i][1], copy=True)
        if arr.size == 0:
            return
        arr.reshape(-1)[where % arr.size] = float(how)
    else:
        i = leaf % len(leaves)
        arr = np.asarray(leaves[i][1])
        if how == "rank" or arr.ndim == 0:
            arr = arr[None]
        elif how == "grow":
            arr = np.concatenate([arr, arr[:1]], 0)
        else:
            arr = arr[: max(arr.shape[0] - 1, 0)] if arr.shape[0] > 1 else arr[:0]
    values = [v for _, v in leaves]
    values[i] = arr
    bad = jax.tree_util.tree_unflatten(treedef, values)
    with pytest.raises(ValueError, match="Scene"):
        bad.validate()
