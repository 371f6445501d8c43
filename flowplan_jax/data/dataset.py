"""Expert snippets from a folder of CommonRoad files: windows, filters, split, cache.

Windows: for every recorded vehicle (the ego) t0 runs over its track from H steps after
its first step to T steps before its last, every `stride` steps (10 = 1 s).

Filters (each counted in `Dataset.filtered`):
- `window`: the track covers t0 - H .. t0 + T without gaps (by construction of the windows).
- `no_route`: the track is map-matched to no lanelet (see `scenes.prepare_recording`).
- `off_lane`: the ego at t0 is more than `max_route_offset` m from its route centerline.
- `short_route`: less than `min_route_ahead` m of route ahead of the ego (map edge).
- `slow`: ego speed at t0 below `min_speed` (0 by default: queues at lights are kept).

Split: by whole files, files sharing a map id (`USA_US101-3_1_T-1` -> `US101-3`) on one
side. Per location, map ids are taken largest first (ties in a seeded order); the first
three go to train, test, val (so every split sees every location that has >= 3 map ids,
and test before val when there are only two), the rest to the split furthest below its
target file fraction. A location that this leaves without val files (NGSIM's Lankershim:
two map ids, Lanker-2 train and Lanker-1 test) gets a time-disjoint val instead: its train
files are grouped by shared vehicle ids (NGSIM keeps a vehicle's id across the files of one
recording, so files sharing an id overlap or touch in time; union-find makes the groups),
and the set of whole groups whose file count is closest to the val target moves to val. No
recorded vehicle is then in both train and val, but they share road geometry, so such a val
measures new traffic on a known map, not a new map.

Cache: a compressed `.npz` under `paths.cache_dir()` named by `Dataset.data_hash`, a hash of
the source files' bytes, the config and `CACHE_VERSION`. It is written through a unique
temporary file and an atomic rename (two processes building it at once both write a whole
file; the last rename wins); one that cannot be read is reported in one warning line,
deleted and rebuilt.

Bad files: a file that cannot be read (`CommonRoadError`, an unreadable file) or that yields
no scene because it is malformed (`SceneError` while preparing it) is skipped with one
`warning:` line naming it and the reason, and listed in `Dataset.skipped` (also in the
cache, so a cached load reports it too). `strict=True` raises instead; a folder where every
file is bad is an error.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import io
import itertools
import json
import re
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.cli import warn
from flowplan_jax.data.commonroad import (
    CommonRoadError,
    location_of,
    map_id_of,
    read_recording,
    skip_file,
)
from flowplan_jax.data.scenes import (
    YAW_HISTORY_STEPS,
    SceneBatch,
    SceneConfig,
    SceneError,
    chunked,
    empty_scenes,
    finish_scenes,
    predict_batch,
    prepare_recording,
    raw_scene,
    window_starts,
)
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.geometry import project_to_centerline
from flowplan_jax.paths import atomic_write_bytes, atomic_write_json, cache_dir, default_data_dir
from flowplan_jax.types import TRAJECTORY_FIELDS, Scene, Trajectory

__all__ = [
    "CACHE_VERSION",
    "SPLITS",
    "Dataset",
    "DatasetConfig",
    "assign_splits",
    "vehicle_groups",
    "vehicle_ids_of",
    "CURVATURE_SPEED_BINS",
    "build_hash",
    "data_hash",
    "dataset_stats",
    "initial_curvature_stats",
    "snippet_metrics",
    "load_cli_dataset",
    "load_dataset",
    "select_files",
    "split_folder",
    "synthetic_hash",
]

CACHE_VERSION = 8  # 7: map-only lanes (current + side lanes), speed limit; 8: TRACKED_INVERSE
SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Static dataset parameters.

    Attributes:
      scene: scene-building parameters.
      stride: steps between consecutive t0 of one vehicle (10 = 1 s).
      min_speed: minimum ego speed at t0 (m/s).
      max_route_offset: maximum ego distance to its route centerline at t0 (m).
      min_route_ahead: minimum route length ahead of the ego (m).
      split_fractions: target (train, val, test) fractions of files.
      seed: tie-breaking order of the split.
      max_files: keep only this many files (interleaved over splits and locations; the
        split itself is always decided on the whole folder), for tests and quick runs.
      files: keep only these file names (after the split of the whole folder).
      synthetic_sizes: (train, val, test) scene counts when there is no data folder.
    """

    scene: SceneConfig = SceneConfig()
    stride: int = 10
    min_speed: float = 0.0
    max_route_offset: float = 2.0
    min_route_ahead: float = 20.0
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
    seed: int = 0
    max_files: int | None = None
    files: tuple[str, ...] | None = None
    synthetic_sizes: tuple[int, int, int] = (1024, 128, 128)

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"DatasetConfig.stride must be >= 1, got {self.stride}")
        fr = self.split_fractions
        if len(fr) != 3 or any(f < 0 for f in fr) or abs(sum(fr) - 1.0) > 1e-6:
            raise ValueError(f"DatasetConfig.split_fractions must be 3 values summing to 1: {fr}")
        if self.max_files is not None and self.max_files < 1:
            raise ValueError(f"DatasetConfig.max_files must be >= 1, got {self.max_files}")


