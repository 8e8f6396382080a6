import csv
import gzip
import json
import os
import stat
import subprocess
import sys
import threading

import numpy as np
import pytest
from support.bad_inputs import BAD_REPLAYS, BAD_TRACES, GOOD_TRACES
from support.paths import DATA

from viresad.cli import main
from viresad.filters.reference import ScalarFilter
from viresad.params import FilterParams
from viresad.replay import replay, summarize
from viresad.trace import TraceError, read_trace

TRACE = DATA / "two-tier.csv"


def test_replay_matches_reference_and_out_csv(tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert main(["replay", str(TRACE), "--filter", "mcckf", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["time", "domain", "usage", "prediction", "allocation"]
    trace = read_trace(TRACE)
    assert [r["domain"] for r in rows] == list(trace.domain)  # input order
    ref = {d: ScalarFilter(FilterParams(filter="mcckf")) for d in ("web", "db")}
    for r in rows:
        pred, alloc = ref[r["domain"]].step(float(r["usage"]))
        assert float(r["prediction"]) == pytest.approx(pred, abs=1e-5)
        assert float(r["allocation"]) == pytest.approx(alloc, abs=1e-5)
    assert "mcckf" in capsys.readouterr().out


def test_summary_definitions():
    trace = read_trace(TRACE)
    run = replay(trace, "last", lambda _: FilterParams())
    s = summarize(trace, run)
    # allocation in force for a domain's first interval is a(1) = a_max
    first = next(i for i, d in enumerate(trace.domain) if d == "web")
    assert run.in_force[first] == 100.0
    assert s.intervals == len(trace)
    assert s.slack == pytest.approx(1 - trace.usage_pct.sum() / run.in_force.sum())
    assert s.shortfall == pytest.approx(np.mean(trace.usage_pct > run.in_force))
    assert 0 < s.shortfall < 1


def test_compare_json_with_oracle(capsys):
    filters = "kalman,hinf,mcckf,last,oracle"
    assert main(["replay", str(TRACE), "--compare", filters, "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    by = {f["filter"]: f for f in doc["filters"]}
    assert set(by) == {"kalman", "hinf", "mcckf", "last", "oracle"}
    assert by["oracle"]["shortfall"] == 0.0
    assert by["kalman"]["shortfall"] > 0.0
    assert doc["domains"] == 2


def test_flags_override_config(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("controller:\n  filter: kalman\n  c: 0.5\n")
    main(["replay", str(TRACE), "--config", str(cfg), "--format", "json"])
    a = json.loads(capsys.readouterr().out)["filters"][0]
    main(["replay", str(TRACE), "--config", str(cfg), "--c", "0.9", "--format", "json"])
    b = json.loads(capsys.readouterr().out)["filters"][0]
    assert a["mean_allocation_pct"] > b["mean_allocation_pct"]


def test_mimo_group_flag_runs(capsys):
    args = ["--group", "app=web,db", "--filter", "hinf", "--format", "json"]
    assert main(["replay", str(TRACE), *args]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["filters"][0]["intervals"] == 80


def test_invalid_parameter_is_named(capsys):
    assert main(["replay", str(TRACE), "--filter", "hinf", "--theta", "1.5"]) == 2
    err = capsys.readouterr().err
    assert "--theta" in err and "1/v" in err
    assert main(["replay", str(TRACE), "--c", "0"]) == 2
    assert "--c" in capsys.readouterr().err


@pytest.mark.parametrize(("text", "message"), BAD_TRACES)
def test_malformed_trace_exits_2_and_writes_nothing(tmp_path, capsys, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    out = tmp_path / "out.csv"
    assert main(["replay", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [path]  # no temp file left either


@pytest.mark.parametrize(("name", "data", "flags", "message"), BAD_REPLAYS)
def test_corrupt_gzip_and_huge_flags_exit_2_in_one_line(
    tmp_path, capsys, name, data, flags, message
):
    path = tmp_path / name
    path.write_bytes(data)
    out = tmp_path / "out.csv"
    assert main(["replay", str(path), *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert err.count("\n") == 1 and err.startswith("viresad: error: ")  # one line, no traceback
    assert not out.exists() and sorted(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize("data", GOOD_TRACES)
def test_a_bom_and_crlf_line_ends_are_accepted(tmp_path, data):
    for name, blob in (("t.csv", data), ("t.csv.gz", gzip.compress(data))):
        path = tmp_path / name
        path.write_bytes(blob)
        trace = read_trace(path)
        assert trace.domain == ("a", "a") and trace.usage_pct.tolist() == [3.0, 4.0]
        assert main(["replay", str(path), "--out", str(tmp_path / "out.csv")]) == 0


def test_a_run_that_overflows_is_refused_not_written(tmp_path, capsys, monkeypatch):
    import viresad.trace as trace_module

    monkeypatch.setattr(trace_module, "MAX_USAGE_PCT", float("inf"))  # past the reader's guard
    path = tmp_path / "t.csv"
    path.write_text("time,domain,usage\n5,a,3\n10,a,1.7e308\n15,a,-0\n20,a,1.7e308\n")
    out = tmp_path / "out.csv"
    with np.errstate(all="ignore"):
        assert (
            main(["replay", str(path), "--filter", "kalman", "--window", "2", "--out", str(out)])
            == 2
        )
    err = capsys.readouterr().err
    assert "computed a non-finite value" in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("name", ["t.csv", "t.csv.gz"])
def test_a_fifo_or_a_directory_as_trace_is_refused_without_blocking(tmp_path, capsys, name):
    fifo = tmp_path / name
    os.mkfifo(fifo)
    codes: list[int] = []
    worker = threading.Thread(target=lambda: codes.append(main(["replay", str(fifo)])))
    worker.start()
    worker.join(30)
    if worker.is_alive():  # blocked in open(): a writer ends it, the test fails
        with open(fifo, "w"):
            pass
        worker.join(30)
        pytest.fail("opening a FIFO as a trace blocked")
    assert codes == [2]
    [line] = capsys.readouterr().err.strip().splitlines()
    assert str(fifo) in line and "is a FIFO, not a regular file" in line
    with pytest.raises(TraceError, match="is a directory, not a regular file"):
        read_trace(tmp_path)


def test_gzip_trace_and_missing_file(tmp_path):
    gz = tmp_path / "t.csv.gz"
    gz.write_bytes(gzip.compress(TRACE.read_bytes()))
    assert len(read_trace(gz)) == 80
    with pytest.raises(TraceError, match="cannot open"):
        read_trace(tmp_path / "nope.csv")


def test_console_script_runs_as_a_process():
    proc = subprocess.run(
        [sys.executable, "-m", "viresad", "replay", str(TRACE), "--compare", "kalman,last"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "kalman" in proc.stdout and "last" in proc.stdout


def test_real_rubis_traces(shared_dir):
    for path in sorted((shared_dir / "data" / "viresa-rubis").glob("*.csv")):
        trace = read_trace(path)
        runs = {
            f: summarize(trace, replay(trace, f, lambda _: FilterParams()))
            for f in ("kalman", "hinf", "mcckf", "last", "oracle")
        }
        assert runs["oracle"].shortfall == 0.0
        assert all(r.intervals == 99 for r in runs.values())
        # all filters allocate above the mean usage on these traces
        assert all(r.mean_allocation_pct > r.mean_usage_pct for r in runs.values())


def test_out_to_a_device_is_written_in_place_not_replaced(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    assert main(["replay", str(TRACE), "--out", str(fifo)]) == 0
    reader.join(10)
    assert got and got[0].startswith("time,domain,usage,prediction,allocation")
    assert stat.S_ISFIFO(fifo.stat().st_mode)  # still a FIFO, not a regular file


def test_adaptive_in_replay_flags_and_refusals(capsys):
    assert main(["replay", str(TRACE), "--compare", "kalman,adaptive", "--format", "json"]) == 0
    by = {f["filter"]: f for f in json.loads(capsys.readouterr().out)["filters"]}
    assert set(by) == {"kalman", "adaptive"}
    assert by["adaptive"]["mean_allocation_pct"] != by["kalman"]["mean_allocation_pct"]

    def mean_allocation(target: str) -> float:
        args = ["replay", str(TRACE), "--filter", "adaptive", "--target-exceedance", target]
        assert main([*args, "--format", "json"]) == 0
        return json.loads(capsys.readouterr().out)["filters"][0]["mean_allocation_pct"]

    assert mean_allocation("0.3") < mean_allocation("0.01")
    assert main(["replay", str(TRACE), "--filter", "adaptive", "--c-min", "2"]) == 2
    assert "--c-min must be in (0, 1]" in capsys.readouterr().err
    assert main(["replay", str(TRACE), "--compare", "adaptive", "--group", "app=web,db"]) == 2
    assert "per domain (SISO) only" in capsys.readouterr().err


def test_adaptive_on_real_traces_cuts_the_shortfall(shared_dir):
    """docs/research.md's claim, on the three RUBiS runs together: less shortfall than Kalman."""
    total = {"kalman": 0.0, "adaptive": 0.0}
    for path in sorted((shared_dir / "data" / "viresa-rubis").glob("*.csv")):
        trace = read_trace(path)
        for f in total:
            total[f] += summarize(trace, replay(trace, f, lambda _: FilterParams())).shortfall
    assert total["adaptive"] < 0.8 * total["kalman"]


def test_ctrl_c_exits_130_without_a_traceback(monkeypatch, capsys):
    import viresad.cli as cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_run_replay", interrupted)
    assert main(["replay", str(TRACE)]) == 130
    assert capsys.readouterr().err == "viresad: interrupted\n"


def test_without_pyarrow_replay_reads_csv_with_the_plain_reader(tmp_path, monkeypatch, capsys):
    """The Debian package has no pyarrow: `viresad replay` on a CSV works the same."""
    import viresad.fleet.cli as fleet_cli

    monkeypatch.setattr(fleet_cli, "have_arrow", lambda: False)
    out = tmp_path / "out.csv"
    assert main(["replay", str(TRACE), "--compare", "kalman,oracle", "--out", str(out)]) == 0
    assert "kalman" in capsys.readouterr().out
    trace = read_trace(TRACE)
    assert len(list(csv.DictReader(out.open()))) == len(trace)
    assert main(["replay", str(TRACE), "--engine", "dask"]) == 2
    assert "pip install 'viresad[fleet]'" in capsys.readouterr().err
    assert main(["replay", str(TRACE), str(TRACE)]) == 2
    capsys.readouterr()


def test_a_process_without_pyarrow_replays_a_csv():
    code = (
        "import sys; sys.modules['pyarrow'] = None; sys.modules['dask'] = None\n"
        "from viresad.cli import main\n"
        f"sys.exit(main(['replay', {str(TRACE)!r}, '--compare', 'mcckf,oracle']))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "mcckf" in proc.stdout and "oracle" in proc.stdout


def test_the_usage_std_column_reaches_the_bank_in_the_plain_replay(tmp_path, monkeypatch):
    from viresad.filters.bank import DomainBank

    seen = []
    step = DomainBank.step

    def spy(self, names, usage, cap=None, throttled=None, usage_std=None):
        seen.append(usage_std)
        return step(self, names, usage, cap, throttled, usage_std=usage_std)

    monkeypatch.setattr(DomainBank, "step", spy)
    path = tmp_path / "t.csv"
    path.write_text("time,domain,usage,usage_max,usage_std\n5,a,3,9,1.5\n10,a,4,,\n")
    replay(read_trace(path), "adaptive", lambda _: FilterParams())
    assert seen[0].tolist() == [1.5] and np.isnan(seen[1][0])
    seen.clear()
    replay(read_trace(TRACE), "kalman", lambda _: FilterParams())
    assert seen and all(s is None for s in seen)  # no such column
