"""The testbed campaign's pure parts (viresad/lab/testbed/campaign.py, quiet.py): the plan,
resume, the quiet check's parsing and verdict, the aggregation and the seed-spread marks.
No testbed run: the runs' JSON files are written here as a finished run leaves them."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
from dataclasses import asdict
from pathlib import Path

import pytest

from viresad.lab.results import Summary
from viresad.lab.testbed import calibration, campaign, quiet
from viresad.lab.testbed.campaign import Run


def summary(ctl: str, slo: float, web_alloc: float = 70.0, mrt: float = 0.2) -> Summary:
    return Summary(
        controller=ctl,
        completed_requests=30000.0,
        usage_pct={"web": 55.0, "db": 15.0},
        allocation_pct={"web": web_alloc, "db": 25.0},
        mean_mrt_s=mrt,
        slo_obedience=slo,
        slo_windows=slo,
    )


def finish(out: Path, run: Run, s: Summary, duration_s: float = 250.0, **record: object) -> Path:
    """The JSON a finished run leaves (write_outputs' list, then its `run` record)."""
    path = run.json_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {**asdict(run), "duration_s": duration_s, "started": "t", **record}
    path.write_text(json.dumps([{**asdict(s), "run": rec}]), encoding="utf-8")
    return path


# ------------------------------------------------------------------ plan


def test_plan_has_every_cell_of_the_issue():
    runs = campaign.plan(seeds=3, mimo_seeds=2)
    siso = [r for r in runs if r.mode == "siso"]
    mimo = [r for r in runs if r.mode == "mimo"]
    assert len(siso) == 2 * 8 * 3 and len(mimo) == 2 * 3 * 2
    cells = {(r.controller, r.equations) for r in siso}
    assert cells == {  # the issue's list, written out: not the constant plan() reads
        ("kalman", "printed"),
        ("hinf", "printed"),
        ("hinf", "code"),
        ("mcckf", "printed"),
        ("mcckf", "code"),
        ("last", "printed"),
        ("adaptive", "printed"),
        ("static", "printed"),
    }
    assert {r.workload for r in runs} == {"wl1", "wl2"}
    # MIMO: code equations, except mcckf, which has no MIMO code form
    assert {(r.controller, r.equations) for r in mimo} == {
        ("kalman", "code"),
        ("hinf", "code"),
        ("mcckf", "printed"),
    }
    assert len({(r.folder, r.stem) for r in runs}) == len(runs)


def test_plan_goes_seed_by_seed():
    runs = campaign.plan(seeds=3, mimo_seeds=2)
    seeds = [r.seed for r in runs]
    assert seeds == sorted(seeds)
    assert [r.seed for r in runs if r.mode == "mimo"][-1] == 2


def test_each_seed_starts_the_controllers_elsewhere():
    runs = campaign.plan(seeds=3, mimo_seeds=2)
    for mode, wl in (("siso", "wl1"), ("mimo", "wl2")):
        order = {
            s: [
                r.stem.rsplit("-seed", 1)[0]
                for r in runs
                if (r.mode, r.workload, r.seed) == (mode, wl, s)
            ]
            for s in (1, 2)
        }
        assert sorted(order[1]) == sorted(order[2]) and order[1] != order[2]
        assert order[1][0] != order[2][0]
    firsts = {r.stem for r in runs if r.mode == "siso" and r.workload == "wl1"}
    assert len(firsts) == 24  # every cell at every seed, still


def test_code_equations_are_the_reproductions():
    run = Run("siso", "wl1", "code", "hinf", 1)
    p = run.params()
    assert (p.equations, p.process_noise, p.w0, p.guard) == ("code", "fixed", 2.56, "off")
    assert Run("siso", "wl1", "printed", "hinf", 1).params().equations == "printed"


def test_estimate_and_dry_run(tmp_path, capsys):
    assert campaign.estimate_s(60, 250.0, 15.0) == 60 * 265.0
    assert campaign.hms(3725) == "1h02m05s"
    first = campaign.plan()[0]
    finish(tmp_path, first, summary("kalman", 0.9))
    assert campaign.main(["--dry-run", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert f"done  {first.folder}/{first.stem}" in text
    assert "60 runs planned, 59 to run" in text
    assert campaign.hms(campaign.estimate_s(59, 250.0)) in text


# ------------------------------------------------------------------ resume


def test_finished_runs_are_skipped_and_the_rest_pending(tmp_path):
    runs = campaign.plan(seeds=1, mimo_seeds=0)
    done, smoke, interrupted, broken = runs[:4]
    finish(tmp_path, done, summary("a", 0.9))
    finish(tmp_path, smoke, summary("b", 0.9), duration_s=60.0)
    # write_outputs wrote the JSON but the run record never came: the run is pending
    p = interrupted.json_path(tmp_path)
    p.write_text(json.dumps([asdict(summary("c", 0.9))]), encoding="utf-8")
    broken.json_path(tmp_path).write_text("[{", encoding="utf-8")
    todo = campaign.pending(runs, tmp_path, 250.0)
    assert done not in todo
    assert smoke in todo and interrupted in todo and broken in todo
    assert len(todo) == len(runs) - 1
    # a smoke campaign at 60 s skips its own run
    assert smoke not in campaign.pending(runs, tmp_path, 60.0)


def write_calibration(folder: Path, knee_clients: float, speed=None, made="2026-12-24") -> Path:
    """A calibration folder as calibration.calibrate leaves it (machine.json; the sweep's
    knee.csv with quiet points)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "knee.csv").write_text("clients,mrt_s,cpu_shares,quiet\n600,0.1,,True\n")
    calibration.Calibration(str(folder), knee_clients, "vm", speed, made).write()
    return folder


def fake_campaign(monkeypatch, tmp_path, max_runs, interrupt_at=None, probes=None):
    """campaign.main's arguments with execute faked (it writes a finished run's JSON; run
    number `interrupt_at` gets SIGTERM first), the machine quiet and a calibration of 945
    clients (scale 0.7) made at 2.0/1.0 ms per request; `probes`, the speed probe's figures
    in turn (else --no-probe). Returns the arguments and the (run, calibration, speed) of
    each run executed."""
    executed: list[tuple[Run, calibration.Calibration, calibration.Speed | None]] = []

    def fake_execute(run, out, duration_s, q, cal, speed=None, cpu_shares=None, cal_warning=None):
        if len(executed) + 1 == interrupt_at:  # before the run's record is written
            os.kill(os.getpid(), signal.SIGTERM)
        finish(out, run, summary(run.controller, 0.9), duration_s=duration_s)
        executed.append((run, cal, speed))
        return summary(run.controller, 0.9)

    quiet_now = quiet.Quiet((0.1, 0.1, 0.1), 0.0, {0: 1.0, 1: 1.0}, (), (), 3.0)
    monkeypatch.setattr(campaign, "execute", fake_execute)
    monkeypatch.setattr(campaign, "wait_quiet", lambda wait_s, say: quiet_now)
    monkeypatch.setattr("viresad.lab.testbed.run.testbed_unavailable_reason", lambda: None)
    cal = write_calibration(tmp_path / "cal", 945.0, calibration.Speed(2.0, 1.0))
    args = ["--out", str(tmp_path / "out"), "--duration-s", "60", "--max-runs", str(max_runs)]
    args += ["--calibration", str(cal), "--no-confirm"]
    if probes is None:
        args.append("--no-probe")
    else:
        figures = iter(probes)
        monkeypatch.setattr(calibration, "probe", lambda: calibration.Speed(*next(figures)))
    return args, executed


def test_max_runs_and_skip_count(tmp_path, capsys, monkeypatch):
    args, executed = fake_campaign(monkeypatch, tmp_path, max_runs=2)
    assert campaign.main(args) == 0
    assert len(executed) == 2
    out = capsys.readouterr().out
    assert "[2/2] wl1 siso hinf seed 1" in out and "ETA" in out
    assert "knee 945 clients, scale 0.700" in out
    assert campaign.main(args) == 0  # the second invocation skips those two
    assert [run for run, _, _ in executed[2:]] == campaign.plan()[2:4]
    assert "(2 done before, skipped)" in capsys.readouterr().out
    assert {cal.scale for _, cal, _ in executed} == {0.7}


def test_each_run_is_probed_and_a_moved_speed_is_warned(tmp_path, capsys, monkeypatch):
    """The probe before each run goes to its record; a run on a machine slower than the
    calibration's (db 2.9 against 2.0 ms) is named."""
    probes = [(2.1, 1.02), (2.9, 1.0), (1.9, 0.97)]
    args, executed = fake_campaign(monkeypatch, tmp_path, max_runs=3, probes=probes)
    assert campaign.main(args) == 0
    assert [speed.db_ms for _, _, speed in executed] == [2.1, 2.9, 1.9]
    out = capsys.readouterr().out
    assert "this machine: db 2.10 ms, app 1.02 ms per request" in out
    moved = [ln for ln in out.splitlines() if "speed moved" in ln]
    assert len(moved) == 1 and "wl1 siso hinf seed 1" in moved[0]
    assert "the calibration's db 2.00 ms, app 1.00 ms per request" in moved[0]


def test_sigterm_stops_with_one_line_and_leaves_the_run_pending(tmp_path, capsys, monkeypatch):
    """SIGTERM mid-run: one line, exit 143, the interrupted run still pending, the handler
    that was there before restored."""
    args, executed = fake_campaign(monkeypatch, tmp_path, max_runs=3, interrupt_at=2)
    before = signal.getsignal(signal.SIGTERM)
    assert campaign.main(args) == 143
    assert signal.getsignal(signal.SIGTERM) is before
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == (
        "interrupted (signal 15) during wl1 siso hinf seed 1: 1 of 3 runs finished; "
        "the same command resumes"
    )
    assert "Traceback" not in "\n".join(lines)
    plan = campaign.plan()
    assert [run for run, _, _ in executed] == plan[:1]
    assert campaign.pending(plan, tmp_path / "out", 60.0)[0] == plan[1]


# ------------------------------------------------------------------ the quiet check

PROC_STAT = (
    "cpu  400 0 200 1000 0 0 0 0 0 0\n"
    "cpu0 300 0 100 400 50 0 0 0 0 0\n"
    "cpu1 100 0 100 600 0 0 0 0 0 0\n"
    "intr 1 2 3\n"
)


def test_quiet_parsing():
    assert quiet.parse_loadavg("0.52 0.31 0.10 3/412 9999\n") == ((0.52, 0.31, 0.1), 3)
    assert quiet.parse_cpu_times(PROC_STAT) == {0: (400, 850), 1: (200, 800)}
    fields = " ".join(["S", *[str(i) for i in range(4, 53)]])  # field n holds n
    name, ticks, cpu = quiet.parse_proc_stat(f"1234 (my (odd) prog) {fields}")
    assert (name, ticks, cpu) == ("my (odd) prog", 14 + 15, 39)


def test_quiet_verdict():
    limits = quiet.Limits(cpu_busy_pct=10.0, process_pct=5.0, running=0.5)
    assert quiet.judge((2.5, 1.0, 0.5), 0.1, {0: 3.0, 1: 8.0}, (), limits) == ()
    busy = (quiet.Busy(42, "qemu", 97.0, 0), quiet.Busy(43, "bench", 20.0, 1))
    warnings = quiet.judge((3.0, 2.0, 1.0), 1.8, {0: 99.0, 1: 30.0}, busy, limits)
    text = "; ".join(warnings)
    assert "1.8 other runnable tasks" in text
    assert "CPU 0 (the tiers' CPU) 99 % busy" in text and "CPU 1 (the clients' CPU)" in text
    assert "process 42 (qemu) at 97 % on the tiers' CPU" in text
    assert "process 43 (bench) at 20 % on CPU 1" in text
    q = quiet.Quiet((3.0, 2.0, 1.0), 1.8, {0: 99.0}, busy, warnings, 3.0)
    rec = q.record()
    assert rec["quiet"] is False and rec["cpu_busy_pct"] == {"0": 99.0}
    assert json.loads(json.dumps(rec))["busy"][0]["pid"] == 42


# ------------------------------------------------------------------ aggregation


def test_beyond_spread():
    assert campaign.beyond_spread([0.90, 0.92, 0.91], [0.80, 0.85, 0.89])
    assert not campaign.beyond_spread([0.90, 0.92, 0.91], [0.85, 0.90, 0.88])  # touch at 0.90
    assert not campaign.beyond_spread([0.9], [0.1, 0.2])  # one seed has no spread
    assert campaign.beyond_spread([0.9, math.nan, 0.95], [0.1, 0.2])


def test_report_aggregates_and_marks_the_spread(tmp_path):
    runs = campaign.plan(seeds=3, mimo_seeds=0)
    wanted = {("kalman", "printed"): 0.90, ("hinf", "code"): 0.50, ("last", "printed"): 0.895}
    for run in runs:
        slo = wanted.get((run.controller, run.equations))
        if run.workload == "wl1" and slo is not None:
            finish(
                tmp_path,
                run,
                summary(run.controller, slo + 0.01 * run.seed, web_alloc=70.0 + run.seed),
                quiet={"quiet": run.seed != 2, "warnings": ["CPU 0 (the tiers' CPU) 90 % busy"]},
            )
    cells, records = campaign.collect(runs, tmp_path, 250.0)
    assert len(records) == 9 and len(cells) == 3
    kalman = cells[Run("siso", "wl1", "printed", "kalman", 1).cell]
    assert sorted(s.slo_obedience for s in kalman) == pytest.approx([0.91, 0.92, 0.93])
    text = campaign.report(runs, tmp_path, 250.0)
    assert "9 of 48 planned runs done" in text
    assert "| kalman | printed | 30000 ± 0 | 55.0 ± 0.0 | 72.0 ± 0.8 |" in text
    assert "| *paper: kalman* |" in text
    slo_line = next(ln for ln in text.splitlines() if ln.startswith("| SLO obedience |"))
    # kalman (0.91-0.93) and last (0.905-0.925) overlap; hinf (0.51-0.53) is below both
    assert "kalman > hinf (code)" in slo_line and "last > hinf (code)" in slo_line
    assert "kalman > last" not in slo_line and "last > kalman" not in slo_line
    assert slo_line.endswith("| 1 | 0 |")
    alloc_line = next(ln for ln in text.splitlines() if ln.startswith("| web alloc % |"))
    assert alloc_line == "| web alloc % | - | 3 | 0 |"  # every controller at 71-73
    assert "Runs started on a busy machine: 3 of 9." in text
    assert "- wl1 siso kalman seed 2: CPU 0 (the tiers' CPU) 90 % busy" in text


def test_report_step_writes_the_markdown(tmp_path, capsys):
    run = campaign.plan()[0]
    finish(tmp_path, run, summary("kalman", 0.9), quiet={"quiet": True, "warnings": []})
    assert campaign.main(["--report", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "report.md").read_text(encoding="utf-8")
    assert text.startswith("# Testbed campaign report")
    assert "1 of 60 planned runs done" in text
    assert "Runs started on a busy machine: 0 of 1." in text
    assert "| SLO obedience | - | 0 | 0 |" in text  # one controller: no pair at all


def test_calibration_warning(tmp_path):
    path = tmp_path / "knee.csv"
    assert "no calibration sweep" in campaign.calibration_warning(tmp_path)
    head = "clients,mrt_s,cpu_shares,quiet\n"
    path.write_text(head + "600,0.02,,True\n800,0.6,,True\n", encoding="utf-8")
    assert campaign.calibration_warning(tmp_path) is None
    path.write_text(head + "600,0.02,16384,True\n800,0.6,16384,False\n", encoding="utf-8")
    text = campaign.calibration_warning(tmp_path)
    assert "1 of 2 points on a busy machine, cpu.shares 16384" in text


# ------------------------------------------------------------------ calibration


def test_speed_matches_within_the_tolerance():
    base = calibration.Speed(2.0, 1.0)
    assert calibration.Speed(2.2, 0.9).matches(base)  # 10 % each
    assert not calibration.Speed(2.9, 1.0).matches(base)  # the two machines of the docstring
    assert not calibration.Speed(2.0, 1.2).matches(base)
    assert not calibration.Speed(math.nan, math.nan).matches(base)  # no probe: never


def test_read_find_and_the_knee_of_a_sweep(tmp_path):
    fast = calibration.Speed(1.44, 0.5)
    slow = calibration.Speed(2.9, 0.55)
    write_calibration(tmp_path / "a", 1200.0, fast, "2026-12-18")
    write_calibration(tmp_path / "b", 900.0, slow, "2026-12-24T10")
    write_calibration(tmp_path / "c", 905.0, slow, "2026-12-24T11")  # newer, same machine
    write_calibration(tmp_path / "d", 999.0, None, "2026-12-25")  # no probe: never found
    assert calibration.find(tmp_path, calibration.Speed(2.8, 0.56)).folder == str(tmp_path / "c")
    assert calibration.find(tmp_path, calibration.Speed(1.5, 0.5)).knee_clients == 1200.0
    assert calibration.find(tmp_path, calibration.Speed(5.0, 0.5)) is None
    old = tmp_path / "old"  # a sweep before machine.json: the knee from knee.csv
    old.mkdir()
    head = "clients,mrt_s,started\n"
    (old / "knee.csv").write_text(head + "1100,0.1,t1\n1200,0.4,t2\n1300,1.4,t3\n")
    cal = calibration.read(old)
    assert cal.knee_clients == pytest.approx(1210.0) and cal.speed is None and cal.made == "t1"
    (old / "knee.csv").write_text(head + "1100,0.1,t1\n")
    with pytest.raises(ValueError, match="no knee"):
        calibration.read(old)


SWEEP = "clients,mrt_s,started,quiet\n800,0.2,t1,True\n900,0.4,t2,True\n1000,1.0,t3,True\n"


def fake_measure(monkeypatch, mrt_at: dict[int, float]) -> list[int]:
    """calibration.measure without a testbed: the point's mRT from `mrt_at` (by clients);
    returns the client counts measured, in turn."""
    measured: list[int] = []

    def measure(clients, duration_s=90.0, warmup_s=30.0, seed=1, cpu_shares=None, say=print):
        measured.append(clients)
        return {
            "clients": clients,
            "mrt_s": mrt_at[clients],
            "throughput_rps": 100.0,
            "web_usage_pct": 80.0,
            "db_usage_pct": 20.0,
            "load_1m": 0.1,
            "quiet": True,
            "started": f"m{len(measured)}",
        }

    monkeypatch.setattr(calibration, "measure", measure)
    return measured


def test_the_confirmation_band_is_the_sweeps_mrt_ten_percent_either_side_of_the_knee():
    points = list(csv.DictReader(io.StringIO(SWEEP)))
    knee_clients = calibration.knee_of(points)  # 0.5 s between 900 (0.4) and 1000 (1.0)
    assert knee_clients == pytest.approx(916.67, abs=0.01)
    low, high = calibration.band(points, knee_clients)
    assert low == pytest.approx(0.2 + 0.2 * (825.0 - 800) / 100)  # at 0.9 x the knee
    assert high == pytest.approx(1.0)  # 1.1 x the knee is past the last point: its mRT
    check = calibration.Confirmation(917, 0.6, low, high)
    assert check.holds and "holds" in check.text()
    assert not calibration.Confirmation(917, 1.3, low, high).holds  # the knee moved down
    assert not calibration.Confirmation(917, 0.2, low, high).holds  # or up


def test_choose_calibration_confirms_in_turn_and_sweeps_when_none_holds(tmp_path, monkeypatch):
    """This machine's probe matches `a` (tried first, though older); its knee does not hold
    (mRT 2.0 s at it), `b`'s does: b's runs, and both confirmations are kept."""
    here = calibration.Speed(1.45, 0.5)
    for name, knee_clients, speed, made in (
        ("a", 917.0, calibration.Speed(1.44, 0.5), "2026-12-18"),
        ("b", 1000.0, calibration.Speed(2.9, 0.55), "2026-12-24"),
        ("c", 1100.0, calibration.Speed(2.9, 0.55), "2026-12-23"),
    ):
        folder = write_calibration(tmp_path / name, knee_clients, speed, made)
        (folder / "knee.csv").write_text(SWEEP.replace("1000,1.0", "1200,1.0"))
    measured = fake_measure(monkeypatch, {917: 2.0, 1000: 0.6, 1100: 0.6})
    said: list[str] = []
    cal = campaign.choose_calibration(None, tmp_path, here, said.append)
    assert cal.folder == str(tmp_path / "b") and measured == [917, 1000]
    assert [c.holds for c in calibration.read(tmp_path / "a").confirmations] == [False]
    assert [c.mrt_s for c in calibration.read(tmp_path / "b").confirmations] == [0.6]
    assert cal.confirmations == calibration.read(tmp_path / "b").confirmations
    assert any("does not hold" in line for line in said)
    # none holds among the first MAX_CONFIRMS: a new sweep, and c is never tried
    made = []

    def fake_calibrate(folder, say):
        made.append(folder)
        return calibration.Calibration(str(folder), 880.0)

    monkeypatch.setattr(calibration, "calibrate", fake_calibrate)
    measured = fake_measure(monkeypatch, {917: 2.0, 1000: 3.0, 1100: 0.6})
    cal = campaign.choose_calibration(None, tmp_path, here, said.append)
    assert cal.knee_clients == 880.0 and made[0].parent == tmp_path
    assert measured == [917, 1000] and campaign.MAX_CONFIRMS == 2
    assert "none holds; sweeping into" in said[-1] and "db 1.45 ms" in said[-1]


def test_choose_calibration_without_confirmation_takes_the_probes_or_sweeps(tmp_path, monkeypatch):
    said: list[str] = []
    write_calibration(tmp_path / "a", 1200.0, calibration.Speed(1.44, 0.5))
    made = []

    def fake_calibrate(folder, say):
        made.append(folder)
        return calibration.Calibration(str(folder), 880.0)

    monkeypatch.setattr(calibration, "calibrate", fake_calibrate)
    here = calibration.Speed(2.9, 0.55)
    cal = campaign.choose_calibration(None, tmp_path, here, said.append, confirm=False)
    assert cal.knee_clients == 880.0 and made[0].parent == tmp_path
    assert "none; sweeping into" in said[0] and "db 2.90 ms" in said[0]
    cal = campaign.choose_calibration(
        None, tmp_path, calibration.Speed(1.5, 0.5), said.append, False
    )
    assert cal.knee_clients == 1200.0
    # given explicitly, a calibration of another machine is used, with warnings
    (tmp_path / "a" / "knee.csv").write_text(SWEEP)
    measured = fake_measure(monkeypatch, {1200: 5.0})
    cal = campaign.choose_calibration(str(tmp_path / "a"), tmp_path, here, said.append)
    assert cal.knee_clients == 1200.0 and measured == [1200]
    assert any("is not the calibration's" in line for line in said[-5:])
    assert "does not hold on this machine" in said[-1]
    assert len(calibration.read(tmp_path / "a").confirmations) == 1  # kept all the same


def test_report_names_each_runs_calibration(tmp_path):
    runs = campaign.plan(seeds=2, mimo_seeds=0)[:2]
    speed = {"db_ms": 2.9, "app_ms": 0.55}
    finish(tmp_path, runs[0], summary("kalman", 0.9), knee_clients=1200, machine="A")
    finish(
        tmp_path,
        runs[1],
        summary("hinf", 0.9),
        knee_clients=880,
        scale=0.6,  # the scale the run was made at, not recomputed from the knee
        machine="B",
        calibration="cal/b",
        speed=speed,
        speed_matches=False,
    )
    text = campaign.report(campaign.plan(seeds=2, mimo_seeds=0), tmp_path, 250.0)
    assert (
        "| docs/testbed/calibration (before machine.json) | 1200 | 0.889 | 1 | - | - | A |" in text
    )
    assert "| cal/b | 880 | 0.600 | 1 | 2.90-2.90 | 0.55-0.55 | B |" in text
    assert "did not match their calibration's: wl1 siso hinf seed 1." in text
    # run by run: the probe, and the run's own CPU per request (15 % x 250 s / 30,000)
    assert "| wl1 siso hinf seed 1 | t | 2.90 | 1.25 | 4.58 | 0.90 |" in text
    assert "| wl1 siso kalman seed 1 | t | - | 1.25 | 4.58 | 0.90 |" in text


def test_calibrate_writes_machine_json_and_refuses_a_moving_machine(tmp_path, monkeypatch):
    """A sweep is kept when a point at its knee, measured after it, lands within its band;
    the probe before it is kept too, whatever the probe after it says."""

    def fake_sweep(out, clients, say, **_):
        points = [
            {"clients": n, "mrt_s": m, "started": f"t{n}"} for n, m in ((800, 0.2), (900, 0.8))
        ]
        out.mkdir(parents=True, exist_ok=True)
        return points

    monkeypatch.setattr(calibration, "sweep", fake_sweep)
    monkeypatch.setattr(calibration, "plot", lambda *a: True)
    probes = iter([(2.9, 0.55), (4.0, 0.8), (2.9, 0.55), (2.9, 0.55)])
    monkeypatch.setattr(calibration, "probe", lambda: calibration.Speed(*next(probes)))
    measured = fake_measure(monkeypatch, {850: 0.45})
    cal = calibration.calibrate(tmp_path / "c", say=lambda _m: None)
    assert cal.knee_clients == pytest.approx(850.0) and cal.made == "t800"
    assert measured == [850] and cal.confirmations[0].holds
    again = calibration.read(tmp_path / "c")
    assert again == cal and again.speed == calibration.Speed(2.9, 0.55)
    fake_measure(monkeypatch, {850: 1.5})  # the knee moved below 0.9 x 850 during the sweep
    with pytest.raises(ValueError, match=r"the knee moved during the sweep: mRT 1\.500 s"):
        calibration.calibrate(tmp_path / "d", say=lambda _m: None)
    assert not (tmp_path / "d" / "machine.json").exists()


def test_the_sweep_stops_two_counts_past_the_knee():
    pts = [{"clients": n, "mrt_s": m} for n, m in ((500, 0.03), (600, 0.2), (700, 0.9))]
    assert not calibration.past_knee(pts, 700)  # one count past: the knee may still move
    pts.append({"clients": 800, "mrt_s": 1.6})
    assert calibration.past_knee(pts, 800)
    assert not calibration.past_knee(pts, 700)
    overloaded = [{"clients": n, "mrt_s": 2.0} for n in (500, 600, 700)]
    assert not calibration.past_knee(overloaded, 700)  # no count met the SLO: go on, or widen


def test_execute_records_the_runs_calibration_and_probe(tmp_path, monkeypatch):
    from viresad.lab.testbed.run import TestbedResult

    made: list[dict[str, object]] = []
    rows = [
        {"interval": float(i), "clients": 477.0, "mrt_s": 0.2}
        | {f"{tier}_{key}_pct": 30.0 for tier in ("web", "db") for key in ("usage", "allocation")}
        for i in range(3)
    ]

    def fake_run_testbed(controller, workload, seed, params, **kw):
        made.append(kw)
        return TestbedResult(
            rows=rows, summary=summary(controller, 0.8), pinned="cpuset", setup_s=1.5
        )

    monkeypatch.setattr("viresad.lab.testbed.run.run_testbed", fake_run_testbed)
    folder = write_calibration(tmp_path / "cal", 945.0, calibration.Speed(2.0, 1.0))
    cal = calibration.read(folder)
    q = quiet.Quiet((0.1, 0.1, 0.1), 0.0, {0: 1.0, 1: 1.0}, (), (), 3.0)
    run_siso = next(r for r in campaign.plan() if r.mode == "siso")
    run_mimo = next(r for r in campaign.plan() if r.mode == "mimo")
    out = tmp_path / "out"
    campaign.execute(run_siso, out, 60.0, q, cal, calibration.Speed(2.5, 1.0), None, "a warning")
    campaign.execute(run_mimo, out, 60.0, q, cal, calibration.Speed(2.1, 1.0))
    assert [(kw["scale"], kw["mimo"], kw["duration_s"]) for kw in made] == [
        (cal.scale, False, 60.0),
        (cal.scale, True, 60.0),
    ]
    siso, mimo = (campaign.run_record(r.json_path(out)) for r in (run_siso, run_mimo))
    assert siso is not None and mimo is not None
    assert siso["scale"] == pytest.approx(0.7) and siso["knee_clients"] == 945.0
    assert siso["calibration"] == str(folder) and siso["setup_s"] == 1.5
    assert (siso["speed"]["db_ms"], siso["speed"]["app_ms"]) == (2.5, 1.0)  # type: ignore[index]
    assert siso["speed_matches"] is False and mimo["speed_matches"] is True  # 25 %, 5 % off
    assert siso["calibration_warning"] == "a warning" and mimo["calibration_warning"] is None
    assert (out / run_siso.folder / f"{run_siso.stem}.csv").exists()


def test_a_calibration_that_cannot_be_read_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    args, executed = fake_campaign(monkeypatch, tmp_path, max_runs=1)
    (tmp_path / "cal" / "machine.json").write_text("{not json")
    assert campaign.main(args) == 2
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("no calibration: ") and not executed