@dataclasses.dataclass
class Dataset:
    """Train / val / test `SceneBatch`es plus provenance.

    - `data_hash`: sha256 (hex, 16 chars) of the source files' names and bytes, the
      `DatasetConfig` (scene building included), the split map and `CACHE_VERSION`: the
      identity of the built scenes, so a model trained on scenes built another way is
      stale in `provenance` (`synthetic_hash` for the built-in scenes).
    - `split_of`: file name -> split; `filtered`: filter name -> snippets dropped.
    - `source`: the data folder (None for synthetic); `from_cache`: loaded from the cache;
      `build_seconds`: time spent building (None when loaded from the cache).
    - `skipped`: `[{"file": NAME, "error": MESSAGE}, ...]`, the files of the folder that
      could not be read and were left out (not in `split_of`).
    """

    train: SceneBatch
    val: SceneBatch
    test: SceneBatch
    data_hash: str
    split_of: dict[str, str]
    filtered: dict[str, int]
    source: Path | None
    from_cache: bool = False
    build_seconds: float | None = None
    skipped: list[dict[str, str]] = dataclasses.field(default_factory=list)

    def split(self, name: str) -> SceneBatch:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; expected one of {SPLITS}")
        return getattr(self, name)


def _seeded_key(seed: int, name: str) -> str:
    return hashlib.sha256(f"{seed}:{name}".encode()).hexdigest()


_OBSTACLE_ID = re.compile(rb'<dynamicObstacle\s+id="(-?\d+)"')


