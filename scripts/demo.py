#!/usr/bin/env python3
"""The README's first command: simulate the default case and track it.

Simulates the paper-like V flight (seed 1, sigma 1 Hz) into out/demo/case,
tracks it online into out/demo/track and prints where the outputs are.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.cli import run_cli  # noqa: E402
from dtrack.pipeline import human_summary, track_case  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, write_doppler_case  # noqa: E402


def main(argv=None):
    out = ROOT / "out" / "demo"
    case = out / "case"
    info = write_doppler_case(case, Scenario("V", "paper", seed=1), DopplerSimConfig())
    print(f"simulated case: {case} ({info['duration_s']:.1f} s, {info['measurements']} Dopplers)")
    summary = track_case(case, out / "track", BackendConfig(mode="online"))
    print(human_summary(summary))
    print(f"outputs: {out / 'track'} (track.csv, track_online.csv, summary.json, track.geojson)")


if __name__ == "__main__":
    sys.exit(run_cli(main))
