"""`viresad frontier`: each point is what `viresad replay` gives at that knob value."""

import csv
import json

import numpy as np
import pytest

pytest.importorskip("pyarrow")

from support.paths import DATA

from viresad.cli import main
from viresad.fleet.frontier import Point, compare, parse_knob
from viresad.params import FilterParams
from viresad.replay import replay, summarize
from viresad.trace import TraceError, read_trace

TRACE = DATA / "two-tier.csv"


def test_every_point_is_the_replay_at_that_knob_value(tmp_path, capsys):
    out = tmp_path / "fr"
    args = ["frontier", str(TRACE), "--filters", "kalman,adaptive,oracle", "--out", str(out)]
    assert main([*args, "--knob", "c=0.6:0.9:0.1"]) == 0
    assert "oracle: shortfall 0" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "frontier.csv").open()))
    trace = read_trace(TRACE)
    assert {r["filter"] for r in rows} == {"kalman", "adaptive", "oracle"}
    for r in rows:
        field = {"c": "c", "target": "target_exceedance"}[r["knob"]]
        params = FilterParams(**{field: float(r["value"])})
        run = replay(trace, r["filter"], lambda _, p=params: p)
        s = summarize(trace, run)
        assert float(r["slack"]) == pytest.approx(s.slack, rel=1e-12)
        assert float(r["shortfall"]) == pytest.approx(s.shortfall, abs=1e-15)
        deficit = np.maximum(trace.usage_pct - run.in_force, 0).sum() / trace.usage_pct.sum()
        assert float(r["cpu_deficit"]) == pytest.approx(deficit, rel=1e-12, abs=1e-15)
    kalman = [r for r in rows if r["filter"] == "kalman"]
    assert [float(r["value"]) for r in kalman] == [0.6, 0.7, 0.8, 0.9]
    adaptive = [r for r in rows if r["filter"] == "adaptive"]
    assert adaptive[0]["knob"] == "target" and len(adaptive) == 10  # its own knob
    assert all(float(r["shortfall"]) == 0 for r in rows if r["filter"] == "oracle")
    doc = json.loads((out / "frontier.json").read_text())
    assert len(doc["points"]) == len(rows) and str(TRACE) in doc["summary"]
    try:
        import matplotlib  # noqa: F401
    except ImportError:  # the plot extra: CSV, JSON and summary are written regardless
        assert not (out / "two-tier.png").exists()
    else:
        assert (out / "two-tier.png").stat().st_size > 1000
    assert "trace:" in (out / "summary.txt").read_text()


def test_compare_interpolates_at_common_slack_and_names_the_dominant():
    def pts(f, xs, ys):
        return [Point("t", f, "c", 0, 1, 0, 0, x, y, 0) for x, y in zip(xs, ys, strict=True)]

    doc = compare(
        pts("a", [0.1, 0.3], [0.2, 0.0])
        + pts("b", [0.0, 0.4], [0.5, 0.1])
        + pts("oracle", [0.05, 0.5], [0, 0])
    )
    levels = doc["levels"]
    assert levels[0]["slack"] == pytest.approx(0.1) and levels[-1]["slack"] == pytest.approx(0.3)
    assert levels[0]["shortfall"]["b"] == pytest.approx(0.4)  # 0.5 - 0.1 * (0.4 / 0.4)
    assert doc["dominates"] == ["a"] and doc["oracle_min_slack"] == 0.05


@pytest.mark.parametrize(
    ("knob", "message"),
    [
        ("c=0.9:0.5:0.1", "LO < HI"),
        ("q=0.1:0.2", "expected c=LO:HI:STEP"),
        ("c=0.5:x", "must be numbers"),
        ("c=0.5:0.9:0", "STEP must be > 0"),
    ],
)
def test_bad_knobs_are_refused(knob, message):
    with pytest.raises(TraceError, match=message):
        parse_knob(knob)


def test_a_knob_value_out_of_range_exits_2(tmp_path, capsys):
    args = ["frontier", str(TRACE), "--filters", "kalman", "--out", str(tmp_path / "o")]
    assert main([*args, "--knob", "c=0.5:1.5:0.5"]) == 2
    err = capsys.readouterr().err
    assert "c=1.5" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_a_wide_frontier_is_replayed_in_slices_of_domains(tmp_path, monkeypatch):
    import viresad.fleet.run as run
    from viresad.fleet.frontier import knob_for

    knobs = {"kalman": knob_for("kalman", parse_knob("c=0.6:0.9:0.1"))}
    whole = run.frontier_local(TRACE, ["kalman"], lambda _: FilterParams(), knobs)
    monkeypatch.setattr(run, "WIDE_DOMAINS", 4)  # one domain (of 2) per slice
    sliced = run.frontier_local(TRACE, ["kalman"], lambda _: FilterParams(), knobs)
    for a, b in zip(whole, sliced, strict=True):
        assert a.shortfall == b.shortfall and a.intervals == b.intervals
        assert a.slack == pytest.approx(b.slack, rel=1e-12)
