"""The README's "Planning from your own JAX code" example runs as written.

The code block is taken from README.md itself and executed with tiny random models saved
into a temporary run folder; the only change is the checkpoint path.
"""

from __future__ import annotations

import re
from pathlib import Path

import jax
import numpy as np

from flowplan_jax.checkpoints import init_planner_params, model_dir, save_model_dir
from flowplan_jax.models.flow import save_flow_model
from flowplan_jax.models.vae import save_vae

README = Path(__file__).parents[1] / "README.md"
SECTION = "## Planning from your own JAX code"
CHECKPOINT = "outputs/paper/models"
TINY = {"hidden": 16, "num_layers": 1, "num_hidden_layers": 1, "num_components": 2,
        "context_dim": 8, "encoder_hidden": 16, "actor_hidden": 8}


def readme_example() -> str:
    text = README.read_text()
    assert SECTION in text, f"README.md lacks the section {SECTION!r}"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, f"no python code block under {SECTION!r}"
    return blocks[0]


def test_readme_planner_example_runs_as_written(tmp_path):
    code = readme_example()
    assert code.count(f'"{CHECKPOINT}"') == 1, "the example loads from one checkpoint path"
    assert "make_scene(" in code and "load_planner_params(" in code
    params = init_planner_params(key=jax.random.key(0), flow_config=TINY)
    run = tmp_path / "models"
    save_model_dir(lambda d: save_vae(params.vae, d), model_dir(run, "vae"))
    save_model_dir(lambda d: save_flow_model(params.flowplan, d), model_dir(run, "flowplan"))
    namespace: dict = {}
    exec(compile(code.replace(CHECKPOINT, str(run)), str(README), "exec"), namespace)
    result = namespace["result"]
    assert np.all(np.isfinite(np.asarray(result.trajectory.xy)))
    assert np.isfinite(float(result.cost))
    assert namespace["obs"].actor_mask.sum() == 2
