"""Public cloud traces converted to the replay format (time, domain, usage[, usage_max]).

    python -m viresad.fleet.formats azure READINGS.csv[.gz]... --vmtable vmtable.csv[.gz]
        --out DIR [--buckets 16]
    python -m viresad.fleet.formats bitbrains DIR_OF_VM_FILES --out TRACE.parquet

Azure public dataset V1 (github.com/Azure/AzurePublicDataset, AzurePublicDatasetV1):
`vm_cpu_readings-file-*-of-125.csv.gz`, no header, `timestamp, vm id, min cpu, max cpu,
avg cpu` (seconds, 5-min readings, percent of the VM), and `vmtable.csv.gz` whose 10th
column is the VM's core count bucket (`>24` is read as 24). usage = avg x cores and
usage_max = max x cores: percent of one CPU, as viresad's traces. The readings are in time
order, so the output is DIR/part-NNNNN.parquet with every VM in one bucket of its id (each
part holds whole VMs, in time order): `viresad replay DIR` replays part by part.

Bitbrains GWA-T-12 (fastStorage, Rnd; gwa.ewi.tudelft.nl): one `N.csv` per VM, `;`
separated with a header, `Timestamp [ms]` (seconds, despite the name), `CPU cores`,
`CPU capacity provisioned [MHZ]`, `CPU usage [MHZ]`. usage = usage MHz / (capacity MHz /
cores) x 100; the domain is the file's stem.

Neither dataset may be redistributed here: tests/data/ holds small synthetic files in
these schemas (tests/data/README.md); docs/fleet.md says where to get the real ones.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from viresad.trace import TraceError

AZURE_READINGS = ("timestamp", "vmid", "min_cpu", "max_cpu", "avg_cpu")
AZURE_CORES_COLUMN = 9  # vmtable: vmid, subscription, deployment, created, deleted,
# maxcpu, avgcpu, p95maxcpu, category, corecount bucket, memory bucket
SCHEMA = pa.schema(
    [
        ("time", pa.float64()),
        ("domain", pa.string()),
        ("usage", pa.float64()),
        ("usage_max", pa.float64()),
    ]
)


def _cores(value: str) -> float:
    text = value.strip().lstrip(">")
    try:
        cores = float(text)
    except ValueError:
        return np.nan
    return cores if cores > 0 else np.nan


def azure_cores(vmtable: Path) -> dict[str, float]:
    table = pacsv.read_csv(
        vmtable,
        read_options=pacsv.ReadOptions(autogenerate_column_names=True),
        convert_options=pacsv.ConvertOptions(
            column_types={"f0": pa.string(), f"f{AZURE_CORES_COLUMN}": pa.string()},
            include_columns=["f0", f"f{AZURE_CORES_COLUMN}"],
        ),
    )
    ids = table.column("f0").to_pylist()
    buckets = table.column(f"f{AZURE_CORES_COLUMN}").to_pylist()
    return {i: _cores(b) for i, b in zip(ids, buckets, strict=True)}


def convert_azure(
    readings: list[Path], vmtable: Path, out: Path, buckets: int = 16
) -> tuple[int, int]:
    """Returns (rows written, rows skipped: a VM without a core count in the VM table)."""
    cores = azure_cores(vmtable)
    ids = pa.array(list(cores), pa.string())
    core_of = np.array(list(cores.values()), dtype=float)
    out.mkdir(parents=True, exist_ok=True)
    writers: dict[int, pq.ParquetWriter] = {}
    written = skipped = 0
    try:
        for path in readings:
            reader = pacsv.open_csv(
                path,
                read_options=pacsv.ReadOptions(column_names=list(AZURE_READINGS)),
                convert_options=pacsv.ConvertOptions(
                    column_types={
                        "timestamp": pa.float64(),
                        "vmid": pa.string(),
                        "min_cpu": pa.float64(),
                        "max_cpu": pa.float64(),
                        "avg_cpu": pa.float64(),
                    }
                ),
            )
            for chunk in reader:
                vm = chunk.column("vmid")
                where = pc.index_in(vm, value_set=ids).to_numpy(zero_copy_only=False)
                known = ~np.isnan(where.astype(float))
                n_cpu = np.full(len(where), np.nan)
                n_cpu[known] = core_of[where[known].astype(np.int64)]
                ok = ~np.isnan(n_cpu)
                skipped += int((~ok).sum())
                avg = chunk.column("avg_cpu").to_numpy(zero_copy_only=False)
                mx = chunk.column("max_cpu").to_numpy(zero_copy_only=False)
                enc = pc.dictionary_encode(vm)
                per_id = np.array([hash_bucket(v, buckets) for v in enc.dictionary.to_pylist()])
                bucket = per_id[enc.indices.to_numpy(zero_copy_only=False)]
                table = pa.table(
                    {
                        "time": chunk.column("timestamp"),
                        "domain": vm,
                        "usage": avg * n_cpu,
                        "usage_max": mx * n_cpu,
                    },
                    schema=SCHEMA,
                ).filter(pa.array(ok))
                kept = bucket[ok]
                for b in np.unique(kept):
                    if int(b) not in writers:
                        writers[int(b)] = pq.ParquetWriter(
                            out / f"part-{int(b):05d}.parquet", SCHEMA
                        )
                    writers[int(b)].write_table(table.filter(pa.array(kept == b)))
                written += table.num_rows
    finally:
        for w in writers.values():
            w.close()
    return written, skipped


def hash_bucket(vmid: str, buckets: int) -> int:
    """A stable bucket of an id (Python's hash() of a str changes between runs)."""
    import zlib

    return zlib.crc32(vmid.encode()) % buckets


BITBRAINS = {
    "time": "Timestamp [ms]",
    "cores": "CPU cores",
    "capacity": "CPU capacity provisioned [MHZ]",
    "usage": "CPU usage [MHZ]",
}


def read_bitbrains_vm(path: Path) -> pa.Table:
    text = path.read_text(encoding="utf-8").replace(";\t", ";")
    table = pacsv.read_csv(
        io.BytesIO(text.encode()),
        parse_options=pacsv.ParseOptions(delimiter=";"),
        convert_options=pacsv.ConvertOptions(strings_can_be_null=False),
    )
    names = {c.strip(): c for c in table.column_names}
    missing = [v for v in BITBRAINS.values() if v not in names]
    if missing:
        raise TraceError(f"{path}: not a Bitbrains VM file: no column(s) {', '.join(missing)}")
    col = lambda k: table.column(names[BITBRAINS[k]]).to_numpy().astype(float)  # noqa: E731
    cores, capacity, usage_mhz = col("cores"), col("capacity"), col("usage")
    with np.errstate(divide="ignore", invalid="ignore"):
        usage = np.where(capacity > 0, usage_mhz / (capacity / cores) * 100.0, 0.0)
    time_s = col("time")
    keep = np.concatenate(([True], np.diff(time_s) > 0))  # a repeated timestamp: the first
    n = int(keep.sum())
    return pa.table(
        {
            "time": time_s[keep],
            "domain": pa.array([path.stem] * n, pa.string()),
            "usage": usage[keep],
            "usage_max": np.full(n, np.nan),
        },
        schema=SCHEMA,
    )


def convert_bitbrains(vm_dir: Path, out: Path) -> int:
    files = sorted(vm_dir.glob("*.csv"), key=lambda p: (len(p.stem), p.stem))
    if not files:
        raise TraceError(f"{vm_dir}: no VM .csv file")
    rows = 0
    with pq.ParquetWriter(out, SCHEMA) as writer:
        for f in files:
            table = read_bitbrains_vm(f)
            writer.write_table(table)
            rows += table.num_rows
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m viresad.fleet.formats",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="format", required=True)
    az = sub.add_parser("azure")
    az.add_argument("readings", nargs="+", type=Path)
    az.add_argument("--vmtable", type=Path, required=True)
    az.add_argument("--out", type=Path, required=True)
    az.add_argument("--buckets", type=int, default=16)
    bb = sub.add_parser("bitbrains")
    bb.add_argument("vm_dir", type=Path)
    bb.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        if args.format == "azure":
            written, skipped = convert_azure(args.readings, args.vmtable, args.out, args.buckets)
            print(f"{args.out}: {written} rows ({skipped} skipped: VM not in the VM table)")
        else:
            print(f"{args.out}: {convert_bitbrains(args.vm_dir, args.out)} rows")
    except (TraceError, OSError, pa.ArrowInvalid) as exc:
        print(f"viresad: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
