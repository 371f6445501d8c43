"""Which config and which upstream model produced a trained model folder.

A trained model folder `STAGE/model/` holds `provenance.json`:

    {"stage": "flowplan", "config_hash": "...", "upstream_hash": "..." | null,
     "data_hash": "..." | null, "model_hash": "..."}

- `config_hash`: sha256 of the training config (`config_hash`), settings that do not change
  the model (progress bars) left out, and so are options added after models were trained
  while they hold the value that reproduces the earlier model (`ADDED_OPTIONS`): adding an
  option to a config does not invalidate every trained model;
- `upstream_hash`: the `model_hash` of the model this one was trained on (the sigma-VAE of a
  flow), null for a VAE;
- `data_hash`: the dataset's hash (null when unknown);
- `model_hash`: sha256 over the folder's files (names and bytes, `provenance.json` left out),
  so a model's own hash is what its downstream stages record as their upstream.

`decide(folder, ...)` says whether a stage may be reused: only when its model folder exists
and all three recorded hashes match; anything else (no record: a folder from before
provenance, another config, a retrained upstream) means retrain, with the reason.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, NamedTuple

from flowplan_jax.paths import atomic_write_json

__all__ = [
    "ADDED_OPTIONS",
    "FILE",
    "PENDING_FILE",
    "Decision",
    "config_hash",
    "decide",
    "model_hash",
    "read",
    "write",
]

FILE = "provenance.json"
PENDING_FILE = "provenance_pending.json"  # in the stage folder while a stage trains
_COSMETIC = ("progress",)
# Options added to a training config after models were trained with it, each with the value
# that trains the earlier model; at that value the option is left out of the hash. Append
# only (a name's value here must never change).
ADDED_OPTIONS: dict[str, Any] = {
    # models.vae.VAEConfig / train.vae.VAETrainConfig (issue 12)
    "latent_gate": False,
    "prior_match_weight": 0.0,
    "prior_match_bandwidth": 3.0,
    "output_match_weight": 0.0,
    "route_features": False,
    # costs.CostConfig, nested in the flow configs (issue 13's road term)
    "w_road": 0.0,
    # models.flow_setup.FlowArchitecture (issue 12: a longitudinal latent coordinate)
    "accel_offset": 0.0,
    "road_half_width": 1.0,
    # models.vae.VAEConfig / train.vae.VAETrainConfig: the low-speed steering hold (issue 12)
    "steer_hold_speeds": None,
    "steer_hold_steps": 5,
    # the low-speed steering freeze (issue 12)
    "steer_freeze_speeds": None,
}


def _is_added_default(name: str, value: Any) -> bool:
    return name in ADDED_OPTIONS and value == ADDED_OPTIONS[name]


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)
                if not _is_added_default(f.name, getattr(x, f.name))}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in sorted(x.items())}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float | int | str | bool) or x is None:
        return x
    return repr(x)


def config_hash(config: Any) -> str:
    """sha256 (16 hex digits) of a training config (dataclass or dict), cosmetic fields
    (`progress`) and options at their `ADDED_OPTIONS` value (at any depth: a flow config's
    nested cost config too) left out."""
    d = _jsonable(config)
    if isinstance(d, dict):
        d = {k: v for k, v in d.items() if k not in _COSMETIC and not _is_added_default(k, v)}
    text = json.dumps(d, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def model_hash(folder: str | Path) -> str:
    """sha256 (16 hex digits) over the files of a model folder (relative names and bytes),
    `provenance.json` excluded."""
    folder = Path(folder)
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != FILE):
        h.update(str(path.relative_to(folder)).encode() + b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def read(folder: str | Path) -> dict[str, Any] | None:
    """The record of a model folder (None when absent or unreadable)."""
    path = Path(folder) / FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write(
    folder: str | Path,
    stage: str,
    cfg_hash: str,
    upstream_hash: str | None,
    data_hash: str | None = None,
) -> dict[str, Any]:
    """Record how the model in `folder` was made (its `model_hash` computed here)."""
    record = {
        "stage": stage,
        "config_hash": cfg_hash,
        "upstream_hash": upstream_hash,
        "data_hash": data_hash,
        "model_hash": model_hash(folder),
    }
    atomic_write_json(Path(folder) / FILE, record)
    return record


class Decision(NamedTuple):
    reuse: bool
    reason: str  # why not (empty when reused)
    record: dict[str, Any] | None


def decide(
    folder: str | Path,
    cfg_hash: str,
    upstream_hash: str | None,
    data_hash: str | None = None,
    *,
    marker: str,
) -> Decision:
    """May the model in `folder` (whose file `marker` shows it is complete) be reused for a
    stage with these hashes? A `data_hash` of None on either side is not compared."""
    folder = Path(folder)
    if not (folder / marker).is_file():
        return Decision(False, "no trained model", None)
    rec = read(folder)
    if rec is None:
        return Decision(False, f"no {FILE} in {folder} (trained before provenance)", None)
    if rec.get("config_hash") != cfg_hash:
        return Decision(False, f"config changed ({rec.get('config_hash')} -> {cfg_hash})", rec)
    if rec.get("upstream_hash") != upstream_hash:
        return Decision(
            False, f"upstream model changed ({rec.get('upstream_hash')} -> {upstream_hash})",
            rec,
        )
    if data_hash is not None and rec.get("data_hash") not in (None, data_hash):
        return Decision(False, f"data changed ({rec.get('data_hash')} -> {data_hash})", rec)
    if rec.get("model_hash") != model_hash(folder):
        return Decision(False, "model files changed since they were recorded", rec)
    return Decision(True, "", rec)
