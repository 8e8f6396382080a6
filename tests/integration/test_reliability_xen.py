"""The real daemon survives every xl/xentop fault, recovers, and never writes a wrong cap."""

import itertools
import re
from datetime import datetime

import pytest
from support.xen_faults import BAD_RELOADS, INTERVAL_S, LONG, run_bad_inputs, run_faults


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    return run_faults(tmp_path_factory.mktemp("faults"))


def test_daemon_survives_every_fault(fault_run):
    assert [c.label for c in fault_run.cases if not c.alive] == []
    assert fault_run.exit_code == 0
    # the 72-character name with `;` is controlled like any other
    assert f'viresad_domain_cap_cpus{{domain="{LONG}"}} 0.31' in fault_run.metrics_text


def test_control_resumes_within_one_interval_after_the_fault_clears(fault_run):
    # The interval in progress when the fault clears may be partial; the next one must be
    # normal. xentop faults add its restart: one period to respawn, one first frame dropped.
    slow = [
        (c.label, c.recovery_s)
        for c in fault_run.cases
        if not c.recovered or c.recovery_s > 2 * INTERVAL_S + 3
    ]
    assert slow == []


def test_no_forbidden_cap_write(fault_run):
    assert fault_run.violations == []


def test_errors_are_counted_by_operation_and_kind(fault_run):
    text = fault_run.metrics_text
    for op, kind in (
        ("list", "exit_status"),
        ("list", "timeout"),
        ("list", "parse"),
        ("set_cap", "exit_status"),
        ("set_cap", "timeout"),
        ("sample", "parse"),
        ("sample", "exit_status"),
    ):
        assert re.search(
            rf'viresad_backend_errors_total\{{kind="{kind}",operation="{op}"\}} [1-9]', text
        ), (op, kind)


def test_errors_are_logged_once_per_kind_per_minute_with_details(fault_run):
    logged: dict[str, list[datetime]] = {}
    for line in fault_run.log:
        m = re.match(r"(\S+ \S+) ERROR (\w+/\w+) ", line)
        if m:
            when = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
            logged.setdefault(m.group(2), []).append(when)
    assert "list/exit_status" in logged and "set_cap/timeout" in logged
    for kind, times in logged.items():
        gaps = [(b - a).total_seconds() for a, b in itertools.pairwise(times)]
        assert all(g >= 60 for g in gaps), (kind, gaps)
    # ... while every occurrence is counted
    counted = float(
        re.search(
            r'viresad_backend_errors_total\{kind="exit_status",operation="list"\} ([\d.]+)',
            fault_run.metrics_text,
        ).group(1)
    )
    assert counted > len(logged["list/exit_status"])
    detail = next(line for line in fault_run.log if " ERROR list/exit_status" in line)
    assert "mock_xen/xl list -c" in detail and "exit 1" in detail
    assert "xencall: error" in detail  # the tool's stderr


# --- one bad input never stops control of the others (issue 12) ---------------------------


@pytest.fixture(scope="module")
def bad_input_run(tmp_path_factory):
    return run_bad_inputs(tmp_path_factory.mktemp("bad-inputs"))


def test_the_other_guests_stay_controlled_while_one_input_is_bad(bad_input_run):
    run = bad_input_run
    assert [c.label for c in run.cases if not (c.alive and c.recovered)] == []
    assert len(run.cases) == 3 + len(BAD_RELOADS)
    assert run.exit_code == 0
    assert run.violations == []  # never a write to the newline guest (domid 7), never out of bounds


def test_a_guest_with_an_absurd_sample_keeps_its_cap_and_is_counted(bad_input_run):
    before, during = bad_input_run.long_caps[:2]
    assert before is not None and during == before  # its cap stayed in force
    assert re.search(
        r'viresad_samples_rejected_total\{reason="not_finite"\} [1-9]', bad_input_run.metrics_text
    )


def test_a_bad_xl_list_row_is_counted_not_fatal(bad_input_run):
    text = bad_input_run.metrics_text
    assert re.search(r'viresad_backend_errors_total\{kind="bad_row",operation="list"\} [1-9]', text)
    assert "odd" not in "".join(re.findall(r'domain="([^"]*)"', text))  # never controlled


def test_every_crashing_reload_is_invalid_and_the_good_one_applies(bad_input_run):
    text = bad_input_run.metrics_text
    invalid = float(re.search(r'viresad_config_reloads_total\{result="invalid"\} (\S+)', text)[1])
    assert invalid == len(BAD_RELOADS)
    assert re.search(r'viresad_config_reloads_total\{result="ok"\} 1', text)
    assert not any("Traceback" in line for line in bad_input_run.log)
