"""realxen.host.host_config: config/host.yaml with values replaced, as the real-Xen suite and
its benchmarks give it to the daemon. Checked here, in the main suite, so that a change of
host.yaml that would break them shows up without QEMU."""

from __future__ import annotations

import sys

import pytest
from support.paths import REPO

from viresad import config as cfg

sys.path.insert(0, str(REPO))  # realxen/ is a top-level folder, not part of the package
from realxen import host as rx


def loaded(text: str, tmp_path) -> cfg.Config:
    path = tmp_path / "host.yaml"
    path.write_text(text)
    return cfg.load(path)


def test_the_suites_settings_reach_the_daemons_config(tmp_path):
    shipped = loaded((REPO / "config" / "host.yaml").read_text(), tmp_path)
    text = rx.host_config(exclude="[excl]", dry_run=True, on_exit="uncap", guard="off")
    c = loaded(text, tmp_path)
    assert c.exclude == frozenset({"excl"}) and c.dry_run is True
    assert c.on_exit == "uncap" and c.controller.guard == "off"
    assert shipped.dry_run is False and shipped.controller.guard != "off"
    # nothing else moved, and every comment stays
    assert c.controller.filter == shipped.controller.filter
    assert len(text.splitlines()) == len((REPO / "config" / "host.yaml").read_text().splitlines())
    assert "# true: compute and export everything, write no cap" in text


def test_the_controllers_filter_not_a_commented_example(tmp_path, monkeypatch):
    text = rx.host_config(filter="kalman")
    assert loaded(text, tmp_path).controller.filter == "kalman"
    # a commented example before the key, as an operator's copy of host.yaml may have
    (tmp_path / "config").mkdir()
    head = "#  filter: hinf   # an example\ncontroller:\n  # filter: adaptive\n"
    (tmp_path / "config" / "host.yaml").write_text(head + "  filter: mcckf  # kept\n")
    monkeypatch.setattr(rx, "REPO", tmp_path)
    assert rx.host_config(filter="kalman") == head + "  filter: kalman  # kept\n"


def test_a_key_host_yaml_does_not_set_is_an_error():
    with pytest.raises(rx.HostError, match="no `nosuchkey:` line"):
        rx.host_config(nosuchkey=1)
