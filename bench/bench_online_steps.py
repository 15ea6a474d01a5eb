#!/usr/bin/env python3
"""Per-step cost of the online tracker on one Doppler case, both schedulings in one run.

    nice -n 10 python bench/bench_online_steps.py out/demo/case [--units 1000]

Runs :class:`dtrack.backend.online.OnlineTracker` on the case twice: with the
background work and the start-up's solve in bounded slices (``--units``, the
configuration's default) and with the baseline that runs the start-up and each
re-check whole in the push that starts it (``background_units = 0``).  Prints,
per run, p50 / p99 / max of the emitting path (wall and CPU), of the whole
step (wall and CPU; per emitted estimate after the first) and of the whole
push (every push, the start-up's included, timed from outside; then split into the pushes
of the start-up, while it buffers and runs in slices up to the one that seeds the smoother,
and those after), the ratios of the CPU p99 and max to the baseline's, and the load average (the development
machine is shared: CPU times are the figures to compare).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.noise import resolve_noise  # noqa: E402
from dtrack.backend.online import OnlineTracker  # noqa: E402
from dtrack.io.site import read_site  # noqa: E402
from dtrack.io.tables import read_dopplers  # noqa: E402
from dtrack.types import batches_from_measurements  # noqa: E402


def run(site, meas, units):
    cfg = resolve_noise(dataclasses.replace(BackendConfig(), background_units=units), capture=False)
    tr = OnlineTracker(site, cfg)
    push_ms, push_cpu_ms, in_startup = [], [], []
    for b in batches_from_measurements(meas):
        # a push of the start-up: buffering or its slices, up to the one that seeds the smoother
        in_startup.append(tr.init is None)
        t, c = time.perf_counter(), time.process_time()
        tr.push(b)
        push_ms.append((time.perf_counter() - t) * 1e3)
        push_cpu_ms.append((time.process_time() - c) * 1e3)
    tr.finish(smooth=False)  # steps any batch still waiting (none on a case longer than the start-up's catch-up)
    out = {c: np.asarray(tr.emitted[c][1:]) for c in ("latency_ms", "cpu_ms", "step_ms", "step_cpu_ms")}
    # every push from the first, the start-up's included (what a live consumer waits for)
    out["push_ms"], out["push_cpu_ms"] = np.asarray(push_ms), np.asarray(push_cpu_ms)
    startup = np.asarray(in_startup)
    out["startup push CPU"] = out["push_cpu_ms"][startup]
    out["later push CPU"] = out["push_cpu_ms"][~startup]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", type=Path, help="folder with site.json and dopplers.csv")
    p.add_argument("--units", type=int, default=BackendConfig().background_units,
                   help="background_units of the sliced run (default: the configuration's)")
    args = p.parse_args(argv)
    site = read_site(args.case / "site.json")
    meas = read_dopplers(args.case / "dopplers.csv", site.receiver_ids)
    res = {}
    for name, units in (("sliced", args.units), ("baseline whole re-checks", 0)):
        r = res[name] = run(site, meas, units)
        q = {c: np.percentile(v, [50, 99, 100]) for c, v in r.items() if len(v)}
        print(f"{name} (background_units {units}), {len(r['step_ms'])} steps, load {os.getloadavg()[0]:.1f}:")
        for c, label in (("latency_ms", "emitting path wall"), ("cpu_ms", "emitting path CPU"),
                         ("step_ms", "whole step wall"), ("step_cpu_ms", "whole step CPU"),
                         ("push_ms", "whole push wall"), ("push_cpu_ms", "whole push CPU"),
                         ("startup push CPU", "  of the start-up"), ("later push CPU", "  after it")):
            if len(r[c]):
                print(f"  {label:20s} p50 {q[c][0]:7.1f}  p99 {q[c][1]:7.1f}  max {q[c][2]:7.1f} ms"
                      f"  ({len(r[c])})")
    for c in ("step_cpu_ms", "push_cpu_ms"):
        a, b = res["sliced"][c], res["baseline whole re-checks"][c]
        print(f"{c}, sliced / baseline: p99 {np.percentile(a, 99) / np.percentile(b, 99):.3f}, "
              f"max {a.max() / b.max():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
