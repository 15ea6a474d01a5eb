#!/usr/bin/env python3
"""Plan a receiver layout from the Cramer-Rao bound.

    plan.py CASE_OR_SITE --out DIR [--speed-mps 3] [--noise-hz 1] ...

CASE_OR_SITE is a case folder (its site.json), a site.json file, or the name
of a simulated layout (paper, one-illuminator, ...).  Maps the expected RMS
position error of a drone passing each point in straight lines at the given
speed (averaged over headings), 2-D at the site's known altitude
(``--altitude-m`` when it has none), and searches where one more receiver
would lower the area's mean error most.

Writes DIR/plan.png (the map as is and with the best new receiver),
DIR/plan.json (the numbers, the best candidates) and DIR/map.csv
(x_m, y_m, rms_error_m[, rms_error_with_new_m]).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.cli import run_cli  # noqa: E402
from dtrack.config import add_dataclass_flags, read_config, resolve  # noqa: E402
from dtrack.errors import InputError  # noqa: E402
from dtrack.evaluate.planning import PlanConfig, plan_layout, plan_summary  # noqa: E402
from dtrack.io.atomic import write_text_atomic  # noqa: E402
from dtrack.io.site import read_site  # noqa: E402


def load_site(arg: str):
    """A site from a case folder, a site.json or a simulated layout's name."""
    from dtrack.sim import SITES, make_site

    path = Path(arg)
    if path.is_dir():
        if not (path / "site.json").exists():
            raise InputError(path, "site.json", "case folder has no site.json")
        return read_site(path / "site.json"), str(path)
    if path.is_file():
        return read_site(path), str(path)
    if arg in SITES:
        return make_site(arg), f"simulated layout {arg!r}"
    raise InputError(arg, "(argument)", f"no such case folder or site file, nor a layout ({', '.join(SITES)})")


def build_parser():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("site", help="case folder, site.json, or simulated layout name")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", type=Path, default=None, help="TOML file with a [plan] table")
    add_dataclass_flags(p, PlanConfig, "planning (see docs/evaluation.md)")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    table = read_config(args.config) if args.config else None
    config = resolve(PlanConfig, args, table, "plan", args.config or "command line")
    for name in ("speed_mps", "noise_hz", "hop_s", "accel_psd_m2ps3", "pass_s", "cell_m", "score_cell_m",
                 "score_hop_s"):
        if not getattr(config, name) > 0:
            raise InputError("command line", f"--{name.replace('_', '-')}", "expected a positive number")
    if config.window_s < 0 or config.candidate_step_m < 0 or config.headings < 1:
        raise InputError("command line", "--window-s/--candidate-step-m/--headings", "out of range")
    site, where = load_site(args.site)
    plan = plan_layout(site, config)
    args.out.mkdir(parents=True, exist_ok=True)
    summary = plan_summary(plan, config)
    summary["site"] = where
    write_text_atomic(args.out / "plan.json", json.dumps(summary, indent=2) + "\n")
    lines = ["x_m,y_m,rms_error_m" + (",rms_error_with_new_m" if plan.rms_error_with_best_m is not None else "")]
    for iy, yv in enumerate(plan.y_m):
        for ix, xv in enumerate(plan.x_m):
            row = f"{xv:.3f},{yv:.3f},{plan.rms_error_m[iy, ix]:.6f}"
            if plan.rms_error_with_best_m is not None:
                row += f",{plan.rms_error_with_best_m[iy, ix]:.6f}"
            lines.append(row)
    write_text_atomic(args.out / "map.csv", "\n".join(lines) + "\n")
    from dtrack.plots.plan import plot_plan

    png = plot_plan(args.out / "plan.png", plan, title=(
        f"{where}: drone at {plan.site.target_altitude_m:g} m, {config.speed_mps:g} m/s, "
        f"{config.noise_hz:g} Hz noise, {config.pass_s:g} s passes"))
    m = summary["map"]
    print(f"{where}: expected RMS error over the area median {m['median_m']:.2f} m, p90 {m['p90_m']:.2f} m "
          f"(range {m['min_m']:.2f}-{m['max_m']:.2f} m)")
    if "best_new_receiver" in summary:
        b = summary["best_new_receiver"]
        w = b["map_with_it"]
        print(f"best new receiver at ({b['position_m'][0]:.1f}, {b['position_m'][1]:.1f}, "
              f"{b['position_m'][2]:.1f}) m on {b['illuminator']}: median {w['median_m']:.2f} m, "
              f"p90 {w['p90_m']:.2f} m")
    print(f"wrote {png}, {args.out / 'plan.json'}, {args.out / 'map.csv'} ({plan.elapsed_s:.1f} s)")


if __name__ == "__main__":
    sys.exit(run_cli(main))
