"""Azure public VM trace and Bitbrains readers, on the synthetic files of tests/data/."""

import numpy as np
import pytest

pytest.importorskip("pyarrow")

import pyarrow.parquet as pq
from support.paths import DATA

from viresad.fleet.formats import convert_azure, convert_bitbrains, main
from viresad.fleet.run import replay_local
from viresad.params import FilterParams

AZURE = DATA / "azure"


def _readings():
    rows = [line.split(",") for line in (AZURE / "vm_cpu_readings-file-1-of-1.csv").open()]
    return [(float(t), vm, float(mn), float(mx), float(avg)) for t, vm, mn, mx, avg in rows]


def test_azure_percent_of_the_vm_becomes_percent_of_one_cpu(tmp_path):
    written, skipped = convert_azure(
        [AZURE / "vm_cpu_readings-file-1-of-1.csv"], AZURE / "vmtable.csv", tmp_path / "az", 3
    )
    readings = _readings()
    assert skipped == sum(vm in ("orphanvm", "notinthetable") for _, vm, *_ in readings)
    assert written == len(readings) - skipped
    table = pq.read_table(tmp_path / "az").to_pylist()
    got = {(r["domain"], r["time"]): r for r in table}
    cores = {line.split(",")[0]: line.split(",")[9] for line in (AZURE / "vmtable.csv").open()}
    for t, vm, _mn, mx, avg in readings:
        if vm in ("orphanvm", "notinthetable"):
            assert (vm, t) not in got
            continue
        n = float(cores[vm].lstrip(">"))
        assert got[(vm, t)]["usage"] == pytest.approx(avg * n)
        assert got[(vm, t)]["usage_max"] == pytest.approx(mx * n)
    # each part holds whole VMs: the dataset replays part by part
    result = replay_local(tmp_path / "az", ["kalman"], lambda _: FilterParams(a_max=2400.0))
    assert result.domains == 3 and result.summaries[0].intervals == written


def test_bitbrains_usage_is_mhz_over_one_cores_capacity(tmp_path):
    out = tmp_path / "bb.parquet"
    assert convert_bitbrains(DATA / "bitbrains", out) == 20
    table = pq.read_table(out)
    assert table.column("domain").to_pylist() == ["1"] * 10 + ["2"] * 10
    src = (DATA / "bitbrains" / "1.csv").read_text().splitlines()[1].split(";\t")
    cores, capacity, used = float(src[1]), float(src[2]), float(src[3])
    assert table.column("usage")[0].as_py() == pytest.approx(used / (capacity / cores) * 100)
    assert np.all(np.isnan(table.column("usage_max").to_numpy()))


def test_not_a_bitbrains_file_is_one_line(tmp_path, capsys):
    (tmp_path / "1.csv").write_text("a;b\n1;2\n")
    assert main(["bitbrains", str(tmp_path), "--out", str(tmp_path / "o.parquet")]) == 2
    err = capsys.readouterr().err
    assert "not a Bitbrains VM file" in err and err.count("\n") == 1
