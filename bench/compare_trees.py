#!/usr/bin/env python3
"""Front end and whole process of this tree against another, alternating.

``process_capture`` from each tree in a fresh interpreter (wall and CPU
seconds, worker processes included), and the whole ``dtrack track CAPTURE
--dopplers-only`` process, alternating ROUNDS times so that both trees see
the same load; prints each round and the sorted values (docs/roofline.md).

Usage: ``python bench/compare_trees.py CAPTURE OTHER_TREE [--rounds 5] [--workers 1,2] [--whole]``
(OTHER_TREE: e.g. ``git archive COMMIT dtrack factors | tar -x -C DIR``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_frontend import time_other_tree, time_whole_process  # noqa: E402


_STAGES = r"""
import json, os, sys
sys.path.insert(0, sys.argv[1])
import dtrack.frontend.stream as S          # the tree's, before bench_frontend puts this checkout first
sys.path.insert(0, sys.argv[3])
from bench_frontend import stage_profile
assert S.__file__.startswith(sys.argv[1]) and sys.modules["dtrack"].__file__.startswith(sys.argv[1])
from dtrack.frontend import FrontendConfig
out = stage_profile(sys.argv[2], FrontendConfig(workers=1))
out["load"] = round(os.getloadavg()[0], 2)
print(json.dumps(out))
"""


def stage_profile_of(tree, capture):
    """:func:`bench_frontend.stage_profile` of ``tree``'s front end, in a fresh interpreter."""
    import subprocess
    out = subprocess.run([sys.executable, "-c", _STAGES, str(Path(tree).resolve()), str(capture),
                          str(Path(__file__).resolve().parent)], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("capture", type=Path)
    p.add_argument("other_tree", type=Path)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--workers", default="1,2", help="FrontendConfig.workers values (comma-separated)")
    p.add_argument("--whole", action="store_true", help="also the whole dtrack track --dopplers-only process")
    p.add_argument("--stages", action="store_true",
                   help="also each tree's CPU per hop and receiver of each stage (bench_frontend.stage_profile)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "compare_trees")
    args = p.parse_args(argv)
    trees = {"this": ROOT, "other": args.other_tree.resolve()}
    runs = {}
    for r in range(args.rounds):
        for w in [int(v) for v in args.workers.split(",") if v]:
            for name, tree in trees.items():
                got = time_other_tree(tree, args.capture, w)
                got["load"] = round(os.getloadavg()[0], 2)
                runs.setdefault(f"frontend_workers{w}_{name}", []).append(got)
                print(json.dumps({"round": r, "what": f"frontend_workers{w}", "tree": name, **got}), flush=True)
        if args.stages:
            for name, tree in trees.items():
                got = stage_profile_of(tree, args.capture)
                runs.setdefault(f"stages_{name}", []).append(got)
                print(json.dumps({"round": r, "what": "stages", "tree": name, **got}), flush=True)
        if args.whole:
            for name, tree in trees.items():
                got = time_whole_process(tree, args.capture.resolve(), (args.out / name).resolve())
                got["load"] = round(os.getloadavg()[0], 2)
                runs.setdefault(f"whole_{name}", []).append(got)
                print(json.dumps({"round": r, "what": "whole", "tree": name, **got}), flush=True)
    stages = {k: runs.pop(k) for k in [k for k in runs if k.startswith("stages_")]}
    summary = {k: {"cpu_s": sorted(round(v["cpu_s"], 2) for v in vs), "wall_s": sorted(round(v["wall_s"], 2) for v in vs),
                   "load": [v["load"] for v in vs]} for k, vs in runs.items()}
    for k, vs in stages.items():   # per stage, the best of the rounds (ms per hop and receiver)
        summary[k] = {stage: min(v[stage] for v in vs) for stage in vs[0] if stage not in ("hop_receivers",)}
    print(json.dumps({"summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
