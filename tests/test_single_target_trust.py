"""The single-target verdict on a track whose start rests on no redundant Doppler (issue 16).

``data/u14_real_car_dopplers.csv`` is the dopplers.csv that the front end of
main (518092c) wrote for issue 16's bench capture U seed 14 (``python
bench/bench_end_to_end.py --dynamics real --flights U --seeds 14 --movers car
--modes batch --sample-rate-hz 250000``): rx3 gives nothing of the drone for
the first 3.5 s (four false rows at 70 Hz), rx1 loses it at 5.75 s.  On rx1
and rx2 alone the start fits a course 35 m off, the track stays about 25 m
off the truth for the whole flight, its chi-square test passes with the
calibrated noise and its sigmas are 1.7 m: main called it trustworthy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dtrack.backend.config import BackendConfig
from dtrack.backend.noise import resolve_noise
from dtrack.backend.tracker import track_measurements
from dtrack.io.tables import read_dopplers
from dtrack.pipeline import track_case
from dtrack.sim import DopplerSimConfig, Scenario, write_doppler_case

DATA = Path(__file__).parent / "data" / "u14_real_car_dopplers.csv"
REASON = "at an end of the track, it rests on 2 receivers"


def test_a_track_started_on_two_receivers_is_not_trusted_when_wrong():
    site, flight, _ = Scenario("U", "paper", 14, dynamics="real").build()
    m = read_dopplers(DATA, site.receiver_ids)
    config = resolve_noise(BackendConfig(mode="batch"), capture=True)   # as dtrack track on a capture
    result = track_measurements(site, m, config)
    t = result.track.t_s
    err = np.linalg.norm(result.track.position_m[:, :2] - flight.position_at(t)[:, :2], axis=1)
    sigma = np.sqrt(result.track.covariance_m2[:, 0, 0] + result.track.covariance_m2[:, 1, 1])
    trusted, why = result.trust(config)
    # a trusted track's errors are within a few of its own sigmas
    assert not trusted or np.percentile(err / sigma, 90) < 4.0, (np.percentile(err, 90), why)
    if np.percentile(err, 90) > 5.0:
        assert any(REASON in w for w in why), why


def test_a_start_without_the_third_receiver_is_named_and_a_full_one_is_not(tmp_path):
    case = tmp_path / "c"
    write_doppler_case(case, Scenario("V", "paper", 3), DopplerSimConfig())
    lines = (case / "dopplers.csv").read_text().splitlines()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "site.json").write_bytes((case / "site.json").read_bytes())
    t0 = min(float(ln.split(",")[0]) for ln in lines[1:])
    # rx3 silent over the first 3 s: the start rests on rx1 and rx2 alone
    keep = [ln for ln in lines[1:] if not (ln.split(",")[1] == "rx3" and float(ln.split(",")[0]) < t0 + 3.0)]
    (cut / "dopplers.csv").write_text("\n".join([lines[0]] + keep) + "\n")
    batch = BackendConfig(mode="batch")
    s = track_case(cut, tmp_path / "o_cut", batch, plots=False)
    assert s["trustworthy"] is False
    named = [w for w in s["why"] if REASON in w]
    assert len(named) == 1, s["why"]
    first, last = (float(v) for v in named[0].split("from ")[1].split(" s,")[0].split(" to "))
    assert first <= t0 + 0.5 and 2.0 <= last - t0 <= 3.5, named
    s = track_case(case, tmp_path / "o", batch, plots=False)
    assert not any(REASON in w for w in s["why"]), s["why"]
