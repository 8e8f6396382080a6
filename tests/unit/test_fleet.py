"""Replay through Arrow (viresad/fleet): same output as the plain replay, byte for byte for
CSV; Parquet in and out; streaming batches of domains; the same refusals."""

import gzip
import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from support.bad_inputs import BAD_TRACES  # noqa: E402
from support.paths import DATA  # noqa: E402

from viresad.cli import main  # noqa: E402
from viresad.fleet.io import Batch, iter_batches  # noqa: E402
from viresad.fleet.run import replay_local  # noqa: E402
from viresad.params import FilterParams  # noqa: E402
from viresad.replay import replay, summarize, write_runs_csv  # noqa: E402
from viresad.trace import TraceError, read_trace  # noqa: E402

TRACE = DATA / "two-tier.csv"
ALL = ["kalman", "hinf", "mcckf", "last", "oracle", "adaptive"]


def params(_):
    return FilterParams()


def _plain(path, filters, out):
    trace = read_trace(path)
    runs = [replay(trace, f, params) for f in filters]
    write_runs_csv(out, trace, runs)
    return [summarize(trace, r) for r in runs]


def _fleet_like(tmp_path, n_domains=7, n_steps=40, seed=3):
    """Domains one after another (as PlanetLab's files), with odd values for formatting."""
    rng = np.random.default_rng(seed)
    lines = ["time,domain,usage"]
    for d in range(n_domains):
        level = rng.uniform(0, 90)
        for k in range(n_steps):
            u = max(0.0, level + rng.normal(0, 15))
            lines.append(f"{300 * k},vm-{d},{u:.7g}")
    path = tmp_path / "fleet.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("filters", [["mcckf"], ALL])
def test_csv_out_is_byte_identical_to_the_plain_writer(tmp_path, filters):
    for path in (TRACE, _fleet_like(tmp_path)):
        old, new = tmp_path / "old.csv", tmp_path / "new.csv"
        sums = _plain(path, filters, old)
        result = replay_local(path, filters, params, out=new)
        assert new.read_bytes() == old.read_bytes()
        assert result.summaries == sums  # the same floats, not only close


def test_the_cli_on_several_traces_and_a_gzip(tmp_path, capsys):
    gz = tmp_path / "t.csv.gz"
    gz.write_bytes(gzip.compress(TRACE.read_bytes()))
    assert (
        main(["replay", str(TRACE), str(gz), "--compare", "kalman,oracle", "--format", "json"]) == 0
    )
    doc = json.loads(capsys.readouterr().out)
    a, b = doc["traces"]
    assert a["filters"] == b["filters"] and a["domains"] == 2
    out = tmp_path / "outs"
    assert main(["replay", str(TRACE), str(gz), "--out", str(out)]) == 0
    assert (out / "two-tier.csv").read_bytes() == (out / "t.csv").read_bytes()


def _sorted(path):
    t = pq.read_table(path)
    t = t.set_column(1, "domain", t.column("domain").cast(pa.string()))
    return t.sort_by([("domain", "ascending"), ("time", "ascending")])


def test_parquet_in_and_out_match_csv(tmp_path):
    src = _fleet_like(tmp_path)
    ref = replay_local(src, ALL, params, out=tmp_path / "ref.parquet")
    # the input as a Parquet file, then as a directory partitioned by domain (hive)
    table = pa.csv.read_csv(
        src, convert_options=pa.csv.ConvertOptions(column_types={"domain": pa.string()})
    )
    pq.write_table(table, tmp_path / "in.parquet", row_group_size=50)
    pq.write_to_dataset(table, tmp_path / "by-domain", partition_cols=["domain"])
    for src2 in (tmp_path / "in.parquet", tmp_path / "by-domain"):
        got = replay_local(src2, ALL, params, out=tmp_path / "o.parquet", batch_domains=2)
        assert got.domains == 7
        for s, r in zip(got.summaries, ref.summaries, strict=True):
            assert s.slack == pytest.approx(r.slack, rel=1e-12)
            assert s.shortfall == r.shortfall
        a, b = _sorted(tmp_path / "o.parquet"), _sorted(tmp_path / "ref.parquet")
        for col in b.column_names:
            if col != "domain":
                assert a.column(col).to_pylist() == b.column(col).to_pylist(), col


def test_streaming_batches_hold_whole_domains_and_give_the_same_rows(tmp_path):
    src = _fleet_like(tmp_path, n_domains=9)
    batches = list(iter_batches(src, batch_domains=2))
    assert [len(b.names) for b in batches] == [2, 2, 2, 2, 1]
    whole, streamed = tmp_path / "whole.csv", tmp_path / "streamed.csv"
    a = replay_local(src, ALL, params, out=whole, batch_domains=0)
    b = replay_local(src, ALL, params, out=streamed, batch_domains=2)
    assert streamed.read_bytes() == whole.read_bytes()
    for s, r in zip(a.summaries, b.summaries, strict=True):
        assert s.intervals == r.intervals and s.shortfall == r.shortfall
        assert s.slack == pytest.approx(r.slack, rel=1e-12)