def vehicle_ids_of(path: Path | str) -> frozenset[int]:
    """The `<dynamicObstacle>` ids of a CommonRoad file, by a byte scan (no XML parse; an
    unreadable file has none)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return frozenset()
    return frozenset(int(m) for m in _OBSTACLE_ID.findall(data))


def vehicle_groups(names: list[str], vehicle_ids: dict[str, frozenset[int]]) -> list[list[str]]:
    """`names` partitioned so that files sharing a vehicle id (directly or through a chain)
    are in one group; groups and their names sorted."""
    parent = {n: n for n in names}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    first_file: dict[int, str] = {}
    for name in sorted(names):
        for vid in sorted(vehicle_ids.get(name, ())):
            if vid in first_file:
                parent[root(name)] = root(first_file[vid])
            else:
                first_file[vid] = name
    groups: dict[str, list[str]] = {}
    for name in sorted(names):
        groups.setdefault(root(name), []).append(name)
    return sorted(groups.values())


def _time_disjoint_val(
    train_names: list[str], vehicle_ids: dict[str, frozenset[int]], target: float, seed: int
) -> list[str]:
    """Whole vehicle groups of `train_names` to move to val: the set whose file count is
    closest to `target` (ties: fewer files, then seeded order), never all of them. A file
    with no vehicle id read (unreadable, or no vehicles) is not known to be time-disjoint
    and stays in train."""
    if target <= 0:
        return []
    groups = [g for g in vehicle_groups(train_names, vehicle_ids)
              if any(vehicle_ids.get(n) for n in g)]
    if len(groups) < 2:  # train keeps at least one group of readable files
        return []
    groups.sort(key=lambda g: _seeded_key(seed, g[0]))
    best: tuple | None = None
    if len(groups) <= 12:
        subsets = itertools.chain.from_iterable(
            itertools.combinations(range(len(groups)), k) for k in range(1, len(groups))
        )
    else:  # greedy prefixes of the seeded order
        subsets = (tuple(range(k)) for k in range(1, len(groups)))
    for subset in subsets:
        count = sum(len(groups[i]) for i in subset)
        score = (abs(count - target), count, subset)
        if best is None or score < best:
            best = score
    assert best is not None
    return sorted(n for i in best[2] for n in groups[i])


def assign_splits(
    names: list[str],
    fractions: tuple[float, float, float] = (0.7, 0.15, 0.15),
    seed: int = 0,
    vehicle_ids: dict[str, frozenset[int]] | None = None,
) -> dict[str, str]:
    """Deterministic file -> split map (see the module docstring).

    Files sharing a map id share a split, except that with `vehicle_ids` (file name -> its
    `vehicle_ids_of`) a location left without val files gets whole vehicle groups of its
    train files as val.
    """
    groups: dict[str, list[str]] = {}
    for name in sorted(names):
        groups.setdefault(map_id_of(name), []).append(name)
    by_location: dict[str, list[str]] = {}
    for gid in groups:
        by_location.setdefault(location_of(groups[gid][0]), []).append(gid)
    target = dict(zip(SPLITS, fractions, strict=True))
    out: dict[str, str] = {}
    for location in sorted(by_location):
        gids = sorted(by_location[location], key=lambda g: (-len(groups[g]), _seeded_key(seed, g)))
        total = sum(len(groups[g]) for g in gids)
        counts = dict.fromkeys(SPLITS, 0)
        seeding = [s for s in ("train", "test", "val") if target[s] > 0]
        for i, gid in enumerate(gids):
            if i < len(seeding):
                split = seeding[i]
            else:
                split = max(SPLITS, key=lambda s: (target[s] * total - counts[s], target[s]))
            counts[split] += len(groups[gid])
            for name in groups[gid]:
                out[name] = split
        if vehicle_ids is not None and target["val"] > 0 and counts["val"] == 0:
            train_names = [n for g in gids if out[groups[g][0]] == "train" for n in groups[g]]
            for name in _time_disjoint_val(train_names, vehicle_ids, target["val"] * total, seed):
                out[name] = "val"
    return out


def split_folder(paths: list[Path], config: DatasetConfig) -> dict[str, str]:
    """`assign_splits` of a folder's files, with their vehicle ids."""
    ids = {p.name: vehicle_ids_of(p) for p in paths}
    return assign_splits(sorted(ids), config.split_fractions, config.seed, vehicle_ids=ids)


def select_files(split_of: dict[str, str], config: DatasetConfig) -> list[str]:
    """The file names to load: all, `config.files`, or `max_files` interleaved over
    (split, location) so that a small slice still fills every split."""
    names = sorted(split_of)
    if config.files is not None:
        missing = [f for f in config.files if f not in split_of]
        if missing:
            raise ValueError(f"DatasetConfig.files: not in the data folder: {missing}")
        names = sorted(config.files)
    if config.max_files is None:
        return names
    # The time-disjoint val files of a location (a map id also in train) queue last, so that
    # a small slice still gets the test files of every location first.
    train_maps = {map_id_of(n) for n in split_of if split_of[n] == "train"}
    queues: dict[tuple[bool, str, str], list[str]] = {}
    for name in names:
        carved = split_of[name] == "val" and map_id_of(name) in train_maps
        queues.setdefault((carved, split_of[name], location_of(name)), []).append(name)
    order = sorted(queues, key=lambda k: (k[0], SPLITS.index(k[1]), k[2]))
    picked: list[str] = []
    while len(picked) < min(config.max_files, len(names)):
        for key in order:
            if queues[key] and len(picked) < config.max_files:
                picked.append(queues[key].pop(0))
    return sorted(picked)


