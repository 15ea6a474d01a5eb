"""A suite of cases, each run by dtrack and by the seed's method, side by side.

Where it sits: ``scripts/evaluate.py`` and the benches call it.  A case is a
folder (site.json, dopplers.csv, truth.csv) given by the user or generated
from a :class:`CaseSpec` (scenario and seed).  :func:`run_case` tracks one
case with each method, scores every track against the truth and the
Cramer-Rao bound of the same case with the same metrics, and returns one row
per method; :func:`run_suite` fans the cases out over Dask workers
(``dask.distributed``; a LocalCluster by default) and gathers the rows in the
order of the cases, so results do not depend on the number of workers (each
case carries its own seed; only the run times vary).
"""

from __future__ import annotations

import csv
import io
import json
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from dtrack.backend.bound import cramer_rao_bound
from dtrack.backend.config import BackendConfig
from dtrack.backend.models import ConstantVelocity
from dtrack.backend.noise import resolve_noise
from dtrack.errors import ArgumentError, DtrackError, InputError
from dtrack.evaluate.metrics import (bound_error_quantile_m, chi2_band, error_quantile_m, nees,
                                     position_errors_m, rmse_m)
from dtrack.evaluate.scoring import causal_scores
from dtrack.evaluate.seed_method import SeedConfig, seed_method
from dtrack.io.atomic import write_text_atomic
from dtrack.io.site import read_site
from dtrack.io.strict import safe_name
from dtrack.io.tables import read_dopplers, read_track, read_truth, write_track
from dtrack.pipeline import track_case
from dtrack.sim import FLIGHTS, SITES, Scenario
from dtrack.sim.doppler import DopplerSimConfig, write_doppler_case

METHODS = ("dtrack", "seed")

#: Columns of the per-case CSV, in order.
COLUMNS = ("case", "method", "dim", "instants", "p50_m", "p90_m", "max_m", "rmse_m", "nees_mean",
           "nees_in_band", "bound_p50_m", "bound_p90_m", "ratio_p90", "converged", "trustworthy",
           "init_ok", "run_s", "causal_p90_m", "filtering_bound_p90_m", "ratio_causal_p90", "note")


@dataclass(frozen=True)
class CaseSpec:
    """A simulated case: scenario, seed and the simulator's impairments.

    Attributes
    ----------
    flight, site : str
        See :class:`dtrack.sim.Scenario`.
    seed : int
    noise_hz : float
    outlier_fraction, dropout_probability : float
    speed_mps : float, optional
    """

    flight: str = "V"
    site: str = "paper"
    seed: int = 0
    noise_hz: float = 1.0
    outlier_fraction: float = 0.0
    dropout_probability: float = 0.0
    speed_mps: float | None = None

    def __post_init__(self):
        if self.flight not in FLIGHTS:
            raise ValueError(f"unknown flight {self.flight!r}; choose from {', '.join(FLIGHTS)}")
        if self.site not in SITES:
            raise ValueError(f"unknown site layout {self.site!r}; choose from {', '.join(SITES)}")

    @property
    def name(self) -> str:
        name = f"{self.site}-{self.flight}-s{self.seed}"
        if self.noise_hz != 1.0:
            name += f"-n{self.noise_hz:g}"
        if self.outlier_fraction:
            name += f"-o{self.outlier_fraction:g}"
        if self.dropout_probability:
            name += f"-d{self.dropout_probability:g}"
        return name

    def write(self, folder) -> Path:
        """Simulate the case (Doppler level) into ``folder``; returns it."""
        sim = DopplerSimConfig(noise_hz=self.noise_hz, outlier_fraction=self.outlier_fraction,
                               dropout_probability=self.dropout_probability)
        write_doppler_case(folder, Scenario(self.flight, self.site, self.seed, speed_mps=self.speed_mps), sim)
        return Path(folder)


def parse_seeds(text: str, where: str = "--seeds") -> list[int]:
    """Seeds from ``"0-299"``, ``"5"`` or ``"1,4,9-12"``, in the order given.

    Parameters
    ----------
    text : str
        Comma-separated integers and inclusive ranges ``LO-HI``.
    where : str
        The flag or field the text came from, named in the error.

    Raises
    ------
    InputError
        When a part is not an integer or a range of two (one line, exit status 2).
    """
    values = []
    for chunk in text.split(","):
        got = re.fullmatch(r"([0-9]+)(?:-([0-9]+))?", chunk.strip())
        if got is None:
            raise InputError(where, text, "seeds must be integers or ranges like 0-99")
        lo, hi = int(got[1]), int(got[2] or got[1])
        values.extend(range(lo, hi + 1))
    return values


