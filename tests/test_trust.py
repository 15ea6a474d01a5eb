"""summary.json's ``trustworthy`` and ``why`` (contract 1.1): the reasons hold for the data they name."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from dtrack.backend.config import BackendConfig
from dtrack.backend.integrity import unresolved_margin
from dtrack.backend.tracker import track_measurements
from dtrack.evaluate.metrics import truth_at
from dtrack.io.site import read_site
from dtrack.io.tables import read_dopplers, read_track, read_truth
from dtrack.pipeline import track_case
from dtrack.sim import DopplerSimConfig, Scenario, write_doppler_case

BATCH = BackendConfig(mode="batch")


def _case(tmp_path, name, **sim):
    case = tmp_path / name
    write_doppler_case(case, Scenario("V", "paper", 3), DopplerSimConfig(**sim))
    return case


def _cut(case, t_max_s, dest):
    dest.mkdir()
    (dest / "site.json").write_bytes((case / "site.json").read_bytes())
    lines = (case / "dopplers.csv").read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= t_max_s]
    (dest / "dopplers.csv").write_text("\n".join(keep) + "\n")
    return dest


def test_a_clean_flight_is_trustworthy_with_no_reason(tmp_path):
    s = track_case(_case(tmp_path, "c"), tmp_path / "o", BATCH, plots=False)
    assert s["trustworthy"] is True and s["why"] == []
    assert s["measurements"] > 0 and s["final_test"]["passed"]


def _truth_errors(track, case):
    inside, ref = truth_at(track, read_truth(case / "truth.csv"))
    return np.linalg.norm(track.position_m[inside, :2] - ref[:, :2], axis=1), inside


def test_a_short_capture_with_a_mirror_is_not_trustworthy_and_says_so(tmp_path):
    """5 s of V seed 3: the search of all the data finds other trajectories
    that explain them nearly as well; the protection level holds the truth."""
    case = _case(tmp_path, "c")
    short = _cut(case, 5.0, tmp_path / "short")
    s = track_case(short, tmp_path / "o", BATCH, plots=False)
    assert s["trustworthy"] is False
    assert any("unresolved ambiguity" in w for w in s["why"]), s["why"]
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["why"] == s["why"]
    err, inside = _truth_errors(read_track(tmp_path / "o" / "track.csv"), case)
    hpl = read_track(tmp_path / "o" / "track.csv").extra["hpl_m"][inside]
    assert np.all(err <= hpl), (err.max(), hpl.min())


def test_a_short_capture_whose_data_rule_out_a_mirror_is_trusted(tmp_path):
    """6 s of V seed 1: the whole-span search finds no trajectory within
    ln(1/risk) of the track, and the track is right (against the truth)."""
    case = tmp_path / "c"
    write_doppler_case(case, Scenario("V", "paper", 1), DopplerSimConfig())
    short = _cut(case, 6.0, tmp_path / "short")
    site = read_site(short / "site.json")
    m = read_dopplers(short / "dopplers.csv", site.receiver_ids)
    r = track_measurements(site, m, BATCH)
    span = r.track.t_s[-1] - r.track.t_s[0]
    assert span < BATCH.ambiguity_search_span_s and r.searched_whole_span
    ok, why = r.trust(BATCH)
    assert ok and why == [], why
    best = r.hypotheses[r.hypothesis_best].rank if r.hypotheses else 0.0
    assert all(h.rank - best > unresolved_margin() for i, h in enumerate(r.hypotheses) if i != r.hypothesis_best)
    err, _ = _truth_errors(r.track, case)
    assert np.percentile(err, 90) < 1.0
    # a segment this short that was not searched (3-D, free clock offsets) is too short to trust
    ok, why = replace(r, searched_whole_span=False).trust(BATCH)
    assert not ok and any("too short a capture" in w for w in why), why


def test_many_rejected_dopplers_are_a_reason(tmp_path):
    case = _case(tmp_path, "c", outlier_fraction=0.25, outlier_span_hz=60.0)
    s = track_case(case, tmp_path / "o", BATCH, plots=False)
    share = s["rejected_outliers"] / (s["measurements"] + s["rejected_outliers"])
    assert share > BATCH.max_rejected_fraction
    assert s["trustworthy"] is False and any("rejected as outliers" in w for w in s["why"]), s["why"]
