"""Closed-loop log-replay evaluation on the NGSIM test split (`flowplan_jax.sim`).

    python -m experiments.closed_loop --out DIR [--checkpoint RUN] [--data DIR]
        [--max-episodes N] [--num-samples N] [--split test] [--cost driving|paper]
        [--control track|plan] [--modes non-reactive,reactive] [--gif] [--gif-episodes K]

Episodes: every test-split vehicle with 2 s of history and >= 2 s of log after t0 (t0 = its
first step + H; episodes up to 6 s), taken round-robin over the files up to
`--max-episodes`. Files sharing a map id replay the same traffic (each lacks only its own
planning-problem vehicle), so a vehicle already taken from another file of the same map
id (same id, t0 and start position) is skipped. Planners at the same sample budget:
FlowPlan and sigma-VAE (when `--checkpoint` holds them), the Frenet grid, fallback-only,
and the logged ego (its logged controls replayed: the noise floor); every planner keeps
the safety fallbacks in its candidate set (max braking, keep-lane and lane-keeping at
-3, -1 and +1.5 m/s^2: `FALLBACK`). Each row runs in both replay modes: the other
vehicles replaying their logs (non-reactive) and reactive IDM agents on their logged paths
(`SimConfig.reactive`, `sim.reactive`). The planner cost is `costs.DRIVING_COST`
(`--cost paper`: the paper's `CostConfig()`); the plan's first control is executed with the
bounded lane-tracking correction (`--control track`, `sim.control`; `--control plan`: as
planned). Writes `closed_loop.json` (config, the aggregate per planner and mode, and
per-episode metrics), `report.md` (the tables) and `closed_loop.png` (a strip of episodes:
driven paths vs the logged path, with the actors); `--gif` also writes `episode_<i>.gif`
for `--gif-episodes` episodes (the first planner row, reactive, with its candidates;
`sim.animation`).

With `--highway-seeds K` (needs the `[sim]` extra) the same planners also drive highway-v0
and merge-v0 (`--highway-envs`) for seeds F..F+K-1 (`--highway-first-seed F`, default 0;
`--highway-steps` policy steps each, reactive IDM/MOBIL traffic), next to the IDM baseline
row (highway-env's own IDMVehicle drives the ego on the same seeds, target speed the
driving cost's desired speed; `sim.highway_env`): `highway_env.json` and a second table in
`report.md`. `--planners` also picks the highway rows (`IDM` names the baseline).
`--no-replay` skips the NGSIM part.

`--flowplan-checkpoint DIR` (a flow training run folder `DIR/model` or a model folder, e.g.
one trained with `python -m flowplan_jax.train.flow --cost driving`) replaces the FlowPlan
flow of `--checkpoint` (whose sigma-VAE is kept): the flow must have been trained on that
VAE, so a provenance record (`provenance.json`) naming another upstream VAE is refused; a
flow without a record is used with a warning (`load_params`).

A scene file that cannot be read is skipped with one warning line and listed under
"skipped" in `closed_loop.json`; `--strict` refuses instead. User errors print one
`error:` line and exit 2 (`--debug` shows the traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from flowplan_jax import costs
from flowplan_jax.cli import add_debug_flag, main_guard
from flowplan_jax.data.commonroad import read_recording, skip_file
from flowplan_jax.data.dataset import SPLITS, DatasetConfig, split_folder
from flowplan_jax.data.scenes import prepare_recording
from flowplan_jax.fallbacks import FallbackConfig
from flowplan_jax.paths import default_data_dir
from flowplan_jax.planner import PlannerConfig
from flowplan_jax.sim import metrics as sim_metrics
from flowplan_jax.sim import replay
from flowplan_jax.sim.control import CONTROL_MODES, ControlConfig
from flowplan_jax.tail import TailConfig

MODES = ("non-reactive", "reactive")
IDM_ROW = "IDM"  # highway-env's IDMVehicle drives the ego (highway table only)
# Every closed-loop planner row: max braking and keep-lane plus lane-keeping at -3, -1 and
# +1.5 m/s^2 (a planner whose samples lose to the fallbacks can still slow down gently and
# speed up again; chosen on highway-env seeds 100-104, never on the reported ones).
FALLBACK = FallbackConfig(lane_accels=(-3.0, -1.0, 1.5))
# Every closed-loop planner row ranks its candidates with a 2 s IDM tail (flowplan_jax.tail;
# chosen with DRIVING_COST's cut-in weight on highway-env val seeds 100-109, see
# costs.CostConfig: mean speed 23.51 -> 23.73 m/s and min settled time gap 1.15 -> 1.28 s on
# highway-v0, merge-v0 min gap 0.51 -> 0.73 s).
TAIL_STEPS = 20
MODE_COLUMNS = (
    ("collision_rate", "collision", "{:.3f}"),
    ("off_route_rate", "off-route", "{:.3f}"),
    ("lane_changes_mean", "lane changes / ep.", "{:.3f}"),
    ("mean_speed_mean", "speed (m/s)", "{:.1f}"),
)

TABLE_COLUMNS = (
    ("collision_rate", "collision", "{:.3f}"),
    ("expert_collision_rate", "log collision", "{:.3f}"),
    ("off_route_rate", "off-route", "{:.3f}"),
    ("progress_ratio_mean", "progress / expert", "{:.3f}"),
    ("progress_mean", "progress (m)", "{:.1f}"),
    ("jerk_mean", "jerk (m/s^3)", "{:.2f}"),
    ("lateral_acceleration_mean", "lat. acc. (m/s^2)", "{:.2f}"),
    ("fallback_fraction_mean", "fallback replans", "{:.3f}"),
    ("mean_speed_mean", "speed (m/s)", "{:.1f}"),
)


def select_episodes(
    data_dir: Path,
    split: str,
    max_episodes: int | None,
    config: replay.SimConfig,
    *,
    skipped: list[dict[str, str]] | None = None,
    strict: bool = False,
) -> tuple[replay.Episode, list[dict]]:
    """Episodes of one split, round-robin over its files (sorted), at most `max_episodes`.

    A file that cannot be read is appended to `skipped` (`{"file", "error"}`, one warning
    line) and left out; `strict` raises instead."""
    paths = sorted(data_dir.glob("*.xml"))
    if not paths:
        raise ValueError(f"data folder {data_dir} holds no *.xml CommonRoad files")
    split_of = split_folder(paths, DatasetConfig())
    files = [p for p in paths if split_of[p.name] == split]
    if not files:
        raise ValueError(f"split {split!r} has no files in {data_dir}")
    preps, cands = [], []
    seen: set[tuple] = set()
    skipped = [] if skipped is None else skipped
    for p in files:
        try:
            prep = prepare_recording(read_recording(p), config.scene)
        except (ValueError, OSError) as err:  # CommonRoadError, SceneError, unreadable
            if strict:
                raise
            skipped.append(skip_file(p, err))
            continue
        preps.append(prep)
        # Files of one map id replay the same traffic (each lacks only its planning-problem
        # vehicle): keep one episode per (map id, vehicle, t0, start position).
        keep = []
        for vid, t0 in replay.episode_candidates(prep, config):
            tr = prep.recording.vehicles[vid]
            key = (prep.recording.map_id, vid, t0, round(float(tr.x[0]), 2),
                   round(float(tr.y[0]), 2))
            if key not in seen:
                seen.add(key)
                keep.append((vid, t0))
        cands.append(keep)
    picked: list[list[tuple[int, int]]] = [[] for _ in preps]
    total, depth = 0, 0
    limit = max_episodes if max_episodes else sum(len(c) for c in cands)
    while total < limit and any(depth < len(c) for c in cands):
        for i, c in enumerate(cands):
            if depth < len(c) and total < limit:
                picked[i].append(c[depth])
                total += 1
        depth += 1
    batches, metas = [], []
    for prep, pairs in zip(preps, picked, strict=True):
        if not pairs:
            continue
        eps, m = replay.build_episodes(prep, pairs, config)
        if eps is not None:
            batches.append(eps)
            metas.extend(m)
    if not batches:
        raise ValueError(f"no episode could be built from split {split!r} of {data_dir}")
    return replay.stack_episodes(batches), metas


def run_planner(
    plan_fn: replay.PlanFn,
    episodes: replay.Episode,
    config: replay.SimConfig,
    batch: int,
    seed: int,
) -> tuple[replay.Rollout, dict[str, np.ndarray], float]:
    """Simulate every episode in fixed-size batches (last one padded: one compile)."""
    sim = replay.make_simulator(plan_fn, config)
    num = int(episodes.step_valid.shape[0])
    size = min(batch, num)
    outs = []
    start_t = time.perf_counter()
    for start in range(0, num, size):
        idx = np.arange(start, start + size).clip(max=num - 1)
        part = jax.tree_util.tree_map(lambda a, idx=idx: a[idx], episodes)
        roll = sim(part, jax.random.fold_in(jax.random.PRNGKey(seed), start))
        take = min(size, num - start)
        outs.append(jax.tree_util.tree_map(lambda a, t=take: np.asarray(a)[:t], roll))
    rollouts = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)
    seconds = time.perf_counter() - start_t
    return rollouts, sim_metrics.batch_metrics(rollouts, episodes), seconds


def cost_config(name: str) -> costs.CostConfig:
    """The planner cost: "driving" = `costs.DRIVING_COST` (the paper's cost where that is
    not available yet, with a warning), "paper" = `CostConfig()`."""
    if name == "paper":
        return costs.CostConfig()
    driving = getattr(costs, "DRIVING_COST", None)
    if driving is None:
        print("warning: flowplan_jax.costs.DRIVING_COST is not available; using the paper's "
              "cost", file=sys.stderr)
        return costs.CostConfig()
    return driving


def planner_config(args: argparse.Namespace, **kw) -> PlannerConfig:
    """A closed-loop planner row's config: `--cost`, the closed-loop fallbacks and the
    `--tail-steps` tail (`flowplan_jax.tail`) on top of `kw`."""
    cost = cost_config(args.cost)
    cut_in = getattr(args, "cut_in_weight", None)
    if cut_in is not None:  # the validation sweep of costs.CostConfig's cut-in weight
        cost = dataclasses.replace(cost, headway_adjacent_weight=cut_in)
    tail = TailConfig(steps=tail_steps(args))
    return PlannerConfig(cost=cost, fallback=FALLBACK, tail=tail, **kw)


def tail_steps(args: argparse.Namespace) -> int:
    """`--tail-steps` (TAIL_STEPS where the namespace has none)."""
    return getattr(args, "tail_steps", TAIL_STEPS)


def load_params(checkpoint: Path | None, example, flowplan_checkpoint: Path | None = None):
    """The planner weights of `checkpoint` (`checkpoints.load_planner_params`, every model
    present), the FlowPlan flow replaced by the one in `flowplan_checkpoint` when given.

    The replacement flow decodes through `checkpoint`'s sigma-VAE, so its provenance record
    must name that VAE's model hash upstream (ValueError otherwise); a flow folder without
    a record (or a VAE without one to compare) loads with a warning on stderr."""
    from flowplan_jax import checkpoints
    from flowplan_jax import provenance as prov

    if checkpoint is None:
        if flowplan_checkpoint is not None:
            raise ValueError("--flowplan-checkpoint needs --checkpoint (the run whose sigma-VAE "
                             "the flow decodes through)")
        return None
    params = checkpoints.load_planner_params(checkpoint, example)
    if flowplan_checkpoint is None:
        return params
    if params.vae is None:
        raise ValueError(f"--flowplan-checkpoint: {checkpoint} holds no sigma-VAE "
                         f"({checkpoints.model_dir(checkpoint, 'vae')})")
    folder = checkpoints.flow_model_folder(flowplan_checkpoint)
    record = prov.read(folder)
    vae_hash = prov.model_hash(checkpoints.model_dir(checkpoint, "vae"))
    upstream = None if record is None else record.get("upstream_hash")
    if upstream is None:
        print(f"warning: --flowplan-checkpoint {folder} records no upstream VAE; assuming it "
              f"was trained on {checkpoints.model_dir(checkpoint, 'vae')} (model hash "
              f"{vae_hash})", file=sys.stderr)
    elif upstream != vae_hash:
        raise ValueError(f"--flowplan-checkpoint: {folder} was trained on the VAE with model "
                         f"hash {upstream}, but {checkpoint}'s VAE has {vae_hash}")
    flow = checkpoints.load_flow_checkpoint(folder, example)
    return dataclasses.replace(params, flowplan=flow)


def _planners(args: argparse.Namespace, episodes: replay.Episode, config: replay.SimConfig,
              candidates: bool = False):
    """(name, plan_fn, planner config description) for every available planner (with the
    candidates in the Decision and without the logged-ego row when `candidates`)."""
    n = args.num_samples
    out = []
    params = None
    if args.checkpoint:
        ep0 = jax.tree_util.tree_map(lambda a: a[0], episodes)
        scene0 = jax.tree_util.tree_map(
            np.asarray, replay.scene_at(ep0, *replay.initial_buffers(ep0, config), 0, config)
        )
        params = load_params(args.checkpoint, scene0, getattr(args, "flowplan_checkpoint", None))
        for name, sampler in (("FlowPlan", "flowplan"), ("sigma-VAE", "vae")):
            needed = ("flowplan", "vae") if sampler == "flowplan" else ("vae",)
            if all(getattr(params, f) is not None for f in needed):
                cfg = planner_config(args, sampler=sampler, num_samples=n,
                                     return_candidates=candidates)
                out.append((name, replay.planner_fn(params, cfg), f"{sampler}, N={n}"))
    cfg = planner_config(args, sampler="frenet_grid", return_candidates=candidates)
    out.append(("Frenet (grid)", replay.planner_fn(None, cfg),
                f"frenet_grid, N={cfg.frenet.grid_size}"))
    cfg = planner_config(args, sampler="fallback", num_samples=1,
                         return_candidates=candidates)
    out.append(("fallback only", replay.planner_fn(None, cfg), "fallback"))
    if not candidates:
        out.append(("logged ego", replay.replay_fn, "log replay, the noise floor"))
    return out, params


def _figure(path: Path, episodes: replay.Episode, metas: list[dict], rollouts: dict,
            num: int = 4) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = pick_episodes(episodes, metas, num)
    fig, axes = plt.subplots(len(picks), 1, figsize=(12, 2.8 * len(picks)), squeeze=False)
    colors = ["tab:red", "tab:blue", "tab:orange", "tab:purple"]
    for ax, i in zip(axes[:, 0], picks, strict=True):
        n = metas[i]["num_steps"]
        route = episodes.route[i][episodes.route_mask[i]]
        ax.plot(route[:, 0], route[:, 1], color="0.7", lw=6, alpha=0.4, label="route")
        cols = slice(replay.YAW_STEPS - 1, replay.YAW_STEPS + n)
        xyh = episodes.actor_xyh[i][:, cols]
        pres = episodes.actor_present[i][:, cols]
        for j in range(xyh.shape[0]):
            if pres[j].any():
                tr = xyh[j][pres[j]]
                ax.plot(tr[:, 0], tr[:, 1], color="0.5", lw=0.8)
                ax.plot(tr[-1, 0], tr[-1, 1], "s", color="0.5", ms=3)
        exp = episodes.expert_states[i][: n + 1]
        ax.plot(exp[:, 0], exp[:, 1], "k--", lw=2, label="logged ego")
        for c, (name, roll) in zip(colors, rollouts.items(), strict=False):
            st = roll.states[i][: n + 1]
            ax.plot(st[:, 0], st[:, 1], color=c, lw=1.5, label=name)
            ax.plot(st[-1, 0], st[-1, 1], "o", color=c, ms=4)
        xs = np.concatenate([exp[:, 0]] + [r.states[i][: n + 1, 0] for r in rollouts.values()])
        ys = np.concatenate([exp[:, 1]] + [r.states[i][: n + 1, 1] for r in rollouts.values()])
        cx, cy = 0.5 * (xs.min() + xs.max()), 0.5 * (ys.min() + ys.max())
        half = 0.5 * max(xs.max() - xs.min() + 20.0, 4.0 * (ys.max() - ys.min() + 16.0))
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half / 4.0, cy + half / 4.0)
        ax.set_aspect("equal", adjustable="box")
        m = metas[i]
        ax.set_title(f"{m['file']} vehicle {m['vehicle_id']} t0={m['t0']} ({n * 0.1:.1f} s)",
                     fontsize=9)
        ax.set_xlabel("x (m, ego frame at t0)")
    axes[0, 0].legend(fontsize=7, loc="upper left", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_highway(args: argparse.Namespace, params, n: int) -> dict:
    """highway-env evaluation of Frenet (and FlowPlan / sigma-VAE with params)."""
    from flowplan_jax.sim import highway_env as hw

    planners = [
        ("Frenet (grid)", None, planner_config(args, sampler="frenet_grid")),
        ("fallback only", None, planner_config(args, sampler="fallback", num_samples=1)),
    ]
    if params is not None:
        for name, sampler in (("FlowPlan", "flowplan"), ("sigma-VAE", "vae")):
            needed = ("flowplan", "vae") if sampler == "flowplan" else ("vae",)
            if all(getattr(params, f) is not None for f in needed):
                planners.insert(0, (name, params, planner_config(
                    args, sampler=sampler, num_samples=n)))
    # The baseline: highway-env's own IDMVehicle (IDM + MOBIL) drives the ego, target speed
    # the driving cost's desired speed on these roads (no map limit: default_speed_limit).
    idm_speed = min(costs.DRIVING_COST.default_speed_limit, costs.DRIVING_COST.desired_speed)
    planners.append((IDM_ROW, None, None))
    wanted = {p.strip() for p in getattr(args, "planners", "").split(",") if p.strip()}
    planners = [p for p in planners if not wanted or p[0] in wanted]
    first = getattr(args, "highway_first_seed", 0)
    seeds = list(range(first, first + args.highway_seeds))
    out: dict = {"seeds": seeds, "steps": args.highway_steps, "cost": args.cost,
                 "checkpoint": str(getattr(args, "checkpoint", None)),
                 "flowplan_checkpoint": str(getattr(args, "flowplan_checkpoint", None)),
                 "control": args.control,
                 "tail_steps": tail_steps(args),
                 "cut_in_weight": getattr(args, "cut_in_weight", None),
                 "idm_target_speed": idm_speed, "results": {}}
    steps = {name: hw.jitted_plan_step(p, pcfg) if pcfg is not None else None
             for name, p, pcfg in planners}  # one compile per planner
    env_ids = [e.strip() for e in getattr(args, "highway_envs", ",".join(hw.ENV_IDS)).split(",")
               if e.strip()]
    for env_id in env_ids:
        cfg = hw.HighwayConfig(env_id=env_id, duration=args.highway_steps * 0.1,
                               control=ControlConfig(mode=args.control))
        for name, _, pcfg in planners:
            t = time.perf_counter()
            res = hw.evaluate(steps[name], cfg, seeds, key=jax.random.PRNGKey(args.seed),
                              max_steps=args.highway_steps, idm_target_speed=idm_speed)
            res["seconds"] = round(time.perf_counter() - t, 1)
            if pcfg is None:
                res["planner"] = f"highway-env IDMVehicle, v0={idm_speed:g} m/s"
            else:
                res["planner"] = pcfg.sampler + (f", N={n}" if pcfg.sampler != "fallback"
                                                 else "")
            out["results"].setdefault(env_id, {})[name] = res
            a = res["aggregate"]
            print(f"{env_id} {name}: collision={a['collision_rate']:.2f} "
                  f"speed={a['mean_speed']:.1f} progress={a['progress_mean']:.0f} "
                  f"min_gap={a['min_time_gap_min']:.2f} lane_changes={a['lane_changes_mean']:.2f} "
                  f"off_road={a['off_road_rate']:.2f}", flush=True)
    return out


@main_guard
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None, help="trained run folder")
    ap.add_argument("--flowplan-checkpoint", type=Path, default=None,
                    help="flow run or model folder replacing --checkpoint's FlowPlan flow "
                         "(trained on --checkpoint's sigma-VAE)")
    ap.add_argument("--data", type=Path, default=None, help="folder of CommonRoad XML files")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--split", default="test", choices=SPLITS)
    ap.add_argument("--max-episodes", type=int, default=128, help="0: every episode")
    ap.add_argument("--num-samples", type=int, default=128)
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--highway-seeds", type=int, default=0, help="highway-env seeds (0: skip)")
    ap.add_argument("--highway-steps", type=int, default=200, help="0.1 s policy steps")
    ap.add_argument("--highway-first-seed", type=int, default=0,
                    help="first highway-env seed (seeds first .. first + K - 1)")
    ap.add_argument("--highway-envs", default="highway-v0,merge-v0",
                    help="comma-separated highway-env ids")
    ap.add_argument("--no-replay", action="store_true", help="skip the NGSIM log replay")
    ap.add_argument("--strict", action="store_true",
                    help="refuse a data folder with an unreadable file (default: skip it)")
    ap.add_argument("--cost", default="driving", choices=("driving", "paper"),
                    help="planner cost: costs.DRIVING_COST or the paper's CostConfig()")
    ap.add_argument("--tail-steps", type=int, default=TAIL_STEPS,
                    help="rank candidates with a lane-following IDM tail of this many 0.1 s "
                         f"steps after the plan (flowplan_jax.tail; default {TAIL_STEPS}, "
                         "0: off)")
    ap.add_argument("--cut-in-weight", type=float, default=None,
                    help="override the driving cost's headway_adjacent_weight (the cut-in "
                         "hypothesis; default: DRIVING_COST's, chosen on val seeds 100-109)")
    ap.add_argument("--control", default="track", choices=CONTROL_MODES,
                    help="plan -> executed control (sim.control)")
    ap.add_argument("--modes", default="non-reactive,reactive",
                    help="comma-separated replay modes: non-reactive, reactive")
    ap.add_argument("--planners", default="",
                    help="comma-separated planner rows to run (default: all)")
    ap.add_argument("--gif", action="store_true", help="write one GIF per chosen episode")
    ap.add_argument("--gif-episodes", type=int, default=2)
    add_debug_flag(ap)
    args = ap.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not args.modes or any(m not in MODES for m in args.modes):
        ap.error(f"--modes: expected a comma-separated subset of {MODES}")
    data_dir = args.data or default_data_dir()
    if not args.no_replay and not data_dir.is_dir():
        raise ValueError(f"--data: no folder {data_dir}")
    if args.checkpoint is not None and not args.checkpoint.is_dir():
        raise ValueError(f"--checkpoint: no folder {args.checkpoint}")
    if args.flowplan_checkpoint is not None:
        if args.checkpoint is None:
            raise ValueError("--flowplan-checkpoint needs --checkpoint (the run whose "
                             "sigma-VAE the flow decodes through)")
        if not args.flowplan_checkpoint.is_dir():
            raise ValueError(f"--flowplan-checkpoint: no folder {args.flowplan_checkpoint}")
    config = replay.SimConfig(max_steps=args.max_steps,
                              control=ControlConfig(mode=args.control))
    args.out.mkdir(parents=True, exist_ok=True)

    lines = ["# Closed-loop evaluation", ""]
    params = None
    if not args.no_replay:
        params = _replay(args, data_dir, config, lines)
    elif args.checkpoint:
        from flowplan_jax.data.synthetic import synthetic_scenes

        batch = synthetic_scenes(1, seed=0).scenes
        example = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], batch)
        params = load_params(args.checkpoint, example, args.flowplan_checkpoint)
    if args.highway_seeds:
        hw_out = run_highway(args, params, args.num_samples)
        (args.out / "highway_env.json").write_text(json.dumps(hw_out, indent=1))
        lines += [
            "## highway-env (reactive IDM/MOBIL traffic)",
            "",
            f"Seeds {hw_out['seeds']}, up to {args.highway_steps} steps of 0.1 s "
            f"(simulation 20 Hz, policy 10 Hz, ContinuousAction); cost {args.cost}, control "
            f"{args.control}, tail {hw_out['tail_steps']} steps. Min time gap: bumper gap to "
            "the leader in the ego's lane / ego "
            "speed while the ego is settled in its lane, from 2 s on (the spawn spacing is "
            "not the policy's), the minimum over all episodes (median of the per-episode "
            "minima); 'from 0 s' counts every step. IDM: highway-env's IDMVehicle drives the "
            "ego.",
            "",
            "| env | planner | collision rate | mean speed (m/s) | progress (m) | "
            "min time gap (s) | from 0 s | lane changes / ep. | off-road | fallback replans | "
            "time (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for env_id, per in hw_out["results"].items():
            for name, r in per.items():
                a = r["aggregate"]
                lines.append(
                    f"| {env_id} | {name} ({r['planner']}) | {a['collision_rate']:.2f} | "
                    f"{a['mean_speed']:.1f} | {a['progress_mean']:.0f} | "
                    f"{a['min_time_gap_min']:.2f} ({a['min_time_gap_median']:.2f}) | "
                    f"{a['min_time_gap_all_min']:.2f} | "
                    f"{a['lane_changes_mean']:.2f} | {a['off_road_rate']:.2f} | "
                    f"{a['fallback_fraction_mean']:.2f} | {r['seconds']} |"
                )
        lines.append("")
    (args.out / "report.md").write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


def _replay(args: argparse.Namespace, data_dir: Path, config: replay.SimConfig,
            lines: list[str]):
    """The NGSIM log-replay part; appends its table to `lines`, returns the params."""
    t0 = time.perf_counter()
    skipped: list[dict[str, str]] = []
    episodes, metas = select_episodes(data_dir, args.split, args.max_episodes, config,
                                      skipped=skipped, strict=args.strict)
    prep_s = time.perf_counter() - t0
    print(f"{len(metas)} episodes from {len({m['file'] for m in metas})} files "
          f"({prep_s:.0f} s)", flush=True)
    results: dict = {}
    rollouts: dict = {}
    planners, params = _planners(args, episodes, config)
    wanted = {p.strip() for p in getattr(args, "planners", "").split(",") if p.strip()}
    planners = [p for p in planners if not wanted or p[0] in wanted]
    for name, fn, desc in planners:
        results[name] = {"planner": desc, "modes": {}}
        for mode in args.modes:
            cfg = dataclasses.replace(config, reactive=mode == "reactive")
            roll, m, secs = run_planner(fn, episodes, cfg, args.batch, args.seed)
            agg = sim_metrics.aggregate(m)
            agg["seconds"] = round(secs, 1)
            results[name]["modes"][mode] = {
                "aggregate": agg, "episodes": {k: v.tolist() for k, v in m.items()}}
            if mode == args.modes[0]:
                rollouts[name] = roll
            print(f"{name} [{mode}]: " + ", ".join(
                f"{k}={agg[k]:.3f}" for k, _, _ in TABLE_COLUMNS + MODE_COLUMNS[2:3])
                + f" ({secs:.0f} s)", flush=True)

    mcfg = sim_metrics.MetricsConfig()
    record = {
        "command": " ".join(["python -m experiments.closed_loop", *args.argv]),
        "data": str(data_dir),
        "split": args.split,
        "num_episodes": len(metas),
        "files": sorted({m["file"] for m in metas}),
        "skipped": skipped,
        "sim_config": {"max_steps": config.max_steps, "dt": config.scene.dt,
                       "control": args.control, "cost": args.cost,
                       "tail_steps": tail_steps(args),
                       "idm": dataclasses.asdict(config.idm),
                       "lane_half_width_m": mcfg.lane_half_width,
                       "off_route_margin_m": mcfg.off_route_margin},
        "num_samples": args.num_samples,
        "episodes": [{k: m[k] for k in ("file", "vehicle_id", "t0", "num_steps")}
                     for m in metas],
        "results": results,
    }
    (args.out / "closed_loop.json").write_text(json.dumps(record, indent=1))
    floor = {mode: next(iter(results.values()))["modes"][mode]["aggregate"][
        "expert_collision_rate"] for mode in args.modes} if results else {}
    lines += [
        "## NGSIM log replay",
        "",
        f"{len(metas)} episodes ({args.split} split of {data_dir.name}, up to "
        f"{config.max_steps * config.scene.dt:.0f} s each, mean "
        f"{np.mean([m['num_steps'] for m in metas]) * 0.1:.2f} s); cost {args.cost}, control "
        f"{args.control}, tail {tail_steps(args)} steps. Non-reactive: "
        "the other vehicles replay the log; reactive: IDM agents "
        "on their logged paths (the log until a leader is closer than in the log). Off-route: "
        f"farther than {mcfg.lane_half_width} + {mcfg.off_route_margin} m from every lane "
        "option of the route's road at t0 (route lane, left, right). Lane changes: the "
        "nearest lane option changes and is held >= 1 s. Noise floor: the logged ego's own "
        "overlap rate with the logged traffic, "
        + ", ".join(f"{mode} {v:.3f}" for mode, v in floor.items()) + ".",
        "",
        "| planner | " + " | ".join(f"{c[1]} ({mode})" for mode in args.modes
                                  for c in MODE_COLUMNS) + " |",
        "|---|" + "---|" * (len(MODE_COLUMNS) * len(args.modes)),
    ]
    for name, r in results.items():
        cells = [fmt.format(r["modes"][mode]["aggregate"][k])
                 for mode in args.modes for k, _, fmt in MODE_COLUMNS]
        lines.append(f"| {name} ({r['planner']}) | " + " | ".join(cells) + " |")
    lines += ["", f"Details ({args.modes[0]}):", "",
              "| planner | " + " | ".join(c[1] for c in TABLE_COLUMNS) + " | time (s) |",
              "|---|" + "---|" * (len(TABLE_COLUMNS) + 1)]
    for name, r in results.items():
        a = r["modes"][args.modes[0]]["aggregate"]
        cells = [fmt.format(a[k]) for k, _, fmt in TABLE_COLUMNS]
        lines.append(f"| {name} ({r['planner']}) | " + " | ".join(cells) + f" | {a['seconds']} |")
    lines += ["", "![episodes](closed_loop.png)", ""]
    _figure(args.out / "closed_loop.png", episodes, metas, rollouts)
    if args.gif:
        for path in write_gifs(args, episodes, metas, config, wanted):
            lines.append(f"![{path.stem}]({path.name})")
        lines.append("")
    return params


def pick_episodes(episodes: replay.Episode, metas: list[dict], num: int) -> list[int]:
    """Long episodes where the logged ego moved, spread over the files (at most `num`)."""
    moved = [i for i in range(len(metas))
             if np.hypot(*episodes.expert_states[i][metas[i]["num_steps"], :2]) > 10.0]
    order = sorted(moved or range(len(metas)), key=lambda i: (-metas[i]["num_steps"], i))
    picks, seen = [], set()
    for i in order:
        if metas[i]["file"] not in seen and len(picks) < num:
            picks.append(i)
            seen.add(metas[i]["file"])
    for i in order:
        if i not in picks and len(picks) < num:
            picks.append(i)
    return picks


def write_gifs(args: argparse.Namespace, episodes: replay.Episode, metas: list[dict],
               config: replay.SimConfig, wanted: set[str] | None = None) -> list[Path]:
    """One GIF per chosen episode: the first planner row, reactive replay, with candidates."""
    from flowplan_jax.sim.animation import write_gif

    picks = pick_episodes(episodes, metas, args.gif_episodes)
    if not picks:
        return []
    planners, _ = _planners(args, episodes, config, candidates=True)
    planners = [p for p in planners if not wanted or p[0] in wanted] or planners
    name, fn, _ = planners[0]
    cfg = dataclasses.replace(config, reactive="reactive" in args.modes)
    sub = jax.tree_util.tree_map(lambda a: np.asarray(a)[np.array(picks)], episodes)
    roll = replay.make_simulator(fn, cfg)(sub, jax.random.PRNGKey(args.seed))
    paths = []
    for j, i in enumerate(picks):
        ep = jax.tree_util.tree_map(lambda a, j=j: np.asarray(a)[j], sub)
        r = jax.tree_util.tree_map(lambda a, j=j: np.asarray(a)[j], roll)
        m = metas[i]
        path = args.out / f"episode_{i}.gif"
        write_gif(path, ep, r, title=f"{name}: {m['file']} vehicle {m['vehicle_id']}")
        paths.append(path)
        print(f"wrote {path}", flush=True)
    return paths


if __name__ == "__main__":
    raise SystemExit(main())