def parse_spec(text: str) -> list[CaseSpec]:
    """Specs from ``SITE:FLIGHT:SEEDS[:key=value,...]``, e.g.
    ``paper:V:0-99`` or ``paper:U:3,5:noise_hz=2,outlier_fraction=0.05``."""
    parts = text.split(":")
    if len(parts) < 3:
        raise InputError("--spec", text, "expected SITE:FLIGHT:SEEDS[:key=value,...]")
    site, flight, seeds = parts[0], parts[1], parts[2]
    values = parse_seeds(seeds, where="--spec")
    extra = {}
    if len(parts) > 3 and parts[3]:
        allowed = {"noise_hz", "outlier_fraction", "dropout_probability", "speed_mps"}
        for kv in parts[3].split(","):
            key, _, val = kv.partition("=")
            if key not in allowed:
                raise InputError("--spec", text, f"unknown key {key!r} (allowed: {', '.join(sorted(allowed))})")
            try:
                extra[key] = float(val)
            except ValueError:
                raise InputError("--spec", text, f"{key} must be a number, got {val!r}") from None
    try:
        return [CaseSpec(flight, site, s, **extra) for s in values]
    except ValueError as exc:
        raise InputError("--spec", text, str(exc)) from None


@dataclass(frozen=True)
class SuiteOptions:
    """What to run on each case.

    Attributes
    ----------
    methods : tuple of str
        Any of ``dtrack`` and ``seed``.
    backend : BackendConfig
        dtrack's parameters (its mode included); the bound uses its noise,
        window and motion intensity.
    seed_config : SeedConfig
    threads_per_task : int
        BLAS threads inside a task (1 keeps workers from oversubscribing).
    """

    methods: tuple = METHODS
    backend: BackendConfig = field(default_factory=lambda: BackendConfig(mode="batch"))
    seed_config: SeedConfig = SeedConfig()
    threads_per_task: int = 1


def _score(track, truth, bound, *, dim, run_s, trustworthy, init_ok, case, method):
    """One row of metrics for one track."""
    row = {c: "" for c in COLUMNS}
    row.update(case=case, method=method, dim=dim, run_s=run_s, trustworthy=trustworthy, init_ok=init_ok)
    t, err = position_errors_m(track, truth)
    ne = nees(track, truth)
    lo, hi = chi2_band(dim, 1)
    # The bound at the track's instants (both live on grids of the same step).
    k = np.clip(np.rint((t - bound.t_s[0]) / bound.step_s).astype(int), 0, len(bound.t_s) - 1)
    b50, b90 = bound_error_quantile_m(bound.smoothing_cov_m2[k], [0.5, 0.9])
    p50, p90 = error_quantile_m(err, [0.5, 0.9])
    row.update(instants=int(len(err)), p50_m=float(p50), p90_m=float(p90), max_m=float(err.max()),
               rmse_m=rmse_m(err), nees_mean=float(np.mean(ne)),
               nees_in_band=float(np.mean((ne >= lo) & (ne <= hi))), bound_p50_m=float(b50),
               bound_p90_m=float(b90), ratio_p90=float(p90 / b90), converged=bool(p90 <= 2.0 * b90))
    return row, err, ne, t


