"""XLA:CPU compile time of one `plan()` executable per sampler, under sets of XLA flags.

    python -m benchmarks.compile_time [--flags "A;B;..."] [--repeats 3] [--json OUT]

Each flag set (`XLA_FLAGS` strings separated by ';', default: the test suite's two settings
and the library default) runs in fresh processes, `--repeats` of them, interleaved across
the sets so that they share the machine's state; a process lowers and compiles `plan` for
each of `--samplers` on a synthetic scene with random weights and times one call of the
compiled executable. Reported: per flag set and sampler, the median seconds of lowering,
of compiling and the median milliseconds of a call, and the ratio of the compile time to
the first set's. It is why `tests/conftest.py` sets `--xla_cpu_use_fusion_emitters=false`
(the suite is mostly compilation): compare the rows here, not across machines.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

DEFAULT_FLAGS = (
    "",
    "--xla_backend_optimization_level=0",
    "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false",
)

_CHILD = r"""
import json, sys, time
import jax
from flowplan_jax.checkpoints import init_planner_params
from flowplan_jax.data.synthetic import synthetic_scenes
from flowplan_jax.planner import PlannerConfig, plan

samplers, n = sys.argv[1].split(","), int(sys.argv[2])
scene = jax.tree.map(lambda a: a[0], synthetic_scenes(1, seed=0).scenes)
params = init_planner_params(key=jax.random.key(0), latent_dim=5)
out = {}
for sampler in samplers:
    cfg = PlannerConfig(sampler=sampler, num_samples=n)
    fn = jax.jit(lambda p, o, k, cfg=cfg: plan(p, o, k, cfg))
    t0 = time.perf_counter()
    lowered = fn.lower(params, scene.observation, jax.random.key(1))
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(params, scene.observation, jax.random.key(1)))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(params, scene.observation, jax.random.key(2)))
    t4 = time.perf_counter()
    out[sampler] = {"lower_s": t1 - t0, "compile_s": t2 - t1, "call_ms": 1e3 * (t4 - t3),
                    "first_call_ms": 1e3 * (t3 - t2)}
print("RESULT " + json.dumps(out))
"""


def run_child(flags: str, samplers: list[str], n: int) -> dict[str, Any]:
    """One fresh process under `XLA_FLAGS=flags`: {sampler: {lower_s, compile_s, call_ms}}."""
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _CHILD, ",".join(samplers), str(n)],
                          env=env, capture_output=True, text=True, check=False)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"compile_time: the child under XLA_FLAGS={flags!r} failed "
                       f"(exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")


def summarise(runs: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Median over a flag set's processes; `compile_over_first` relative to the first set."""
    rows = []
    first: dict[str, float] = {}
    for i, (flags, results) in enumerate(runs.items()):
        for sampler in results[0]:
            med = {k: statistics.median(r[sampler][k] for r in results)
                   for k in ("lower_s", "compile_s", "call_ms")}
            if i == 0:
                first[sampler] = med["compile_s"]
            rows.append({"xla_flags": flags, "sampler": sampler, "repeats": len(results),
                         **{k: round(v, 3) for k, v in med.items()},
                         "compile_over_first": round(med["compile_s"] / first[sampler], 3)})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.compile_time",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--flags", default=";".join(DEFAULT_FLAGS),
                   help="XLA_FLAGS strings separated by ';' (the first is the reference)")
    p.add_argument("--samplers", default="frenet_random,flowplan,vae")
    p.add_argument("--num-samples", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.repeats < 1 or args.num_samples < 1:
        p.error("--repeats and --num-samples must be >= 1")
    flag_sets = [f.strip() for f in args.flags.split(";")]
    samplers = [s.strip() for s in args.samplers.split(",") if s.strip()]
    runs: dict[str, list[dict[str, Any]]] = {f: [] for f in flag_sets}
    failed: dict[str, str] = {}
    for _ in range(args.repeats):
        for flags in flag_sets:
            if flags in failed:
                continue
            try:
                runs[flags].append(run_child(flags, samplers, args.num_samples))
            except RuntimeError as err:  # e.g. a flag this jaxlib does not know: say so, go on
                failed[flags] = str(err).splitlines()[-1][-300:]
                print(f"skipped {flags!r}: {failed[flags]}", file=sys.stderr)
    runs = {f: r for f, r in runs.items() if f not in failed}
    if not runs:
        print("error: every flag set failed", file=sys.stderr)
        return 1
    rows = summarise(runs)
    for r in rows:
        print(f"{r['xla_flags'] or '(none)':<80} {r['sampler']:<14} lower {r['lower_s']:6.2f} s"
              f"  compile {r['compile_s']:6.2f} s ({r['compile_over_first']:.2f}x)"
              f"  call {r['call_ms']:8.2f} ms")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "num_samples": args.num_samples,
                                         "failed": failed}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
