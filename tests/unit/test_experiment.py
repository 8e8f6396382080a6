"""`viresad experiment` on the simulated host: the paper's table, deterministic per seed."""

import csv
import json
from dataclasses import replace

import pytest

from viresad.cli import main
from viresad.lab.experiment import parse_sweep, run_controller
from viresad.lab.reproduction import paper_params
from viresad.lab.results import SLO_S, slo_obedience, summarize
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
    p = paper_params()
    _, static = run_controller("static", "wl1", 1, p)
    _, oracle = run_controller("oracle", "wl1", 1, p)
    _, kalman = run_controller("kalman", "wl1", 1, p)
    assert static.allocation_pct == {"web": 100.0, "db": 100.0}
    assert static.slo_obedience >= 0.97
    # perfect prediction: SLO at least the filter's, at about the same allocation
    assert oracle.slo_obedience >= kalman.slo_obedience
    assert oracle.mean_mrt_s < kalman.mean_mrt_s
    assert abs(oracle.allocation_pct["web"] - kalman.allocation_pct["web"]) < 5
    assert kalman.allocation_pct["web"] < static.allocation_pct["web"]


def test_rows_follow_the_paper_definitions():
    rows, s = run_controller("mcckf", "wl2", 3, FilterParams())
    assert len(rows) == 50  # 250 s of 5-s windows
    windows = [r["mrt_s"] for r in rows]
    done = [r["completed_requests"] for r in rows]
    within = sum(d for d, w in zip(done, windows, strict=True) if w <= SLO_S)
    assert s.slo_obedience == pytest.approx(within / sum(done))  # request-weighted
    assert s.slo_windows == pytest.approx(sum(w <= SLO_S for w in windows) / len(windows))
    assert s.mean_mrt_s == pytest.approx(sum(windows) / len(windows))
    assert s.completed_requests == pytest.approx(sum(done))
    # the client steps of WL2: 700 clients, 1,200 in samples 10-25 and 30-45
    assert rows[5]["clients"] == 700 and rows[15]["clients"] == 1200
    # WL2 asks more than the web tier serves in its steps: some of them are at the cap
    saturated = [r["saturated"] for r in rows]
    assert set(saturated) <= {0.0, 1.0} and any(saturated[10:25]) and any(saturated[30:45])


def test_the_allocation_is_the_cap_in_force_second_by_second():
    """The guard's reflex raises a cap within an interval: the row's allocation is the mean
    cap in force over its seconds, not the one written at its start."""
    reflex = FilterParams(filter="kalman", guard="probe", guard_reflex_polls=1)
    rows, _ = run_controller("kalman", "wl1", 1, reflex)
    above = [r for r in rows if r["web_usage_pct"] > r["web_allocation_pct"] + 1e-9]
    assert not above  # the usage never passes the cap that was in force
    rows_off, _ = run_controller("kalman", "wl1", 1, replace(reflex, guard_reflex_polls=0))
    caps = [r["web_allocation_pct"] for r in rows_off]
    assert all(c == int(c) for c in caps)  # without the reflex: the written whole percent
    assert any(c != int(c) for c in (r["web_allocation_pct"] for r in rows))  # raised within


def row(mrt_s, done, web=50.0):
    return {
        "completed_requests": done,
        "mrt_s": mrt_s,
        "web_usage_pct": web,
        "web_allocation_pct": 80.0,
        "db_usage_pct": 10.0,
        "db_allocation_pct": 20.0,
    }


def test_slo_obedience_is_request_weighted_on_a_hand_made_example():
    # 3 windows: 100 requests at 0.2 s, 300 at 0.9 s, 600 at exactly 0.5 s (within: <=)
    rows = [row(0.2, 100), row(0.9, 300), row(0.5, 600)]
    assert slo_obedience(rows) == pytest.approx(700 / 1000)
    s = summarize("x", rows)
    assert s.slo_obedience == pytest.approx(0.7)
    assert s.slo_windows == pytest.approx(2 / 3)  # the per-window share differs
    assert s.mean_mrt_s == pytest.approx((0.2 + 0.9 + 0.5) / 3)
    assert s.usage_pct["web"] == 50.0 and s.allocation_pct["web"] == 80.0
    # a window without a measured mRT counts as outside the SLO; no requests: nan
    assert slo_obedience([row(float("nan"), 50), row(0.1, 50)]) == pytest.approx(0.5)
    assert slo_obedience([row(0.1, 0)]) != slo_obedience([row(0.1, 0)])


def test_mimo_runs_one_group_with_theta_01():
    p = FilterParams()
    _, siso = run_controller("hinf", "wl1", 1, p)
    _, mimo = run_controller("hinf", "wl1", 1, p, mimo=True)
    assert mimo != siso  # theta 0.1 and eq. (covariance) instead of the SISO theta 0.7
    _, theta7 = run_controller("hinf", "wl1", 1, p, mimo=True, group_theta=0.7)
    assert theta7 != mimo and theta7.mean_mrt_s > mimo.mean_mrt_s  # the group's own theta
    _, static = run_controller("static", "wl1", 1, p, mimo=True)
    assert static == run_controller("static", "wl1", 1, p)[1]  # no filter, nothing to group


def test_parse_sweep():
    assert parse_sweep("theta=0.1:0.9:0.2") == ("theta", (0.1, 0.3, 0.5, 0.7, 0.9))
    assert parse_sweep("c=0.7,0.8,0.9,0.95") == ("c", (0.7, 0.8, 0.9, 0.95))
    assert parse_sweep("window=3:10:1")[1] == tuple(float(v) for v in range(3, 11))
    for bad in ("theta", "psi=1,2", "c=0.9:0.7:0.1", "c=a,b", "c=0.1:0.2:0"):
        with pytest.raises(ValueError, match="--sweep"):
            parse_sweep(bad)


def test_sweep_and_mimo_flags(tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["experiment", "--filters", "kalman", "--sweep", "c=0.7,0.95", "--out", str(out)]
    assert main([*args, "--clients", "1000", "--static-clients"]) == 0
    text = capsys.readouterr().out
    assert "sweep of c" in text and "1000 static clients" in text
    rows = list(csv.DictReader((out / "fig6-c.csv").open()))
    assert [r["c"] for r in rows] == ["0.7", "0.95"]
    assert float(rows[1]["mean_mrt_s"]) > float(rows[0]["mean_mrt_s"])
    assert main(["experiment", "--filters", "hinf", "--mimo"]) == 0
    assert "MIMO" in capsys.readouterr().out
    assert main(["experiment", "--sweep", "psi=1"]) == 2
    assert main(["experiment", "--clients", "1000"]) == 2  # without --static-clients


def test_the_testbed_refuses_a_sweep_before_looking_for_the_testbed(capsys):
    args = ["experiment", "--backend", "cgroup", "--filters", "kalman", "--sweep", "c=0.7,0.9"]
    assert main(args) == 2
    assert "--sweep runs on the simulated host only" in capsys.readouterr().err


def test_outputs_written(tmp_path, capsys):
    out = tmp_path / "exp"
    assert (
        main(["experiment", "--filters", "kalman,oracle", "--repeat", "2", "--out", str(out)]) == 0
    )
    table = capsys.readouterr().out
    assert "kalman" in table and "±" in table and "SLO windows" in table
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