def run_case(case, out_root, options: SuiteOptions = SuiteOptions(), name: str | None = None) -> dict:
    """Run every method on one case and score it.

    Parameters
    ----------
    case : CaseSpec or path-like
        A spec (simulated into ``out_root/cases/NAME``) or a case folder with
        site.json, dopplers.csv and truth.csv.
    out_root : path-like
        Tracks go to ``out_root/runs/NAME/METHOD/``.
    options : SuiteOptions
    name : str, optional
        NAME; by default the spec's name or the folder's, made a safe file
        name (:func:`dtrack.io.strict.safe_name`; :func:`run_suite` passes
        names unique over the suite).

    Returns
    -------
    dict
        ``rows`` (one dict per method, :data:`COLUMNS`), ``errors``
        (method -> per-instant position errors), ``nees`` (method -> (t_s
        from the case start, NEES)), ``bound_cov`` (bound covariances at the
        measured instants), ``case`` (name) and ``case_dir``.
    """
    from threadpoolctl import threadpool_limits

    out_root = Path(out_root)
    if name is None:
        name = safe_name(case.name if isinstance(case, CaseSpec) else Path(case).absolute().name)
    elif name != safe_name(name):
        raise ArgumentError(f"name: {name!r} is not a safe file name (see dtrack.io.strict.safe_name)")
    if isinstance(case, CaseSpec):
        case_dir = case.write(out_root / "cases" / name)
    else:
        case_dir = Path(case)
    site = read_site(case_dir / "site.json")
    measurements = read_dopplers(case_dir / "dopplers.csv", site.receiver_ids)
    truth_path = case_dir / "truth.csv"
    if not truth_path.exists():
        raise InputError(truth_path, "(file)", "evaluation needs truth.csv in every case")
    truth = read_truth(truth_path)
    dim = 2 if site.is_planar else 3
    cfg = resolve_noise(options.backend, capture=False)
    result = {"case": name, "case_dir": str(case_dir), "rows": [], "errors": {}, "nees": {}}
    with threadpool_limits(options.threads_per_task):
        bound = cramer_rao_bound(site, measurements, truth, noise_hz=cfg.noise_hz, window_s=cfg.window_s,
                                 motion=ConstantVelocity(cfg.accel_psd_m2ps3),
                                 filtering=cfg.mode == "online")
        t_meas = np.unique(measurements.t_s)
        k = np.clip(np.rint((t_meas - bound.t_s[0]) / bound.step_s).astype(int), 0, len(bound.t_s) - 1)
        result["bound_cov"] = bound.smoothing_cov_m2[k]
        t_start = float(measurements.t_s.min())
        for method in options.methods:
            run_dir = out_root / "runs" / name / method
            if method not in METHODS:
                raise DtrackError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
            try:
                if method == "dtrack":
                    t0 = time.perf_counter()
                    summary = track_case(case_dir, run_dir, cfg)
                    run_s = time.perf_counter() - t0
                    track = read_track(run_dir / "track.csv")
                    init_ok = bool(summary["initialiser"]["test"]["passed"])
                    row, err, ne, t = _score(track, truth, bound, dim=dim, run_s=run_s,
                                             trustworthy=bool(summary["trustworthy"]), init_ok=init_ok,
                                             case=name, method=method)
                    if cfg.mode == "online" and (run_dir / "track_online.csv").exists():
                        causal = causal_scores(read_track(run_dir / "track_online.csv"), truth, bound,
                                               t_start, cfg.startup_s)
                        if causal["causal_p50_m"] is not None:
                            row.update(causal_p90_m=causal["causal_p90_m"],
                                       filtering_bound_p90_m=causal["filtering_bound_p90_m"],
                                       ratio_causal_p90=causal["ratio_p90_to_filtering_bound"])
                elif method == "seed":
                    if not site.is_planar:
                        row = {c: "" for c in COLUMNS}
                        row.update(case=name, method=method, dim=dim,
                                   note="the seed's method is 2-D only")
                        result["rows"].append(row)
                        continue
                    res = seed_method(site, measurements, replace(options.seed_config, noise_hz=cfg.noise_hz))
                    run_dir.mkdir(parents=True, exist_ok=True)
                    write_track(run_dir / "track.csv", res.track)
                    write_text_atomic(run_dir / "summary.json", json.dumps(
                        {"cost": res.cost, "dof": res.dof, "n_starts": res.n_starts, "wall_s": res.wall_s,
                         "iterations": res.iterations}, indent=2) + "\n")
                    ok = bool(2 * res.cost <= chi2.ppf(cfg.chi2_confidence, max(res.dof, 1)))
                    row, err, ne, t = _score(res.track, truth, bound, dim=dim, run_s=res.wall_s, trustworthy=ok,
                                             init_ok=ok, case=name, method=method)
                    row["note"] = f"{res.n_starts} starts"
            except DtrackError as exc:
                # One method refusing a case (unobservable, bad input) must
                # not lose the others' results: record why.
                row = {c: "" for c in COLUMNS}
                row.update(case=name, method=method, dim=dim, note=f"failed: {exc}")
                result["rows"].append(row)
                continue
            result["rows"].append(row)
            result["errors"][method] = err
            result["nees"][method] = (t - t_start, ne)
    return result


def run_suite(cases, out_root, options: SuiteOptions = SuiteOptions(), *, scheduler: str | None = None,
              n_workers: int = 2, progress=None) -> list[dict]:
    """Run :func:`run_case` on every case through Dask; results in case order.

    Parameters
    ----------
    cases : list of CaseSpec or path-like
    out_root : path-like
        Shared by all workers (a local folder, or a shared file system when
        ``scheduler`` names a remote cluster).
    scheduler : str, optional
        Address of an existing ``dask.distributed`` scheduler; by default a
        LocalCluster of ``n_workers`` single-threaded processes.
    n_workers : int
        0 runs the cases in this process, without Dask.
    progress : callable, optional
        Called with each finished case's result (in completion order).

    Returns
    -------
    list of dict
        :func:`run_case` results in the order of ``cases``.
    """
    cases = list(cases)
    taken = set()
    names = [safe_name(c.name if isinstance(c, CaseSpec) else Path(c).absolute().name, taken) for c in cases]
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    if scheduler is None and n_workers == 0:
        results = []
        for c, name in zip(cases, names):
            results.append(run_case(c, out_root, options, name))
            if progress:
                progress(results[-1])
        return results
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0")
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(run_case, c, str(out_root), options, name, pure=False, key=f"case-{i}")
                   for i, (c, name) in enumerate(zip(cases, names))]
        index = {f.key: i for i, f in enumerate(futures)}
        results = [None] * len(cases)
        for fut in as_completed(futures):
            res = fut.result()
            results[index[fut.key]] = res
            if progress:
                progress(res)
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------- reporting

