#!/usr/bin/env python3
"""Front end alone: ``frontend.py CAPTURE --out OUT`` writes OUT/dopplers.csv and
one time-Doppler spectrogram PNG per receiver (with truth when truth.csv exists)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.cli import run_cli  # noqa: E402
from dtrack.config import add_dataclass_flags, read_config, resolve  # noqa: E402
from dtrack.frontend import FrontendConfig  # noqa: E402
from dtrack.io.capture import read_capture  # noqa: E402
from dtrack.pipeline import run_frontend_outputs  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("capture", type=Path, help="capture folder (site.json + SigMF recordings)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [frontend] table")
    p.add_argument("--no-plots", action="store_true", help="skip the spectrogram PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_flags(p, FrontendConfig, "front end parameters")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    config = resolve(FrontendConfig, args, read_config(args.config) if args.config else None, "frontend",
                     args.config or "config")
    read_capture(args.capture)  # every check of the capture before any work
    protected = list(args.capture.iterdir())
    _, info = run_frontend_outputs(args.capture, args.out, config, plots=not args.no_plots,
                                   progress=not args.no_progress, protected=protected)
    print(json.dumps(info))


if __name__ == "__main__":
    sys.exit(run_cli(main))
