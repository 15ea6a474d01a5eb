#!/usr/bin/env python3
"""What the vertical-motion model costs the online tracker, against no vertical model in the same run.

    nice -n 10 python bench/bench_vertical_cost.py CASE [CASE ...] --noise-hz 0.4 [--repeat 2]

Runs :class:`dtrack.backend.online.OnlineTracker` on each Doppler case (told
``--noise-hz``, as bench/bench_scenes.py tells its scenes) with
``vertical_speed_std_mps = 0`` (the baseline: no vertical model) and with
``vertical_online`` (each causal Doppler's sigma made at the latest
estimates, the vertical speed estimated on the start-up's Dopplers),
alternating, ``--repeat`` times.  Prints per configuration the CPU time
(``process_time``) of the start-up's pushes (up to the one that completes it),
the mean / p99 CPU of the pushes after it, the vertical speed the
start-up estimated, and the ratios to the baseline; and the load average
(the development machine is shared: CPU times are the figures to compare).
"""

from __future__ import annotations

import argparse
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


def run(site, meas, config):
    tr = OnlineTracker(site, resolve_noise(config, capture=False))
    cpu, first = [], None
    for i, b in enumerate(batches_from_measurements(meas)):
        t0 = time.process_time()
        tr.push(b)
        cpu.append(time.process_time() - t0)
        if first is None and tr.init is not None:
            first = i  # the push that completed the start-up (its solve's last slice, the vertical estimate)
    cpu = np.array(cpu) * 1e3
    after = cpu[first + 1:]
    head = tr._head
    sv = head.vertical.sigma_mps if head is not None and head.vertical is not None else 0.0
    return {"startup_ms": float(cpu[:first + 1].sum()), "mean_ms": float(after.mean()),
            "p99_ms": float(np.percentile(after, 99)), "sigma_vz": sv}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cases", nargs="+")
    ap.add_argument("--noise-hz", type=float, required=True)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    for case in args.cases:
        site = read_site(Path(case) / "site.json")
        meas = read_dopplers(Path(case) / "dopplers.csv", site.receiver_ids)
        res = {"baseline": [], "vertical": []}
        for _ in range(args.repeat):
            for name, sv in (("baseline", 0.0), ("vertical", BackendConfig().vertical_speed_std_mps)):
                res[name].append(run(site, meas, BackendConfig(noise_hz=args.noise_hz, vertical_speed_std_mps=sv,
                                                               vertical_online=sv > 0)))
        print(f"{case} (load {os.getloadavg()[0]:.1f})")
        base = {k: np.median([r[k] for r in res["baseline"]]) for k in res["baseline"][0]}
        for name, runs in res.items():
            med = {k: np.median([r[k] for r in runs]) for k in runs[0]}
            print(f"  {name:9s} start-up {med['startup_ms']:8.1f} ms  step mean {med['mean_ms']:6.2f} ms  "
                  f"p99 {med['p99_ms']:6.2f} ms  sigma_vz {med['sigma_vz']:.3f} m/s  ratios "
                  f"{med['startup_ms'] / base['startup_ms']:.2f} / {med['mean_ms'] / base['mean_ms']:.2f} / "
                  f"{med['p99_ms'] / base['p99_ms']:.2f}")


if __name__ == "__main__":
    main()
