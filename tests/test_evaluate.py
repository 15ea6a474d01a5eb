"""The suite: scores, worker-count independence, the script's outputs and errors."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtrack.backend.config import BackendConfig
from dtrack.errors import InputError
from dtrack.evaluate.seed_method import SeedConfig
from dtrack.evaluate.suite import (COLUMNS, CaseSpec, SuiteOptions, aggregate, parse_seeds, parse_spec, rows_of,
                                   run_suite)

ROOT = Path(__file__).resolve().parents[1]
FAST_SEED = SeedConfig(grid_step_m=12.0, velocity_starts=2, max_iterations=60)


def test_parse_spec():
    specs = parse_spec("paper:U:3,5-6:noise_hz=2,outlier_fraction=0.05")
    assert [s.seed for s in specs] == [3, 5, 6]
    assert all(s.flight == "U" and s.noise_hz == 2.0 and s.outlier_fraction == 0.05 for s in specs)
    assert specs[0].name == "paper-U-s3-n2-o0.05"
    with pytest.raises(InputError):
        parse_spec("paper:V")
    with pytest.raises(InputError):
        parse_spec("paper:V:1:colour=3")
    with pytest.raises(InputError):
        parse_spec("nowhere:V:1")



def test_parse_seeds_ranges_in_order_and_one_line_errors():
    """Ranges are inclusive and kept in the order given (the benches' seed lists); a part
    that is not a plain decimal integer or range is refused, naming the flag."""
    assert parse_seeds("9-11,2,5-5") == [9, 10, 11, 2, 5]
    for bad in ("1_0", "3-", "-2", "1,,2", "x", "1.5"):
        with pytest.raises(InputError, match="^--seeds: "):
            parse_seeds(bad)
    with pytest.raises(InputError, match="^--spec: "):
        parse_spec("paper:V:1_0")

def _strip_times(results):
    rows = []
    for r in rows_of(results):
        rows.append({k: v for k, v in r.items() if k != "run_s"})
    return rows


def test_results_do_not_depend_on_workers(tmp_path):
    specs = [CaseSpec("L", "paper", 2), CaseSpec("V", "paper", 4)]
    options = SuiteOptions(methods=("seed",), seed_config=SeedConfig(grid_step_m=20.0, velocity_starts=1,
                                                                     max_iterations=40))
    local = run_suite(specs, tmp_path / "a", options, n_workers=0)
    dask2 = run_suite(specs, tmp_path / "b", options, n_workers=2)
    assert [r["case"] for r in dask2] == [s.name for s in specs]
    assert _strip_times(local) == _strip_times(dask2)
    # The same sweep on an existing cluster, by its scheduler's address.
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        remote = run_suite(specs, tmp_path / "c", options, scheduler=cluster.scheduler_address)
    assert _strip_times(remote) == _strip_times(local)
    for a, b in zip(local, dask2):
        np.testing.assert_array_equal(a["errors"]["seed"], b["errors"]["seed"])


def test_run_case_scores_dtrack_and_seed(tmp_path):
    options = SuiteOptions(methods=("dtrack", "seed"), seed_config=FAST_SEED,
                           backend=BackendConfig(mode="batch"))
    (res,) = run_suite([CaseSpec("U", "paper", 7)], tmp_path, options, n_workers=0)
    by = {r["method"]: r for r in res["rows"]}
    assert set(by) == {"dtrack", "seed"}
    for r in by.values():
        assert set(r) == set(COLUMNS)
        # Consistency of the row with its own error array.
        err = res["errors"][r["method"]]
        assert r["p90_m"] == pytest.approx(np.quantile(err, 0.9))
        assert r["rmse_m"] == pytest.approx(np.sqrt(np.mean(err**2)))
        assert r["ratio_p90"] == pytest.approx(r["p90_m"] / r["bound_p90_m"])
        # Decimetre-level bound in paper-like geometry at 1 Hz, and errors
        # of the same order (one run's p90 may fall below the bound's: the
        # bound is a statement about the spread over noise draws).
        assert 0.05 < r["bound_p90_m"] < 1.0
        assert 0.3 < r["ratio_p90"] < 5.0
    agg = aggregate([res])
    assert agg["dtrack"]["cases"] == 1
    assert (tmp_path / "runs" / "paper-U-s7" / "dtrack" / "track.csv").exists()
    assert (tmp_path / "runs" / "paper-U-s7" / "seed" / "track.csv").exists()


def test_script_writes_csv_table_and_pngs(tmp_path):
    out = tmp_path / "ev"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--spec", "paper:L:1",
                           "--out", str(out), "--workers", "0", "--seed-grid-m", "12",
                           "--seed-velocity-starts", "2", "--plots", "1"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "ratio" in proc.stdout and "paper-L-s1" in proc.stdout
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["dtrack", "seed"]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["aggregate"]) == {"dtrack", "seed"}
    for png in ("cdf.png", "tracks_paper-L-s1.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_script_bad_input_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--spec", "paper:V:x",
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "seeds must be integers" in proc.stderr
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), str(tmp_path),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "site.json" in proc.stderr


def test_seed_method_row_on_3d_site_says_why(tmp_path):
    (res,) = run_suite([CaseSpec("L", "3d", 1)], tmp_path, SuiteOptions(methods=("seed",)), n_workers=0)
    (row,) = res["rows"]
    assert row["p90_m"] == "" and "2-D only" in row["note"]
    assert res["bound_cov"].shape[1:] == (3, 3)
    assert aggregate([res]) == {}
