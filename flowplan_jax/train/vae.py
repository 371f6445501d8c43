"""Train the conditional sigma-VAE on expert snippets; validate by bicycle rollouts.

    python -m flowplan_jax.train.vae --data DIR --out DIR --latent-dim 5 --epochs N
    python -m flowplan_jax.train.vae --data DIR --out DIR --sweep 3,5,8,16,32 --epochs N

Validation after every epoch (on the val split, eval-mode batch norm, z = encoder mean):
control MSE against the model's (smoothed, see `VAEConfig.smoothing_steps`) target
(normalised units, and per channel in m^2/s^4, rad^2), the position error of the
reconstruction rolled out with `rollout_bicycle` from the expert's step-0 state, against the
rollout of the expert's own controls (the VAE's target, so the number isolates the VAE's
error) at 1 s and 2 s (median, p95, m), the same against the logged expert positions, the
KL per latent dimension (nats) and sigma (normalised units, sqrt of the val MSE).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flowplan_jax.data.dataset import DatasetConfig, load_cli_dataset
from flowplan_jax.dynamics import BicycleConfig, initial_state_from, rollout_bicycle
from flowplan_jax.models.vae import (
    VAEConfig,
    VAEModel,
    _prepare,
    compute_normalizer,
    decode,
    encode,
    init_vae,
    save_vae,
    sigma_vae_loss,
    smooth_controls,
    vae_context,
)
from flowplan_jax.paths import atomic_replace_dir
from flowplan_jax.train.common import (
    LoopConfig,
    OptimizerConfig,
    batched_apply,
    create_train_state,
    fit,
    make_mesh,
    make_optimizer,
    make_train_step,
)
from flowplan_jax.types import DT, Scene

__all__ = ["VAETrainConfig", "evaluate_vae", "main", "scene_arrays", "train_vae"]


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    """Settings of one VAE training run.

    Attributes:
      epochs, batch_size: loop length and global batch (multiple of the device count).
      learning_rate, weight_decay, warmup_epochs, end_lr_factor, clip_norm: AdamW with a
        warmup-cosine schedule over the whole run and global-norm clipping.
      seed: parameter init, reparameterisation noise and data order.
      latent_dim, conv_channels, kernel_size, hidden, smoothing_steps, init_log_std,
        steer_target, min_steer_speed, per_channel_sigma, position_weight, steer_output,
        kl_weight, decoder, decoder_layers, latent_gate, prior_match_weight,
        prior_match_bandwidth, output_match_weight, steer_hold_speeds, steer_hold_steps,
        steer_freeze_speeds: the
        model's `models.vae.VAEConfig` fields of these names (`vae_config` passes every
        field the two share, so a field added here reaches the model without more code);
        the loss fields and steer_hold_speeds default to the trained setting, not to
        `VAEConfig()`'s original one.
      bicycle: dynamics (decoder bounds and validation rollouts).
      eval_batch_size: validation batch; keep_checkpoints: keep the last k epoch
        checkpoints.
      progress: tqdm bar.
    """

    epochs: int = 60
    batch_size: int = 128
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    warmup_epochs: float = 1.0
    end_lr_factor: float = 0.02
    clip_norm: float = 5.0
    seed: int = 0
    latent_dim: int = 5
    conv_channels: tuple[int, ...] = VAEConfig().conv_channels
    kernel_size: int = VAEConfig().kernel_size
    hidden: int = VAEConfig().hidden
    smoothing_steps: float = VAEConfig().smoothing_steps
    init_log_std: float = VAEConfig().init_log_std
    # The loss (issue 12; chosen on the NGSIM val split of a 32-file slice): steering as
    # lateral acceleration, masked below 1 m/s, one sigma per channel, x / y position NLL
    # through the rollout. Median 2 s error 0.47 -> 0.25 m, KL per dim [1.0 1.4 0.06 0.35
    # 0.27] -> [1.3 0.9 3.2 2.0 0.6]; `VAEConfig()` keeps the original loss.
    steer_target: str = "lateral_accel"
    min_steer_speed: float = 1.0
    per_channel_sigma: bool = True
    position_weight: float = 1.0
    steer_output: str = VAEConfig().steer_output
    kl_weight: float = VAEConfig().kl_weight
    decoder: str = VAEConfig().decoder
    decoder_layers: int = VAEConfig().decoder_layers
    latent_gate: bool = VAEConfig().latent_gate
    prior_match_weight: float = VAEConfig().prior_match_weight
    prior_match_bandwidth: float = VAEConfig().prior_match_bandwidth
    # Trajectory-space prior matching (issue 12), chosen on the val split (all 756 snippets,
    # fast profile, seeds 0-2): p90 |y_T| of decoded prior samples / experts' at > 15 m/s
    # 3.0-3.5 -> 1.5-1.7, at 8-15 m/s 1.0-1.2 -> 0.8-0.9, at 3-8 m/s 0.7-1.0 -> 1.2-1.35;
    # median 2 s error 0.15-0.19 m either way. Weights 100-3000 and a 1 m/s speed kernel
    # did not do better at > 15 m/s. Each point: `python -m flowplan_jax.train.vae --data DIR
    # --epochs 30 --decoder split --output-match-weight W --seed S --out RUN`, then
    # `python -m experiments.vae_coverage --vae RUN/model --data DIR --split val`.
    output_match_weight: float = 300.0
    # The route ahead as context (issue 12), chosen on the val split (all 756 snippets, fast
    # profile, seeds 0-2, p90 |y_T| ratio prior / experts at 3-8 / 8-15 / > 15 m/s): without
    # 1.29-1.88 / 0.78-0.88 / 1.52-1.68, with 1.17-1.43 / 0.87-0.99 / 1.34-1.48; median 2 s
    # error 0.16 -> 0.18-0.21 m. Same commands as above with `--route-features 1`.
    route_features: bool = True
    # Hold the current steering at low speed (issue 12), chosen on the val split: the fast
    # profile's VAE and T = 0.25 FlowPlan of a run without it, their decoder post-processed
    # with each setting by a throwaway script (not in the repo; 256 val scenes, 3 seeds;
    # coverage on all 756 val snippets). With the repo's commands: write the setting into a
    # copy of the VAE folder's vae_config.json, run `experiments.vae_coverage` and
    # `experiments.flow_sweep` on it, and group the sweep's per-scene costs by the scenes'
    # current speed. In the 43 scenes below 8 m/s, FlowPlan best-of-16 cost 38.2
    # without it; with (3, 8) m/s and K = 20 / 10 / 5 steps 19.0 / 20.4 / 22.5 (random
    # Frenet best-of-1024: 18.6); but the prior's p90 |y_T| / experts' at 3-8 m/s went 1.21
    # -> 2.49 / 1.67 / 1.19, so K = 5. (2, 5) m/s was worse (22.4 at K = 20), (5, 10) no
    # better (18.5); the correction at every speed raised the cost above 8 m/s (-13.5 ->
    # -8.4 in 50 scenes), (3, 8) leaves those scenes untouched.
    steer_hold_speeds: tuple[float, float] | None = (3.0, 8.0)
    steer_hold_steps: int = 5
    # Chosen on val (outputs of `experiments.flow_sweep` with the fast-profile VAE and
    # FlowPlan, 256 scenes, 3 seeds; the freeze applied at decode time to those models).
    # FlowPlan best-of-16 - random Frenet best-of-1024, paired: without the freeze -0.37
    # [-1.21, 0.46] (Lankershim +2.32 [1.51, 3.24], twist +2.70 of its +3.76 below 3 m/s);
    # (1, 3) m/s -0.93 [-1.70, -0.14] (Lankershim +1.23); (0, 3) and (2, 5) the same within
    # 0.02; a freeze from the hold's (3, 8) m/s -1.03 but the prior's p90 |y_T| / experts'
    # at 3-8 m/s 0.91 -> 1.30 (outside the 25 % target), (1, 3) leaves it at 0.91.
    # With VAE and FlowPlan retrained with the freeze (fast profile, outputs/fast_run7's
    # models, the same sweep): -0.38 [-1.18, 0.39] (Lankershim +1.39 [0.83, 1.98], US-101
    # -2.16), against the sigma-VAE best-of-64 -1.13 (was -1.99): the decode-time gain did
    # not carry over to the retrained pair as a whole (one training seed each).
    steer_freeze_speeds: tuple[float, float] | None = (1.0, 3.0)
    bicycle: BicycleConfig = BicycleConfig()
    eval_batch_size: int = 1024
    keep_checkpoints: int = 3
    progress: bool = True

    def vae_config(self) -> VAEConfig:
        """The model config: every `VAEConfig` field this config has, the decoder bounds
        and wheelbase of `bicycle`, `VAEConfig`'s defaults for the rest."""
        mine = {f.name for f in dataclasses.fields(self)}
        kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(VAEConfig)
                  if f.name in mine}
        kwargs["conv_channels"] = tuple(kwargs["conv_channels"])
        return VAEConfig.from_bicycle(self.bicycle, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        for name in ("steer_hold_speeds", "steer_freeze_speeds"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d


def scene_arrays(scenes: Any, name: str = "scenes") -> dict[str, np.ndarray]:
    """Host arrays of a batched Scene (or a `data.scenes.SceneBatch`) for the VAE: x
    `(N, T, 2)`, c `(N, H, 13)` (`vae_context`), state0 `(N, 6)` (expert step 0),
    expert_xy `(N, T+1, 2)`. Raises ValueError on bad input."""
    scenes = getattr(scenes, "scenes", scenes)
    if not isinstance(scenes, Scene):
        raise ValueError(f"{name}: expected a batched Scene or SceneBatch, got "
                         f"{type(scenes).__name__}")
    x = np.asarray(scenes.expert_controls, dtype=np.float32)
    if x.ndim != 3 or x.shape[-1] != 2:
        raise ValueError(f"{name}.expert_controls: expected (N, T, 2), got {x.shape}")
    out = {
        "x": x,
        "c": np.asarray(vae_context(scenes), dtype=np.float32),
        "state0": np.asarray(initial_state_from(scenes.expert, 0), dtype=np.float32),
        "expert_xy": np.asarray(scenes.expert.xy, dtype=np.float32),
    }
    for k, v in out.items():
        if v.shape[0] != x.shape[0]:
            raise ValueError(f"{name}: {k} has {v.shape[0]} examples, expected {x.shape[0]}")
        if not np.all(np.isfinite(v)):
            bad = np.argwhere(~np.isfinite(v))[0]
            raise ValueError(f"{name}: non-finite {k} at index {tuple(int(i) for i in bad)}")
    return out


@functools.partial(jax.jit, static_argnames=("bicycle",))
def _eval_batch(model: VAEModel, batch: dict[str, jnp.ndarray],
                bicycle: BicycleConfig) -> dict[str, jnp.ndarray]:
    """Per-example validation quantities of one batch."""
    mean, log_std = encode(model, batch["x"], batch["c"])
    x_hat = decode(model, mean, batch["c"])
    norm = model.norm
    target = smooth_controls(batch["x"], model.config.smoothing_steps)
    sq_n = ((x_hat - target) / norm.x_std) ** 2
    traj = rollout_bicycle(batch["state0"], x_hat, bicycle)
    ref = rollout_bicycle(batch["state0"], batch["x"], bicycle)
    err_ref = jnp.linalg.norm(traj.xy - ref.xy, axis=-1)
    err_log = jnp.linalg.norm(traj.xy - batch["expert_xy"], axis=-1)
    kl_dims = 0.5 * (mean**2 + jnp.exp(2.0 * log_std) - 1.0 - 2.0 * log_std)
    return {
        "mse_n": jnp.mean(sq_n, axis=(1, 2)),
        "sq_phys": jnp.mean((x_hat - target) ** 2, axis=1),
        "err_ref": err_ref,
        "err_log": err_log,
        "kl_dims": kl_dims,
    }


def evaluate_vae(model: VAEModel, data: dict[str, np.ndarray], *, mesh: Any = None,
                 batch_size: int = 1024, bicycle: BicycleConfig | None = None
                 ) -> dict[str, Any]:
    """Validation numbers (see the module docstring) over `data` from `scene_arrays`."""
    mesh = make_mesh() if mesh is None else mesh
    bicycle = BicycleConfig() if bicycle is None else bicycle
    fn = functools.partial(_eval_batch, model, bicycle=bicycle)
    out = batched_apply(fn, data, batch_size, mesh)
    i1, i2 = round(1.0 / DT), min(round(2.0 / DT), out["err_ref"].shape[1] - 1)
    mse = float(np.mean(out["mse_n"]))
    res: dict[str, Any] = {
        "mse": mse,
        "mse_accel": float(np.mean(out["sq_phys"][:, 0])),
        "mse_steer": float(np.mean(out["sq_phys"][:, 1])),
        "sigma": float(np.sqrt(mse)),
        "kl": float(np.mean(out["kl_dims"].sum(-1))),
        "kl_per_dim": np.mean(out["kl_dims"], 0).tolist(),
    }
    for tag, key in (("", "err_ref"), ("_vs_log", "err_log")):
        for sec, i in (("1s", i1), ("2s", i2)):
            e = out[key][:, i]
            res[f"pos_err_{sec}{tag}_median"] = float(np.median(e))
            res[f"pos_err_{sec}{tag}_p95"] = float(np.percentile(e, 95))
    return res


def train_vae(
    dataset: Any,
    config: VAETrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = True,
    mesh: Any = None,
    stop_after_epoch: int | None = None,
) -> tuple[VAEModel, dict[str, list[Any]]]:
    """Train on `dataset.train`, validate on `dataset.val` every epoch.

    Args:
      dataset: an object with `.train` and `.val` batched Scenes (numpy, leading axis N).
      config: run settings; out_dir: run folder (checkpoints/, metrics.jsonl, model/).
      resume: continue from the last checkpoint of `out_dir`.
      mesh: device mesh (default: all local devices on the "data" axis).
      stop_after_epoch: stop early as if interrupted (testing / time budgets).

    Returns:
      (the model after the last epoch run, saved to `out_dir/model`; the history dict of
      per-epoch lists, keys epoch, step, train_*, val_*, time_s).
    """
    out_dir = Path(out_dir)
    mesh = make_mesh() if mesh is None else mesh
    train = scene_arrays(dataset.train, "dataset.train")
    val = scene_arrays(dataset.val, "dataset.val")
    vcfg = config.vae_config()
    if train["x"].shape[1] != vcfg.horizon or train["c"].shape[1] != vcfg.history:
        raise ValueError(
            f"dataset.train: horizon/history {train['x'].shape[1]}/{train['c'].shape[1]} do "
            f"not match the VAEConfig {vcfg.horizon}/{vcfg.history}"
        )
    c_read = jnp.asarray(train["c"])[..., : vcfg.context_channels]
    x_s, c_s = _prepare(jnp.asarray(train["x"]), c_read, vcfg)
    norm = compute_normalizer(np.asarray(x_s), np.asarray(c_s))  # of what the networks see
    key_init, key_state = jax.random.split(jax.random.PRNGKey(config.seed))
    model0 = init_vae(vcfg, norm, key=key_init)
    n = train["x"].shape[0]
    steps_per_epoch = max(1, n // config.batch_size)
    opt_cfg = OptimizerConfig(
        learning_rate=config.learning_rate,
        weight_decay=config.weight_decay,
        warmup_steps=int(config.warmup_epochs * steps_per_epoch),
        total_steps=config.epochs * steps_per_epoch,
        end_lr_factor=config.end_lr_factor,
        clip_norm=config.clip_norm,
    )
    optimizer = make_optimizer(opt_cfg)

    def loss_fn(params, model_state, batch, key):
        loss, (stats, metrics) = sigma_vae_loss(
            params, model_state["batch_stats"], norm, batch["x"], batch["c"], vcfg, key=key,
            state0=batch.get("state0"),
        )
        return loss, ({"batch_stats": stats}, metrics)

    step = make_train_step(loss_fn, optimizer, mesh)
    state = create_train_state(model0.params, optimizer, key=key_state,
                               model_state={"batch_stats": model0.batch_stats})

    def to_model(st) -> VAEModel:
        return VAEModel(st.params, st.model_state["batch_stats"], norm, vcfg)

    def eval_fn(st, epoch):
        return evaluate_vae(to_model(st), val, mesh=mesh, batch_size=config.eval_batch_size,
                            bicycle=config.bicycle)

    loop = LoopConfig(
        epochs=config.epochs,
        batch_size=config.batch_size,
        seed=config.seed,
        keep_checkpoints=config.keep_checkpoints,
        progress=config.progress,
    )
    train_data = {"x": train["x"], "c": train["c"]}
    if vcfg.needs_state0:
        train_data["state0"] = train["state0"]
    state, history = fit(
        state, step, train_data, loop, out_dir, mesh=mesh, eval_fn=eval_fn, resume=resume,
        meta={"trainer": "vae", "config": config.to_dict()},
        stop_after_epoch=stop_after_epoch, desc=f"vae D={config.latent_dim}",
    )
    model = jax.device_get(to_model(state))
    if jax.process_index() == 0:  # several processes (flowplan_jax.distributed): one writer
        # The whole model folder at once: an interrupted save leaves the old folder or none.
        atomic_replace_dir(lambda d: save_vae(model, d), out_dir / "model")
    return model, history


# ----------------------------------------------------------------------------- CLI

SUMMARY_KEYS = (
    "val_pos_err_1s_median",
    "val_pos_err_1s_p95",
    "val_pos_err_2s_median",
    "val_pos_err_2s_p95",
    "val_pos_err_2s_vs_log_median",
    "val_pos_err_2s_vs_log_p95",
    "val_mse",
    "val_kl",
    "val_kl_per_dim",
    "val_sigma",
)


def _summary(history: dict[str, list[Any]], wall: float, latent_dim: int,
             num_train: int) -> dict[str, Any]:
    out: dict[str, Any] = {"latent_dim": latent_dim, "wall_time_s": wall,
                           "epochs": len(history.get("epoch", [])), "num_train": num_train}
    for k in SUMMARY_KEYS:
        if k in history:
            out[k] = history[k][-1]
    if "train_time_s" in history:
        out["train_time_s_total"] = float(np.sum(history["train_time_s"]))
    return out


def _hold_speeds(text: str) -> tuple[float, float] | None:
    """argparse type of --steer-hold-speeds: "3,8" -> (3.0, 8.0); "none" -> None."""
    if text.strip().lower() == "none":
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected V_HOLD,V_FREE (m/s) or 'none', got {text!r}") from None
    if not 0.0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"expected 0 <= V_HOLD < V_FREE, got {text!r}")
    return (lo, hi)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowplan_jax.train.vae", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="NGSIM CommonRoad folder (default: paths)")
    p.add_argument("--out", required=True, help="run folder (per D a subfolder with --sweep)")
    p.add_argument("--latent-dim", type=int, default=5)
    p.add_argument("--sweep", default=None, help="comma-separated latent sizes, e.g. 3,5,8")
    p.add_argument("--epochs", type=int, default=VAETrainConfig.epochs)
    p.add_argument("--batch-size", type=int, default=VAETrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=VAETrainConfig.learning_rate)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steer-target", default=VAETrainConfig.steer_target,
                   choices=("angle", "lateral_accel"))
    p.add_argument("--min-steer-speed", type=float, default=VAETrainConfig.min_steer_speed)
    p.add_argument("--per-channel-sigma", type=int, default=int(VAETrainConfig.per_channel_sigma),
                   help="1: one optimal sigma per reconstruction channel")
    p.add_argument("--position-weight", type=float, default=VAETrainConfig.position_weight)
    p.add_argument("--kl-weight", type=float, default=VAETrainConfig.kl_weight)
    p.add_argument("--steer-output", default=VAETrainConfig.steer_output,
                   choices=("angle", "lateral_accel"))
    p.add_argument("--decoder", default=VAETrainConfig.decoder, choices=("tiled", "split"),
                   help="models.vae.VAEConfig.decoder")
    p.add_argument("--decoder-layers", type=int, default=VAETrainConfig.decoder_layers)
    p.add_argument("--latent-gate", type=int, default=int(VAETrainConfig.latent_gate),
                   help="1: scale z per dimension by a learned gain of the context "
                        "(models.vae.VAEConfig.latent_gate)")
    p.add_argument("--prior-match-weight", type=float,
                   default=VAETrainConfig.prior_match_weight,
                   help="weight of the speed-conditional MMD of the posterior samples to "
                        "N(0, I) (models.vae.VAEConfig.prior_match_weight)")
    p.add_argument("--prior-match-bandwidth", type=float,
                   default=VAETrainConfig.prior_match_bandwidth, help="m/s")
    p.add_argument("--output-match-weight", type=float,
                   default=VAETrainConfig.output_match_weight,
                   help="weight of the speed-conditional MMD between rollouts of decoded "
                        "prior draws and of the expert controls "
                        "(models.vae.VAEConfig.output_match_weight)")
    p.add_argument("--route-features", type=int, default=int(VAETrainConfig.route_features),
                   help="1: condition on the route ahead as well "
                        "(models.vae.VAEConfig.route_features)")
    p.add_argument("--steer-hold-speeds", type=_hold_speeds,
                   default=VAETrainConfig.steer_hold_speeds,
                   help="V_HOLD,V_FREE (m/s) or 'none' (models.vae.VAEConfig.steer_hold_speeds)")
    p.add_argument("--steer-hold-steps", type=int, default=VAETrainConfig.steer_hold_steps)
    p.add_argument("--steer-freeze-speeds", type=_hold_speeds,
                   default=VAETrainConfig.steer_freeze_speeds,
                   help="V_FREEZE,V_THAW (m/s) or 'none' "
                        "(models.vae.VAEConfig.steer_freeze_speeds)")
    p.add_argument("--max-files", type=int, default=None, help="use only the first N files")
    p.add_argument("--synthetic", action="store_true", help="built-in synthetic scenes")
    p.add_argument("--no-resume", action="store_true", help="start over in --out")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    synthetic = DatasetConfig().synthetic_sizes[0] if args.synthetic else 0
    dataset = load_cli_dataset(args.data, args.max_files, synthetic)
    dims = [args.latent_dim] if args.sweep is None else [int(s) for s in args.sweep.split(",")]
    out = Path(args.out)
    results = []
    for d in dims:
        cfg = VAETrainConfig(epochs=args.epochs, batch_size=args.batch_size,
                             learning_rate=args.lr, seed=args.seed, latent_dim=d,
                             steer_target=args.steer_target,
                             min_steer_speed=args.min_steer_speed,
                             per_channel_sigma=bool(args.per_channel_sigma),
                             position_weight=args.position_weight,
                             steer_output=args.steer_output, kl_weight=args.kl_weight,
                             decoder=args.decoder, decoder_layers=args.decoder_layers,
                             latent_gate=bool(args.latent_gate),
                             prior_match_weight=args.prior_match_weight,
                             prior_match_bandwidth=args.prior_match_bandwidth,
                             output_match_weight=args.output_match_weight,
                             route_features=bool(args.route_features),
                             steer_hold_speeds=args.steer_hold_speeds,
                             steer_hold_steps=args.steer_hold_steps,
                             steer_freeze_speeds=args.steer_freeze_speeds,
                             progress=not args.no_progress)
        run_dir = out if args.sweep is None else out / f"D{d}"
        t0 = time.perf_counter()
        _, history = train_vae(dataset, cfg, run_dir, resume=not args.no_resume)
        wall = time.perf_counter() - t0
        summary = _summary(history, wall, d, len(scene_arrays(dataset.train)["x"]))
        results.append(summary)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary))
    if args.sweep is not None:
        (out / "sweep.json").write_text(json.dumps(results, indent=1))
        print(f"wrote {out / 'sweep.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
