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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("capture", type=Path, help="capture folder (site.json + SigMF recordings)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [frontend] table")
    p.add_argument("--no-plots", action="store_true", help="skip the spectrogram PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_flags(p, FrontendConfig, "front end parameters")
    return p


def run_frontend(capture, out, config: FrontendConfig, plots=True, progress=True):
    """Process ``capture`` and write ``out/dopplers.csv`` (+ PNGs); returns a summary dict."""
    import numpy as np

    from dtrack.frontend import process_capture
    from dtrack.io.capture import read_capture
    from dtrack.io.tables import write_dopplers

    capture, out = Path(capture), Path(out)
    cap = read_capture(capture)
    inputs = [capture / "site.json", capture / "truth.csv"] + [Path(r.meta_path) for r in cap.recordings] \
        + [Path(r.data_path) for r in cap.recordings]
    result = process_capture(capture, config, progress=progress)
    write_dopplers(out / "dopplers.csv", result.measurements, protected=inputs)
    written = [str(out / "dopplers.csv")]
    if plots:
        from dtrack.plots.spectrogram import write_spectrograms
        written += write_spectrograms(out, capture, result, config.window_s, protected=inputs)
    n_inst = len(result.instants_s)
    return {"dopplers": len(result.measurements), "instants": n_inst,
            "per_receiver": {rid: int(np.sum(result.measurements.receiver == rid)) for rid in cap.site.receiver_ids},
            "written": written}


def main(argv=None):
    args = build_parser().parse_args(argv)
    config = resolve(FrontendConfig, args, read_config(args.config) if args.config else None, "frontend",
                     args.config or "config")
    info = run_frontend(args.capture, args.out, config, plots=not args.no_plots, progress=not args.no_progress)
    print(json.dumps(info))


if __name__ == "__main__":
    sys.exit(run_cli(main))
