#!/usr/bin/env python3
"""Track a capture or a case folder: ``track.py CASE --out OUT [--mode online|batch]``.

CASE holds site.json and either the SigMF recordings of every receiver (a
capture: the front end runs first and writes OUT/dopplers.csv and one
spectrogram PNG per receiver) or dopplers.csv; truth.csv is optional.  Every
back-end parameter is a flag (defaults in brackets) or a key of the
``[backend]`` table of a ``--config`` TOML file; every front-end parameter is
a ``--frontend-...`` flag or a key of its ``[frontend]`` table; flags win over
the file.  In online mode a capture is processed hop by hop and the back end
consumes each instant as soon as it is measured.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.cli import run_cli  # noqa: E402
from dtrack.config import add_dataclass_flags, read_config, resolve  # noqa: E402
from dtrack.errors import InputError  # noqa: E402
from dtrack.frontend import FrontendConfig  # noqa: E402
from dtrack.pipeline import human_summary, track_case  # noqa: E402


def _field_docs(cls) -> dict:
    """First sentence of each attribute's entry in a NumPy-style class docstring."""
    docs, name, lines = {}, None, []
    for raw in (cls.__doc__ or "").splitlines():
        line = raw.strip()
        if raw.startswith("    ") and not raw.startswith("        ") and " : " in line:
            if name:
                docs[name] = " ".join(lines)
            name, lines = line.split(" : ")[0], []
        elif name and raw.startswith("        "):
            lines.append(line)
    if name:
        docs[name] = " ".join(lines)
    return {k: v.split(". ")[0].rstrip(".") for k, v in docs.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", type=Path, help="capture or case folder (site.json, recordings or dopplers.csv, "
                   "[truth.csv])")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML file with [backend] and/or [frontend] tables")
    p.add_argument("--input", choices=("auto", "capture", "dopplers"), default="auto",
                   help="auto (default): the recordings when the folder has them, else dopplers.csv")
    p.add_argument("--dopplers-only", action="store_true",
                   help="stop after the front end (OUT/dopplers.csv and spectrograms)")
    p.add_argument("--no-plots", action="store_true", help="skip the spectrogram PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar for the front end")
    group = add_dataclass_flags(p, BackendConfig, "back end (see docs/backend.md)")
    docs = _field_docs(BackendConfig)
    for action in group._group_actions:
        if action.dest in docs:
            action.help = f"{docs[action.dest]} {action.help}".replace("%", "%%")
    group = add_dataclass_flags(p, FrontendConfig, "front end, for captures (see docs/frontend.md)",
                                prefix="frontend-")
    docs = _field_docs(FrontendConfig)
    for action in group._group_actions:
        name = action.dest[len("frontend_"):]
        if name in docs:
            action.help = f"{docs[name]} {action.help}".replace("%", "%%")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    config_table = read_config(args.config) if args.config else None
    config = resolve(BackendConfig, args, config_table, "backend",
                     args.config or "command line").validate(args.config or "command line")
    if not args.case.is_dir():
        raise InputError(args.case, "(folder)", "case folder not found")
    if args.out.resolve() == args.case.resolve():
        raise InputError(args.out, "--out", "the output folder must differ from the case folder")
    frontend = resolve(FrontendConfig, args, config_table, "frontend", args.config or "command line",
                       prefix="frontend-")
    summary = track_case(args.case, args.out, config, frontend_config=frontend, source=args.input,
                         dopplers_only=args.dopplers_only, plots=not args.no_plots,
                         progress=not args.no_progress)
    print(human_summary(summary))
    print(f"outputs in {args.out}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
