"""Simulate a case folder: ``dtrack simulate --level doppler --flight V --seed 1 --out DIR``.

``--level iq`` writes a capture instead (site.json, one 2-channel SigMF
recording per receiver, truth.csv, truths.csv, sim.json); its parameters are the
``IQ level`` flags or the keys of an ``[iq]`` table of a ``--config`` file.
With ``--scene`` its movers are that scene's (``dtrack.sim.movers``; the
same scenes as ``--level detections``), else the drone of ``--flight`` and
``--mover``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dtrack.cli import ArgumentParser
from dtrack.config import add_dataclass_flags, read_config, resolve
from dtrack.errors import OutputError

SUMMARY = "simulate a Doppler-level case or an IQ-level capture"


def build_parser(prog: str | None = None) -> ArgumentParser:
    from dtrack.sim import FLIGHTS, SITES, DopplerSimConfig
    from dtrack.sim.dynamics import DYNAMICS
    from dtrack.sim.iq import IqSimConfig

    p = ArgumentParser(prog=prog, description=__doc__)
    p.add_argument("--level", choices=("doppler", "iq", "detections"), default="doppler",
                   help="doppler: dopplers.csv as an ideal front end would give (default); "
                        "iq: SigMF captures (LTE-like illuminator, clutter, echo); "
                        "detections: a scene with several movers (--scene): detections.csv with misses and "
                        "false alarms, truth.csv (the drone) and truths.csv (every mover)")
    from dtrack.sim.movers import SCENES
    p.add_argument("--scene", choices=SCENES, default=None,
                   help="the movers (dtrack.sim.movers) and their site (--site) and flight (--seed); its length "
                        "is --duration-s (0: 25 s).  --level detections: default walker-car; --level iq: "
                        "default none (the drone of --flight, and --mover); the drone's per-sample SNR is "
                        "--echo-snr-db and each other mover's is the scene's relative to the drone's")
    p.add_argument("--false-alarms", type=float, default=0.3,
                   help="--level detections: false alarms per receiver and instant (default 0.3)")
    p.add_argument("--drone-miss", type=float, default=0.08,
                   help="--level detections: chance of missing the drone's echo (default 0.08)")
    p.add_argument("--flight", choices=FLIGHTS, default="V", help="flight shape (default V)")
    p.add_argument("--site", choices=SITES, default="paper", help="site layout (default paper)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--altitude-m", type=float, default=None, help="flight altitude, m (default U(8, 15) m)")
    p.add_argument("--speed-mps", type=float, default=None, help="cruise speed, m/s (default U(1, 4) m/s)")
    p.add_argument("--dynamics", choices=DYNAMICS, default="ideal",
                   help="ideal: the flight shape as generated (default); real: flown by a closed-loop multirotor "
                        "with wobble, gusts, speed and altitude changes (dtrack.sim.dynamics)")
    p.add_argument("--out", type=Path, default=None, help="case folder to write (required unless --publish-from)")
    p.add_argument("--force", action="store_true", help="write into an existing non-empty folder")
    d = DopplerSimConfig()
    g = p.add_argument_group("Doppler level")
    g.add_argument("--window-s", type=float, default=d.window_s,
                   help=f"integration window, s (default {d.window_s} s)")
    g.add_argument("--hop-s", type=float, default=d.hop_s, help=f"instant spacing, s (default {d.hop_s} s)")
    g.add_argument("--noise-hz", type=float, default=d.noise_hz,
                   help=f"Gaussian noise sigma, Hz (default {d.noise_hz} Hz)")
    g.add_argument("--dropout-probability", type=float, default=d.dropout_probability,
                   help=f"chance of a single missing instant, 1 (default {d.dropout_probability})")
    g.add_argument("--dropout-runs-per-min", type=float, default=d.dropout_runs_per_min,
                   help=f"rate of 1-2 s outages per receiver, 1/min (default {d.dropout_runs_per_min})")
    g.add_argument("--outlier-fraction", type=float, default=d.outlier_fraction,
                   help=f"fraction of gross outliers, 1 (default {d.outlier_fraction})")
    g.add_argument("--outlier-span-hz", type=float, default=d.outlier_span_hz,
                   help=f"outliers uniform in +-span, Hz (default {d.outlier_span_hz} Hz)")
    g.add_argument("--blind-below-hz", type=float, default=d.blind_below_hz,
                   help=f"drop |Doppler| below this, as clutter cancellation does, Hz (default "
                        f"{d.blind_below_hz}: off)")
    add_dataclass_flags(p, IqSimConfig, "IQ level (--level iq)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with an [iq] table (IQ level)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (IQ level)")
    g = p.add_argument_group("publish (the simulator publisher: dtrack.live.publisher)")
    g.add_argument("--publish", metavar="URL", default=None,
                   help="after writing the IQ capture, stream it at real-time pace: zmq-pub://H:P, zmq-push://H:P "
                        "(?tags=1: GNU Radio's tag header) or tcp://H:P; receiver i on port P + i")
    g.add_argument("--publish-from", type=Path, default=None, metavar="CAPTURE",
                   help="publish this existing capture instead of simulating one")
    g.add_argument("--publish-layout", choices=("interleaved", "two-streams"), default="interleaved",
                   help="one interleaved stream per receiver (default) or two (ports P + 2i, P + 2i + 1)")
    g.add_argument("--publish-receivers", default=None, help="comma-separated receiver ids (default: all)")
    g.add_argument("--publish-epoch-utc", default=None,
                   help="UTC of the capture's first sample (default: now); a later start begins mid-capture")
    g.add_argument("--publish-speed", type=float, default=1.0, help="pace, times real time (default 1)")
    g.add_argument("--publish-chunk-s", type=float, default=0.01, help="samples per message, s (default 0.01)")
    g.add_argument("--publish-loop", action="store_true", help="start over at the end")
    return p


def _publish(args, capture):
    from dtrack.commands import stop_on_signals
    from dtrack.live.publisher import CapturePublisher, print_description, source_flags
    from dtrack.live.sources import utc_ns

    epoch = utc_ns(args.publish_epoch_utc, "--publish-epoch-utc") / 1e9 if args.publish_epoch_utc else None
    receivers = args.publish_receivers.split(",") if args.publish_receivers else None
    pub = CapturePublisher(capture, args.publish, args.publish_layout, receivers, epoch, args.publish_speed,
                           args.publish_chunk_s, args.publish_loop)
    if args.publish_speed != 1 and not pub.tags:
        print(f"note: untagged streams are placed by their arrival; at --publish-speed {args.publish_speed:g} "
              "a listener that joins after the first sample places each receiver off by "
              f"{1 / args.publish_speed - 1:+g} x the seconds it missed (ZMQ with ?tags=1 carries rx_time)",
              file=sys.stderr, flush=True)
    with stop_on_signals() as stop:
        try:
            pub.start()
            print_description(pub)
            print("listen with: dtrack live", capture / "site.json", " ".join(source_flags(pub.describe())),
                  flush=True)
            while not stop.is_set() and any(t.is_alive() for t in pub._threads):
                stop.wait(0.2)
        finally:
            pub.stop()
    print(json.dumps({"published": pub.stats()}), flush=True)


def main(argv: list[str] | None = None, prog: str | None = None):
    from dtrack.sim import DopplerSimConfig, Scenario, write_doppler_case
    from dtrack.sim.iq import IqSimConfig, write_iq_capture

    args = build_parser(prog).parse_args(argv)
    if args.publish_from is not None:
        if not args.publish:
            raise OutputError("--publish-from needs --publish URL")
        _publish(args, args.publish_from)
        return
    if args.out is None:
        raise OutputError("--out is required (the folder to write)")
    if args.publish and args.level != "iq":
        raise OutputError("--publish streams an IQ capture: add --level iq")
    table = read_config(args.config) if args.config else None
    config = resolve(IqSimConfig, args, table, "iq", args.config or "command line")
    from dtrack.io.outputs import OutputSet, check_output_folder

    check_output_folder(args.out)
    if args.out.is_dir() and any(args.out.iterdir()) and not args.force:
        raise OutputError(f"{args.out}: exists and is not an empty folder; pass --force to write into it")
    if args.level == "detections":
        from dtrack.sim.movers import DetectionSimConfig, write_scene_case
        sim = DetectionSimConfig(window_s=args.window_s, hop_s=args.hop_s, noise_hz=args.noise_hz,
                                 false_alarms_per_instant=args.false_alarms)
        with OutputSet(args.out) as outputs:
            info = write_scene_case(outputs.root, args.scene or "walker-car", args.seed, sim, layout=args.site,
                                    duration_s=config.duration_s or 25.0, drone_miss=args.drone_miss)
        info["case"] = str(args.out)
        print(json.dumps(info))
        return
    scenario = Scenario(args.flight, args.site, args.seed, args.altitude_m, args.speed_mps, args.dynamics)
    if args.level == "iq" and args.scene is not None:
        from dtrack.sim.iq import IqScene
        scenario = IqScene(args.scene, args.seed, args.site)
    elif args.scene is not None:
        raise OutputError("--scene needs --level iq or --level detections")
    if args.level == "iq":
        with OutputSet(args.out) as outputs:
            info = write_iq_capture(outputs.root, scenario, config, progress=not args.no_progress)
        info["case"] = str(args.out)
        print(json.dumps({k: info[k] for k in ("case", "duration_s", "sample_rate_hz", "receivers",
                                               "start_offsets_s", "clipped_samples")}), flush=True)
        if args.publish:
            _publish(args, args.out)
        return
    doppler = DopplerSimConfig(window_s=args.window_s, hop_s=args.hop_s, noise_hz=args.noise_hz,
                               dropout_probability=args.dropout_probability,
                               dropout_runs_per_min=args.dropout_runs_per_min,
                               outlier_fraction=args.outlier_fraction,
                               outlier_span_hz=args.outlier_span_hz,
                               blind_below_hz=args.blind_below_hz)
    with OutputSet(args.out) as outputs:
        info = write_doppler_case(outputs.root, scenario, doppler)
    info["case"] = str(args.out)
    print(json.dumps(info))
