"""CommonRoad reader: real files, a hand-written file, malformed variants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flowplan_jax.data.commonroad import (
    CommonRoadError,
    centerline_from_bounds,
    location_of,
    map_id_of,
    read_recording,
)

REAL_FILES = ("USA_US101-3_1_T-1.xml", "USA_Lanker-2_10_T-1.xml", "USA_US101-3_5_T-1.xml")

MINIMAL = """<?xml version="1.0" ?>
<commonRoad benchmarkID="ZAM_Test-7_1_T-1" commonRoadVersion="2020a" timeStepSize="0.1">
  <lanelet id="10">
    <leftBound>
      <point><x>0</x><y>2</y></point>
      <point><x>10</x><y>2</y></point>
      <point><x>10</x><y>2</y></point>
      <point><x>20</x><y>2</y></point>
    </leftBound>
    <rightBound>
      <point><x>0</x><y>-2</y></point>
      <point><x>20</x><y>-2</y></point>
    </rightBound>
    <successor ref="11"/>
    <adjacentLeft ref="12" drivingDir="opposite"/>
  </lanelet>
  <lanelet id="11">
    <leftBound><point><x>20</x><y>2</y></point><point><x>30</x><y>2</y></point></leftBound>
    <rightBound><point><x>20</x><y>-2</y></point><point><x>30</x><y>-2</y></point></rightBound>
    <predecessor ref="10"/>
  </lanelet>
  <dynamicObstacle id="5">
    <type>car</type>
    <shape><rectangle><length>4.5</length><width>1.8</width></rectangle></shape>
    <initialState>
      <position><point><x>1.0</x><y>0.5</y></point></position>
      <orientation><exact>0.1</exact></orientation>
      <time><exact>3</exact></time>
      <velocity><exact>10.0</exact></velocity>
      <acceleration><exact>0.5</exact></acceleration>
    </initialState>
    <trajectory>
      <state>
        <position><point><x>2.0</x><y>0.6</y></point></position>
        <orientation><exact>0.2</exact></orientation>
        <time><exact>4</exact></time>
        <velocity><exact>10.05</exact></velocity>
        <acceleration><exact>-0.5</exact></acceleration>
      </state>
    </trajectory>
  </dynamicObstacle>
  <planningProblem id="9">
    <goalState><position><lanelet ref="11"/></position></goalState>
  </planningProblem>
