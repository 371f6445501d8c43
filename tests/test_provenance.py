"""Provenance of trained stages: reuse only when config and upstream hashes match."""

from __future__ import annotations

import dataclasses
import json

import jax
import pytest

from experiments.profiles import QUICK
from experiments.run import Stages, train_models
from flowplan_jax import provenance as prov
from flowplan_jax.data.dataset import DatasetConfig, load_dataset
from flowplan_jax.train.flow import FlowTrainConfig
from flowplan_jax.train.vae import VAETrainConfig

SMALL = dict(epochs=1, batch_size=16, num_layers=1, hidden=16, num_hidden_layers=2,
             num_components=4, context_dim=8, encoder_hidden=16, actor_hidden=8,
             num_samples=4, eval_samples=4, eval_scenes=4, progress=False)
TINY_VAE = VAETrainConfig(epochs=1, batch_size=32, conv_channels=(8, 8, 8), hidden=32,
                          progress=False)
TINY = dataclasses.replace(
    QUICK, vae=TINY_VAE, flowplan=FlowTrainConfig(variant="flowplan", **SMALL),
    naf=FlowTrainConfig(variant="naf", **SMALL), il=FlowTrainConfig(variant="il", **SMALL),
)
# The VAE and one flow on it (NAF and IL go through the same `Stages.flow`; CI time is short).
VARIANTS = ("flowplan",)
STAGES = ("vae", *VARIANTS)


def test_config_hash_ignores_progress_and_sees_everything_else():
    a = prov.config_hash(TINY_VAE)
    assert a == prov.config_hash(dataclasses.replace(TINY_VAE, progress=True))
    assert a != prov.config_hash(dataclasses.replace(TINY_VAE, epochs=2))
    assert a != prov.config_hash(dataclasses.replace(TINY_VAE, conv_channels=(8, 8, 16)))


def test_options_added_later_keep_old_hashes_at_their_old_value():
    # The fast profile's sigma-VAE config hashed to this before VAEConfig gained latent_gate /
    # prior_match_* (outputs/fast_run's provenance.json records it): at their ADDED_OPTIONS
    # value the new options leave the hash, and so the trained models, as they were.
    from experiments.profiles import FAST

    # output_match_weight and route_features were added later still, and the trained loss
    # now sets them (300, True): at their ADDED_OPTIONS values (0, False) the hash is the
    # old one, at the trained values a new model.
    old_vae = dataclasses.replace(FAST.vae, output_match_weight=0.0, route_features=False,
                                  steer_hold_speeds=None, steer_freeze_speeds=None)
    assert prov.config_hash(old_vae) == "c7fdc8083031275e"
    assert prov.config_hash(FAST.vae) != "c7fdc8083031275e"
    assert prov.config_hash(dataclasses.replace(old_vae, route_features=True)) != (
        "c7fdc8083031275e")
    for name in ("latent_gate", "prior_match_weight", "prior_match_bandwidth",
                 "output_match_weight", "route_features", "steer_hold_speeds",
                 "steer_hold_steps", "steer_freeze_speeds"):
        assert getattr(old_vae, name) == prov.ADDED_OPTIONS[name]
    # nested: the flows' cost config gained the road term (w_road = 0 in the paper's cost)
    assert prov.config_hash(FAST.naf) == "6dc25c9c5107ab90"
    assert FAST.naf.cost.w_road == prov.ADDED_OPTIONS["w_road"]
    assert prov.config_hash(
        dataclasses.replace(FAST.naf, cost=dataclasses.replace(FAST.naf.cost, w_road=1.0))
    ) != "6dc25c9c5107ab90"
    # any other value is a different config
    assert prov.config_hash(dataclasses.replace(old_vae, latent_gate=True)) != "c7fdc8083031275e"
    assert prov.config_hash(
        dataclasses.replace(old_vae, prior_match_weight=100.0)) != "c7fdc8083031275e"


def test_model_hash_and_decision(tmp_path):
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "vae_config.json").write_text("{}")
    h = prov.model_hash(folder)
    assert not prov.decide(folder, "c", None, marker="vae_config.json").reuse  # no record
    prov.write(folder, "vae", "c", None, "d")
    assert prov.model_hash(folder) == h  # the record is not part of the model
    assert prov.decide(folder, "c", None, "d", marker="vae_config.json").reuse
    assert prov.decide(folder, "c", None, None, marker="vae_config.json").reuse
    for args, why in [(("x", None, "d"), "config"), (("c", "u", "d"), "upstream"),
                      (("c", None, "e"), "data")]:
        d = prov.decide(folder, *args, marker="vae_config.json")
        assert not d.reuse and why in d.reason
    (folder / "vae_config.json").write_text('{"changed": 1}')
    assert "changed" in prov.decide(folder, "c", None, "d", marker="vae_config.json").reason


@pytest.fixture(scope="module")
def tiny_data():
    return load_dataset(None, DatasetConfig(synthetic_sizes=(64, 8, 8)), progress=False)


def _stages(tmp, data):
    example = jax.tree_util.tree_map(lambda a: a[0], data.test.scenes)
    return Stages(tmp / "models", data, example, resume=True, data_hash=data.data_hash)


def test_stages_reuse_when_hashes_match_and_retrain_downstream_of_a_changed_vae(
    tiny_data, tmp_path, capsys
):
    first = _stages(tmp_path, tiny_data)
    train_models(first, TINY, VARIANTS)
    assert {s: first.provenance[s]["action"] for s in STAGES} == dict.fromkeys(STAGES, "trained")
    vae_hash = first.provenance["vae"]["model_hash"]
    assert first.provenance["flowplan"]["upstream_hash"] == vae_hash
    assert first.provenance["vae"]["upstream_hash"] is None
    rec = json.loads((tmp_path / "models" / "flowplan" / "model" / prov.FILE).read_text())
    assert rec["config_hash"] == prov.config_hash(TINY.flowplan)
    assert rec["upstream_hash"] == vae_hash and rec["stage"] == "flowplan"

    again = _stages(tmp_path, tiny_data)
    train_models(again, TINY, VARIANTS)
    assert again.skipped == list(STAGES)
    assert {s: again.provenance[s]["action"] for s in STAGES} == dict.fromkeys(STAGES, "reused")
    capsys.readouterr()

    changed = dataclasses.replace(TINY, vae=dataclasses.replace(TINY_VAE, hidden=16))
    third = _stages(tmp_path, tiny_data)
    train_models(third, changed, VARIANTS)
    log = capsys.readouterr().out
    assert {s: third.provenance[s]["action"] for s in STAGES} == dict.fromkeys(STAGES, "trained")
    assert "vae: retraining: config changed" in log
    assert "flowplan: retraining: upstream model changed" in log
    assert third.provenance["flowplan"]["upstream_hash"] == third.provenance["vae"]["model_hash"]
    assert third.provenance["vae"]["model_hash"] != vae_hash
