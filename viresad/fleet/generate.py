"""PlanetLab-like synthetic traces for benchmarks and tests: a fleet of any size.

    python -m viresad.fleet.generate --domains N --intervals K --seed S --out DIR
        [--interval-s 300] [--part-domains 10000] [--format parquet|csv]

Per domain (the shape of the CoMon PlanetLab days in ../shared/data: most VMs low, a few
busy, integer percent): a log-normal level (median 8 %), a diurnal term with a random
phase, AR(1) noise, bursts (rare onsets, a few intervals long, up to 100 %), and a share of
idle domains (0-3 %). Written as DIR/part-NNNNN.parquet (domains in order, each domain's
rows together, one row group per 1,000 domains) or DIR/trace.csv.gz. Same seed, same
bytes. Synthetic: no claim that it matches any real fleet beyond this rough shape.
"""

from __future__ import annotations

import argparse
import gzip
import sys
from pathlib import Path

import numpy as np

IDLE_SHARE = 0.05
ROW_GROUP_DOMAINS = 1_000


def usage_matrix(rng: np.random.Generator, n: int, k: int, interval_s: float = 300.0) -> np.ndarray:
    """(n domains, k intervals) of integer percent of one CPU, in [0, 100]."""
    level = np.exp(rng.normal(np.log(8.0), 1.0, n))[:, None]
    t = np.arange(k) * interval_s
    phase = rng.uniform(0, 2 * np.pi, n)[:, None]
    diurnal = 1.0 + rng.uniform(0.0, 0.5, n)[:, None] * np.sin(2 * np.pi * t / 86400 + phase)
    noise = np.empty((n, k))
    e = rng.normal(0.0, 1.0, (n, k)) * (0.25 * level)
    noise[:, 0] = e[:, 0]
    for j in range(1, k):  # AR(1): a domain's usage is correlated from one reading to the next
        noise[:, j] = 0.7 * noise[:, j - 1] + e[:, j]
    usage = level * diurnal + noise
    onsets = rng.random((n, k)) < 0.01
    length = rng.integers(1, 6, (n, k))
    height = rng.uniform(20, 100, (n, k))
    burst = np.zeros((n, k))
    for d in range(5):  # a burst lasts `length` intervals from its onset
        on = np.roll(onsets & (length > d), d, axis=1)
        on[:, :d] = False
        burst = np.maximum(burst, np.where(on, np.roll(height, d, axis=1), 0.0))
    usage = np.maximum(usage, burst)
    idle = rng.random(n) < IDLE_SHARE
    usage[idle] = rng.integers(0, 4, (int(idle.sum()), k))
    return np.clip(np.rint(usage), 0, 100)


def write(
    out: Path,
    domains: int,
    intervals: int,
    seed: int,
    interval_s: float = 300.0,
    part_domains: int = 10_000,
    fmt: str = "parquet",
) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    width = len(str(max(domains - 1, 1)))
    written = []
    csv_fh = None
    if fmt == "csv":
        csv_path = out / "trace.csv.gz"
        csv_fh = gzip.open(csv_path, "wt", newline="", compresslevel=1)  # noqa: SIM115 (finally)
        csv_fh.write("time,domain,usage\n")
        written.append(csv_path)
    try:
        for part, start in enumerate(range(0, domains, part_domains)):
            n = min(part_domains, domains - start)
            rng = np.random.default_rng([seed, part])  # a part is the same whatever N
            usage = usage_matrix(rng, n, intervals, interval_s)
            names = [f"vm-{i:0{width}d}" for i in range(start, start + n)]
            time_s = np.tile(np.arange(intervals) * interval_s, n)
            if csv_fh is not None:
                for i, name in enumerate(names):
                    csv_fh.writelines(
                        f"{t:g},{name},{u:g}\n"
                        for t, u in zip(time_s[:intervals], usage[i], strict=True)
                    )
                continue
            import pyarrow as pa
            import pyarrow.parquet as pq

            codes = np.repeat(np.arange(n, dtype=np.int32), intervals)
            table = pa.table(
                {
                    "time": time_s,
                    "domain": pa.DictionaryArray.from_arrays(codes, pa.array(names)),
                    "usage": usage.reshape(-1),
                }
            )
            path = out / f"part-{part:05d}.parquet"
            pq.write_table(table, path, row_group_size=ROW_GROUP_DOMAINS * intervals)
            written.append(path)
    finally:
        if csv_fh is not None:
            csv_fh.close()
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m viresad.fleet.generate", description=__doc__)
    ap.add_argument("--domains", type=int, required=True)
    ap.add_argument("--intervals", type=int, default=288)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--interval-s", type=float, default=300.0)
    ap.add_argument("--part-domains", type=int, default=10_000)
    ap.add_argument("--format", choices=("parquet", "csv"), default="parquet")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.domains < 1 or args.intervals < 1 or args.part_domains < 1:
        ap.error("--domains, --intervals and --part-domains must be >= 1")
    files = write(
        args.out,
        args.domains,
        args.intervals,
        args.seed,
        args.interval_s,
        args.part_domains,
        args.format,
    )
    print(
        f"{args.out}: {args.domains} domains x {args.intervals} intervals in {len(files)} file(s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
