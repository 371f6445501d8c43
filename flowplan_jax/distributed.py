"""Several JAX processes (one per host) training one model data-parallel.

    initialize(coordinator="10.0.0.1:1234", num_processes=2, process_id=0)  # explicit
    initialize(auto=True)             # SLURM / Open MPI / TPU: jax detects the rest
    initialize()                      # JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
                                      # JAX_PROCESS_ID from the environment, else no-op

`initialize` must run before the first JAX computation (the CLIs call it right after
parsing their flags). With one process, or with nothing configured, it does nothing and
every helper below degrades to the single-process behaviour (`is_primary()` is True,
`barrier` returns at once).

After it, `jax.devices()` lists every process's devices; `train.common.make_mesh` builds the
"data" mesh over all of them and each process feeds its own rows of every global batch.
On CPU the cross-process collectives are gloo over TCP (`jax_cpu_collectives_implementation`,
jax's default since 0.5.1; set here when a jax leaves it unset). Files (models, epoch
checkpoints, logs) are written by process 0 only, see `is_primary`; every process reads the
checkpoint a run resumes from (`train.common.fit`, with `barrier`s around the writes).
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import jax

__all__ = [
    "ENV_COORDINATOR",
    "ENV_NUM_PROCESSES",
    "ENV_PROCESS_ID",
    "add_distributed_flags",
    "barrier",
    "initialize",
    "initialize_from_args",
    "is_initialized",
    "is_primary",
    "process_count",
    "process_index",
]

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"  # read by jax.distributed.initialize as well
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
_BARRIER_COUNT: dict[str, int] = {}


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value.strip() == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer") from None


def is_initialized() -> bool:
    """True when `jax.distributed` is initialized (in this or a caller's code)."""
    return bool(jax.distributed.is_initialized())


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    auto: bool = False,
    local_device_ids: list[int] | None = None,
    timeout_s: int = 300,
) -> bool:
    """Join the processes of one job; return True when running multi-process.

    Args:
      coordinator: "HOST:PORT" of process 0 (its reachable address, not localhost, on a
        multi-host cluster); default `$JAX_COORDINATOR_ADDRESS`.
      num_processes, process_id: default `$JAX_NUM_PROCESSES`, `$JAX_PROCESS_ID`.
      auto: call `jax.distributed.initialize` even when the three are not all known, so jax
        detects them (SLURM, Open MPI, Cloud TPU; `cluster_detection_method` otherwise).
      local_device_ids: restrict this process to these local accelerators (default: jax's
        choice, e.g. one GPU per SLURM task).
      timeout_s: how long to wait for every process to connect.

    A no-op returning False when `num_processes` is 1, or when nothing is configured and
    `auto` is False. Raises ValueError on a partial or inconsistent configuration and
    RuntimeError when JAX already computed something in this process.
    """
    if is_initialized():
        return jax.process_count() > 1
    coordinator = coordinator or os.environ.get(ENV_COORDINATOR) or None
    num_processes = num_processes if num_processes is not None else _env_int(ENV_NUM_PROCESSES)
    process_id = process_id if process_id is not None else _env_int(ENV_PROCESS_ID)
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes must be >= 1, got {num_processes}")
    if num_processes == 1:
        return False
    given = {"coordinator": coordinator, "num_processes": num_processes,
             "process_id": process_id}
    if not auto:
        if all(v is None for v in given.values()):
            return False
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise ValueError(
                f"distributed: {', '.join(missing)} not set (flags --coordinator, "
                f"--num-processes, --process-id or ${ENV_COORDINATOR}, ${ENV_NUM_PROCESSES}, "
                f"${ENV_PROCESS_ID}); --distributed lets jax detect them on SLURM / MPI / TPU"
            )
    if process_id is not None and num_processes is not None and not (
        0 <= process_id < num_processes
    ):
        raise ValueError(f"process_id {process_id} not in [0, {num_processes})")
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("distributed.initialize must run before the first JAX computation")
    # CPU: cross-process collectives need an implementation; gloo (TCP, bundled with
    # jaxlib) is jax's default since 0.5.1, older versions default to none.
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        initialization_timeout=timeout_s,
    )
    return jax.process_count() > 1


def process_index() -> int:
    """This process's index (0 when single-process)."""
    return jax.process_index() if is_initialized() else 0


def process_count() -> int:
    """Number of processes (1 when single-process)."""
    return jax.process_count() if is_initialized() else 1


def is_primary() -> bool:
    """True on process 0, the one process that writes files and logs."""
    return process_index() == 0


def barrier(name: str, timeout_s: float = 7 * 24 * 3600.0) -> None:
    """Wait until every process reached `barrier(name)` (every process must call it the
    same number of times with the same names). A host-side barrier of the coordination
    service, not a device collective, so it may wait for hours (e.g. while process 0
    evaluates). No-op with one process."""
    if process_count() == 1:
        return
    from jax._src import distributed as _dist

    n = _BARRIER_COUNT.get(name, 0)
    _BARRIER_COUNT[name] = n + 1
    client = _dist.global_state.client
    assert client is not None
    client.wait_at_barrier(f"flowplan:{name}:{n}", int(timeout_s * 1000))


def add_distributed_flags(parser: argparse.ArgumentParser) -> None:
    """--distributed, --coordinator, --num-processes, --process-id (see `initialize`)."""
    g = parser.add_argument_group(
        "multi-process (one process per host; see README 'Scale out')")
    g.add_argument("--distributed", action="store_true",
                   help="join a multi-process job; unset values are detected by jax "
                        "(SLURM, Open MPI, TPU) or read from $JAX_COORDINATOR_ADDRESS, "
                        "$JAX_NUM_PROCESSES, $JAX_PROCESS_ID")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0 (with --num-processes and --process-id)")
    g.add_argument("--num-processes", type=int, default=None, metavar="K")
    g.add_argument("--process-id", type=int, default=None, metavar="I")


def initialize_from_args(args: Any) -> bool:
    """`initialize` from the flags of `add_distributed_flags`; without any of them the
    environment variables still apply (and nothing set: single-process)."""
    return initialize(args.coordinator, args.num_processes, args.process_id,
                      auto=bool(args.distributed))
