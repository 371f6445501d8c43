"""Training infrastructure shared by the VAE and flow trainers.

- `OptimizerConfig` / `make_optimizer`: global-norm clipping -> AdamW with a linear-warmup
  cosine-decay learning rate (one `optax.GradientTransformation`).
- `TrainState`: one pytree (step, params, opt_state, model_state such as batch_stats, base
  PRNG key, non-finite step counters) checkpointed as a whole.
- `make_mesh`, `shard_batch`, `replicate`: data parallelism with `jax.sharding`. A 1-D
  `Mesh` over all devices of all processes (`jax.devices()`) with the axis "data"; batches
  are placed with `NamedSharding(mesh, P("data"))` (split over the leading batch axis), the
  state with `NamedSharding(mesh, P())` (replicated). The jitted step is written for the
  global batch; XLA's SPMD partitioner inserts the cross-device reductions (batch means,
  batch-norm statistics, gradient sums), so the same code runs on 1 or N devices and on 1 or
  K processes (`flowplan_jax.distributed`).
- Several processes: every process holds the whole (host) training set and computes the
  same global data order; each places only the rows of the global batch that its own
  devices hold (`jax.make_array_from_callback`), so a K-process run sees the same global
  batches as a single-process one. Only process 0 writes the checkpoints and
  `metrics.jsonl`, shows the bar and logs; every process reads the checkpoint it resumes
  from. `batched_apply` gathers its outputs to every process
  (`multihost_utils.process_allgather`). The run folder must be on a filesystem all
  processes share.
- `make_train_step`: the jitted step with the non-finite guard: a step whose loss or
  gradients are not all finite leaves params, opt state and model state unchanged and is
  counted (`num_skipped`, `last_skipped`); `check_nonfinite` raises a `RuntimeError` naming
  the step once more than `max_fraction` (1 %) of the steps were skipped.
- `fit`: the epoch loop. Data order is a pure function of (seed, epoch)
  (`epoch_permutation`), the per-step PRNG key is `fold_in(state.key, step)`, and a
  checkpoint (`train.checkpointing`: `checkpoints/<step>/state.npz` + `meta.json`, the
  format of the exported models; keep last k) is written after every epoch, so
  `resume=True` continues an interrupted run and ends with the same parameters as an
  uninterrupted one. A tqdm bar, one log line per epoch and a JSON-lines log
  `metrics.jsonl` in the run folder.
- `batched_apply`: run a jitted function over a dataset in fixed-size sharded batches
  (validation).

The loss function contract of `make_train_step`:

    loss_fn(params, model_state, batch, key) -> (loss, (new_model_state, metrics))

with `loss` a scalar and `metrics` a dict of arrays (scalars or small vectors).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm.auto import tqdm

from flowplan_jax import distributed
from flowplan_jax.train import checkpointing

__all__ = [
    "LoopConfig",
    "OptimizerConfig",
    "TrainState",
    "batched_apply",
    "check_nonfinite",
    "create_train_state",
    "epoch_permutation",
    "fit",
    "make_mesh",
    "make_optimizer",
    "make_train_step",
    "read_metrics",
    "replicate",
    "shard_batch",
    "take_batch",
]

DATA_AXIS = "data"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"

LossFn = Callable[[Any, Any, Any, jax.Array], tuple[jnp.ndarray, tuple[Any, dict[str, Any]]]]


# ----------------------------------------------------------------------------- optimizer


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW + warmup-cosine schedule + global-norm clipping.

    Attributes:
      learning_rate: peak learning rate after the warmup.
      weight_decay: AdamW decoupled weight decay.
      warmup_steps: linear warmup from 0 to `learning_rate`.
      total_steps: schedule length (warmup included); cosine decay to
        `end_lr_factor * learning_rate` at `total_steps`.
      end_lr_factor: final learning rate as a fraction of the peak.
      clip_norm: global gradient-norm clip (<= 0 disables clipping).
      b1, b2: Adam moments.
    """

    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    total_steps: int = 10_000
    end_lr_factor: float = 0.01
    clip_norm: float = 1.0
    b1: float = 0.9
    b2: float = 0.999

    def __post_init__(self) -> None:
        if not self.learning_rate > 0:
            raise ValueError(f"OptimizerConfig.learning_rate must be > 0, got {self.learning_rate}")
        if self.warmup_steps < 0 or self.total_steps < 1:
            raise ValueError(
                "OptimizerConfig: need warmup_steps >= 0 and total_steps >= 1, got "
                f"{self.warmup_steps}, {self.total_steps}"
            )


