"""The state file (state.py): atomic saves, files not trusted, the lock, the daemon's store."""

import json
import logging
import os
from dataclasses import replace

import pytest

from viresad.backends.base import DomainRef
from viresad.config import Config, ConfigError, build
from viresad.state import (
    SCHEMA,
    VERSION,
    Entry,
    Identity,
    StateLocked,
    StateStore,
    for_daemon,
    parse,
    render,
)

HERE = Identity("m" * 32, "dom0", "boot-1", "xen")
WEB = Entry("web 1", 3, 70, True)
DB = Entry("db", 4, 0, True)


def saved(path, *entries, identity=HERE):
    store = StateStore(path, identity)
    store.put(entries)
    assert store.save()
    return store


def test_entries_survive_a_new_process_and_the_file_is_private(tmp_path):
    path = tmp_path / "state.json"
    saved(path, WEB, DB)
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    again = StateStore.open(path, HERE)
    assert again.entries() == {WEB.ref: WEB, DB.ref: DB}
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]  # no temp file left


def test_a_save_killed_midway_leaves_the_old_file_and_its_temp_file_goes(tmp_path):
    path = tmp_path / "state.json"
    saved(path, WEB)
    (tmp_path / ".state.json.tmp-123-456").write_text('{"half": ')  # kill -9 during a save
    assert StateStore.open(path, HERE).entries() == {WEB.ref: WEB}
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_save_replaces_the_file_whole_and_skips_identical_saves(tmp_path):
    path = tmp_path / "state.json"
    store = saved(path, WEB)
    before = path.stat().st_mtime_ns, path.stat().st_ino
    assert store.save()
    assert (path.stat().st_mtime_ns, path.stat().st_ino) == before  # nothing changed
    store.drop([WEB.ref])
    assert store.save()
    assert path.stat().st_ino != before[1]  # a new file renamed over the old one
    assert json.loads(path.read_text())["domains"] == []


@pytest.mark.parametrize(
    "text",
    [
        "{not json",
        "",
        '{"schema": "something-else", "version": 1}',
        json.dumps({"schema": SCHEMA, "version": VERSION + 1}),
        render(HERE, [WEB]).replace('"domid": 3', '"domid": true'),
        render(HERE, [WEB]).replace('"original_pct": 70', '"original_pct": -5'),
        render(HERE, [WEB]).replace('"written": true', '"written": "yes"'),
        render(HERE, [WEB, replace(WEB, original_pct=10)]),  # the same instance twice
        "[" * 100_000,  # deep nesting
    ],
)
def test_a_corrupt_file_is_set_aside_and_never_trusted(tmp_path, caplog, text):
    path = tmp_path / "state.json"
    path.write_text(text)
    store = StateStore(path, HERE)
    with caplog.at_level(logging.ERROR, "viresad.state"):
        assert store.load().startswith("not trusted")
    assert store.entries() == {}
    assert not path.exists()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("state.json.corrupt-")]
    assert len(aside) == 1 and aside[0].read_text() == text
    assert "not trusted" in caplog.text and aside[0].name in caplog.text


@pytest.mark.parametrize(
    ("writer", "why"),
    [
        (replace(HERE, machine_id="o" * 32, hostname="other"), "written on machine"),
        (replace(HERE, backend="fake"), "written for backend 'fake'"),
        (replace(HERE, machine_id="", hostname="other"), "written on host 'other'"),
    ],
)
def test_another_hosts_or_backends_file_is_set_aside(tmp_path, caplog, writer, why):
    path = tmp_path / "state.json"
    saved(path, WEB, identity=writer)
    with caplog.at_level(logging.ERROR, "viresad.state"):
        store = StateStore.open(path, HERE)
    assert store.entries() == {} and not path.exists() and why in caplog.text


def test_a_previous_boots_entries_are_dropped_not_applied(tmp_path, caplog):
    path = tmp_path / "state.json"
    saved(path, WEB, identity=replace(HERE, boot_id="boot-0"))
    with caplog.at_level(logging.INFO, "viresad.state"):
        store = StateStore.open(path, HERE)
    assert store.entries() == {} and "previous boot" in caplog.text
    assert path.exists()  # ours, only stale: rewritten at the next save
    assert store.save() and parse(path.read_text()) == (HERE, {})


