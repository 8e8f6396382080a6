"""`viresad record` (viresad/record.py): a host's own trace, readable by `viresad replay`."""

from __future__ import annotations

import gzip
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from support.xen_host import EVIL, EVIL_CAP_AT_START, EXCLUDED, WEB, MockXenHost, config_text

from viresad.backends.fake import DemandConfig, FakeBackend, FakeConfig, FakeDomainConfig
from viresad.cli import main
from viresad.clock import ManualClock
from viresad.config import Config, build
from viresad.record import HEADER, RecordError, record
from viresad.trace import read_trace

ROOT = Path(__file__).resolve().parents[2]


def fake_maker(*specs: FakeDomainConfig, start_s: float = 0.0):
    made = {}

    def make(config: Config):
        clock = ManualClock(start_s)
        backend = FakeBackend(FakeConfig(domains=specs), clock, sample_period_s=1.0)
        made["backend"] = backend
        return backend, clock

    return make, made


def constant(name: str, pct: float, cap: int = 0, noise: float = 0.0) -> FakeDomainConfig:
    demand = DemandConfig(model="constant", pct=pct)
    return FakeDomainConfig(name, demand=demand, noise_pct=noise, cap_pct=cap)


def test_rows_per_domain_per_interval_with_the_sample_spread_and_cap(tmp_path: Path):
    make, made = fake_maker(constant("web", 40.0, noise=3.0), constant("db", 70.0, cap=50))
    out = tmp_path / "t.csv"
    got = record(Config(), out, max_intervals=4, make=make)
    # the first period after start gives no sample (as xentop): 4 intervals of 5 s, 2 domains
    assert got.rows == 8 and got.intervals == 4
    trace = read_trace(str(out))
    assert set(trace.domains()) == {"web", "db"}
    assert trace.usage_max is not None and trace.usage_std is not None
    lines = out.read_text().splitlines()
    assert lines[0] + "\n" == HEADER
    rows = [line.split(",") for line in lines[1:]]
    db = [r for r in rows if r[1] == "db"]
    assert all(r[5] == "50" for r in db)  # the cap in force, as the backend reports it
    assert all(float(r[2]) == pytest.approx(50.0) for r in db)  # pinned at its cap
    web = [r for r in rows if r[1] == "web"]
    assert all(r[5] == "" for r in web)  # uncapped
    assert all(float(r[4]) > 0.5 and float(r[3]) >= float(r[2]) for r in web)  # noise seen
    assert not made["backend"].cap_writes  # records, never caps
    times = sorted({float(r[0]) for r in rows})
    assert [round(b - a, 2) for a, b in itertools.pairwise(times)] == [5.0, 5.0, 5.0]


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz"])
def test_appending_keeps_one_header_and_stays_readable(
    tmp_path: Path, suffix: str, monkeypatch: pytest.MonkeyPatch
):
    out = tmp_path / f"t{suffix}"
    now = time.time()
    for later_s in (0.0, 3600.0):  # a run an hour later (the time column is Unix time)
        monkeypatch.setattr(time, "time", lambda later_s=later_s: now + later_s)
        make, _ = fake_maker(constant("web", 30.0))
        record(Config(), out, max_intervals=2, make=make)
    opener = gzip.open if suffix.endswith(".gz") else open
    with opener(out, "rt") as f:
        text = f.read()
    assert text.count("time,domain") == 1
    trace = read_trace(str(out))
    assert len(trace) == 4


def test_refuses_to_append_to_another_format(tmp_path: Path):
    out = tmp_path / "t.csv"
    out.write_text("time,domain,usage\n0,web,10\n")
    make, _ = fake_maker(constant("web", 30.0))
    with pytest.raises(RecordError, match="header"):
        record(Config(), out, max_intervals=1, make=make)
    assert out.read_text() == "time,domain,usage\n0,web,10\n"  # untouched


