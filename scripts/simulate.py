#!/usr/bin/env python3
"""Simulate a case folder: ``simulate.py --level doppler --flight V --seed 1 --out DIR``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.cli import run_cli  # noqa: E402
from dtrack.errors import OutputError  # noqa: E402
from dtrack.sim import FLIGHTS, SITES, DopplerSimConfig, Scenario, write_doppler_case  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--level", choices=("doppler",), default="doppler",
                   help="doppler: dopplers.csv as an ideal front end would give (default)")
    p.add_argument("--flight", choices=FLIGHTS, default="V", help="flight shape (default V)")
    p.add_argument("--site", choices=SITES, default="paper", help="site layout (default paper)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--altitude-m", type=float, default=None, help="flight altitude (default U(8, 15) m)")
    p.add_argument("--speed-mps", type=float, default=None, help="cruise speed (default U(1, 4) m/s)")
    p.add_argument("--out", required=True, type=Path, help="case folder to write")
    p.add_argument("--force", action="store_true", help="write into an existing non-empty folder")
    d = DopplerSimConfig()
    g = p.add_argument_group("Doppler level")
    g.add_argument("--window-s", type=float, default=d.window_s, help=f"integration window (default {d.window_s} s)")
    g.add_argument("--hop-s", type=float, default=d.hop_s, help=f"instant spacing (default {d.hop_s} s)")
    g.add_argument("--noise-hz", type=float, default=d.noise_hz, help=f"Gaussian noise sigma (default {d.noise_hz} Hz)")
    g.add_argument("--dropout-probability", type=float, default=d.dropout_probability,
                   help="chance of a single missing instant (default 0)")
    g.add_argument("--dropout-runs-per-min", type=float, default=d.dropout_runs_per_min,
                   help="rate of 1-2 s outages per receiver (default 0 per minute)")
    g.add_argument("--outlier-fraction", type=float, default=d.outlier_fraction,
                   help="fraction of gross outliers (default 0)")
    g.add_argument("--outlier-span-hz", type=float, default=d.outlier_span_hz,
                   help=f"outliers uniform in +-span (default {d.outlier_span_hz} Hz)")
    g.add_argument("--blind-below-hz", type=float, default=d.blind_below_hz,
                   help="drop |Doppler| below this, as clutter cancellation does (default 0: off)")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        raise OutputError(f"{args.out}: folder exists and is not empty; pass --force to write into it")
    scenario = Scenario(args.flight, args.site, args.seed, args.altitude_m, args.speed_mps)
    config = DopplerSimConfig(window_s=args.window_s, hop_s=args.hop_s, noise_hz=args.noise_hz,
                              dropout_probability=args.dropout_probability,
                              dropout_runs_per_min=args.dropout_runs_per_min,
                              outlier_fraction=args.outlier_fraction,
                              outlier_span_hz=args.outlier_span_hz,
                              blind_below_hz=args.blind_below_hz)
    info = write_doppler_case(args.out, scenario, config)
    print(json.dumps(info))


if __name__ == "__main__":
    sys.exit(run_cli(main))
