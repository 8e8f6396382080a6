"""A prototype, measured before it is built: raising a pinned domain's cap within the interval.

    python benchmarks/reflex_prototype.py [--seeds 5] [--workloads wl1,wl2] [--jobs 2]

The daemon acts at the end of each 5-s interval; in the simulated host's client steps the
SLO is lost in the first seconds of a step, while the cap is still the low phase's
(docs/research.md, closed loop). This runs the closed-loop simulated host with a control
loop that, after every 1-s poll, raises the cap of each domain whose newest sample reads
>= (1 - MARGIN) x its cap in force, K polls running, to GROWTH x the cap (within a_max, by
the same validated write as the interval's caps), and prints SLO obedience and allocation
against the unchanged loop for kalman and last at c = 0.75-0.85 and adaptive at targets
0.05-0.2 (guard off, mean of seeds).

It subclasses ControlLoop and reads its private members: a measurement of the idea, not
the feature. The plant's accounting is exact (a pinned tier reads its cap), so MARGIN is
small; on the real Xen a pinned guest reads 0.7-0.9 of its cap (filters/guard.py), where
this test would need the guard's learned ratio and evidence.
"""

from __future__ import annotations

import argparse
import statistics
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from viresad.lab import experiment
from viresad.lab.reproduction import paper_params
from viresad.loop import ControlLoop

MARGIN = 0.05
GROWTH = 1.3
VARIANTS = (
    *(("kalman", {"c": c}) for c in (0.75, 0.8, 0.85)),
    *(("last", {"c": c}) for c in (0.75, 0.8, 0.85)),
    *(("adaptive", {"target_exceedance": t}) for t in (0.05, 0.1, 0.2)),
)


class ReflexLoop(ControlLoop):
    polls = 1  # K: polls running at the cap before the raise (0: the unchanged loop)

    def tick(self) -> None:
        newest: dict = {}
        poll = self.backend.poll

        def recording():
            out = poll()
            for frame in out.frames:
                newest.update(frame.usage_pct)
            return out

        self.backend.poll = recording  # type: ignore[method-assign]
        try:
            super().tick()
        finally:
            del self.backend.poll
        if self.polls:
            self._raise(newest)

    def _raise(self, newest: dict) -> None:
        pinned_for = self.__dict__.setdefault("_pinned_for", {})
        infos, allocations, params = [], [], []
        for ref, usage in newest.items():
            cap = self._caps.in_force.get(ref)
            if not cap or not self._domains._is_current(ref):  # uncapped, or not controlled
                continue
            pinned = usage >= (1.0 - MARGIN) * cap
            pinned_for[ref] = pinned_for.get(ref, 0) + 1 if pinned else 0
            if pinned_for[ref] >= self.polls:
                p = self.config.effective_params(ref.name)
                infos.append(self._domains.info(ref.name))
                allocations.append(min(GROWTH * cap, p.a_max))
                params.append(p)
                pinned_for[ref] = 0
        if infos:
            self._caps.apply(self.config, infos, np.array(allocations), params)


def one_run(task: tuple[int, str, str, dict, int]) -> tuple[float, float, float]:
    polls, workload, controller, knob, seed = task
    ReflexLoop.polls = polls
    experiment.ControlLoop = ReflexLoop  # run_controller builds its loop from this name
    summary = experiment.run_controller(controller, workload, seed, paper_params(**knob))[1]
    return summary.allocation_pct["web"], summary.allocation_pct["db"], summary.slo_obedience


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--workloads", default="wl1,wl2")
    ap.add_argument("--polls", default="0,1,2", help="K values to compare (0: unchanged)")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    seeds = range(1, args.seeds + 1)
    polls = [int(k) for k in args.polls.split(",")]
    cells = [
        (k, wl, ctl, knob)
        for wl in args.workloads.split(",")
        for ctl, knob in VARIANTS
        for k in polls
    ]
    tasks = [(*cell, seed) for cell in cells for seed in seeds]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(one_run, tasks, chunksize=len(seeds)))
    print(
        f"{'workload':8} {'controller':10} {'knob':24} {'K':>2} {'web %':>6} {'db %':>6} {'SLO':>6}"
    )
    for i, (k, wl, ctl, knob) in enumerate(cells):
        runs = results[i * len(seeds) : (i + 1) * len(seeds)]
        web, db, slo = (statistics.fmean(r[j] for r in runs) for j in range(3))
        label = ", ".join(f"{key}={value:g}" for key, value in knob.items())
        print(f"{wl:8} {ctl:10} {label:24} {k:>2} {web:>6.1f} {db:>6.1f} {slo:>6.3f}")


if __name__ == "__main__":
    main()