def test_cli_rejects_bad_arguments(tmp_path: Path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("backend: fake\n")
    args = ["record", "--config", str(cfg), "--out", str(tmp_path / "x.csv")]
    assert main([*args, "--intervals", "0"]) == 2
    assert "--intervals" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("backend: fake\ninterval: -1\n")
    assert main(["record", "--config", str(bad), "--out", str(tmp_path / "x.csv")]) == 2
    assert not (tmp_path / "x.csv").exists()  # nothing half-written


def test_stops_between_intervals_when_asked(tmp_path: Path):
    make, _ = fake_maker(constant("web", 30.0))
    stop = threading.Event()
    stop.set()
    got = record(Config(), tmp_path / "t.csv", stop=stop, make=make)
    assert got.rows == 0
    assert (tmp_path / "t.csv").read_text() == HEADER


def _wait_for_rows(path: Path, n: int, deadline_s: float) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size > 0:
            try:
                if len(read_trace(str(path))) >= n:
                    return
            except Exception:
                pass
        time.sleep(0.2)
    raise AssertionError(f"{path}: fewer than {n} rows after {deadline_s} s")


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz"])
def test_sigterm_stops_cleanly_with_every_row_complete(tmp_path: Path, suffix: str):
    cfg = tmp_path / "fake.yaml"
    domains = {f"d{i}": {"vcpus": 1, "demand": {"model": "constant", "pct": 30}} for i in range(5)}
    cfg.write_text(yaml.safe_dump({"backend": "fake", "fake": {"speedup": 50, "domains": domains}}))
    out = tmp_path / f"t{suffix}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "viresad", "record", "--config", str(cfg), "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        if suffix == ".csv":
            _wait_for_rows(out, 10, 60.0)
        else:
            time.sleep(3.0)  # a .gz is readable once closed
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    trace = read_trace(str(out))  # the .gz has its trailer: closed, not cut
    assert len(trace) % 5 == 0 and len(trace) >= 5  # whole intervals only
    opener = gzip.open if suffix.endswith(".gz") else open
    with opener(out, "rt") as f:
        text = f.read()
    assert text.endswith("\n")
    assert all(line.count(",") == 5 for line in text.splitlines())


def test_mock_xen_host_is_recorded_and_never_capped(tmp_path: Path):
    host = MockXenHost(tmp_path)
    cfg = host.write_config(config_text())
    out = tmp_path / "xen.csv"
    env = {**os.environ, **host.env, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "viresad", "record", "--config", str(cfg), "--out", str(out)]
    done = subprocess.run([*cmd, "--intervals", "3"], env=env, capture_output=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert host.set_calls() == []  # recording writes no cap
    trace = read_trace(str(out))
    names = set(trace.domains())
    assert {WEB, EVIL} <= names and EXCLUDED not in names and "Domain-0" not in names
    evil_rows = [line for line in out.read_text().splitlines() if "touch PWNED" in line]
    assert evil_rows and all(line.endswith(f",{EVIL_CAP_AT_START}") for line in evil_rows)
    assert not (tmp_path / "PWNED").exists()


def test_a_recorded_trace_replays(tmp_path: Path, capsys):
    make, _ = fake_maker(constant("web", 40.0, noise=2.0), constant("db", 20.0, noise=2.0))
    out = tmp_path / "t.csv.gz"
    record(build({"interval": 5}, "t"), out, max_intervals=12, make=make)
    assert main(["replay", str(out)]) == 0
    table = capsys.readouterr().out
    assert "mcckf" in table and " 24 " in table  # 12 intervals x 2 domains


def test_a_domain_that_keeps_sending_bad_samples_is_logged_once_a_minute(tmp_path, caplog):
    from viresad.backends.base import DomainInfo, DomainRef, Frame, Poll
    from viresad.record import Recorder

    ref = DomainRef("bad", 1)

    class Absurd:  # every sample a CPU % no 1-vCPU guest can have
        t = 0.0

        def start(self):
            pass

        def poll(self):
            self.t += 1.0
            return Poll((DomainInfo(ref, 1),), (Frame(self.t, ((ref, 1e9),)),))

        def drain_errors(self):
            return []

    rec = Recorder(Config(), Absurd(), ManualClock(), (tmp_path / "t.csv").open("w"))
    with caplog.at_level("WARNING"):
        for _ in range(30):
            rec.tick()
    dropped = [r for r in caplog.records if "dropped" in r.getMessage()]
    assert len(dropped) == 1, [r.getMessage() for r in dropped]
