#!/usr/bin/env python3
"""The README's first command: simulate the default case and process it."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dtrack.cli import run_cli  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, write_doppler_case  # noqa: E402


def main(argv=None):
    out = ROOT / "out" / "demo"
    case = out / "case"
    info = write_doppler_case(case, Scenario("V", "paper", seed=1), DopplerSimConfig())
    print(f"simulated case: {case} ({info['duration_s']:.1f} s, {info['measurements']} Dopplers)")


if __name__ == "__main__":
    sys.exit(run_cli(main))
