"""`viresad replay` at fleet scale, next to a plain Python loop in the same run.

    python benchmarks/bench_replay.py [--shared ../shared] [--work /tmp/bench_replay]
        [--skip-million] [--skip-dask] [--profile]

Targets (issue 17): one PlanetLab day with --out >= 8x faster than a per-row Python loop
doing the same filter step and writing the same rows; the ten days in one call < 2 s; a
synthetic 100,000 domains x 288 intervals, Parquet in and out, < 10 s and < 2 GB RSS;
1,000,000 domains streaming with RSS < 2 GB (time reported); Dask 1 vs 2 workers.
Wall times are of `python -m viresad ...` processes (interpreter and imports included)
unless marked in-process; RSS is the process's peak (getrusage of the child).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from viresad.filters.reference import ScalarFilter
from viresad.params import FilterParams

PY = sys.executable


def plain_loop(day: Path, out: Path) -> float:
    """The per-row loop: csv module in, ScalarFilter per domain, csv module out."""
    t0 = time.perf_counter()
    filters: dict[str, ScalarFilter] = {}
    with gzip.open(day, "rt", newline="") as fh, open(out, "w", newline="") as dst:
        w = csv.writer(dst)
        w.writerow(["time", "domain", "usage", "prediction", "allocation"])
        reader = csv.reader(fh)
        next(reader)
        for t, d, u in reader:
            f = filters.get(d)
            if f is None:
                f = filters[d] = ScalarFilter(FilterParams(filter="mcckf"))
            usage = float(u)
            pred, alloc = f.step(usage)
            w.writerow([f"{float(t):.10g}", d, f"{usage:.6f}", f"{pred:.6f}", f"{alloc:.6f}"])
    return time.perf_counter() - t0


_MEASURE = (
    "import resource, subprocess, sys, time; t0 = time.perf_counter(); "
    "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
    "print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
)


def run(cmd: list[str], timeout_s: float = 3600) -> tuple[float, float]:
    """(wall s, peak RSS GB) of one command, measured by a fresh parent of its own (the
    children's ru_maxrss is a maximum over every child a process has waited for)."""
    proc = subprocess.run(
        [PY, "-c", _MEASURE, *cmd], check=True, capture_output=True, text=True, timeout=timeout_s
    )
    wall, rss_kb = proc.stdout.split()
    return float(wall), int(rss_kb) / 2**20


def best(cmd: list[str], n: int = 3) -> float:
    return min(run(cmd)[0] for _ in range(n))


def generate(out: Path, domains: int) -> None:
    if (out / "part-00000.parquet").exists():
        return
    cmd = [PY, "-m", "viresad.fleet.generate", "--domains", str(domains), "--intervals", "288"]
    subprocess.run([*cmd, "--seed", "1", "--out", str(out)], check=True, timeout=3600)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.environ.get("VIRESAD_SHARED", "../shared"))
    ap.add_argument("--work", default="/tmp/bench_replay")
    ap.add_argument("--skip-million", action="store_true")
    ap.add_argument("--skip-dask", action="store_true")
    ap.add_argument("--profile", action="store_true", help="cProfile one 10,000-domain part")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    days = sorted((Path(args.shared) / "data" / "planetlab").glob("*.csv.gz"))
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start")

    if days:
        day = max(days, key=lambda p: p.stat().st_size)  # the largest day
        loop = min(plain_loop(day, work / "loop.csv") for _ in range(2))
        from viresad.fleet.run import replay_local

        p = FilterParams()
        inproc = []
        for _ in range(3):
            t0 = time.perf_counter()
            replay_local(day, ["mcckf"], lambda _: p, out=work / "fleet.csv")
            inproc.append(time.perf_counter() - t0)
        same = (work / "loop.csv").read_bytes() == (work / "fleet.csv").read_bytes()
        cli = best([PY, "-m", "viresad", "replay", str(day), "--out", str(work / "cli.csv")])
        print(
            f"one day ({day.name}) with --out: plain loop {loop:.2f} s; fleet in-process "
            f"{min(inproc):.3f} s ({loop / min(inproc):.1f}x); `viresad replay` process "
            f"{cli:.2f} s ({loop / cli:.1f}x); loop's CSV identical: {same}"
        )
        ten = best([PY, "-m", "viresad", "replay", *map(str, days)])
        ten_out = best([PY, "-m", "viresad", "replay", *map(str, days), "--out", str(work / "ten")])
        print(f"ten days in one call: {ten:.2f} s; with --out: {ten_out:.2f} s")
        idle = best([PY, "-c", "import viresad.cli, viresad.fleet.run"])
        print(f"  of which interpreter + imports (numpy, pyarrow): {idle:.2f} s")
    else:
        print(f"PlanetLab: skipped, no days under {args.shared}/data/planetlab")

    fleet = work / "100k"
    generate(fleet, 100_000)
    shutil.rmtree(work / "100k-out", ignore_errors=True)
    wall, rss = run([PY, "-m", "viresad", "replay", str(fleet), "--out", f"{work}/100k-out/"])
    print(f"100,000 domains x 288, Parquet in and out: {wall:.2f} s, peak RSS {rss:.2f} GB")
    if args.profile:
        profile(fleet / "part-00000.parquet", work)

    if not args.skip_dask:
        for workers in (1, 2):
            shutil.rmtree(work / "dask-out", ignore_errors=True)
            cmd = [PY, "-m", "viresad", "replay", str(fleet), "--engine", "dask"]
            wall, _ = run([*cmd, "--workers", str(workers), "--out", f"{work}/dask-out/"])
            print(
                f"dask, {workers} worker(s), 100,000 domains, Parquet in and out: {wall:.2f} s "
                "(LocalCluster start included)"
            )

    if not args.skip_million:
        million = work / "1m"
        t0 = time.perf_counter()
        generate(million, 1_000_000)
        print(f"1,000,000 domains generated in {time.perf_counter() - t0:.0f} s (or cached)")
        wall, rss = run([PY, "-m", "viresad", "replay", str(million)])
        print(f"1,000,000 domains x 288 streaming (no --out): {wall:.1f} s, peak RSS {rss:.2f} GB")


def profile(part: Path, work: Path) -> None:
    import cProfile
    import pstats

    from viresad.fleet.run import replay_local

    p = FilterParams()
    shutil.rmtree(work / "prof-out", ignore_errors=True)
    prof = cProfile.Profile()
    prof.enable()
    replay_local(part, ["mcckf"], lambda _: p, out=f"{work}/prof-out/")
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(12)
    print("profile of one 10,000-domain part (tottime):")
    print("\n".join(buf.getvalue().splitlines()[6:22]))


if __name__ == "__main__":
    main()
