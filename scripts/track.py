#!/usr/bin/env python3
"""Track a case folder: ``track.py CASE --out OUT [--mode online|batch]``.

CASE holds site.json and dopplers.csv (truth.csv optional).  Every back-end
parameter is a flag (defaults in brackets) or a key of the ``[backend]``
table of a ``--config`` TOML file; flags win over the file.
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
    p.add_argument("case", type=Path, help="case folder (site.json, dopplers.csv[, truth.csv])")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [backend] table")
    group = add_dataclass_flags(p, BackendConfig, "back end (see docs/backend.md)")
    docs = _field_docs(BackendConfig)
    for action in group._group_actions:
        if action.dest in docs:
            action.help = f"{docs[action.dest]} {action.help}".replace("%", "%%")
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
    summary = track_case(args.case, args.out, config)
    print(human_summary(summary))
    print(f"outputs in {args.out}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
