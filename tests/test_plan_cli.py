"""`python -m flowplan_jax.plan` on a real scene, and its argument errors."""

from __future__ import annotations

import pytest

from flowplan_jax.data.scenes import parse_scene_id
from flowplan_jax.plan import main


def test_parse_scene_id():
    assert parse_scene_id("USA_US101-24_1_T-1.xml:14:30") == ("USA_US101-24_1_T-1.xml", 14, 30)
    with pytest.raises(ValueError, match="FILE:VEHICLE:T0"):
        parse_scene_id("USA_US101-24_1_T-1.xml:14")
    with pytest.raises(ValueError, match="integers"):
        parse_scene_id("a.xml:x:3")


def test_cli_plans_a_real_scene_and_draws_it(data_dir, tmp_path, capsys):
    out = tmp_path / "plan.png"
    code = main([
        "--data", str(data_dir), "--scene", "USA_US101-24_1_T-1.xml:14:30", "--out", str(out),
        "--sampler", "fallback",
    ])
    text = capsys.readouterr().out
    assert code == 0, text
    assert out.stat().st_size > 10_000
    for term in ("progress", "centerline", "obstacle", "jerk", "twist"):
        assert term in text
    assert "safety fallback" in text


def test_cli_errors_name_the_problem(data_dir, tmp_path, capsys):
    png = str(tmp_path / "p.png")
    code = main(["--data", str(data_dir), "--scene", "nope.xml:1:2", "--out", png])
    assert code == 2
    assert "no file" in capsys.readouterr().err
    code = main(["--data", str(data_dir), "--scene", "USA_US101-24_1_T-1.xml:14:2",
                 "--out", str(tmp_path / "p.png"), "--sampler", "fallback"])
    assert code == 2  # t0 = 2 has no 2 s history
