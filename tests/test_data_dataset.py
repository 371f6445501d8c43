"""Dataset: split by map id, file slices, cache round trip, stats figures, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from flowplan_jax.data.__main__ import main
from flowplan_jax.data.commonroad import location_of, map_id_of
from flowplan_jax.data.dataset import (
    SPLITS,
    DatasetConfig,
    assign_splits,
    build_hash,
    data_hash,
    dataset_stats,
    initial_curvature_stats,
    load_dataset,
    select_files,
    snippet_metrics,
    split_folder,
    synthetic_hash,
    vehicle_groups,
    vehicle_ids_of,
)

SLICE = DatasetConfig(max_files=5)


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("FLOWPLAN_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def sliced(cache_env, data_dir):
    return load_dataset(data_dir, SLICE, progress=False)


def _names(data_dir: Path) -> list[str]:
    return sorted(p.name for p in data_dir.glob("*.xml"))


def test_split_by_map_id_deterministic(data_dir):
    names = _names(data_dir)
    split = assign_splits(names)
    assert split == assign_splits(list(reversed(names)))  # order-independent
    assert set(split) == set(names)
    sides: dict[str, set[str]] = {}
    for name, s in split.items():
        sides.setdefault(map_id_of(name), set()).add(s)
    assert all(len(v) == 1 for v in sides.values())  # a map id never straddles splits
    by_loc = {(location_of(n), s) for n, s in split.items()}
    # US101 (22 map ids) reaches every split; Lankershim (2 map ids) train and test.
    assert {("US101", s) for s in SPLITS} <= by_loc
    assert {("Lanker", "train"), ("Lanker", "test")} <= by_loc
    train_frac = sum(s == "train" for s in split.values()) / len(names)
    assert 0.6 <= train_frac <= 0.8
    other = assign_splits(names, seed=3)
    assert all(len({other[n] for n in names if map_id_of(n) == g}) == 1 for g in sides)


def test_assign_splits_hand_example():
    names = [f"USA_A-{g}_{k}_T-1.xml" for g in range(1, 5) for k in range(1, 1 + g)]
    split = assign_splits(names, (0.5, 0.25, 0.25))
    # Largest groups first: A-4 (4 files) train, A-3 test, A-2 val, then A-1 (1 file) to
    # the split furthest below target: targets 5 / 2.5 / 2.5 files -> train (5 - 4 = 1
    # beats val 2.5 - 2 = 0.5 and test 2.5 - 3 < 0).
    assert {split[n] for n in names if "A-4_" in n} == {"train"}
    assert {split[n] for n in names if "A-3_" in n} == {"test"}
    assert {split[n] for n in names if "A-2_" in n} == {"val"}
    assert {split[n] for n in names if "A-1_" in n} == {"train"}


def test_vehicle_groups_hand_example():
    ids = {"a": frozenset({1, 2}), "b": frozenset({3}), "c": frozenset({2, 4}),
           "d": frozenset({4}), "e": frozenset()}
    # a-c share 2, c-d share 4: one chain; b and e alone.
    assert vehicle_groups(list(ids), ids) == [["a", "c", "d"], ["b"], ["e"]]


def test_assign_splits_time_disjoint_val_hand_example():
    # One location with two map ids: B-1 (6 files) train, B-2 (2 files) test, no val.
    names = [f"USA_B-1_{k}_T-1.xml" for k in range(1, 7)] + [
        f"USA_B-2_{k}_T-1.xml" for k in (1, 2)]
    assert "val" not in assign_splits(names, (0.6, 0.2, 0.2)).values()
    ids = {n: frozenset() for n in names}
    # Train vehicle groups: {1, 2, 3} (ids chain 10-11), {4}, {5, 6}.
    for k, vids in {1: {10}, 2: {10, 11}, 3: {11}, 4: {20}, 5: {30}, 6: {30}}.items():
        ids[f"USA_B-1_{k}_T-1.xml"] = frozenset(vids)
    split = assign_splits(names, (0.6, 0.2, 0.2), vehicle_ids=ids)
    # Val target 0.2 * 8 = 1.6 files: {5, 6} (2 files, off by 0.4) beats {4} (off by 0.6).
    assert [n for n in names if split[n] == "val"] == ["USA_B-1_5_T-1.xml", "USA_B-1_6_T-1.xml"]
    assert {split[f"USA_B-1_{k}_T-1.xml"] for k in (1, 2, 3, 4)} == {"train"}
    assert {split[f"USA_B-2_{k}_T-1.xml"] for k in (1, 2)} == {"test"}
    # A file whose vehicle ids could not be read is not moved: {4} is then the best set.
    blind = {**ids, "USA_B-1_5_T-1.xml": frozenset(), "USA_B-1_6_T-1.xml": frozenset()}
    split = assign_splits(names, (0.6, 0.2, 0.2), vehicle_ids=blind)
    assert [n for n in names if split[n] == "val"] == ["USA_B-1_4_T-1.xml"]
    # A location whose map ids already fill val is left as the map-id rule has it.
    many = [f"USA_C-{g}_1_T-1.xml" for g in range(1, 5)]
    assert assign_splits(many, vehicle_ids={n: frozenset({1}) for n in many}) == \
        assign_splits(many)


def test_vehicle_ids_of_reads_obstacle_ids(data_dir, tmp_path):
    path = sorted(data_dir.glob("*.xml"))[0]
    from flowplan_jax.data.commonroad import read_recording

    assert vehicle_ids_of(path) == frozenset(read_recording(path).vehicles)
    assert vehicle_ids_of(tmp_path / "missing.xml") == frozenset()


def test_folder_split_gives_lankershim_a_vehicle_disjoint_val(data_dir):
    paths = sorted(data_dir.glob("*.xml"))
    split = split_folder(paths, DatasetConfig())
    assert split == split_folder(list(reversed(paths)), DatasetConfig())
    by_loc = {(location_of(n), s) for n, s in split.items()}
    assert {(loc, s) for loc in ("US101", "Lanker") for s in SPLITS} <= by_loc
    ids = {p.name: vehicle_ids_of(p) for p in paths}
    for loc in ("US101", "Lanker"):
        names = [n for n in split if location_of(n) == loc]
        seen = {s: set().union(*(ids[n] for n in names if split[n] == s)) for s in SPLITS}
        if loc == "Lanker":  # carved from train's map id: no recorded vehicle on both sides
            assert not seen["train"] & seen["val"]
            val_maps = {map_id_of(n) for n in names if split[n] == "val"}
            assert val_maps <= {map_id_of(n) for n in names if split[n] == "train"}
        n_val = sum(split[n] == "val" for n in names)
        assert 0.1 * len(names) <= n_val <= 0.25 * len(names), (loc, n_val)
    # Map ids still never straddle train and test.
    for n, s in split.items():
        if s == "test":
            assert all(split[m] == "test" for m in split if map_id_of(m) == map_id_of(n))


def test_select_files_interleaves_splits(data_dir):
    split = assign_splits(_names(data_dir))
    picked = select_files(split, SLICE)
    assert len(picked) == 5 and {split[n] for n in picked} == set(SPLITS)
    assert select_files(split, DatasetConfig(files=(picked[0],))) == [picked[0]]
    with pytest.raises(ValueError, match="not in the data folder"):
        select_files(split, DatasetConfig(files=("nope.xml",)))


def test_slice_counts_and_no_file_on_two_sides(sliced):
    counts = {s: len(sliced.split(s)) for s in SPLITS}
    assert all(n > 0 for n in counts.values()), counts
    files = {s: {m["file"] for m in sliced.split(s).meta} for s in SPLITS}
    maps = {s: {m["map_id"] for m in sliced.split(s).meta} for s in SPLITS}
    for a in SPLITS:
        for b in SPLITS:
            if a < b:  # a map id shared by train and val is the time-disjoint val's
                assert not files[a] & files[b]
                assert (a, b) == ("train", "val") or not maps[a] & maps[b]
    for s in SPLITS:
        assert all(sliced.split_of[f] == s for f in files[s])
    assert len(sliced.data_hash) == 16 and not sliced.from_cache


def test_slice_scenes_valid_and_ego_frame(sliced):
    for s in SPLITS:
        batch = sliced.split(s)
        sc = batch.scenes
        assert sc.predictions.dtype == np.float32 and sc.actor_mask.dtype == bool
        for i in range(len(batch)):
            batch.scene(i).validate()
        np.testing.assert_array_equal(sc.history.x[:, -1], 0)
        np.testing.assert_array_equal(sc.history.y[:, -1], 0)
        np.testing.assert_array_equal(sc.history.heading[:, -1], 0)
        np.testing.assert_array_equal(sc.expert.x[:, 0], 0)
        np.testing.assert_array_equal(sc.expert.heading[:, 0], 0)
        for m in batch.meta:
            assert m["route_offset_m"] <= SLICE.max_route_offset
            assert m["route_ahead_m"] >= SLICE.min_route_ahead
        # No jump or backtrack in a route (a lane change is smoothed; a step back would turn
        # by ~pi). Lankershim lanelet junctions have map kinks of up to ~0.7 rad per segment.
        seg = np.diff(sc.centerline.astype(np.float64), axis=1)
        heading = np.arctan2(seg[..., 1], seg[..., 0])
        turn = np.abs((np.diff(heading, axis=1) + np.pi) % (2 * np.pi) - np.pi)
        assert np.all(turn[sc.centerline_mask[:, 2:]] < 1.0)


def test_quality_figures_on_slice(sliced):
    stats = dataset_stats(sliced)
    # Lanes come from the map, not from the expert's track (the old oracle route was fit to
    # the track and had 90 % within 1 m): NGSIM tracks sit a median 0.3 m (p90 0.85 m) off
    # the mapped lane centre at t0, and a lane change passes 1.75 m from both lanes. On this
    # slice 87 % stay within 1 m of a lane option, 95 % within 1.5 m.
    assert stats["lane_option_within_1m"] >= 0.8
    assert stats["lane_option_within_1m"] >= stats["centerline_within_1m"]
    assert stats["reconstruction_error_m"]["median"] < 0.05
    assert stats["reconstruction_error_m"]["p95"] < 0.5
    # The figures are what snippet_metrics measures, split by split.
    err, off, lane_off = snippet_metrics(sliced.train)
    assert err.shape == (len(sliced.train),) and np.all(np.isfinite(off))
    assert np.all(lane_off <= off + 1e-6)  # the nearest lane is never further than the current
    assert np.mean(lane_off <= 1.5) >= 0.9 and np.median(lane_off) < 0.6
    assert stats["snippets"] == {s: len(sliced.split(s)) for s in SPLITS}


def test_cache_round_trip_is_exact(sliced, data_dir):
    again = load_dataset(data_dir, SLICE, progress=False)
    assert again.from_cache and again.data_hash == sliced.data_hash
    for s in SPLITS:
        assert again.split(s).meta == sliced.split(s).meta
        for a, b in zip(jax.tree_util.tree_leaves(again.split(s).scenes),
                        jax.tree_util.tree_leaves(sliced.split(s).scenes), strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)


def test_cli_stats_writes_json(sliced, data_dir, tmp_path, capsys):
    out = tmp_path / "stats.json"
    assert main(["stats", "--data", str(data_dir), "--max-files", "5", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written == json.loads(capsys.readouterr().out)
    assert written["files"] == 5 and written["snippets"]["train"] == len(sliced.train)
    assert set(written) >= {"files", "snippets", "by_location", "reconstruction_error_m",
                            "centerline_within_1m", "initial_curvature"}
    curv = written["initial_curvature"]
    assert sum(curv["snippets"]) == sum(written["snippets"].values())


def test_initial_curvature_stats_hand_example():
    from flowplan_jax.dynamics import BicycleConfig

    bic = BicycleConfig()
    bound = np.tan(bic.max_steer) / bic.wheelbase
    # bin [1, 3): |kappa| = 0.0, 0.1, bound, bound -> p50 (0.1 + bound) / 2, half at the bound
    speed = np.array([0.5, 1.0, 2.0, 2.5, 2.9, 20.0])
    curv = np.array([0.3, 0.0, -0.1, bound, -bound, 0.01])
    out = initial_curvature_stats(speed, curv, bic)
    assert out["speed_bins"][1] == [1.0, 3.0] and out["speed_bins"][-1] == [15.0, None]
    assert out["snippets"] == [1, 4, 0, 0, 0, 1]
    np.testing.assert_allclose(out["abs_p50"][1], (0.1 + bound) / 2)
    np.testing.assert_allclose(out["abs_p90"][1], bound)
    assert out["at_steer_bound"][1] == 0.5 and out["at_steer_bound"][0] == 1.0
    assert out["abs_p50"][2] is None and out["at_steer_bound"][-1] == 0.0


def test_cli_standstill_speed_flag(data_dir, capsys):
    assert main(["stats", "--data", str(data_dir), "--standstill-speed", "0"]) == 2
    assert "--standstill-speed must be > 0" in capsys.readouterr().err


def test_data_hash_tracks_bytes(cache_env, data_dir, tmp_path):
    src = data_dir / "USA_US101-1_1_T-1.xml"
    copy = tmp_path / src.name
    copy.write_bytes(src.read_bytes())
    first = data_hash([copy])
    assert data_hash([copy]) == first
    text = copy.read_text().replace("<x>", "<x>1", 1)
    copy.write_text(text)
    assert data_hash([copy]) != first


def test_build_hash_tracks_scene_building(sliced):
    """A model's provenance records `Dataset.data_hash`, the build hash: scenes built with
    another control inverse (or any other scene setting) are another dataset."""
    import dataclasses

    from flowplan_jax.data.scene_config import SceneConfig
    from flowplan_jax.dynamics import InverseConfig

    files = "0123456789abcdef"
    split_of = dict(sliced.split_of)
    base = build_hash(files, SLICE, split_of)
    assert base == build_hash(files, DatasetConfig(max_files=5), dict(split_of))
    # What only picks files or sizes the synthetic scenes is not part of the build.
    assert base == build_hash(files, DatasetConfig(max_files=7, synthetic_sizes=(8, 8, 8)),
                              split_of)
    assert build_hash(files, DatasetConfig(stride=5), split_of) != base
    old_inverse = dataclasses.replace(SLICE, scene=SceneConfig(inverse=InverseConfig()))
    assert build_hash(files, old_inverse, split_of) != base
    assert build_hash("fedcba9876543210", SLICE, split_of) != base
    moved = {**split_of, next(iter(split_of)): "test" if next(iter(split_of.values())) != "test"
             else "train"}
    assert build_hash(files, SLICE, moved) != base
    # The loaded slice's hash is this build hash of its files, not the files' hash alone.
    paths = [sliced.source / n for n in sorted(sliced.split_of)]
    assert sliced.data_hash != data_hash(paths)


def test_bad_folders_and_synthetic_default(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_dataset(tmp_path / "missing", progress=False)
    with pytest.raises(ValueError, match=r"no \*\.xml"):
        load_dataset(tmp_path, progress=False)
    ds = load_dataset(None, DatasetConfig(synthetic_sizes=(6, 3, 3)))
    assert [len(ds.split(s)) for s in SPLITS] == [6, 3, 3]
    assert ds.data_hash.startswith("synthetic-0-") and ds.source is None
    # The built-in scenes' hash follows what builds them, as the real-data build hash does.
    import dataclasses

    from flowplan_jax.data.scene_config import SceneConfig
    from flowplan_jax.dynamics import InverseConfig

    cfg = DatasetConfig(synthetic_sizes=(6, 3, 3))
    assert synthetic_hash(cfg) == ds.data_hash
    assert synthetic_hash(dataclasses.replace(cfg, synthetic_sizes=(6, 3, 4))) != ds.data_hash
    assert synthetic_hash(dataclasses.replace(cfg, scene=SceneConfig(inverse=InverseConfig()))
                          ) != ds.data_hash
    assert synthetic_hash(dataclasses.replace(cfg, seed=1)).startswith("synthetic-1-")
    with pytest.raises(ValueError, match="split_fractions"):
        DatasetConfig(split_fractions=(0.5, 0.5, 0.5))
