"""`viresad experiment` on the simulated host: the paper's table, deterministic per seed."""

import csv
import json

import pytest

from viresad.cli import main
from viresad.lab.experiment import run_controller
from viresad.lab.results import SLO_S
from viresad.params import FilterParams


def test_same_seed_same_table_other_seed_differs(capsys):
    args = ["experiment", "--workload", "wl1", "--filters", "kalman,last"]
    main(args)
    first = capsys.readouterr().out
    main(args)
    assert capsys.readouterr().out == first
    main([*args, "--seed", "2"])
    assert capsys.readouterr().out != first


def test_static_oracle_and_filters_order():
    p = FilterParams()
    _, static = run_controller("static", "wl1", 1, p)
    _, oracle = run_controller("oracle", "wl1", 1, p)
    _, kalman = run_controller("kalman", "wl1", 1, p)
    assert static.allocation_pct == {"web": 100.0, "db": 100.0}
    assert static.slo_obedience == 1.0
    # perfect prediction: SLO at least the filter's, at about the same allocation
    assert oracle.slo_obedience >= kalman.slo_obedience
    assert oracle.mean_mrt_s < kalman.mean_mrt_s
    assert abs(oracle.allocation_pct["web"] - kalman.allocation_pct["web"]) < 5
    assert kalman.allocation_pct["web"] < static.allocation_pct["web"]


def test_rows_follow_the_paper_definitions():
    rows, s = run_controller("mcckf", "wl2", 3, FilterParams())
    assert len(rows) == 50  # 250 s of 5-s windows
    windows = [r["mrt_s"] for r in rows]
    assert s.slo_obedience == pytest.approx(sum(w < SLO_S for w in windows) / len(windows))
    assert s.mean_mrt_s == pytest.approx(sum(windows) / len(windows))
    # the client steps of WL2: 700 clients, 1,200 in samples 10-25 and 30-45
    assert rows[5]["clients"] == 700 and rows[15]["clients"] == 1200


def test_outputs_written(tmp_path, capsys):
    out = tmp_path / "exp"
    assert (
        main(["experiment", "--filters", "kalman,oracle", "--repeat", "2", "--out", str(out)]) == 0
    )
    table = capsys.readouterr().out
    assert "kalman" in table and "±" in table
    rows = list(csv.DictReader((out / "kalman.csv").open()))
    assert {r["run"] for r in rows} == {"0", "1"} and len(rows) == 100
    summary = json.loads((out / "oracle.json").read_text())
    assert len(summary) == 2 and summary[0]["controller"] == "oracle"
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert not (out / "kalman.png").exists()
    else:
        assert (out / "kalman.png").stat().st_size > 10_000


def test_bad_arguments_exit_2(capsys):
    assert main(["experiment", "--filters", "kalman,psychic"]) == 2
    assert "psychic" in capsys.readouterr().err
    assert main(["experiment", "--repeat", "0"]) == 2
