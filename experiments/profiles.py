"""Experiment profiles: "quick" (CI, minutes), "paper" (the full setup, under an hour here)
and "fast" (the paper's setup with models sized for a planning budget).

A profile fixes every setting of a run (data subset, model sizes, epochs, evaluation
budgets, seeds); `results.json` records it, so a report says exactly what produced it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from flowplan_jax.train.flow import FlowTrainConfig
from flowplan_jax.train.vae import VAETrainConfig


@dataclasses.dataclass(frozen=True)
class Profile:
    """Everything a run does.

    Attributes:
      name: "quick", "paper" or "fast".
      max_files: real-data subset (None = every file); synthetic_sizes: scenes per split
        when running without data.
      vae, flowplan, naf, il: training configs.
      eval_scenes: test scenes evaluated: a seeded sample spread over locations and files
        (`experiments.evaluation.sample_scenes`), all of them when the split is smaller.
      table_samples: N per plan for the metrics table (every sampler, the grid sized to it).
      best_of_ns: N values of the best-of-N curves.
      cem_density_iterations, cem_samples, cem_elites: figure (b).
      cem_cost_iterations: the appendix refinement (1, 2, 5 iterations).
      latent_sweep: sigma-VAE + FlowPlan latent sizes; sweep_vae_epochs, sweep_flow_epochs.
      diag_samples: samples per scene of the partition-function estimates.
      seed: the root seed (recorded).
      num_seeds: S, planning seeds per evaluated scene (table and best-of-N; a scene's
        value is its mean over the seeds).
      bootstrap_resamples: resamples of the paired bootstrap behind every 95 % interval.
    """

    name: str
    max_files: int | None
    synthetic_sizes: tuple[int, int, int]
    vae: VAETrainConfig
    flowplan: FlowTrainConfig
    naf: FlowTrainConfig
    il: FlowTrainConfig
    eval_scenes: int
    table_samples: int
    best_of_ns: tuple[int, ...]
    cem_density_iterations: int
    cem_samples: int
    cem_elites: int
    cem_cost_iterations: tuple[int, ...]
    latent_sweep: tuple[int, ...]
    sweep_vae_epochs: int
    sweep_flow_epochs: int
    diag_samples: int
    seed: int = 0
    num_seeds: int = 1
    bootstrap_resamples: int = 2000

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _flow(variant: str, **kw: Any) -> FlowTrainConfig:
    return FlowTrainConfig(variant=variant, **kw)


# The quick profile is what `python -m experiments.run` runs first (synthetic scenes, a few
# minutes on 2 cores). It is sized so that its table means something: with the old setting
# (256 scenes, VAE 4 epochs, flows 1 epoch at temperature 1) FlowPlan, sigma-VAE and IL were
# the same untrained prior, and the keep-lane fallback beat every sample in 15 of 16 scenes.
# Chosen on the synthetic VAL split (32 scenes, 2 seeds; outputs of a throwaway script, never
# the test table), VAE and flow steps being milliseconds after compilation:
# - VAE 4 -> 40 epochs on 512 training scenes: val 2 s position error 0.89 -> 0.16 m; the
#   sigma-VAE picks a fallback (N = 32) in 12 % of the val scenes instead of ~90 %.
# - FlowPlan: temperature 1 -> 0.2 (prior-IQR units), 10 epochs at lr 1e-3. Val plan cost at
#   N = 1 (sigma-VAE -22.9): T = 1, 3 epochs (plateau) -23.4; T = 0.5 -24.3; T = 0.2 -25.5;
#   T = 0.1 -25.5; at N = 32 T = 0.2 was as good as T = 0.5 (-27.0) and better than T = 0.1
#   (-26.8), and picked a fallback in 3 % of val scenes (T = 0.5: 9 %, T = 1: 9 %).
# - IL 4 epochs. NAF stays at 1 epoch: 10 epochs at T = 0.2 still gave costs in the
#   thousands (the 40-dimensional control flow needs the paper's budget), so it keeps
#   choosing the fallback; the report shows that as it is.
# On the 6-file NGSIM slice of the tests the same settings give fallbacks in 0 of 16 scenes,
# but FlowPlan stops on its val plateau after 4 epochs, only 0.2 below the prior at N = 1.
QUICK = Profile(
    name="quick",
    max_files=6,
    synthetic_sizes=(512, 32, 32),
    vae=VAETrainConfig(epochs=40, batch_size=64, progress=False),
    flowplan=_flow("flowplan", epochs=10, batch_size=16, num_samples=8, hidden=64,
                   num_layers=2, temperature=0.2, learning_rate=1e-3, eval_scenes=16,
                   eval_samples=16, progress=False),
    naf=_flow("naf", epochs=1, batch_size=16, num_samples=8, hidden=64, num_layers=2,
              eval_scenes=16, eval_samples=16, progress=False),
    il=_flow("il", epochs=4, batch_size=16, hidden=64, num_layers=2, eval_scenes=16,
             eval_samples=16, progress=False),
    eval_scenes=16,
    table_samples=32,
    best_of_ns=(1, 8, 64),  # 3 points: one grid compile fewer pays for the training
    cem_density_iterations=3,
    cem_samples=32,
    cem_elites=4,
    cem_cost_iterations=(1, 2),
    latent_sweep=(5,),  # one point (the trained models): D = 3 as well cost 48 s of 5.5 min
    sweep_vae_epochs=2,
    sweep_flow_epochs=1,
    diag_samples=64,
    num_seeds=2,  # the paper's protocol has 3; 2 keeps CI fast
)

PAPER = Profile(
    name="paper",
    max_files=None,
    synthetic_sizes=(4096, 512, 512),
    vae=VAETrainConfig(epochs=30),
    flowplan=_flow("flowplan", epochs=2),
    naf=_flow("naf", epochs=2),
    il=_flow("il", epochs=4),
    eval_scenes=256,
    table_samples=64,
    best_of_ns=(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024),
    cem_density_iterations=5,
    cem_samples=64,
    cem_elites=8,
    cem_cost_iterations=(1, 2, 5),
    latent_sweep=(3, 5, 8, 16, 32),
    sweep_vae_epochs=8,
    sweep_flow_epochs=1,
    diag_samples=256,
    num_seeds=3,
)

# The paper's setup with models sized for the planning budget (issue 14), chosen on the
# validation split with `benchmarks.latency --curve` (quality against latency): the
# sigma-VAE's "split" decoder (its convolutions run once per scene, not once per sample)
# and 64-unit flow conditioners (the paper's are 256). Flows train until their validation
# objective plateaus (at most 10 epochs) instead of a fixed 2. FlowPlan's deep sigmoidal
# layers have K = 4 sigmoids instead of 8: in one `benchmarks.latency --curve
# k8=RUN_K8,k4=RUN_K4 --curve-ns 16,64,1024 --curve-scenes 128` run on val (no fallbacks)
# best-of-N cost K = 8 / K = 4 was -5.02 / -4.93 at N = 16, -6.32 / -6.21 at N = 64,
# -7.42 / -7.37 at N = 1024 (intervals ~11 wide), and plan() at N = 1024 took 19.5 / 11.5
# ms (machine under load; the DSF layers are most of the sampling pass). The latent sweep
# is the paper profile's business; here it only re-reports D = 5.
# FlowPlan's temperature (prior-IQR units), learning rate and epochs (issue 12) were chosen
# on the val split with `python -m experiments.flow_sweep` (256 val scenes, 3 seeds, no
# fallbacks; best-of-16 minus random Frenet's best-of-1024, paired 95 % interval):
# - with the sigma-VAE before its low-speed steering hold, 10 epochs at lr 3e-4 with the
#   2-epoch plateau stop: T = 1 +2.80 [-0.28, 6.53], T = 0.5 +2.71, T = 0.25 +1.91
#   [-0.60, 4.83], T = 0.1 +2.22 (the stop came after 3-7 epochs);
# - with the hold (`VAETrainConfig.steer_hold_speeds`), 10 epochs at lr 1e-3 without the
#   stop (the val objective still fell at epoch 10): T = 0.5 -0.56 [-1.77, 0.65], T = 0.25
#   -0.98 [-2.14, 0.17], T = 0.1 -0.65 [-1.83, 0.55]; against sigma-VAE best-of-64 -0.43,
#   -0.85 [-1.26, -0.50], -0.52;
# - 20 epochs at T = 0.25: val objective -9.53 -> -10.08, val mean sample cost -11.99 ->
#   -12.62 (the trainer's own val metrics), and in the sweep -1.36 [-2.46, -0.22] against
#   random Frenet's best-of-1024 and -1.23 [-1.65, -0.86] against the sigma-VAE's
#   best-of-64 (density-cost Spearman 0.81).
# - scenes rebuilt with `dynamics.TRACKED_INVERSE` (a slow car's recovered steering held
#   near 0), VAE and flow retrained, T = 0.25: 20 epochs -1.60 [-2.64, -0.64] against
#   random Frenet's best-of-1024 (largest per-scene loss 22 instead of 67), -0.87 against
#   the sigma-VAE's best-of-64; 40 epochs (val objective -9.47 -> -10.25, flat from epoch
#   30) -2.11 [-3.09, -1.17] and -1.38 [-1.66, -1.08], Spearman 0.75.
# - those val scenes were all US-101 (the map-id split left Lankershim out of val). With
#   the time-disjoint Lankershim val (`data.dataset.assign_splits`), VAE and flow
#   retrained, 40 epochs at T = 0.25: -0.37 [-1.21, 0.46] (US-101 -3.07, Lankershim +2.32
#   [1.51, 3.24]), -1.99 [-2.44, -1.55] against the sigma-VAE, Spearman 0.77; with the
#   sigma-VAE's steering freeze below 1 m/s applied to those models at decode time
#   (`VAETrainConfig.steer_freeze_speeds`) -0.93 [-1.70, -0.14]; both retrained with the
#   freeze -0.38 [-1.18, 0.39] (Lankershim +1.39, US-101 -2.16), -1.13 against the
#   sigma-VAE, Spearman 0.74: the val target is not met.
# - the freeze shrinks a standing car's prior cost spread, the unit of the normalised energy
#   (`flow_sweep`'s "prior_cost_spread", IQR of 16 prior sample costs: Lankershim below
#   3 m/s median 0.51 and p10 0.11, against medians 3.2-5.1 in the
#   moving bins), so those scenes ran at a much lower effective temperature and larger
#   gradients (train grad norm ~60 against ~10, clipped at 10). `min_cost_spread` 0.1 -> 1.0
#   (floors 16 % of the val scenes), retrained on the same VAE: -0.50 [-1.27, 0.26] against
#   random Frenet's best-of-1024 (Lankershim +1.33, US-101 -2.33), -1.25 [-1.74, -0.81]
#   against the sigma-VAE, Spearman 0.74; the floor-0.1 flow with another training seed
#   gave -0.27 [-1.09, 0.53], so the gain (0.12-0.23) is within the seed-to-seed spread
#   (0.11). Kept as the val-best, and because it removes the gradient imbalance.
# - what remains on Lankershim is the latent's, not the flow's: `flow_sweep --oracle-samples
#   4096 --oracle-accel-offsets 0,2` (the best of 4096 decoded latents of the |z| <= 3 box
#   per scene) minus random Frenet's best-of-1024 is +0.82 [0.41, 1.26] on Lankershim
#   (-3.35 on US-101): no sampler in this latent beats Frenet there, whose best plans
#   accelerate harder than the sigma-VAE's decoder ever does (the per-term gap at 8-15 m/s
#   is progress). With a constant acceleration offset in U(-2, 2) m/s^2 added to each
#   decoded plan the same oracle gives -0.66 [-1.20, -0.11]. Hence `accel_offset`: one more
#   flow coordinate, times 1 m/s^2, added to every decoded acceleration
#   (`FlowArchitecture.accel_offset`). Retrained on the same VAE with the same settings:
#   -1.92 [-2.74, -1.15] against random Frenet's best-of-1024 (Lankershim -0.59 [-1.26,
#   0.08], US-101 -3.25), paired interval below 0 from N = 4; -2.67 [-3.34, -2.02] against
#   the sigma-VAE's best-of-64 (which has no offset coordinate); Spearman 0.78; lateral
#   spread per speed bin 0.19 / 0.35 / 0.55 m above 3 m/s (0.15 / 0.32 / 0.54 without).
# - the same settings on the fast profile's own sigma-VAE (`outputs/fast_run10`, whose VAE
#   the trainer CLI reproduces bit for bit), two training seeds, with the offset's ablation
#   as a reference (`flow_sweep --references frenet_random=1024,vae=64,vae_offset=64
#   --prior-accel-offset 1`: the sigma-VAE prior drawn in the flow's 6-d variable). Seed 0 /
#   seed 1, FlowPlan@16 minus: random Frenet's best-of-1024 -2.78 [-3.58, -2.04] / -2.53
#   [-3.36, -1.75] (Lankershim -1.17 / -1.02, US-101 -4.39 / -4.05); the sigma-VAE's
#   best-of-64 -3.21 / -2.97; the ablation's best-of-64 -1.75 [-2.11, -1.41] / -1.51
#   [-1.89, -1.11] (the flow itself, not only its coordinate, buys the gain; the ablation's
#   best-of-64 is 3.19 against the plain prior's 4.65); Spearman 0.744 / 0.736.
FAST = dataclasses.replace(
    PAPER,
    name="fast",
    vae=VAETrainConfig(epochs=30, decoder="split"),
    flowplan=_flow("flowplan", epochs=40, hidden=64, num_components=4, temperature=0.25,
                   min_cost_spread=1.0, accel_offset=1.0, learning_rate=1e-3,
                   plateau_patience=0),
    naf=_flow("naf", epochs=10, hidden=64),
    il=_flow("il", epochs=4, hidden=64),
    latent_sweep=(5,),
)

PROFILES = {"quick": QUICK, "paper": PAPER, "fast": FAST}