def rows_of(results) -> list[dict]:
    return [row for r in results for row in r["rows"]]


def write_rows_csv(path, rows) -> Path:
    """Per-case metrics as CSV (:data:`COLUMNS`)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    path = Path(path)
    write_text_atomic(path, buf.getvalue())
    return path


def _fmt(v, width=7, digits=2):
    if v == "" or v is None:
        return "-".rjust(width)
    if isinstance(v, bool):
        return ("yes" if v else "no").rjust(width)
    if isinstance(v, float):
        return f"{v:{width}.{digits}f}"
    return str(v).rjust(width)


def format_table(rows) -> str:
    """A fixed-width table of the rows for stdout."""
    cols = [("case", 24), ("method", 6), ("p50_m", 6), ("p90_m", 6), ("max_m", 6), ("rmse_m", 6),
            ("nees_mean", 6), ("bound_p90_m", 6), ("ratio_p90", 6), ("converged", 5), ("trustworthy", 5),
            ("run_s", 7)]
    heads = {"p50_m": "p50", "p90_m": "p90", "max_m": "max", "rmse_m": "rmse", "nees_mean": "NEES",
             "bound_p90_m": "CRB90", "ratio_p90": "ratio", "converged": "conv", "trustworthy": "chi2",
             "run_s": "time_s"}
    lines = [" ".join(heads.get(c, c).rjust(w) if i else heads.get(c, c).ljust(w)
                      for i, (c, w) in enumerate(cols))]
    for row in rows:
        cells = []
        for i, (c, w) in enumerate(cols):
            v = row.get(c, "")
            cells.append(str(v)[:w].ljust(w) if i == 0 else _fmt(v, w, 1 if c == "run_s" else 2))
        lines.append(" ".join(cells))
    return "\n".join(lines)


def aggregate(results, methods=METHODS) -> dict:
    """Suite-level figures per method.

    - pooled p50/p90 of all instants, the bound's pooled p90, their ratio;
    - fraction of cases converged (p90 <= 2 x bound p90);
    - median run time;
    - NEES over the runs: at each time since the case start (0.05 s bins),
      the average NEES of the runs covering it, and the fraction of those
      instants inside the chi-square band of that many runs.
    """
    out = {}
    for method in methods:
        rows = [r for res in results for r in res["rows"] if r["method"] == method and r.get("p90_m") != ""]
        if not rows:
            continue
        errs = np.concatenate([res["errors"][method] for res in results if method in res["errors"]])
        bcov = np.concatenate([res["bound_cov"] for res in results if method in res["errors"]])
        p50, p90 = error_quantile_m(errs, [0.5, 0.9])
        b90 = bound_error_quantile_m(bcov, 0.9)
        dim = int(rows[0]["dim"])
        bins = {}
        for res in results:
            if method not in res["nees"]:
                continue
            t, ne = res["nees"][method]
            for key, v in zip(np.rint(t / 0.05).astype(int), ne):
                bins.setdefault(key, []).append(v)
        inside = []
        for key, vals in bins.items():
            if len(vals) >= 2:
                lo, hi = chi2_band(dim, len(vals))
                inside.append(lo <= np.mean(vals) <= hi)
        out[method] = {
            "cases": len(rows),
            "pooled_p50_m": float(p50), "pooled_p90_m": float(p90), "bound_pooled_p90_m": float(b90),
            "ratio_pooled_p90": float(p90 / b90),
            "converged_fraction": float(np.mean([bool(r["converged"]) for r in rows])),
            "trustworthy_fraction": float(np.mean([bool(r["trustworthy"]) for r in rows])),
            "median_ratio_p90": float(np.median([r["ratio_p90"] for r in rows])),
            "median_run_s": float(np.median([r["run_s"] for r in rows])),
            "nees_mean": float(np.mean([r["nees_mean"] for r in rows])),
            "nees_avg_in_band_fraction": float(np.mean(inside)) if inside else float("nan"),
        }
    return out


def write_summary_json(path, results, options: SuiteOptions) -> dict:
    summary = {"cases": [r["case"] for r in results], "aggregate": aggregate(results, options.methods),
               "backend": asdict(options.backend), "seed_config": asdict(options.seed_config)}
    write_text_atomic(path, json.dumps(summary, indent=2) + "\n")
    return summary