def test_streaming_refuses_a_domain_whose_rows_are_apart(tmp_path, capsys):
    out = tmp_path / "o.csv"
    assert main(["replay", str(TRACE), "--batch-domains", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "has rows apart" in err and "--batch-domains 0" in err and err.count("\n") == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("text", "message"), BAD_TRACES)
def test_bad_parquet_rows_are_named_by_row(tmp_path, capsys, text, message):
    """The plain reader's checks, on Parquet: file, row, problem; exit 2; nothing written."""
    path = tmp_path / "bad.csv"
    path.write_text(text)
    try:
        table = pa.csv.read_csv(
            path,
            convert_options=pa.csv.ConvertOptions(
                column_types={"domain": pa.string(), "time": pa.float64(), "usage": pa.float64()}
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        pytest.skip("not representable as a typed Parquet table")
    if set(table.column_names) != {"time", "domain", "usage"} or table.num_rows == 0:
        pytest.skip("header problems are CSV's")
    pq.write_table(table, tmp_path / "bad.parquet")
    out = tmp_path / "o.csv"
    assert main(["replay", str(tmp_path / "bad.parquet"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.parquet: row " in err and err.count("\n") == 1
    assert not out.exists()


def test_the_usage_std_column_reaches_the_bank(tmp_path, monkeypatch):
    from viresad.filters.bank import SisoBank

    seen = []
    step = SisoBank.step

    def spy(self, slots, y, cap=None, throttled=None, usage_std=None):
        seen.append(usage_std)
        return step(self, slots, y, cap, throttled, usage_std=usage_std)

    monkeypatch.setattr(SisoBank, "step", spy)
    path = tmp_path / "t.csv"
    path.write_text("time,domain,usage,usage_max,usage_std\n5,a,3,9,1.5\n10,a,4,,\n")
    trace = read_trace(path)
    assert trace.usage_max[0] == 9 and np.isnan(trace.usage_std[1])
    replay_local(path, ["adaptive"], params)
    assert seen[0].tolist()[0] == 1.5 and np.isnan(seen[1][0])
    back = Batch.from_trace(trace).to_trace()
    assert back.domain == trace.domain and back.usage_max.tolist()[0] == 9.0


def test_domains_sharing_parameters_replay_as_domains_added_one_by_one(tmp_path):
    """One FilterParams object for every domain: one SisoBank.add_many for them all; a new
    object per domain (this module's `params`): one add per domain. Same bytes."""
    shared = FilterParams()
    src = _fleet_like(tmp_path, n_domains=12)
    many = replay_local(src, ALL, lambda _: shared, out=tmp_path / "a.csv")
    one_by_one = replay_local(src, ALL, params, out=tmp_path / "b.csv")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert many.summaries == one_by_one.summaries


def test_generator_is_seeded_and_planetlab_like(tmp_path):
    from viresad.fleet.generate import main as generate

    for d in ("a", "b"):
        assert (
            generate(
                [
                    "--domains",
                    "30",
                    "--intervals",
                    "288",
                    "--seed",
                    "4",
                    "--part-domains",
                    "16",
                    "--out",
                    str(tmp_path / d),
                ]
            )
            == 0
        )
    parts = sorted((tmp_path / "a").iterdir())
    assert [p.name for p in parts] == ["part-00000.parquet", "part-00001.parquet"]
    a, b = pq.read_table(tmp_path / "a"), pq.read_table(tmp_path / "b")
    assert a.equals(b)
    usage = np.asarray(a.column("usage")).reshape(30, 288)
    assert usage.min() >= 0 and usage.max() <= 100 and (usage == np.rint(usage)).all()
    assert 2 < np.median(usage.mean(axis=1)) < 30  # mostly low, as PlanetLab's VMs
    result = replay_local(tmp_path / "a", ["kalman"], params, batch_domains=5)
    assert result.domains == 30 and result.summaries[0].intervals == 30 * 288


def test_names_that_need_quotes_are_written_as_csv_writer_quotes_them(tmp_path):
    path = tmp_path / "q.csv"
    path.write_text('time,domain,usage\n5,"a,b",3\n10,"a,b",4.25\n5,"q""x",1e-7\n7, web ,2\n')
    old, new = tmp_path / "old.csv", tmp_path / "new.csv"
    _plain(path, ALL, old)
    replay_local(path, ALL, params, out=new)
    assert new.read_bytes() == old.read_bytes() and b'"a,b"' in new.read_bytes()
    gz = tmp_path / "new.csv.gz"
    replay_local(path, ALL, params, out=gz)
    assert gzip.decompress(gz.read_bytes()) == old.read_bytes()


def test_groups_replay_the_whole_trace_and_absent_members_are_named(tmp_path, capsys):
    src = _fleet_like(tmp_path, n_domains=4)
    args = ["replay", str(src), "--group", "g=vm-0,vm-1", "--format", "json"]
    assert main([*args, "--batch-domains", "1"]) == 0  # members in one batch regardless
    assert json.loads(capsys.readouterr().out)["filters"][0]["intervals"] == 160
    assert main(["replay", str(src), "--group", "g=vm-0,nope"]) == 2
    assert "group domain(s) nope do not occur" in capsys.readouterr().err


def test_progress_bar_only_on_a_terminal(tmp_path, capsys, monkeypatch):
    pytest.importorskip("tqdm")
    src = _fleet_like(tmp_path)
    assert main(["replay", str(src)]) == 0
    assert capsys.readouterr().err == ""  # not a TTY: no bar
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert main(["replay", str(src), "--batch-domains", "2"]) == 0
    assert "domains" in capsys.readouterr().err


def test_a_large_csv_streams_and_names_rows(tmp_path, monkeypatch, capsys):
    """Past the size limits (lowered here): Arrow's streaming reader, and problems named by
    data row rather than by the plain reader's line."""
    import viresad.fleet.io as fio

    src = _fleet_like(tmp_path, n_domains=6)
    gz = tmp_path / "big.csv.gz"
    gz.write_bytes(gzip.compress(src.read_bytes()))
    whole = replay_local(src, ALL, params, out=tmp_path / "a.csv", batch_domains=0)
    monkeypatch.setattr(fio, "WHOLE_BYTES", 16)
    monkeypatch.setattr(fio, "EXACT_BYTES", 16)
    monkeypatch.setattr(fio, "_READ_BLOCK", 1 << 10)  # many chunks
    monkeypatch.setattr(fio, "BATCH_DOMAINS", 4)
    for path in (src, gz):
        got = replay_local(path, ALL, params, out=tmp_path / "b.csv")
        assert (tmp_path / "b.csv").read_bytes() == (tmp_path / "a.csv").read_bytes()
        assert [s.shortfall for s in got.summaries] == [s.shortfall for s in whole.summaries]
    bad = tmp_path / "bad.csv"
    lines = src.read_text().splitlines()
    lines[50] = lines[50].rsplit(",", 1)[0] + ",-4"
    bad.write_text("\n".join(lines) + "\n")
    assert main(["replay", str(bad), "--out", str(tmp_path / "c.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: row 50: negative usage -4" in err and err.count("\n") == 1
    assert not (tmp_path / "c.csv").exists()


def test_what_the_plain_reader_accepts_is_accepted(tmp_path):
    """Lines of blanks, which Arrow's parser refuses, are skipped as the plain reader does."""
    path = tmp_path / "t.csv"
    path.write_text("time,domain,usage\n5,a,3\n   \n , , \n10,a,4\n")
    old, new = tmp_path / "old.csv", tmp_path / "new.csv"
    _plain(path, ALL, old)
    replay_local(path, ALL, params, out=new)
    assert new.read_bytes() == old.read_bytes()


def test_parquet_datasets_by_url(tmp_path):
    """file:// through pyarrow's filesystems; memory:// through fsspec's (object storage,
    s3:// or gs://, takes the same paths)."""
    from viresad.fleet.generate import write as generate

    generate(tmp_path / "in", domains=30, intervals=24, seed=2, part_domains=10)
    ref = replay_local(tmp_path / "in", ALL, params)
    got = replay_local(f"file://{tmp_path / 'in'}", ALL, params)
    assert got.summaries == ref.summaries and got.domains == 30
    fsspec = pytest.importorskip("fsspec")
    mem = fsspec.filesystem("memory")
    for f in sorted((tmp_path / "in").iterdir()):
        mem.pipe(f"/fleet-test/in/{f.name}", f.read_bytes())
    try:
        got = replay_local("memory://fleet-test/in", ALL, params)
        assert got.summaries == ref.summaries
        with pytest.raises(TraceError, match="not found"):
            replay_local("memory://fleet-test/nothing", ALL, params)
    finally:
        mem.rm("/fleet-test", recursive=True)


def test_the_generator_writes_the_same_trace_as_csv(tmp_path):
    from viresad.fleet.generate import write as generate

    generate(tmp_path / "p", domains=12, intervals=20, seed=5, part_domains=5)
    generate(tmp_path / "c", domains=12, intervals=20, seed=5, part_domains=5, fmt="csv")
    a = replay_local(tmp_path / "p", ALL, params, batch_domains=0)
    b = replay_local(tmp_path / "c" / "trace.csv.gz", ALL, params)
    assert a.summaries == b.summaries and a.domains == b.domains == 12


def test_with_sample_columns_both_paths_agree(tmp_path):
    rng = np.random.default_rng(9)
    lines = ["time,domain,usage,usage_max,usage_std"]
    for d in range(5):
        for k in range(60):
            u = rng.uniform(0, 80)
            extra = ",," if k % 7 == 0 else f",{u + rng.uniform(0, 20):.4g},{rng.uniform(0, 9):.4g}"
            lines.append(f"{5 * k},vm{d},{u:.4g}{extra}")
    path = tmp_path / "s.csv"
    path.write_text("\n".join(lines) + "\n")
    old, new = tmp_path / "old.csv", tmp_path / "new.csv"
    sums = _plain(path, ALL, old)
    got = replay_local(path, ALL, params, out=new)
    assert new.read_bytes() == old.read_bytes() and got.summaries == sums
