"""Every command line: a user error is one `error:` line on stderr and exit 2; a traceback
only with `--debug` or for a genuine bug (`flowplan_jax.cli.main_guard`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from flowplan_jax import checkpoints
from flowplan_jax.cli import main_guard
from flowplan_jax.models import vae as V

REPO = Path(__file__).resolve().parents[1]


def _one_error_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


@main_guard
def _fake_main(argv=None) -> int:
    what = (argv or ["ok"])[0]
    if what == "value":
        raise ValueError("bad\nargument value")
    if what == "missing":
        open("/nonexistent/dir/file.json")
    if what == "bug":
        raise RuntimeError("a genuine bug")
    if what == "interrupt":
        raise KeyboardInterrupt
    return 0


def test_main_guard_user_errors_bugs_debug_interrupt(capsys):
    assert _fake_main(["ok"]) == 0
    assert _fake_main(["value"]) == 2
    assert _one_error_line(capsys.readouterr().err) == "error: bad argument value"
    assert _fake_main(["missing"]) == 2
    assert "/nonexistent/dir/file.json" in _one_error_line(capsys.readouterr().err)
    with pytest.raises(RuntimeError):  # a bug keeps its traceback
        _fake_main(["bug"])
    with pytest.raises(ValueError):
        _fake_main(["value", "--debug"])
    assert _fake_main(["interrupt"]) == 130
    assert capsys.readouterr().err.strip() == "interrupted"


def _main_of(module: str):
    import importlib

    mod = importlib.import_module(module if module != "flowplan_jax.data" else
                                  "flowplan_jax.data.__main__")
    return mod.main


@pytest.mark.parametrize("module,args", [
    ("flowplan_jax.data", ["stats", "--data", "/nonexistent/folder"]),
    ("flowplan_jax.data", ["plot", "--data", "/nonexistent/folder", "--out", "/tmp/x.png"]),
    ("experiments.evaluate", ["--checkpoint", "/nonexistent/run", "--out", "/tmp/x"]),
    ("experiments.closed_loop", ["--data", "/nonexistent/folder", "--out", "/tmp/x"]),
    ("experiments.run", ["--data", "/nonexistent/folder", "--out", "/tmp/x"]),
    ("flowplan_jax.plan", ["--scene", "a.xml:1", "--out", "/tmp/x.png"]),
    ("benchmarks.latency", ["--ns", "a,b"]),
    ("benchmarks.samples_per_budget", ["--ns", "1,x"]),
    ("benchmarks.costs", ["--json", "/tmp/x.json", "--repeats", "0"]),
])
def test_clis_print_one_error_line_and_exit_2(module, args, capsys):
    main = _main_of(module)
    assert main(args) == 2
    _one_error_line(capsys.readouterr().err)
    with pytest.raises((ValueError, OSError)):
        main([*args, "--debug"])


def test_python_m_exits_2_with_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "flowplan_jax.data", "stats", "--data", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 2
    assert "holds no *.xml" in _one_error_line(proc.stderr)


def test_plan_cli_with_a_damaged_model_names_the_file(data_dir, tmp_path, capsys):
    from flowplan_jax.plan import main

    norm = V.compute_normalizer(np.zeros((1, 1, 2)), np.zeros((1, 1, 3)))
    model = V.init_vae(V.VAEConfig(latent_dim=2), norm, key=jax.random.key(0))
    run = tmp_path / "run"
    folder = checkpoints.model_dir(run, "vae")
    checkpoints.save_model_dir(lambda d: V.save_vae(model, d), folder)
    arrays = folder / "vae_arrays.npz"
    arrays.write_bytes(arrays.read_bytes()[:3000])  # a model file cut short
    code = main(["--checkpoint", str(run), "--data", str(data_dir), "--scene",
                 "USA_US101-24_1_T-1.xml:14:30", "--out", str(tmp_path / "p.png")])
    assert code == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(arrays) in line and "retrain" in line
