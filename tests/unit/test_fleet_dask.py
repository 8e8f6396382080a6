"""`--engine dask` on a LocalCluster of 2 workers: the local engine's results, exactly."""

import json

import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("distributed")

from viresad.cli import main
from viresad.fleet.generate import write as generate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    generate(root / "in", domains=120, intervals=96, seed=7, part_domains=40)
    return root


def test_dask_replay_equals_local(dataset, capsys):
    flags = ["--compare", "kalman,adaptive,oracle", "--format", "json"]
    assert main(["replay", str(dataset / "in"), *flags, "--out", f"{dataset / 'local'}/"]) == 0
    local = json.loads(capsys.readouterr().out)
    args = ["replay", str(dataset / "in"), *flags, "--engine", "dask", "--workers", "2"]
    assert main([*args, "--out", f"{dataset / 'dask'}/"]) == 0
    dask = json.loads(capsys.readouterr().out)
    assert dask == local and dask["domains"] == 120
    names = sorted(p.name for p in (dataset / "local").iterdir())
    assert names == sorted(p.name for p in (dataset / "dask").iterdir()) and len(names) == 3
    for name in names:  # the same rows, the same bytes
        assert (dataset / "local" / name).read_bytes() == (dataset / "dask" / name).read_bytes()


def test_dask_frontier_equals_local(dataset, capsys):
    base = ["frontier", str(dataset / "in"), "--filters", "kalman,oracle", "--format", "json"]
    assert main([*base, "--knob", "c=0.6:0.9:0.1", "--out", str(dataset / "fl")]) == 0
    local = json.loads(capsys.readouterr().out)
    dask_args = [*base, "--knob", "c=0.6:0.9:0.1", "--engine", "dask"]
    assert main([*dask_args, "--out", str(dataset / "fd")]) == 0
    assert json.loads(capsys.readouterr().out) == local
    assert (dataset / "fl" / "frontier.csv").read_bytes() == (
        dataset / "fd" / "frontier.csv"
    ).read_bytes()


def test_a_bad_part_is_one_line_and_nothing_is_written(dataset, capsys):
    bad = dataset / "bad"
    bad.mkdir()
    (bad / "part-00000.parquet").write_bytes(b"not parquet")
    out = dataset / "bad-out"
    assert main(["replay", str(bad), "--engine", "dask", "--out", f"{out}/"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("viresad: error: ") and err.count("\n") == 1
    assert not out.exists() and not [p for p in dataset.iterdir() if "bad-out" in p.name]


def test_dask_reads_a_dataset_by_url(dataset, capsys):
    flags = ["--compare", "kalman", "--format", "json"]
    assert main(["replay", str(dataset / "in"), *flags]) == 0
    local = json.loads(capsys.readouterr().out)
    assert main(["replay", f"file://{dataset / 'in'}", *flags, "--engine", "dask"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["filters"] == local["filters"] and got["domains"] == 120