def test_an_oversized_file_is_not_read_whole(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    saved(path, WEB)
    monkeypatch.setattr("viresad.state.MAX_BYTES", 100)
    assert StateStore.open(path, HERE).entries() == {}
    assert any(p.name.startswith("state.json.corrupt-") for p in tmp_path.iterdir())


def test_one_process_holds_the_lock(tmp_path):
    first = StateStore(tmp_path / "state.json", HERE)
    second = StateStore(tmp_path / "state.json", HERE)
    assert first.lock()
    assert not second.lock()


def test_the_daemon_store_without_its_directory_keeps_memory_only(tmp_path, caplog):
    missing = tmp_path / "no-such-dir" / "state.json"
    with caplog.at_level(logging.WARNING, "viresad.state"):
        store = for_daemon(str(missing), "xen")
    assert store.path is None and "does not exist" in caplog.text
    store.put([WEB])
    assert store.save() and not missing.parent.exists()
    assert for_daemon("", "xen").path is None


def test_the_daemon_store_locks_and_reads_its_file(tmp_path, caplog):
    path = tmp_path / "state.json"
    identity = Identity.here("xen")
    saved(path, WEB, identity=identity)
    store = for_daemon(str(path), "xen")
    assert store.path == path and store.entries() == {WEB.ref: WEB}
    with pytest.raises(
        StateLocked, match=rf"locked by another viresad process \(pid {os.getpid()}\)"
    ):
        for_daemon(str(path), "xen")  # a second controller would fight the first


def test_the_daemon_store_survives_a_directory_among_its_temp_files(tmp_path, caplog):
    (tmp_path / ".state.json.tmp-123-456").mkdir()  # not a save killed midway: not ours
    with caplog.at_level(logging.WARNING, "viresad.state"):
        store = for_daemon(str(tmp_path / "state.json"), "xen")
    assert store.path == tmp_path / "state.json" and "cannot remove" in caplog.text


def test_an_unreadable_state_file_is_never_replaced(tmp_path, caplog):
    path = tmp_path / "state.json"
    path.mkdir()  # open() fails with an OSError other than "not found"
    (path / "keep").write_text("x")
    with caplog.at_level(logging.ERROR, "viresad.state"):
        store = for_daemon(str(path), "xen")
    assert store.path is None and "cannot read" in caplog.text
    store.put([WEB])
    assert store.save() and (path / "keep").read_text() == "x"


def test_a_save_that_fails_is_reported_not_raised(tmp_path, caplog):
    (tmp_path / "file").write_text("")
    store = StateStore(tmp_path / "file" / "state.json", HERE)  # its "directory" is a file
    store.put([WEB])
    with caplog.at_level(logging.ERROR, "viresad.state"):
        assert not store.save()
    assert "cannot write" in caplog.text and store.entries() == {WEB.ref: WEB}


def test_a_name_with_a_non_utf8_byte_is_saved_and_read_back(tmp_path):
    odd = Entry("caf\udce9", 7, 40, True)  # xl list's bytes decoded with surrogateescape
    path = tmp_path / "state.json"
    saved(path, WEB, odd)
    assert StateStore.open(path, HERE).entries() == {WEB.ref: WEB, odd.ref: odd}


def test_a_save_that_cannot_be_rendered_is_reported_not_raised(tmp_path, caplog, monkeypatch):
    import viresad.state as state

    def unrenderable(*_args):
        raise ValueError("cannot render")

    monkeypatch.setattr(state, "render", unrenderable)
    store = StateStore(tmp_path / "state.json", HERE)
    store.put([WEB])
    with caplog.at_level(logging.ERROR, "viresad.state"):
        assert not store.save()
    assert "cannot write" in caplog.text


def test_entry_identity_is_name_and_domid():
    assert WEB.ref == DomainRef("web 1", 3)


@pytest.mark.parametrize("value", ["state.json", "./lib/state.json", "var/lib/viresad/x"])
def test_a_relative_state_file_is_refused(value):
    with pytest.raises(ConfigError) as exc:
        build({"state_file": value}, "host.yaml")
    assert exc.value.problems == [
        f"host.yaml:1:1: state_file: must be an absolute path or \"\", got '{value}'"
    ]
    assert build({"state_file": ""}, "t").state_file == ""
    assert Config().state_file == "/var/lib/viresad/state.json"


def test_viresad_restore_keeps_the_entry_of_a_domain_missing_from_one_listing(
    tmp_path, monkeypatch, capsys
):
    """The daemon's rule: an entry goes when the name has another domid or the domid another
    name; a domain simply not listed (its row skipped as malformed) keeps its original."""
    from support.scripted import ScriptedBackend

    import viresad.daemon as daemon
    from viresad import cli
    from viresad.clock import ManualClock

    path = tmp_path / "state.json"
    store = StateStore(path, Identity.here("fake"))
    store.put([Entry("web", 5, 70, True), Entry("db", 6, 30, True), Entry("old", 7, 20, True)])
    assert store.save()
    config = tmp_path / "c.yaml"
    config.write_text(f"backend: fake\nstate_file: {path}\n")
    be = ScriptedBackend(ManualClock())
    web, db = be.add("web", 5, 0.0, cap=50), be.add("db", 6, 0.0, cap=50)
    be.add("old", 9, 0.0, cap=0)  # "old" rebooted: a new domid, its instance is gone
    listed = be.read_caps
    be.read_caps = lambda: {r: c for r, c in listed().items() if r != db}  # db's row skipped
    monkeypatch.setattr(daemon, "make_backend", lambda _config: (be, None))
    assert cli.main(["restore", "--config", str(config)]) == 1
    out, err = capsys.readouterr()
    assert "old (domid 7): gone" in out and "db (domid 6): not listed" in err
    assert be.caps[web] == 70 and be.caps[db] == 50
    assert StateStore.open(path, Identity.here("fake")).entries() == {
        DomainRef("db", 6): Entry("db", 6, 30, True)
    }
