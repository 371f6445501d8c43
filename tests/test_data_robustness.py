"""Bad files never cost a run: skipped scene files, self-healing caches, atomic writes.

A folder of two small real NGSIM files plus broken ones (a truncated copy, a non-CommonRoad
XML); caches go to a per-test folder (`FLOWPLAN_CACHE`).
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
from pathlib import Path

import numpy as np
import pytest

from flowplan_jax.data import __main__ as data_cli
from flowplan_jax.data.commonroad import CommonRoadError
from flowplan_jax.data.dataset import dataset_stats, load_dataset
from flowplan_jax.paths import atomic_replace_dir, atomic_write_bytes

SMALL = ("USA_US101-1_1_T-1.xml", "USA_US101-1_2_T-1.xml")  # the two smallest files
BAD = "USA_US101-9_1_T-1.xml"  # a truncated copy (own map id: its own split)


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("FLOWPLAN_CACHE", str(folder))
    return folder


@pytest.fixture()
def folder(tmp_path: Path, data_dir: Path) -> Path:
    out = tmp_path / "data"
    out.mkdir()
    for name in SMALL:
        shutil.copy(data_dir / name, out / name)
    text = (data_dir / SMALL[0]).read_bytes()
    (out / BAD).write_bytes(text[: len(text) // 2])
    return out


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning:")]


def test_bad_file_is_skipped_reported_and_cached(folder, cache, capsys):
    ds = load_dataset(folder, progress=False)
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and BAD in lines[0] and "truncated XML" in lines[0]
    assert [s["file"] for s in ds.skipped] == [BAD]
    assert "truncated XML" in ds.skipped[0]["error"]
    assert BAD not in ds.split_of and set(ds.split_of) == set(SMALL)
    assert sum(len(ds.split(s)) for s in ("train", "val", "test")) > 0
    stats = dataset_stats(ds)
    assert stats["skipped"] == ds.skipped and stats["files"] == 2

    again = load_dataset(folder, progress=False)
    assert again.from_cache and again.skipped == ds.skipped
    lines = _warnings(capsys.readouterr().err)
    assert len(lines) == 1 and BAD in lines[0]


def test_strict_refuses_fresh_and_cached(folder, cache):
    with pytest.raises(CommonRoadError, match=BAD):
        load_dataset(folder, progress=False, strict=True)
    load_dataset(folder, progress=False)  # cache it (skipping)
    with pytest.raises(CommonRoadError, match=BAD):
        load_dataset(folder, progress=False, strict=True)


def test_every_file_bad_or_not_commonroad_is_an_error(tmp_path, cache, data_dir, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "a.xml").write_text("<html><body>not a scenario</body></html>")
    (bad / "b.xml").write_bytes((data_dir / SMALL[0]).read_bytes()[:5000])
    with pytest.raises(CommonRoadError, match="none of the 2"):
        load_dataset(bad, progress=False)
    assert len(_warnings(capsys.readouterr().err)) == 2


def test_damaged_cache_is_reported_deleted_and_rebuilt(folder, cache, capsys):
    first = load_dataset(folder, progress=False)
    (npz,) = cache.glob("dataset-*.npz")
    npz.write_bytes(npz.read_bytes()[:1000])  # a copy cut short
    capsys.readouterr()
    healed = load_dataset(folder, progress=False)
    lines = _warnings(capsys.readouterr().err)
    assert any(npz.name in line and "rebuilding" in line for line in lines)
    assert not healed.from_cache
    np.testing.assert_array_equal(healed.train.scenes.expert.x, first.train.scenes.expert.x)
    assert load_dataset(folder, progress=False).from_cache  # the rebuilt file is whole


def test_damaged_digest_memo_heals(folder, cache, capsys):
    load_dataset(folder, progress=False)
    memo = cache / "file-digests.json"
    memo.write_text('{"trunc')
    capsys.readouterr()
    assert load_dataset(folder, progress=False).from_cache  # same data hash
    assert any(memo.name in line for line in _warnings(capsys.readouterr().err))
    assert isinstance(json.loads(memo.read_text()), dict)


def _writer(path: str, fill: int, times: int) -> None:
    for _ in range(times):
        atomic_write_bytes(path, bytes([fill]) * 2_000_000)


def test_concurrent_atomic_writes_never_interleave(tmp_path):
    path = tmp_path / "dataset-x.npz"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(str(path), fill, 8)) for fill in (1, 2)]
    for p in procs:
        p.start()
    seen = set()
    while any(p.is_alive() for p in procs):
        if path.is_file():
            data = path.read_bytes()
            assert len(data) == 2_000_000 and len(set(data)) == 1  # whole, one writer's
            seen.add(data[0])
    for p in procs:
        p.join()
        assert p.exitcode == 0
    assert set(path.read_bytes()) <= {1, 2}
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left over


def test_atomic_replace_dir_keeps_old_folder_when_interrupted(tmp_path):
    target = tmp_path / "model"
    atomic_replace_dir(lambda d: (d / "a.json").write_text("1"), target)

    def broken(d: Path) -> None:
        (d / "a.json").write_text("2")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_replace_dir(broken, target)
    assert (target / "a.json").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["model"]
    atomic_replace_dir(lambda d: (d / "b.json").write_text("3"), target)
    assert sorted(p.name for p in target.iterdir()) == ["b.json"]


def test_stats_cli_skips_reports_and_strict_exits_2(folder, cache, tmp_path, capsys):
    out = tmp_path / "stats.json"
    assert data_cli.main(["stats", "--data", str(folder), "--json", str(out)]) == 0
    stats = json.loads(out.read_text())
    assert [s["file"] for s in stats["skipped"]] == [BAD]
    capsys.readouterr()
    assert data_cli.main(["stats", "--data", str(folder), "--strict"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and BAD in err[0]


def test_stats_cli_bad_arguments_are_one_line(tmp_path, cache, capsys):
    for argv in (["stats", "--data", str(tmp_path / "nowhere")],
                 ["stats", "--data", str(tmp_path), "--max-files", "0"]):
        assert data_cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
    with pytest.raises(ValueError, match="does not exist"):
        data_cli.main(["stats", "--data", str(tmp_path / "nowhere"), "--debug"])


def test_closed_loop_episodes_skip_a_bad_file(folder, data_dir, capsys):
    from experiments.closed_loop import select_episodes
    from flowplan_jax.sim import replay

    bad = folder / "USA_US101-1_3_T-1.xml"  # same map id as the good files: same split
    bad.write_text("<commonRoad timeStepSize='0.1'><lanelet id='1'></lanelet></commonRoad>")
    (folder / BAD).unlink()
    skipped: list[dict] = []
    _, metas = select_episodes(folder, "train", 2, replay.SimConfig(), skipped=skipped)
    assert [s["file"] for s in skipped] == [bad.name] and "leftBound" in skipped[0]["error"]
    assert metas and {m["file"] for m in metas} <= set(SMALL)
    assert any(bad.name in line for line in _warnings(capsys.readouterr().err))
    with pytest.raises(CommonRoadError, match=bad.name):
        select_episodes(folder, "train", 2, replay.SimConfig(), strict=True)
