"""Multi-process data parallelism (flowplan_jax.distributed + train.common).

The main test starts two CPU processes on localhost (one device each, gloo collectives)
that train the sigma-VAE for a few steps with `train.common.fit` on a tiny synthetic set,
and compares them with a third, independent single-process run of the same global batches.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from flowplan_jax import distributed

WORKER = textwrap.dedent(
    """
    import json, sys
    mode, port, pid, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    from flowplan_jax import distributed
    if mode == "dist":  # before any JAX computation
        assert distributed.initialize(f"127.0.0.1:{port}", 2, pid, timeout_s=60)
    import jax, jax.numpy as jnp, numpy as np
    from flowplan_jax.models.vae import (VAEConfig, _prepare, compute_normalizer, init_vae,
                                         sigma_vae_loss)
    from flowplan_jax.train import common as C
    vcfg = VAEConfig(latent_dim=3, conv_channels=(4, 4, 4), hidden=16)
    rng = np.random.default_rng(0)  # the whole set on every process
    n = 32
    x = rng.normal(0.0, [0.5, 0.02], (n, vcfg.horizon, 2)).astype(np.float32)
    c = rng.normal(0.0, 1.0, (n, vcfg.history, 3)).astype(np.float32)
    xs, cs = _prepare(jnp.asarray(x), jnp.asarray(c), vcfg)
    norm = compute_normalizer(np.asarray(xs), np.asarray(cs))
    k_init, k_state = jax.random.split(jax.random.PRNGKey(0))
    m0 = init_vae(vcfg, norm, key=k_init)
    opt = C.make_optimizer(C.OptimizerConfig(learning_rate=3e-3, warmup_steps=1,
                                             total_steps=8))

    def loss_fn(params, ms, batch, key):
        loss, (stats, metrics) = sigma_vae_loss(params, ms["batch_stats"], norm, batch["x"],
                                                batch["c"], vcfg, key=key)
        return loss, ({"batch_stats": stats}, metrics)

    mesh = C.make_mesh()  # every process's devices
    step = C.make_train_step(loss_fn, opt, mesh)
    st = C.create_train_state(m0.params, opt, key=k_state,
                              model_state={"batch_stats": m0.batch_stats})
    per_row = jax.jit(lambda b: {"s": b["x"].sum((1, 2)) + b["c"].sum((1, 2))})
    rows = {}

    def eval_fn(state, epoch):  # batched_apply: sharded batches, every row back on each
        rows["s"] = C.batched_apply(per_row, {"x": x, "c": c}, 6, mesh)["s"].tolist()
        return {"s": float(np.sum(rows["s"]))}

    loop = C.LoopConfig(epochs=2, batch_size=8, seed=5, progress=False)
    st, hist = C.fit(st, step, {"x": x, "c": c}, loop, out, mesh=mesh, eval_fn=eval_fn,
                     resume=False)
    params = jax.device_get({"params": st.params, "state": st.model_state})
    flat = {jax.tree_util.keystr(p): np.ravel(a).tolist()
            for p, a in jax.tree_util.tree_flatten_with_path(params)[0]}
    # train-mode batch norm over all rows: blind to the pre-norm conv biases (see the test)
    full, (_, full_m) = sigma_vae_loss(params["params"], params["state"]["batch_stats"], norm,
                                       x, c, vcfg, key=jax.random.PRNGKey(9))
    print("RESULT" + json.dumps({
        "processes": jax.process_count(), "devices": len(jax.devices()),
        "local": len(jax.local_devices()), "process": jax.process_index(),
        "loss": hist["train_loss"], "val_s": hist["val_s"], "rows": rows["s"],
        "step": int(st.step), "params": flat,
        "full": [float(full), float(full_m["mse"])]}), flush=True)
    """
)


TIMEOUT_S = 150.0  # all three runs together (about 40 s on 2 busy cores)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES,
                        distributed.ENV_PROCESS_ID, "XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"  # one CPU device per process
    # Compile fast (halves this test's CPU time); the same flag in every run compared.
    env["XLA_FLAGS"] = "--xla_backend_optimization_level=0"
    env["PYTHONPATH"] = str(Path(__file__).parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _result(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT")]
    assert lines, stdout[-2000:]
    return json.loads(lines[-1][len("RESULT"):])


def test_two_processes_match_one_process(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    port, env = _free_port(), _env()
    cmds = {
        "ref": ["ref", "0", "0", str(tmp_path / "ref")],
        "p0": ["dist", str(port), "0", str(tmp_path / "dist")],
        "p1": ["dist", str(port), "1", str(tmp_path / "dist")],
    }
    logs = {k: (tmp_path / f"{k}.out", tmp_path / f"{k}.err") for k in cmds}
    start = time.monotonic()
    procs = {}
    try:
        for k, a in cmds.items():  # output to files: a full pipe cannot stall a collective
            with open(logs[k][0], "w") as out, open(logs[k][1], "w") as err:
                procs[k] = subprocess.Popen([sys.executable, str(script), *a], env=env,
                                            stdout=out, stderr=err)
        for p in procs.values():  # one deadline for all: never hangs
            p.wait(timeout=max(1.0, TIMEOUT_S - (time.monotonic() - start)))
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    for k, p in procs.items():
        assert p.returncode == 0, (k, logs[k][1].read_text()[-3000:])
    res = {k: _result(logs[k][0].read_text()) for k in procs}
    ref, p0, p1 = res["ref"], res["p0"], res["p1"]
    assert (ref["processes"], ref["devices"]) == (1, 1)
    assert [(r["processes"], r["devices"], r["local"], r["process"]) for r in (p0, p1)] == [
        (2, 2, 1, 0), (2, 2, 1, 1)]
    # Both processes end with one replicated state and every gathered row.
    assert p0["loss"] == p1["loss"] and p0["params"] == p1["params"]
    assert p0["rows"] == p1["rows"]
    np.testing.assert_allclose(p0["rows"], ref["rows"], rtol=1e-6)
    # The same global batches as the single-process run (tolerance of the 2-device test).
    assert p0["step"] == ref["step"] == 8
    np.testing.assert_allclose(p0["loss"], ref["loss"], rtol=2e-3)
    # A conv bias in front of batch norm has a zero gradient up to rounding, which Adam
    # turns into lr-sized steps of either sign: those biases (and the running means that
    # absorb them) differ by up to lr * steps in any two runs that sum in another order;
    # they cancel in the output of train-mode batch norm: the loss over all rows below.
    free = [k for k in ref["params"] if re.search(r"Conv_\d+'\]\['bias'\]$|'mean'\]$", k)]
    assert len(free) == 2 * 2 * 3, free  # encoder + decoder, 3 convs, bias + running mean
    assert p0["params"].keys() == ref["params"].keys()
    for k in ref["params"]:
        if k not in free:
            np.testing.assert_allclose(p0["params"][k], ref["params"][k], rtol=2e-3,
                                       atol=1e-5, err_msg=k)
    np.testing.assert_allclose(p0["full"], ref["full"], rtol=2e-3)
    # One writer: each epoch once in metrics.jsonl and one checkpoint per epoch (process 0
    # writes state.npz + meta.json; nothing else, no temporary folder, is left behind).
    lines = (tmp_path / "dist" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["epoch"] for ln in lines] == [1, 2]
    ckpts = tmp_path / "dist" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["1", "2"]
    for step in ("1", "2"):
        assert sorted(p.name for p in (ckpts / step).iterdir()) == ["meta.json", "state.npz"]
    # The two-process checkpoint holds the state the processes ended with.
    with np.load(ckpts / "2" / "state.npz") as saved:
        assert int(saved[".step"]) == 8
        for k, v in p0["params"].items():
            name = ".params" + k[len("['params']"):] if k.startswith("['params']") else (
                ".model_state" + k[len("['state']"):])
            np.testing.assert_array_equal(np.ravel(saved[name]), np.float32(v), err_msg=k)


def test_initialize_is_a_noop_for_one_process(monkeypatch):
    for name in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES,
                 distributed.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    assert distributed.initialize() is False  # nothing configured
    assert distributed.initialize("127.0.0.1:1", 1, 0) is False  # one process
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "1")
    assert distributed.initialize() is False
    assert distributed.process_count() == 1 and distributed.is_primary()
    distributed.barrier("noop")  # returns at once


def test_initialize_rejects_partial_configuration(monkeypatch):
    for name in (distributed.ENV_COORDINATOR, distributed.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "2")
    with pytest.raises(ValueError, match="coordinator, process_id not set"):
        distributed.initialize()
    with pytest.raises(ValueError, match="not in"):
        distributed.initialize("127.0.0.1:1", 2, 2)
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "two")
    with pytest.raises(ValueError, match="not an integer"):
        distributed.initialize()


def test_cli_flags():
    parser = argparse.ArgumentParser()
    distributed.add_distributed_flags(parser)
    args = parser.parse_args([])
    assert not args.distributed and args.coordinator is None
    args = parser.parse_args(["--coordinator", "h:1", "--num-processes", "4",
                              "--process-id", "3"])
    assert (args.coordinator, args.num_processes, args.process_id) == ("h:1", 4, 3)