def _file_digest(path: Path, memo: dict[str, Any]) -> str:
    stat = path.stat()
    key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}"
    if key not in memo:
        memo[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return memo[key]


def build_hash(files_hash: str, config: DatasetConfig, split_of: dict[str, str]) -> str:
    """sha256 (16 hex chars) of what the built scenes depend on: the files' `data_hash`, the
    config (scene building, `SceneConfig.inverse` included), the split map and
    `CACHE_VERSION`. The cache file's name and the real-data `Dataset.data_hash`.

    The fields that only pick files (`max_files`, `files`: the files are in `files_hash`)
    or size the synthetic scenes do not count, so a profile's config and the CLI's default
    share one cache."""
    building = dataclasses.replace(config, max_files=None, files=None,
                                   synthetic_sizes=DatasetConfig.synthetic_sizes)
    text = f"{CACHE_VERSION}|{files_hash}|{building!r}|{sorted(split_of.items())}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def data_hash(paths: list[Path]) -> str:
    """sha256 (16 hex chars) of the files' names and contents, in name order.

    Per-file digests are memoised in the cache folder keyed by path, size and mtime.
    """
    memo_path = cache_dir() / "file-digests.json"
    memo: Any = {}
    if memo_path.is_file():
        try:
            memo = json.loads(memo_path.read_text())
        except (OSError, ValueError) as err:
            warn(f"{memo_path}: unreadable digest memo, rebuilt ({type(err).__name__})")
        if not isinstance(memo, dict):
            memo = {}
    before = len(memo)
    h = hashlib.sha256()
    for path in sorted(paths, key=lambda p: p.name):
        h.update(path.name.encode())
        h.update(_file_digest(path, memo).encode())
    if len(memo) != before or not memo_path.is_file():
        try:  # unique temporary file + atomic rename: concurrent writers never interleave
            atomic_write_json(memo_path, memo, indent=None)
        except OSError:
            pass
    return h.hexdigest()[:16]


def _flatten(scenes: Scene) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(scenes)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def _unflatten(arrays: dict[str, np.ndarray], config: SceneConfig) -> Scene:
    template = empty_scenes(config, 0)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(
        treedef, [arrays[jax.tree_util.keystr(p)] for p, _ in paths]
    )


def _columns(rows: list[dict]) -> dict[str, list]:
    """List of dicts -> dict of lists (compact, fast JSON)."""
    keys = list(rows[0]) if rows else []
    return {k: [r[k] for r in rows] for k in keys} | {"__len__": len(rows)}


def _rows(cols: dict[str, list]) -> list[dict]:
    """Inverse of `_columns`."""
    cols = dict(cols)
    num = cols.pop("__len__")
    if not cols:
        return [{} for _ in range(num)]
    keys = list(cols)
    return [dict(zip(keys, vals, strict=True)) for vals in zip(*cols.values(), strict=True)]


_NOT_CACHED = (".predictions", ".prediction_probs")


def _leaf_key(config: SceneConfig, name: str) -> str:
    """The flattened key (`keystr` path) of the Scene leaf called `name`, wherever it sits
    in the Scene's structure."""
    template = _flatten(empty_scenes(config, 0))
    (key,) = [k for k in template if k == f".{name}" or k.endswith(f".{name}")]
    return key


def _save(path: Path, dataset: Dataset, headings: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write the cache. Predictions are not stored: they are recomputed on load from the
    stored actor heading histories (`headings[split]` = (N, A, M) values, mask), which is
    bit-identical and halves the file (and the load time)."""
    arrays: dict[str, np.ndarray] = {}
    for split in SPLITS:
        for key, arr in _flatten(dataset.split(split).scenes).items():
            if not key.endswith(_NOT_CACHED):
                arrays[f"{split}/{key}"] = arr
        arrays[f"{split}:yaw_history"], arrays[f"{split}:yaw_history_mask"] = headings[split]
    info = {
        "meta": {s: _columns(dataset.split(s).meta) for s in SPLITS},
        "data_hash": dataset.data_hash,
        "split_of": dataset.split_of,
        "filtered": dataset.filtered,
        "skipped": dataset.skipped,
    }
    arrays["info"] = np.frombuffer(json.dumps(info).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())  # unique temp name + os.replace


def _load(path: Path, config: DatasetConfig, source: Path) -> Dataset:
    with open(path, "rb") as f, np.load(f) as data:  # a bad file leaks no handle
        info = json.loads(data["info"].tobytes().decode())
        splits = {}
        for split in SPLITS:
            prefix = f"{split}/"
            arrays = {k[len(prefix) :]: data[k] for k in data.files if k.startswith(prefix)}
            leaf = functools.partial(_leaf_key, config.scene)
            if len(arrays[leaf("actor_mask")]):
                preds, probs = predict_batch(
                    arrays[leaf("actor_state")],
                    arrays[leaf("actor_mask")],
                    data[f"{split}:yaw_history"],
                    data[f"{split}:yaw_history_mask"],
                    config.scene,
                )
            else:
                empty = _flatten(empty_scenes(config.scene, 0))
                preds, probs = empty[leaf("predictions")], empty[leaf("prediction_probs")]
            arrays[leaf("predictions")], arrays[leaf("prediction_probs")] = preds, probs
            meta = _rows(info["meta"][split])
            splits[split] = SceneBatch(_unflatten(arrays, config.scene), meta)
    return Dataset(
        **splits,
        data_hash=info["data_hash"],
        split_of=info["split_of"],
        filtered=info["filtered"],
        source=source,
        from_cache=True,
        skipped=list(info.get("skipped", [])),
    )


def _progress(items: list, enabled: bool, desc: str):
    if not enabled:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, unit="file")


def _build(
    paths: list[Path],
    split_of: dict[str, str],
    config: DatasetConfig,
    progress: bool,
    skipped: list[dict[str, str]] | None = None,
    strict: bool = False,
) -> tuple[dict[str, SceneBatch], dict[str, int], dict[str, tuple]]:
    """Scenes of `paths`. A file that cannot be read or prepared is appended to `skipped`
    as `{"file", "error"}` with one warning line (`strict`: the error is raised)."""
    raws: dict[str, list[dict]] = {s: [] for s in SPLITS}
    metas: dict[str, list[dict]] = {s: [] for s in SPLITS}
    filtered = dict.fromkeys(("no_route", "off_lane", "short_route", "slow"), 0)
    skipped = [] if skipped is None else skipped
    for path in _progress(paths, progress, "building scenes"):
        try:
            rec = read_recording(path)
            prep = prepare_recording(rec, config.scene)
        except (ValueError, OSError) as err:  # CommonRoadError, SceneError, unreadable
            if strict:
                raise
            skipped.append(skip_file(path, err))
            continue
        split = split_of[path.name]
        for vid, track in rec.vehicles.items():
            for k0 in window_starts(track.num_steps, config.scene, config.stride):
                t0 = int(track.time[k0])
                if float(track.velocity[k0]) < config.min_speed:
                    filtered["slow"] += 1
                    continue
                try:
                    raw, meta = raw_scene(prep, vid, t0)
                except SceneError:
                    filtered["no_route"] += 1
                    continue
                if meta["route_offset_m"] > config.max_route_offset:
                    filtered["off_lane"] += 1
                    continue
                if meta["route_ahead_m"] < config.min_route_ahead:
                    filtered["short_route"] += 1
                    continue
                raws[split].append(raw)
                metas[split].append(meta)
    out, headings = {}, {}
    num_a, num_h = config.scene.max_actors, YAW_HISTORY_STEPS
    for split in SPLITS:
        if raws[split]:
            scenes = finish_scenes(raws[split], config.scene)
            yaw = np.stack([r["yaw_history"] for r in raws[split]]).astype(np.float32)
            yaw_mask = np.stack([r["yaw_history_mask"] for r in raws[split]])
        else:
            scenes = empty_scenes(config.scene, 0)
            yaw = np.zeros((0, num_a, num_h), np.float32)
            yaw_mask = np.zeros((0, num_a, num_h), bool)
        out[split] = SceneBatch(scenes, metas[split])
        headings[split] = (yaw, yaw_mask)
    return out, filtered, headings


def synthetic_hash(config: DatasetConfig) -> str:
    """`Dataset.data_hash` of the built-in scenes: "synthetic-<seed>-" and 8 hex chars of
    what they are built from (the scene config and the split sizes)."""
    text = f"{CACHE_VERSION}|{config.scene!r}|{tuple(config.synthetic_sizes)}"
    return f"synthetic-{config.seed}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"


def _synthetic(config: DatasetConfig) -> Dataset:
    """The built-in scenes of `config`: built once per process (building 512 scenes inverts
    their controls, seconds of work), each caller gets its own copy of the arrays."""
    built = _synthetic_built(config.scene, tuple(config.synthetic_sizes), config.seed)
    return dataclasses.replace(
        built,
        **{split: _copy_batch(getattr(built, split)) for split in SPLITS},
    )


@functools.lru_cache(maxsize=4)
def _synthetic_built(scene: SceneConfig, sizes: tuple[int, ...], seed: int) -> Dataset:
    from flowplan_jax.data.synthetic import synthetic_scenes

    batches = {
        split: synthetic_scenes(n, seed=seed * 1000 + i, config=scene)
        for i, (split, n) in enumerate(zip(SPLITS, sizes, strict=True))
    }
    return Dataset(
        **batches,
        data_hash=synthetic_hash(DatasetConfig(scene=scene, synthetic_sizes=sizes, seed=seed)),
        split_of={},
        filtered={},
        source=None,
    )


def _copy_batch(batch: SceneBatch) -> SceneBatch:
    return SceneBatch(jax.tree_util.tree_map(np.array, batch.scenes),
                      copy.deepcopy(batch.meta))


def load_dataset(
    data_dir: Path | str | None,
    config: DatasetConfig = DatasetConfig(),
    *,
    cache: bool = True,
    progress: bool = True,
    strict: bool = False,
) -> Dataset:
    """Load (or build and cache) the snippets of a folder of CommonRoad XML files.

    Args:
      data_dir: folder with `*.xml` scenario files; None -> the built-in synthetic scenes
        (`config.synthetic_sizes`, seeded by `config.seed`).
      config: windows, filters, split, subset.
      cache: read / write the compressed cache under `paths.cache_dir()`.
      progress: show a tqdm bar while building.
      strict: raise on the first file that cannot be read instead of skipping it.

    Returns:
      the dataset; `Dataset.skipped` lists the files left out (one warning line each).

    Raises:
      ValueError: the folder is missing or holds no `*.xml`; `CommonRoadError` when no
        file can be read (or, with `strict`, for the first malformed file).
    """
    if data_dir is None:
        return _synthetic(config)
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"data folder {data_dir} does not exist")
    all_paths = sorted(data_dir.glob("*.xml"))
    if not all_paths:
        raise ValueError(f"data folder {data_dir} holds no *.xml CommonRoad files")
    split_of = split_folder(all_paths, config)
    names = select_files(split_of, config)
    paths = [data_dir / n for n in names]
    key = build_hash(data_hash(paths), config, split_of)
    cache_path = cache_dir() / f"dataset-{key}.npz"
    dataset = None
    if cache and cache_path.is_file():
        try:
            dataset = _load(cache_path, config, data_dir)
        except Exception as err:  # any damage (BadZipFile, zlib, KeyError...): rebuild
            warn(f"{cache_path}: unreadable dataset cache ({type(err).__name__}: {err}); "
                 "deleted, rebuilding")
            cache_path.unlink(missing_ok=True)
        else:
            for item in dataset.skipped:
                if strict:
                    raise CommonRoadError(f"{data_dir / item['file']}: {item['error']}")
                warn(f"skipping {data_dir / item['file']}: {item['error']}")
    if dataset is None:
        start = time.perf_counter()
        skipped: list[dict[str, str]] = []
        splits, filtered, headings = _build(
            paths, split_of, config, progress, skipped=skipped, strict=strict
        )
        if len(skipped) == len(paths):
            raise CommonRoadError(
                f"{data_dir}: none of the {len(paths)} *.xml files is a readable CommonRoad "
                f"scenario (first: {skipped[0]['file']}: {skipped[0]['error']})"
            )
        bad = {item["file"] for item in skipped}
        dataset = Dataset(
            **splits,
            data_hash=key,
            split_of={n: split_of[n] for n in names if n not in bad},
            filtered=filtered,
            source=data_dir,
            build_seconds=round(time.perf_counter() - start, 1),
            skipped=skipped,
        )
        if cache:
            _save(cache_path, dataset, headings)
    return dataset


def load_cli_dataset(
    data: Path | str | None, max_files: int | None = None, synthetic: int = 0
) -> Dataset:
    """The dataset a command line asks for (cached): `synthetic` > 0 built-in synthetic
    scenes (that many train scenes, an eighth of it, at least 8, each for val and test),
    else the CommonRoad folder `data` (default `paths.default_data_dir()`), `max_files`
    of it (all if None)."""
    if synthetic > 0:
        n_va = max(8, synthetic // 8)
        return load_dataset(None, DatasetConfig(max_files=max_files,
                                                synthetic_sizes=(synthetic, n_va, n_va)))
    return load_dataset(data or default_data_dir(), DatasetConfig(max_files=max_files))


@functools.lru_cache(maxsize=4)
def _jitted_metrics(bicycle: BicycleConfig):
    def metrics(stacked, controls, lanes, lanes_mask):
        expert = Trajectory.from_stacked(stacked)
        roll = rollout_bicycle(initial_state_from(expert, 0), controls, bicycle)
        err = jnp.hypot(roll.x[:, -1] - expert.x[:, -1], roll.y[:, -1] - expert.y[:, -1])
        # |d| of every expert position to each lane option (B, L, T+1); absent lanes: inf.
        per_lane = jax.vmap(jax.vmap(project_to_centerline, (None, 0, 0)))
        _, d = per_lane(expert.xy, lanes, lanes_mask)
        valid = jnp.sum(lanes_mask, axis=-1) >= 2
        d = jnp.where(valid[..., None], jnp.abs(d), jnp.inf)
        current = jnp.max(d[:, 0], axis=-1)
        nearest = jnp.max(jnp.min(d, axis=1), axis=-1)
        return err, current, nearest

    return jax.jit(metrics)


def snippet_metrics(
    batch: SceneBatch, bicycle: BicycleConfig = BicycleConfig(), *, chunk: int = 1024
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-snippet data-quality figures.

    Returns:
      reconstruction_error `(N,)` (m): distance at step T between the logged expert
        position and `rollout_bicycle` of the recovered `expert_controls` from the
        expert's step-0 state.
      max_offset `(N,)` (m): max over the expert's T+1 logged positions of |d| to the
        current lane's centerline (`geometry.project_to_centerline`).
      max_lane_offset `(N,)` (m): max over the positions of |d| to the NEAREST lane option
        (current or side lane): small also for an expert that changes lanes.
    """
    if len(batch) == 0:
        empty = np.zeros((0,), np.float32)
        return empty, empty, empty
    sc = batch.scenes
    stacked = np.stack([getattr(sc.expert, f) for f in TRAJECTORY_FIELDS], -1)
    lanes = np.concatenate([sc.centerline[:, None], sc.side_lanes], 1)
    lanes_mask = np.concatenate([sc.centerline_mask[:, None], sc.side_lanes_mask], 1)
    err, off, lane_off = chunked(
        _jitted_metrics(bicycle), [stacked, sc.expert_controls, lanes, lanes_mask], chunk
    )
    return err, off, lane_off


def dataset_stats(dataset: Dataset, bicycle: BicycleConfig = BicycleConfig()) -> dict[str, Any]:
    """The figures of `python -m flowplan_jax.data stats` (see the module docstring).

    `centerline_within_1m`: share of snippets whose logged expert positions (steps 0..T) all
    stay within 1 m of the current lane's centerline (an expert that changes lanes leaves
    it); `lane_option_within_1m`: the same within 1 m of the nearest lane option;
    `reconstruction_error_m`: median / p95 of `snippet_metrics`' reconstruction error, over
    all splits.
    """
    errs, offs, lane_offs, locs, speeds, curvs = [], [], [], [], [], []
    by_location: dict[str, dict[str, Any]] = {}
    for split in SPLITS:
        batch = dataset.split(split)
        if len(batch):
            speeds.append(np.asarray(batch.scenes.history.speed)[:, -1])
            curvs.append(np.asarray(batch.scenes.history.curvature)[:, -1])
        err, off, lane_off = snippet_metrics(batch, bicycle)
        lane_offs.append(lane_off)
        errs.append(err)
        offs.append(off)
        for m in batch.meta:
            loc = by_location.setdefault(m["location"], {"files": set(), "snippets": 0})
            loc["files"].add(m["file"])
            loc["snippets"] += 1
            locs.append(m["location"])
    for name, split in dataset.split_of.items():
        loc = by_location.setdefault(location_of(name), {"files": set(), "snippets": 0})
        loc["files"].add(name)
        loc.setdefault("splits", {}).setdefault(split, set()).add(name)
    err = np.concatenate(errs)
    off = np.concatenate(offs)
    within = off <= 1.0
    within_lane = np.concatenate(lane_offs) <= 1.0
    loc_arr = np.asarray(locs)
    for name, loc in by_location.items():
        loc["files"] = len(loc["files"])
        loc["splits"] = {s: len(v) for s, v in sorted(loc.get("splits", {}).items())}
        sel = loc_arr == name
        loc["centerline_within_1m"] = float(within[sel].mean()) if sel.any() else None
        loc["lane_option_within_1m"] = float(within_lane[sel].mean()) if sel.any() else None
    num_files = len(dataset.split_of) if dataset.split_of else len({m["file"] for m in
                                                                     dataset.train.meta})
    return {
        "files": num_files,
        "snippets": {s: len(dataset.split(s)) for s in SPLITS},
        "by_location": dict(sorted(by_location.items())),
        "reconstruction_error_m": {
            "median": float(np.median(err)) if err.size else None,
            "p95": float(np.percentile(err, 95)) if err.size else None,
        },
        "centerline_within_1m": float(within.mean()) if within.size else None,
        "lane_option_within_1m": float(within_lane.mean()) if within_lane.size else None,
        "initial_curvature": initial_curvature_stats(
            np.concatenate(speeds) if speeds else np.zeros(0),
            np.concatenate(curvs) if curvs else np.zeros(0), bicycle),
        "filtered": dataset.filtered,
        "skipped": dataset.skipped,
        "data_hash": dataset.data_hash,
    }


CURVATURE_SPEED_BINS = ((0.0, 1.0), (1.0, 3.0), (3.0, 5.0), (5.0, 8.0), (8.0, 15.0),
                        (15.0, None))


def initial_curvature_stats(
    speed: np.ndarray, curvature: np.ndarray, bicycle: BicycleConfig = BicycleConfig()
) -> dict[str, Any]:
    """The planners' start curvature (the last history step) per speed bin: speeds `(N,)`
    (m/s), curvatures `(N,)` (1/m) -> {"speed_bins", "snippets", "abs_p50", "abs_p90"
    (1/m), "at_steer_bound" (share within 2 % of tan(max_steer) / L)}; None for an empty
    bin. How much of the recovered steering of slow cars is tracking noise
    (`SceneConfig.inverse`)."""
    speed, curvature = np.asarray(speed, np.float64), np.abs(np.asarray(curvature, np.float64))
    bound = np.tan(bicycle.max_steer) / bicycle.wheelbase
    out: dict[str, Any] = {"speed_bins": [list(b) for b in CURVATURE_SPEED_BINS],
                           "snippets": [], "abs_p50": [], "abs_p90": [], "at_steer_bound": []}
    for lo, hi in CURVATURE_SPEED_BINS:
        sel = (speed >= lo) & (speed < (np.inf if hi is None else hi))
        k = curvature[sel]
        out["snippets"].append(int(sel.sum()))
        out["abs_p50"].append(float(np.median(k)) if k.size else None)
        out["abs_p90"].append(float(np.percentile(k, 90)) if k.size else None)
        out["at_steer_bound"].append(float(np.mean(k >= 0.98 * bound)) if k.size else None)
    return out
