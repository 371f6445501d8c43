"""Command line: `python -m flowplan_jax.data stats|plot|scene`.

    python -m flowplan_jax.data stats --data DIR --json OUT.json [--standstill-speed 1]
    python -m flowplan_jax.data plot --data DIR --out PNG [--num 6 --seed 0 --split test]
    python -m flowplan_jax.data scene FILE.xml:VEHICLE:T0 --json OUT.json [--data DIR]

`scene` writes one scene as {"observation": {...}, "labels": {...}, "meta": {...}} with the
Scene's field names (nested ones dotted: "history.x"); FILE is a path, or a name in --data.

`stats` includes the planners' start curvature per speed bin ("initial_curvature");
`--standstill-speed V` builds the scenes with the control inverse's steering prior acting up
to V m/s (the default is `dynamics.TRACKED_INVERSE`'s 5 m/s).

`--data` defaults to `paths.default_data_dir()`; `--data synthetic` uses the built-in scenes.
Works on any folder of CommonRoad 2020a files (the dataset cache is keyed by their bytes).
A file that cannot be read is skipped with one warning line and listed under "skipped" in
the stats JSON; `--strict` refuses instead (exit 2). User errors print one `error:` line
and exit 2 (`--debug` shows the traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.data.dataset import SPLITS, DatasetConfig, dataset_stats, load_dataset
from flowplan_jax.data.scene_config import SceneConfig
from flowplan_jax.paths import atomic_write_text, default_data_dir


def _data_arg(value: str | None) -> Path | None:
    if value is None:
        return default_data_dir()
    if value == "synthetic":
        return None
    return Path(value)


def _config(args: argparse.Namespace) -> DatasetConfig:
    scene = SceneConfig()
    if args.standstill_speed is not None:
        if not args.standstill_speed > 0:
            raise ValueError(f"--standstill-speed must be > 0 m/s, got {args.standstill_speed}")
        inverse = dataclasses.replace(scene.inverse, standstill_speed=args.standstill_speed)
        scene = dataclasses.replace(scene, inverse=inverse)
    return DatasetConfig(max_files=args.max_files, seed=args.split_seed, scene=scene)


def _load(args: argparse.Namespace):
    start = time.perf_counter()
    ds = load_dataset(_data_arg(args.data), _config(args), cache=not args.no_cache,
                      strict=args.strict)
    where = "cache" if ds.from_cache else f"built in {ds.build_seconds} s"
    print(f"loaded {sum(len(ds.split(s)) for s in SPLITS)} snippets ({where}) "
          f"in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return ds


def _stats(args: argparse.Namespace) -> int:
    ds = _load(args)
    stats = dataset_stats(ds)
    text = json.dumps(stats, indent=2)
    print(text)
    if args.json:
        atomic_write_text(args.json, text + "\n")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from flowplan_jax.data.plot import plot_scenes

    ds = _load(args)
    batch = ds.split(args.split)
    if len(batch) == 0:
        print(f"error: split {args.split} is empty", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    indices = sorted(rng.choice(len(batch), size=min(args.num, len(batch)), replace=False))
    out = plot_scenes(batch, [int(i) for i in indices], args.out, data_dir=_data_arg(args.data))
    print(f"wrote {out}")
    return 0


def _scene(args: argparse.Namespace) -> int:
    from flowplan_jax.data.commonroad import read_recording
    from flowplan_jax.data.scenes import build_scene, parse_scene_id, scene_to_json

    name, vehicle, t0 = parse_scene_id(args.spec)
    path = Path(name)
    if not path.is_file():
        path = (_data_arg(args.data) or Path(".")) / name
    if not path.is_file():
        raise ValueError(f"scene: no CommonRoad file {name!r} (nor {path})")
    scene, meta = build_scene(read_recording(path), vehicle, t0)
    scene.validate()
    text = json.dumps(scene_to_json(scene, meta))
    if args.json:
        atomic_write_text(args.json, text + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    else:
        print(text)
    return 0


@main_guard
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flowplan_jax.data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_flag(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("stats", "plot"):
        p = add_debug_flag(sub.add_parser(name))
        p.add_argument("--data", default=None, help="CommonRoad folder, or 'synthetic'")
        p.add_argument("--max-files", type=int, default=None, help="load a slice of the folder")
        p.add_argument("--split-seed", type=int, default=0)
        p.add_argument("--no-cache", action="store_true")
        p.add_argument("--strict", action="store_true",
                       help="refuse a folder with an unreadable file instead of skipping it")
        p.add_argument("--standstill-speed", type=float, default=None,
                       help="speed (m/s) up to which the control inverse's steering prior "
                            "acts (default: dynamics.TRACKED_INVERSE's 5; 1 = the generic "
                            "InverseConfig's)")
        if name == "stats":
            p.add_argument("--json", default=None, help="also write the figures here")
        else:
            p.add_argument("--out", required=True, help="PNG path")
            p.add_argument("--num", type=int, default=6)
            p.add_argument("--seed", type=int, default=0)
            p.add_argument("--split", default="test", choices=SPLITS)
    p = add_debug_flag(sub.add_parser("scene", help="one scene as JSON"))
    p.add_argument("spec", help="FILE.xml:VEHICLE:T0")
    p.add_argument("--json", default=None, help="write here (default: stdout)")
    p.add_argument("--data", default=None, help="folder to find FILE in")
    args = parser.parse_args(argv)
    commands = {"stats": _stats, "plot": _plot, "scene": _scene}
    return commands[args.command](args)


if __name__ == "__main__":
    raise SystemExit(main())
