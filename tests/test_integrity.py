"""Integrity: protection level, mixture covariance, randomised scenes, the unresolved-mirror flag."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from dtrack.backend.config import BackendConfig
from dtrack.backend.hypotheses import Hypothesis
from dtrack.backend.integrity import (HPL_PROBABILITY, circle_probability, mixture_covariance,
                                      mixture_protection_level_m, protection_level_m, track_protection_levels,
                                      unresolved_alternatives, unresolved_margin)
from dtrack.backend.tracker import track_measurements
from dtrack.errors import OutputError
from dtrack.io.site import Illuminator, Receiver, Site
from dtrack.io.tables import CsvFormatError, read_hypotheses, read_track, write_hypotheses, write_track
from dtrack.sim.doppler import DopplerSimConfig, simulate_dopplers
from dtrack.sim.scenes import RANGES, SCENE_FLIGHTS, draw_scene, write_scene_case
from dtrack.sim.trajectories import legs_flight


def _random_covariances(rng, n):
    a = rng.normal(size=(n, 2, 2)) * rng.uniform(0.05, 5.0, size=(n, 1, 1))
    return a @ a.transpose(0, 2, 1) + 1e-4 * np.eye(2)


# ------------------------------------------------------------------ protection level

def test_hpl_holds_999_permille_of_an_independent_monte_carlo():
    rng = np.random.default_rng(3)
    covs = _random_covariances(rng, 6)
    covs[0] = np.diag([4.0, 1e-6])           # nearly one-dimensional
    covs[1] = np.eye(2) * 0.3                # circular
    hpl = protection_level_m(covs)
    n = 400_000
    for c, r in zip(covs, hpl):
        e = rng.multivariate_normal(np.zeros(2), c, size=n)
        inside = np.mean(np.linalg.norm(e, axis=1) <= r)
        # binomial standard deviation of the share at 0.999: 5e-5; 5 of them
        assert abs(inside - HPL_PROBABILITY) < 5 * np.sqrt(0.999 * 0.001 / n)


def test_hpl_lies_between_the_one_and_two_dimensional_chi_square_radii():
    rng = np.random.default_rng(4)
    covs = _random_covariances(rng, 50)
    lam = np.linalg.eigvalsh(covs)[:, -1]
    hpl = protection_level_m(covs)
    assert np.all(hpl >= np.sqrt(chi2.ppf(0.999, 1) * lam) * (1 - 1e-9))
    assert np.all(hpl <= np.sqrt(chi2.ppf(0.999, 2) * lam) * (1 + 1e-9))
    # circular: exactly the conservative bound; its probability is 0.999
    assert protection_level_m(np.eye(2) * 2.0) == pytest.approx(np.sqrt(chi2.ppf(0.999, 2) * 2.0), rel=1e-9)
    assert circle_probability(covs, hpl) == pytest.approx(np.full(50, 0.999), abs=1e-9)


def test_mixture_hpl_is_conservative_against_monte_carlo_and_exact_for_one_mode():
    rng = np.random.default_rng(5)
    c = np.array([[1.0, 0.3], [0.3, 0.5]])
    # one mode: the same as the single Gaussian
    assert mixture_protection_level_m(c[None], [0.0], [1.0]) == pytest.approx(protection_level_m(c), rel=1e-12)
    # a mirror mode 20 m away with 2 % of the weight: the circle must reach it
    means = np.array([[0.0, 0.0], [20.0, 0.0]])
    w = np.array([0.98, 0.02])
    r = float(mixture_protection_level_m(np.stack([c, c]), np.linalg.norm(means, axis=1), w))
    n = 400_000
    k = rng.random(n) < w[1]
    e = rng.multivariate_normal(np.zeros(2), c, size=n) + means[k.astype(int)]
    assert np.mean(np.linalg.norm(e, axis=1) <= r) >= HPL_PROBABILITY
    assert r > 20.0 and r < 20.0 + protection_level_m(c) + 1e-9
    # a mode of negligible weight (below the risk) does not widen it beyond its own reach
    r_small = float(mixture_protection_level_m(np.stack([c, c]), [0.0, 20.0], [1 - 1e-5, 1e-5]))
    assert r_small < 5.0


def test_track_protection_levels_cover_a_live_mirror():
    n = 20
    pos = np.column_stack([np.linspace(0, 10, n), np.full(n, 5.0)])
    cov = np.repeat(np.eye(2)[None] * 0.01, n, axis=0)
    x = np.column_stack([pos, np.ones(n), np.zeros(n)])
    mirror = x.copy()
    mirror[:, 1] = -5.0
    one = track_protection_levels(pos, cov, 0.05)
    two = track_protection_levels(pos, cov, 0.05, [Hypothesis(x, 1.0, 1.0), Hypothesis(mirror, 1.0, 1.0)], 0)
    assert np.all(one < 1.0)
    assert np.all(two > 10.0)


# ------------------------------------------------------------------ mixture covariance

def test_mixture_covariance_equals_the_direct_second_moment():
    rng = np.random.default_rng(6)
    p = np.array([1.0, -2.0])
    covs = _random_covariances(rng, 3)
    means = p + rng.normal(size=(3, 2)) * 5
    means[0] = p
    w = np.array([0.6, 0.3, 0.1])
    got = mixture_covariance(p, covs[0], means[1:], covs[1:], w)
    # law of total variance: the mixture's covariance about its mean, plus the mean's offset from p
    mean = w @ means
    within = np.einsum("k,kij->ij", w, covs)
    between = np.einsum("k,ki,kj->ij", w, means - mean, means - mean)
    direct = within + between + np.outer(mean - p, mean - p)
    np.testing.assert_allclose(got, direct, rtol=1e-12)
    # and against samples of the mixture
    n = 400_000
    k = rng.choice(3, size=n, p=w)
    z = rng.standard_normal((n, 2))
    chol = np.linalg.cholesky(covs)
    samples = means[k] + np.einsum("nij,nj->ni", chol[k], z)
    d = samples - p
    np.testing.assert_allclose(d.T @ d / n, got, rtol=0.02, atol=0.02)
    # one mode: its own covariance
    np.testing.assert_allclose(mixture_covariance(p, covs[0], np.empty((0, 2)), np.empty((0, 2, 2)), [1.0]),
                               covs[0])


# ------------------------------------------------------------------ scenes

def test_scenes_are_deterministic_per_seed_and_within_their_ranges():
    shapes = set()
    for seed in range(10):
        for dyn in ("ideal", "real") if seed < 2 else ("ideal",):
            a, b = draw_scene(seed, dyn), draw_scene(seed, dyn)
            assert a.facts() == b.facts()
            np.testing.assert_array_equal(a.flight.position_m, b.flight.position_m)
            assert a.site == b.site
            f = a.facts()
            shapes.add(f["shape"])
            assert f["shape"] in SCENE_FLIGHTS
            assert RANGES["receivers"][0] <= f["receivers"] <= RANGES["receivers"][1]
            assert RANGES["illuminators"][0] <= f["illuminators"] <= RANGES["illuminators"][1]
            assert f["one_illuminator"] == (f["illuminators"] == 1)
            assert RANGES["noise_hz"][0] <= f["noise_hz"] <= RANGES["noise_hz"][1]
            assert RANGES["altitude_m"][0] <= f["altitude_m"] <= RANGES["altitude_m"][1]
            short, long_ = RANGES["short_duration_s"], RANGES["long_duration_s"]
            tol = 0.01
            assert (short[0] - tol <= f["duration_s"] <= short[1] + tol
                    or long_[0] - tol <= f["duration_s"] <= long_[1] + tol)
            for r in a.site.receivers:
                ring = np.hypot(*r.position_m[:2])
                assert RANGES["receiver_ring_m"][0] <= ring <= RANGES["receiver_ring_m"][1]
                assert RANGES["receiver_height_m"][0] <= r.position_m[2] <= RANGES["receiver_height_m"][1]
            az = np.sort([np.arctan2(r.position_m[1], r.position_m[0]) for r in a.site.receivers])
            gaps = np.diff(np.r_[az, az[0] + 2 * np.pi])
            assert gaps.min() >= np.deg2rad(RANGES["receiver_min_separation_deg"][0]) - 1e-9
            for ill in a.site.illuminators.values():
                assert RANGES["illuminator_range_m"][0] <= np.hypot(*ill.position_m[:2]) <= \
                    RANGES["illuminator_range_m"][1]
                assert RANGES["carrier_hz"][0] <= ill.carrier_hz <= RANGES["carrier_hz"][1]
            assert {r.illuminator for r in a.site.receivers} == set(a.site.illuminators)
            if dyn == "ideal" and f["shape"] != "curve":
                speed = np.linalg.norm(a.flight.velocity_mps[:, :2], axis=1)
                assert speed.max() <= RANGES["speed_mps"][1] * 1.05
    assert len(shapes) >= 4
    assert draw_scene(1).facts() != draw_scene(2).facts()


def test_a_scene_case_reads_back(tmp_path):
    from dtrack.io.site import read_site
    from dtrack.io.tables import read_dopplers, read_truth
    scene = draw_scene(6)
    info = write_scene_case(tmp_path / "case", scene)
    site = read_site(tmp_path / "case" / "site.json")
    assert site.receiver_ids == scene.site.receiver_ids
    m = read_dopplers(tmp_path / "case" / "dopplers.csv", site.receiver_ids)
    assert len(m) == info["measurements"]
    assert read_truth(tmp_path / "case" / "truth.csv").t_s[-1] == pytest.approx(scene.duration_s, abs=0.05)


# ------------------------------------------------------------------ files

def test_hypotheses_csv_round_trip_and_strict_reader(tmp_path):
    table = {"t_s": np.array([4.0, 4.0, 4.05]), "hypothesis": np.array([0, 1, 0]),
             "emitted": np.array([1, 0, 1]), "weight": np.array([0.7, 0.3, 1.0]),
             "p": np.array([[1.0, 2.0], [1.0, -2.0], [1.1, 2.0]])}
    path = tmp_path / "hypotheses.csv"
    write_hypotheses(path, table)
    back = read_hypotheses(path)
    np.testing.assert_allclose(back["p"], table["p"])
    np.testing.assert_array_equal(back["emitted"], table["emitted"])
    bad = dict(table, weight=np.array([0.7, 1.3, 1.0]))
    with pytest.raises(OutputError):
        write_hypotheses(tmp_path / "bad.csv", bad)
    path.write_text("t_s,hypothesis,emitted,weight,x_m,y_m\n4.0,0,2,0.5,1,2\n")
    with pytest.raises(CsvFormatError):
        read_hypotheses(path)


# ------------------------------------------------------------------ the unresolved mirror

def _collinear_site():
    """Every receiver and the illuminator on the x axis: a track and its
    reflection in that axis give the same Dopplers at every receiver."""
    ill = {"bs1": Illuminator("bs1", np.array([400.0, 0.0, 30.0]), 1.85e9)}
    rx = tuple(Receiver(f"rx{i + 1}", np.array(p), "bs1", f"rx{i + 1}")
               for i, p in enumerate([(-25.0, 0.0, 1.5), (2.0, 0.0, 4.0), (22.0, 0.0, 1.5)]))
    return Site(ill, rx, 10.0)


def test_an_unresolved_mirror_is_flagged_untrustworthy_and_covered_by_hpl():
    site = _collinear_site()
    fl = legs_flight([0.3, 2.2], [20.0, 15.0], 3.0, start_m=(-10.0, 5.0), altitude_m=10.0)
    m, _, _ = simulate_dopplers(site, fl, np.random.default_rng(1), DopplerSimConfig(noise_hz=0.3))
    config = BackendConfig(mode="batch", noise_hz=0.3)
    r = track_measurements(site, m, config)
    ok, why = r.trust(config)
    assert fl.duration_s > config.min_trust_span_s     # not flagged for its length
    assert not ok
    assert any("unresolved" in w for w in why)
    # the protection level reaches the mirror: at least twice the distance from the axis
    y = np.abs(r.track.position_m[:, 1])
    assert np.all(r.track.extra["hpl_m"] >= 2 * y - 1e-6)


def test_unresolved_alternatives_margin():
    x = np.zeros((5, 4))
    far = x.copy()
    far[:, 1] = 30.0
    near = x.copy()
    near[:, 1] = 0.5
    margin = unresolved_margin()
    assert margin == pytest.approx(np.log(1000.0))
    hyps = [Hypothesis(x, 10.0, 10.0), Hypothesis(far, 12.0, 10.0 + margin - 0.1),
            Hypothesis(far, 12.0, 10.0 + margin + 0.1), Hypothesis(near, 10.0, 10.0)]
    got = unresolved_alternatives(hyps, 0, 2, 1.0)
    assert [g[0] for g in got] == [1]                 # too improbable (2) and the same track (3) are not


def test_track_csv_keeps_hpl_column(tmp_path):
    site = _collinear_site()
    fl = legs_flight([0.3], [12.0], 3.0, start_m=(-10.0, 5.0), altitude_m=10.0)
    m, _, _ = simulate_dopplers(site, fl, np.random.default_rng(2), DopplerSimConfig(noise_hz=0.3))
    r = track_measurements(site, m, BackendConfig(mode="batch", noise_hz=0.3))
    write_track(tmp_path / "track.csv", r.track)
    back = read_track(tmp_path / "track.csv")
    np.testing.assert_allclose(back.extra["hpl_m"], r.track.extra["hpl_m"], rtol=1e-8)


def test_variance_factors_are_the_windowed_mean_square_and_never_below_one():
    from dtrack.backend.integrity import variance_factors
    t_meas = np.arange(0.0, 10.0, 0.1)
    r = np.where(t_meas >= 5.0, 3.0, 0.5)          # a misfit from 5 s on
    f = variance_factors([2.0, 5.05, 9.9], t_meas, r, window_s=1.0)
    assert f[0] == 1.0                              # a good fit is not shrunk
    assert f[2] == pytest.approx(9.0)
    assert 1.0 < f[1] < 9.0                         # the window straddles the change
    centred = variance_factors([5.0], t_meas, r, window_s=2.0, centred=True)
    assert centred[0] == pytest.approx((10 * 0.25 + 10 * 9.0) / 20, rel=0.1)


def test_long_run_variance_factor_is_one_for_white_residuals_and_tau_for_correlated_ones():
    """Batch means against the exact variance of an AR(1) block sum:
    ``Var(S_n) / n = (1 + phi) / (1 - phi) - 2 phi (1 - phi^n) / (n (1 - phi)^2)``."""
    from dtrack.backend.integrity import long_run_variance_factors
    rng = np.random.default_rng(3)
    hop, n_rx, span = 0.05, 10, 200.0
    t = np.arange(0.0, span, hop)
    t_all = np.tile(t, n_rx)
    g = np.repeat(np.arange(n_rx), len(t))
    white = rng.standard_normal(len(t_all))
    f = long_run_variance_factors([span - hop / 2], t_all, g, white, window_s=span, block_s=2.0)
    assert 1.0 <= f[0] < 1.1                             # fits the model: not widened
    phi = 0.8
    ar = np.empty((n_rx, len(t)))
    ar[:, 0] = rng.standard_normal(n_rx)
    innov = rng.standard_normal((n_rx, len(t))) * np.sqrt(1 - phi**2)   # unit variance
    for i in range(1, len(t)):
        ar[:, i] = phi * ar[:, i - 1] + innov[:, i]
    nb = 40                                              # 2 s blocks of 0.05 s
    exact = (1 + phi) / (1 - phi) - 2 * phi * (1 - phi**nb) / (nb * (1 - phi) ** 2)
    f = long_run_variance_factors([span - hop / 2], t_all, g, ar.ravel(), window_s=span, block_s=2.0)
    assert f[0] == pytest.approx(exact, rel=0.15)       # 1000 blocks: 4.5 % standard error
    # the mean square alone would say 1: the correlation is what the smoother cannot average
    assert np.mean(ar**2) == pytest.approx(1.0, rel=0.1)


def test_long_run_variance_factor_counts_a_shared_bias_per_receiver():
    from dtrack.backend.integrity import long_run_variance_factors
    t = np.arange(0.0, 1.0, 0.1)                         # 10 Dopplers per receiver, one 1 s block
    t_all, g = np.r_[t, t], np.r_[np.zeros(10, int), np.ones(10, int)]
    r = np.r_[np.full(10, 0.5), np.full(10, -0.5)]       # opposite biases: receivers are not mixed
    f = long_run_variance_factors([0.95], t_all, g, r, window_s=1.0, block_s=1.0)
    assert f[0] == pytest.approx((5.0**2 + 5.0**2) / 20)  # 2.5, where the mean square (0.25) says 1
    with pytest.raises(ValueError):
        long_run_variance_factors([0.95], t_all, g, r, window_s=1.0, block_s=0.0)


def test_a_scene_whose_legs_cannot_fill_its_duration_takes_its_longest_draw():
    s = draw_scene(150, "ideal")                         # a hover of 41-56 s drawn for 59 s at 0.7 m/s
    assert RANGES["long_duration_s"][0] <= s.duration_s <= RANGES["long_duration_s"][1]
    assert s.flight.duration_s == pytest.approx(s.duration_s)


def test_long_run_variance_factor_is_never_below_the_mean_square():
    """Residuals of a fitted track are high-passed: alternating ones cancel in a
    block sum, but their mean square (4) still says the fit is poor."""
    from dtrack.backend.integrity import long_run_variance_factors
    t = np.arange(0.0, 1.0, 0.1)
    r = np.where(np.arange(10) % 2, 2.0, -2.0)
    f = long_run_variance_factors([0.95], t, np.zeros(10, int), r, window_s=1.0, block_s=1.0)
    assert f[0] == pytest.approx(4.0)
