#!/usr/bin/env python3
"""Run every benchmark in bench/ and print each figure against its baseline.

    nice -n 10 python bench/run_all.py [--quick] [--only backend,evaluation]

Each ``bench/bench_*.py`` module exposes ``main(argv)`` and prints its own
lines (ratios against baselines measured in the same run).  This runner
calls them one after the other in this process (never two heavy runs at
once), with ``--quick`` arguments when asked, tees their output, and ends
with every line that states a ratio, so one screen shows the figures.
Benches added later are picked up by name; unknown ones run with no
arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import re
import sys
import time
import traceback
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path.insert(0, str(ROOT))

#: Arguments per bench: (full, quick).  Full runs what the issues ask for.
ARGS = {
    "frontend": ([], ["--flights", "V", "--duration-s", "8", "--keep", "--reuse",
                      "--out", str(ROOT / "out" / "bench_frontend_quick")]),
    "backend": ([], ["--seeds", "5", "--robust-seeds", "3", "--seeds-3d", "3", "--noise-seeds", "2",
                     "--long-s", "60.5", "--batch-steps", "400", "--gtsam-lm-steps", "200"]),
    "evaluation": (["--seeds", "10"], ["--seeds", "1", "--seed-grid-m", "5", "--sections", "seed,bound"]),
    "clock_offset": ([], ["--seeds", "1-2", "--lengths-s", "4,8,12"]),
    "batch_unaligned": ([], ["--flights", "L", "--seeds", "2"]),
    "final_smoothing": ([], ["--minutes", "1,4"]),
    "short_captures": ([], ["--seeds", "1", "--lengths-s", "4,8"]),
    "scenes": (["--seeds", "0-299", "--jobs", "2"],
               ["--seeds", "0-7", "--jobs", "2", "--results", str(ROOT / "out" / "bench_scenes_quick" / "results"),
                "--work", str(ROOT / "out" / "bench_scenes_quick" / "cases")]),
}

#: A line "states a figure" when it mentions one of these.
FIGURE = re.compile(r"ratio|speed-?up|x baseline|vs baseline", re.IGNORECASE)


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()


def _flatten(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _flatten(v, f"{prefix}{k}." if not isinstance(v, (int, float)) else f"{prefix}{k}")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield prefix, obj


def extract_figures(text: str) -> list[str]:
    """Lines that state a ratio; from JSON output, its ratio-like keys.

    A multi-line JSON dump (indented) is parsed whole so its keys keep their
    paths; plain lines are kept as printed.
    """
    out, block = [], []
    for line in text.splitlines():
        stripped = line.strip()
        if block or stripped == "{":
            block.append(line)
            if line.startswith("}"):
                try:
                    obj = json.loads("\n".join(block))
                    out += [f"{k} = {v:.4g}" for k, v in _flatten(obj) if FIGURE.search(k)]
                except ValueError:
                    pass
                block = []
            continue
        if stripped.startswith("{"):
            try:
                obj = json.loads(stripped)
            except ValueError:
                continue
            label = obj.get("bench") or obj.get("section") or obj.get("flight") or ""
            out += [f"{label + ': ' if label else ''}{k} = {v:.4g}" for k, v in _flatten(obj) if FIGURE.search(k)]
        elif FIGURE.search(line):
            out.append(stripped)
    return out


def discover() -> dict:
    """``name -> path`` of every bench/bench_NAME.py."""
    return {p.stem[len("bench_"):]: p for p in sorted(BENCH.glob("bench_*.py"))}


def load(name, path):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="few seeds, short flights (minutes, not hours)")
    p.add_argument("--only", default="", help="comma list of bench names (default all found)")
    args = p.parse_args(argv)
    found = discover()
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(found)
    figures, status = [], {}
    for name in names:
        if name not in found:
            print(f"# {name}: no bench/bench_{name}.py, skipped", flush=True)
            status[name] = "missing"
            continue
        full, quick = ARGS.get(name, ([], []))
        bench_argv = quick if args.quick else full
        print(f"# ===== bench {name} {' '.join(bench_argv)}", flush=True)
        buf = io.StringIO()
        t0 = time.perf_counter()
        try:
            module = load(name, found[name])
            with contextlib.redirect_stdout(_Tee(sys.stdout, buf)):
                rc = module.main(bench_argv)
            status[name] = f"ok ({time.perf_counter() - t0:.0f} s)" if not rc else f"exit {rc}"
        except SystemExit as exc:
            status[name] = "ok" if not exc.code else f"exit {exc.code}"
        except Exception:  # a broken bench must not stop the others
            traceback.print_exc()
            status[name] = "failed"
        figures += [(name, f) for f in extract_figures(buf.getvalue())]
    print("\n# ===== figures (each against its baseline measured in the same run)")
    for name, line in figures:
        print(f"[{name}] {line}")
    print("\n# ===== benches: " + ", ".join(f"{n} {s}" for n, s in status.items()))
    return 0 if all(s.startswith("ok") for s in status.values() if s != "missing") else 1


if __name__ == "__main__":
    sys.exit(main())