def make_schedule(config: OptimizerConfig) -> optax.Schedule:
    """The learning-rate schedule of `make_optimizer`."""
    total = max(config.total_steps, config.warmup_steps + 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0 if config.warmup_steps > 0 else config.learning_rate,
        peak_value=config.learning_rate,
        warmup_steps=config.warmup_steps,
        decay_steps=total,
        end_value=config.learning_rate * config.end_lr_factor,
    )


def make_optimizer(config: OptimizerConfig) -> optax.GradientTransformation:
    """clip_by_global_norm(clip_norm) -> adamw(warmup-cosine schedule, weight_decay)."""
    parts = []
    if config.clip_norm > 0:
        parts.append(optax.clip_by_global_norm(config.clip_norm))
    parts.append(
        optax.adamw(make_schedule(config), b1=config.b1, b2=config.b2,
                    weight_decay=config.weight_decay)
    )
    return optax.chain(*parts)


# ----------------------------------------------------------------------------- state


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue (the optimizer itself is static, not stored).

    - `step`: int32 scalar, optimizer steps attempted (skipped ones included).
    - `params`, `opt_state`: model parameters and optax state.
    - `model_state`: non-trainable state (e.g. `{"batch_stats": ...}`), `{}` if none.
    - `key`: uint32 `(2,)` base PRNG key; step i uses `fold_in(key, i)`.
    - `num_skipped`: int32, steps skipped by the non-finite guard; `last_skipped`: int32
      index of the latest skipped step (-1 if none).
    """

    step: Any
    params: Any
    opt_state: Any
    model_state: Any
    key: Any
    num_skipped: Any
    last_skipped: Any


def create_train_state(
    params: Any, optimizer: optax.GradientTransformation, *, key: jax.Array,
    model_state: Any = None,
) -> TrainState:
    """A fresh state at step 0."""
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=optimizer.init(params),
        model_state={} if model_state is None else model_state,
        key=jnp.asarray(key),
        num_skipped=jnp.zeros((), jnp.int32),
        last_skipped=jnp.full((), -1, jnp.int32),
    )


# ----------------------------------------------------------------------------- sharding


def make_mesh(devices: Any = None) -> Mesh:
    """A 1-D mesh with axis "data" over `devices` (default: every device of every process,
    `jax.devices()`; the local devices when single-process)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("make_mesh: no devices")
    return Mesh(np.asarray(devs), (DATA_AXIS,))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf of `tree` replicated on all devices of `mesh`."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def _check_divisible(sizes: Any, n_dev: int, what: str) -> None:
    for path, size in sizes:
        if size is None or size % n_dev:
            raise ValueError(
                f"{what}: leaf {jax.tree_util.keystr(path)} has leading size {size}, "
                f"not divisible by {n_dev} devices"
            )


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Split every leaf of `batch` over its leading axis across the "data" axis of `mesh`.

    `batch` is the global batch (the same on every process); with several processes each
    places only the rows its own devices hold. Raises ValueError when the leading size is
    not divisible by the number of devices.
    """
    leaves = jax.tree_util.tree_flatten_with_path(batch)[0]
    _check_divisible([(p, np.shape(x)[0] if np.ndim(x) else None) for p, x in leaves],
                     mesh.devices.size, "shard_batch")
    sharding = NamedSharding(mesh, P(DATA_AXIS))
    if mesh.is_multi_process:
        return jax.tree.map(
            lambda a: jax.make_array_from_callback(np.shape(a), sharding,
                                                   lambda index: np.asarray(a[index])),
            batch)
    return jax.device_put(batch, sharding)


def take_batch(data: Any, idx: np.ndarray, mesh: Mesh) -> Any:
    """`shard_batch` of the rows `idx` of the host pytree `data` (the global batch); with
    several processes each process gathers only the rows its devices hold."""
    idx = np.asarray(idx)
    if not mesh.is_multi_process:
        return shard_batch(jax.tree.map(lambda a: np.asarray(a)[idx], data), mesh)
    leaves = jax.tree_util.tree_flatten_with_path(data)[0]
    _check_divisible([(p, len(idx)) for p, _ in leaves], mesh.devices.size, "take_batch")
    sharding = NamedSharding(mesh, P(DATA_AXIS))

    def put(a: Any) -> jax.Array:
        a = np.asarray(a)
        shape = (len(idx),) + a.shape[1:]
        return jax.make_array_from_callback(shape, sharding,
                                            lambda index: a[idx[index[0]]][(slice(None),)
                                                                           + index[1:]])

    return jax.tree.map(put, data)


# ----------------------------------------------------------------------------- step


def _tree_select(pred: jnp.ndarray, new: Any, old: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def _all_finite(tree: Any) -> jnp.ndarray:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def make_train_step(
    loss_fn: LossFn, optimizer: optax.GradientTransformation, mesh: Mesh
) -> Callable[[TrainState, Any], tuple[TrainState, dict[str, jnp.ndarray]]]:
    """Jitted `step(state, batch) -> (state, metrics)` with the non-finite guard.

    The state is replicated and the batch sharded over "data" (see `shard_batch`); the
    output state stays replicated. `metrics` gets `finite` (bool) and `grad_norm` added.
    The state argument is donated.
    """
    repl = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P(DATA_AXIS))

    def step(state: TrainState, batch: Any) -> tuple[TrainState, dict[str, jnp.ndarray]]:
        key = jax.random.fold_in(state.key, state.step)
        (loss, (model_state, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.model_state, batch, key
        )
        finite = jnp.isfinite(loss) & _all_finite(grads) & _all_finite(model_state)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(
            step=state.step + 1,
            params=_tree_select(finite, params, state.params),
            opt_state=_tree_select(finite, opt_state, state.opt_state),
            model_state=_tree_select(finite, model_state, state.model_state),
            num_skipped=state.num_skipped + jnp.where(finite, 0, 1).astype(jnp.int32),
            last_skipped=jnp.where(finite, state.last_skipped, state.step),
        )
        metrics = dict(metrics)
        metrics["finite"] = finite
        metrics["grad_norm"] = optax.global_norm(grads)
        return new, metrics

    return jax.jit(step, in_shardings=(repl, data), out_shardings=(repl, repl),
                   donate_argnums=0)


def check_nonfinite(
    num_skipped: int, steps_done: int, last_skipped: int, *, max_fraction: float = 0.01,
    min_steps: int = 100,
) -> None:
    """Raise RuntimeError if more than `max_fraction` of the steps were skipped.

    The fraction is taken over max(steps_done, min_steps) steps, so a single bad batch early
    in a run is tolerated but a second one within the first 100 steps is not.
    """
    if num_skipped > max_fraction * max(steps_done, min_steps):
        raise RuntimeError(
            f"non-finite loss or gradients at step {last_skipped}: {num_skipped} of "
            f"{steps_done} steps skipped (more than {100 * max_fraction:g} %)"
        )


# ----------------------------------------------------------------------------- loop


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of `fit`.

    Attributes:
      epochs: total epochs of the run.
      batch_size: global batch (a multiple of the device count); the last partial batch of
        an epoch is dropped (fixed shapes).
      seed: data-order seed (`epoch_permutation`).
      keep_checkpoints: keep the last k epoch checkpoints (>= 1).
      log_every: steps between host syncs (progress-bar postfix, non-finite check).
      max_nonfinite_fraction: see `check_nonfinite`.
      progress: show a tqdm bar.
    """

    epochs: int
    batch_size: int
    seed: int = 0
    keep_checkpoints: int = 3
    log_every: int = 20
    max_nonfinite_fraction: float = 0.01
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(
                f"LoopConfig: epochs and batch_size must be >= 1, got {self.epochs}, "
                f"{self.batch_size}"
            )
        if self.keep_checkpoints < 1:
            raise ValueError(
                f"LoopConfig: keep_checkpoints must be >= 1, got {self.keep_checkpoints}"
            )


