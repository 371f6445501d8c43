"""Coverage of a trained sigma-VAE's prior on a split, issue 12's target, without the flows:
`python -m experiments.vae_coverage --vae RUN/model --data DIR --split val [--json OUT]`.

Per speed bin of the ego's current speed, the p90 of |y_T| (lateral offset at 2 s) of the
decoded prior samples against the expert futures' (`flowplan_jax.coverage.coverage_report`,
the `results.json["coverage"]` section of `experiments.run`), the target (within 25 % in
every bin from 3 m/s) and the reconstruction error at 2 s. With `python -m
flowplan_jax.train.vae ... --out RUN` this is the validation loop behind a sigma-VAE loss
setting: the split is the profile's (`--profile`, default fast), so `--split val` never sees
a test scene.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from experiments.evaluate import load_split
from experiments.evaluation import select_scenes, split_meta
from experiments.profiles import PROFILES
from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.coverage import coverage_report
from flowplan_jax.models.vae import load_vae
from flowplan_jax.paths import atomic_write_json


def vae_coverage(vae_dir: str | Path, data: Path | None, *, split: str = "val",
                 profile: str = "fast", scenes: int = 4096, samples: int = 64,
                 seed: int = 12) -> dict:
    """`coverage_report` of the VAE in `vae_dir` on up to `scenes` scenes of `split` (a
    seeded sample spread over locations and files; all of them when fewer)."""
    prof = PROFILES[profile]
    model = load_vae(vae_dir)
    dataset, batch = load_split(data, prof, split)
    batch, meta, _ = select_scenes(batch, split_meta(dataset, split), scenes, prof.seed)
    lane_change = (None if meta is None
                   else np.array([bool(m.get("lane_change", False)) for m in meta]))
    report = coverage_report(model, batch, lane_change=lane_change, num_samples=samples,
                             key=jax.random.key(seed))
    report["split"], report["profile"], report["vae_dir"] = split, profile, str(vae_dir)
    return report


def _fmt(values) -> str:
    return "[" + ", ".join("-" if v is None else f"{v:.2f}" for v in values) + "]"


@main_guard
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.vae_coverage",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", required=True, help="a sigma-VAE model folder (RUN/model)")
    p.add_argument("--data", default=None, help="CommonRoad folder (default: synthetic)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--profile", default="fast", choices=sorted(PROFILES))
    p.add_argument("--scenes", type=int, default=4096)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--json", default=None, help="write the whole report here")
    add_debug_flag(p)
    args = p.parse_args(argv)
    rep = vae_coverage(args.vae, Path(args.data) if args.data else None, split=args.split,
                       profile=args.profile, scenes=args.scenes, samples=args.samples,
                       seed=args.seed)
    print(f"speed bins (m/s): {rep['speed_bins']}  scenes per bin: {rep['expert']['count']}")
    print(f"expert p90 |y_T| (m): {_fmt(rep['expert']['abs_y_T_p90'])}")
    print(f"prior  p90 |y_T| (m): {_fmt(rep['vae']['abs_y_T_p90'])}")
    ci = rep["vae"].get("ratio_abs_y_T_p90_ci95", [])
    print(f"ratio: {_fmt(rep['vae']['ratio_abs_y_T_p90'])}  95 % interval over scenes: "
          f"{ci}  target met: {rep['vae']['met']}")
    print(f"2 s position error median (m): {rep['vae_model']['pos_err_2s_median']:.3f}")
    if args.json:
        atomic_write_json(args.json, rep)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