</commonRoad>
"""


@pytest.fixture(scope="module")
def real(data_dir: Path):
    return {name: read_recording(data_dir / name) for name in REAL_FILES}


def _write(tmp_path: Path, text: str, name: str = "ZAM_Test-7_1_T-1.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_minimal_file_hand_checked(tmp_path):
    rec = read_recording(_write(tmp_path, MINIMAL))
    assert rec.benchmark_id == "ZAM_Test-7_1_T-1" and rec.map_id == "Test-7"
    assert rec.dt == pytest.approx(0.1)
    assert sorted(rec.lanelets) == [10, 11]
    ll = rec.lanelets[10]
    assert ll.left.shape == (3, 2)  # the duplicate (10, 2) was dropped
    assert ll.successors == (11,) and ll.predecessors == ()
    assert ll.adjacent_left == 12 and not ll.adjacent_left_same_dir
    assert ll.adjacent_right is None
    np.testing.assert_allclose(ll.centerline[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(ll.centerline[[0, -1], 0], [0.0, 20.0])
    assert rec.lanelets[11].predecessors == (10,)
    tr = rec.vehicles[5]
    assert (tr.length, tr.width, tr.type) == (4.5, 1.8, "car")
    np.testing.assert_array_equal(tr.time, [3, 4])
    np.testing.assert_allclose(tr.x, [1.0, 2.0])
    np.testing.assert_allclose(tr.orientation, [0.1, 0.2])
    np.testing.assert_allclose(tr.acceleration, [0.5, -0.5])


def test_centerline_from_bounds_is_pointwise_mean():
    # Bounds of different vertex counts over the same quarter-annulus-like strip.
    left = np.array([[0.0, 1.0], [5.0, 1.0], [10.0, 1.0]])
    right = np.array([[0.0, -1.0], [10.0, -3.0]])
    c = centerline_from_bounds(left, right, spacing=1.0)
    frac = np.linspace(0.0, 1.0, len(c))
    expected = 0.5 * (np.stack([10 * frac, np.ones_like(frac)], -1)
                      + np.stack([10 * frac, -1 - 2 * frac], -1))
    np.testing.assert_allclose(c, expected, atol=1e-9)


def test_real_files_parse(real):
    for name, rec in real.items():
        assert rec.path.name == name and rec.dt == pytest.approx(0.1)
        assert len(rec.lanelets) > 0 and len(rec.vehicles) > 0
        for ll in rec.lanelets.values():
            assert ll.left.shape[1] == 2 and len(ll.centerline) >= 2
            assert np.all(np.isfinite(ll.centerline))
            for ref in ll.successors + ll.predecessors:
                assert isinstance(ref, int)
        for tr in rec.vehicles.values():
            n = tr.num_steps
            for arr in (tr.x, tr.y, tr.orientation, tr.velocity, tr.acceleration):
                assert arr.shape == (n,) and np.all(np.isfinite(arr))
            assert np.all(np.diff(tr.time) > 0) and tr.length > 0 and tr.width > 0
    assert real["USA_US101-3_1_T-1.xml"].map_id == "US101-3"
    assert real["USA_Lanker-2_10_T-1.xml"].location == "Lanker"


def test_missing_acceleration_is_derived_from_velocity(real):
    # USA_US101-3_5 records no accelerations at all.
    tr = next(iter(real["USA_US101-3_5_T-1.xml"].vehicles.values()))
    expected = np.gradient(tr.velocity, tr.time * 0.1)
    np.testing.assert_allclose(tr.acceleration, expected, rtol=1e-12)


def test_map_and_location_ids():
    assert map_id_of("USA_US101-22_4_T-1.xml") == "US101-22"
    assert location_of("USA_US101-22_4_T-1") == "US101"
    assert map_id_of("USA_Lanker-1_10_T-1.xml") == "Lanker-1"
    assert location_of("DEU_Muc-3_2_T-1.xml") == "Muc"


@pytest.mark.parametrize(
    ("old", "new", "pattern"),
    [
        # missing required elements
        (MINIMAL[MINIMAL.index("<leftBound>") : MINIMAL.index("</leftBound>") + 12], "",
         r"lanelet id=10.*missing required element <leftBound>"),
        ("<position><point><x>2.0</x><y>0.6</y></point></position>", "",
         r"dynamicObstacle id=5.*state 0.*missing required element <position>"),
        ("<velocity><exact>10.05</exact></velocity>", "",
         r"dynamicObstacle id=5.*state 0.*missing required element <velocity>"),
        ("<shape><rectangle><length>4.5</length>", "<shape><rectangle><len>4.5</len>",
         r"dynamicObstacle id=5.*<rectangle>.*missing required element <length>"),
        # non-numeric / non-finite values
        ("<point><x>20</x><y>-2</y></point>\n    </rightBound>",
         "<point><x>2O</x><y>-2</y></point>\n    </rightBound>",
         r"lanelet id=10.*rightBound.*point 1.*<x> is not a number: '2O'"),
        ("<orientation><exact>0.2</exact>", "<orientation><exact>nan</exact>",
         r"dynamicObstacle id=5.*state 0.*<orientation>.*not finite"),
        ('timeStepSize="0.1"', 'timeStepSize="fast"', r"<commonRoad>.*timeStepSize"),
        ('<successor ref="11"/>', '<successor ref="eleven"/>', r"lanelet id=10.*successor"),
        # acceleration is optional, but not for some states only
        ("<acceleration><exact>-0.5</exact></acceleration>", "",
         r"dynamicObstacle id=5.*state 0.*missing <acceleration>"),
        ("<time><exact>4</exact></time>", "<time><exact>4.5</exact></time>",
         r"dynamicObstacle id=5.*state 0 <time>.*integer"),
        ("<time><exact>4</exact></time>", "<time><exact>3</exact></time>",
         r"dynamicObstacle id=5.*strictly increasing"),
    ],
)
def test_malformed_variants_name_file_and_element(tmp_path, old, new, pattern):
    assert old in MINIMAL
    path = _write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(CommonRoadError, match=pattern) as info:
        read_recording(path)
    assert str(path) in str(info.value)


def test_truncated_file_names_open_element(tmp_path, data_dir):
    text = (data_dir / "USA_US101-3_1_T-1.xml").read_text()
    cut = text.index("<dynamicObstacle") + 300  # inside the first obstacle
    path = _write(tmp_path, text[:cut], name="USA_US101-3_1_T-1.xml")
    with pytest.raises(CommonRoadError, match=r"truncated XML.*<dynamicObstacle id=") as info:
        read_recording(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_file_and_empty_map(tmp_path):
    with pytest.raises(CommonRoadError, match="no such file"):
        read_recording(tmp_path / "nope.xml")
    start, end = MINIMAL.index("<lanelet id"), MINIMAL.index("<dynamicObstacle")
    path = _write(tmp_path, MINIMAL[:start] + MINIMAL[end:])
    with pytest.raises(CommonRoadError, match="missing required element <lanelet>"):
        read_recording(path)