def epoch_permutation(num_examples: int, seed: int, epoch: int) -> np.ndarray:
    """The data order of `epoch` (0-based): a permutation of `num_examples`, a pure function
    of (seed, epoch)."""
    return np.random.default_rng([int(seed), int(epoch)]).permutation(num_examples)


def _num_examples(data: Any) -> int:
    leaves = jax.tree.leaves(data)
    if not leaves:
        raise ValueError("fit: train_data has no arrays")
    sizes = {np.shape(x)[0] for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"fit: train_data leaves disagree on the leading size: {sorted(sizes)}")
    return sizes.pop()


def _to_float(v: Any) -> Any:
    a = np.asarray(v)
    if a.ndim == 0:
        return float(a)
    return a.astype(float).tolist()


def _mean_metrics(records: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    good = [r for r in records if bool(r.get("finite", True))]
    if not good:
        return {}
    out = {}
    for k in good[0]:
        if k == "finite":
            continue
        out[k] = _to_float(np.mean(np.stack([np.asarray(r[k], np.float64) for r in good]), 0))
    return out


def read_metrics(out_dir: str | Path) -> list[dict[str, Any]]:
    """The records of `out_dir/metrics.jsonl` (one dict per epoch), [] if none."""
    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _history(records: list[dict[str, Any]]) -> dict[str, list[Any]]:
    keys: list[str] = []
    for r in records:
        keys += [k for k in r if k not in keys]
    return {k: [r.get(k) for r in records] for k in keys}


def fit(
    state: TrainState,
    train_step: Callable[[TrainState, Any], tuple[TrainState, dict[str, Any]]],
    train_data: Any,
    config: LoopConfig,
    out_dir: str | Path,
    *,
    mesh: Mesh,
    eval_fn: Callable[[TrainState, int], dict[str, Any]] | None = None,
    resume: bool = True,
    meta: dict[str, Any] | None = None,
    stop_after_epoch: int | None = None,
    desc: str = "train",
) -> tuple[TrainState, dict[str, list[Any]]]:
    """Train for `config.epochs` epochs with checkpoints; return (state, history).

    Args:
      state: the initial state (used as is when no checkpoint is resumed, else only as the
        restore template).
      train_step: from `make_train_step` (jitted, state replicated on `mesh`).
      train_data: pytree of host arrays with a common leading axis N (numpy).
      config: loop settings; out_dir: run folder (checkpoints/, metrics.jsonl).
      mesh: the device mesh of `train_step`.
      eval_fn: `eval_fn(state, epoch) -> dict of floats` after every epoch (logged with a
        `val_` prefix).
      resume: continue from the latest checkpoint in `out_dir` if there is one; False
        deletes the folder's checkpoints and metrics and starts over. A checkpoint of other
        data (seed, batch size, example count) or whose arrays do not fit `state` (another
        model size) is an error saying "cannot resume from" it.
      meta: JSON-able run description saved with each checkpoint.
      stop_after_epoch: return after this many epochs (1-based) have completed, as an
        interrupted run would (the schedule still spans `config.epochs`).

    Returns:
      (final state, history): history maps each logged key (epoch, step, train_*, val_*,
      time_s, ...) to its per-epoch list, resumed epochs included.
    """
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    n = _num_examples(train_data)
    n_dev = mesh.devices.size
    if config.batch_size % n_dev:
        raise ValueError(f"fit: batch_size {config.batch_size} not divisible by {n_dev} devices")
    steps_per_epoch = n // config.batch_size
    if steps_per_epoch < 1:
        raise ValueError(f"fit: {n} examples is less than one batch of {config.batch_size}")
    run_meta = {
        "data_seed": config.seed,
        "batch_size": config.batch_size,
        "num_examples": n,
        "steps_per_epoch": steps_per_epoch,
        "epochs": config.epochs,
        **(meta or {}),
    }
    primary = distributed.is_primary()
    if not resume and primary:
        shutil.rmtree(out_dir / CHECKPOINT_DIR, ignore_errors=True)
        (out_dir / METRICS_FILE).unlink(missing_ok=True)
    distributed.barrier("fit-start")
    ckpt_dir = out_dir / CHECKPOINT_DIR
    start_epoch = 0
    latest = checkpointing.latest_step(ckpt_dir)
    if resume and latest is not None:
        saved = checkpointing.read_meta(ckpt_dir, latest)
        for k in ("data_seed", "batch_size", "num_examples"):
            if saved.get(k) != run_meta[k]:
                raise ValueError(
                    f"fit: cannot resume from {ckpt_dir}: checkpoint {k}="
                    f"{saved.get(k)} but this run has {run_meta[k]}"
                )
        state = checkpointing.load_state(ckpt_dir, latest, state)
        start_epoch = int(saved["epoch"])
        kept = [r for r in read_metrics(out_dir) if r["epoch"] <= start_epoch]
        distributed.barrier("fit-resume")  # every process read it first
        if primary:
            (out_dir / METRICS_FILE).write_text("".join(json.dumps(r) + "\n" for r in kept))
    state = replicate(state, mesh)
    last_epoch = config.epochs if stop_after_epoch is None else min(config.epochs,
                                                                    stop_after_epoch)
    for epoch in range(start_epoch, last_epoch):
        t0 = time.perf_counter()
        perm = epoch_permutation(n, config.seed, epoch)
        records: list[dict[str, np.ndarray]] = []
        pending: list[dict[str, Any]] = []
        bar = tqdm(total=steps_per_epoch, desc=f"{desc} {epoch + 1}/{config.epochs}",
                   disable=not (config.progress and primary), leave=False)
        for i in range(steps_per_epoch):
            idx = perm[i * config.batch_size:(i + 1) * config.batch_size]
            batch = take_batch(train_data, idx, mesh)
            state, metrics = train_step(state, batch)
            pending.append(metrics)
            if len(pending) >= config.log_every or i == steps_per_epoch - 1:
                fetched = jax.device_get(pending)
                records += fetched
                pending = []
                bar.update(len(fetched))
                bar.set_postfix(loss=f"{float(fetched[-1]['loss']):.4g}")
                check_nonfinite(int(state.num_skipped), int(state.step),
                                int(state.last_skipped),
                                max_fraction=config.max_nonfinite_fraction)
        bar.close()
        train_time = time.perf_counter() - t0
        record: dict[str, Any] = {"epoch": epoch + 1, "step": int(state.step)}
        record.update({f"train_{k}": v for k, v in _mean_metrics(records).items()})
        record["num_skipped"] = int(state.num_skipped)
        if eval_fn is not None:
            record.update({f"val_{k}": _to_float(v) for k, v in eval_fn(state, epoch).items()})
        record["train_time_s"] = train_time
        record["time_s"] = time.perf_counter() - t0
        if primary:  # every process holds the whole replicated state: one writer
            checkpointing.save(ckpt_dir, epoch + 1, state, {**run_meta, "epoch": epoch + 1},
                               keep=config.keep_checkpoints)
            with open(out_dir / METRICS_FILE, "a") as f:
                f.write(json.dumps(record) + "\n")
            tqdm.write(_log_line(desc, record, config.epochs))
    distributed.barrier("fit-end")  # metrics.jsonl complete for every reader
    return state, _history(read_metrics(out_dir))


def _log_line(desc: str, record: dict[str, Any], epochs: int) -> str:
    parts = [f"[{desc}] epoch {record['epoch']}/{epochs} step {record['step']}"]
    for k, v in record.items():
        if k in ("epoch", "step") or not isinstance(v, float):
            continue
        parts.append(f"{k}={v:.4g}")
    if record.get("num_skipped"):
        parts.append(f"skipped={record['num_skipped']}")
    return " ".join(parts)


# ----------------------------------------------------------------------------- eval


def batched_apply(
    fn: Callable[[Any], Any], data: Any, batch_size: int, mesh: Mesh
) -> Any:
    """Apply jitted `fn(batch) -> pytree of arrays with leading batch axis` over all of
    `data` (host pytree, leading axis N) in sharded batches of `batch_size`; the last batch
    is padded by repeating the final example and trimmed. Returns host numpy arrays with
    leading axis N. With several processes every process gets all N rows."""
    n = _num_examples(data)
    n_dev = mesh.devices.size
    bs = max(n_dev, int(math.ceil(batch_size / n_dev)) * n_dev)
    outs = []
    for start in range(0, n, bs):
        idx = np.minimum(np.arange(start, start + bs), n - 1)
        out = fn(take_batch(data, idx, mesh))
        if mesh.is_multi_process:  # rows live on every process: gather them to each
            out = multihost_utils.process_allgather(out, tiled=True)
        outs.append(jax.device_get(out))
    cat = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *outs)
    return jax.tree.map(lambda a: a[:n], cat)
