"""The online tracker's speed-ups keep its numbers (issues 14, 15).

Every output of :class:`dtrack.backend.online.OnlineTracker` (the causal
estimates, covariances, protection levels, the hypotheses' table and their
end state, the rebuilds, the background work's log and the last online
estimate of every state) is compared with the code before the speed-ups:
``tests/data/online_before.npz``, written by that code (commit 4cad9fd) with
``python tests/test_online_speed.py`` on the same simulated cases.  The cases
re-check near-tied start-up hypotheses, re-run the initialiser, switch or
re-seed, and recover from failed updates (2-D and 3-D), so each path the
speed-ups touch is pinned.  Speed itself is measured in bench/.

The consistency re-solve (issue 9, ``OnlineTracker._check_consistency``)
came after the reference and changes only the emitted covariances and
protection levels, by widening them: with it on (the default), every other
output still equals the reference, and the covariances and protection
levels are at least the reference's.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dtrack.backend.config import BackendConfig  # noqa: E402
from dtrack.backend.noise import resolve_noise  # noqa: E402
from dtrack.backend.online import OnlineTracker  # noqa: E402
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers  # noqa: E402
from dtrack.types import DopplerMeasurements, batches_from_measurements  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "online_before.npz"

#: The outputs that are estimates (positions, velocities, covariances,
#: protection levels) rather than decisions.
CONTINUOUS = frozenset({"p", "v", "cov", "hpl", "x_online", "alt_p"}) | {f"hyp{i}_x" for i in range(8)}
#: The outputs the consistency re-solve widens (the reference has them without it).
WIDENED = frozenset({"cov", "hpl"})

#: (name, flight, site, seed, seconds of data, steps whose update fails)
CASES = (("V0", "V", "paper", 0, 12.0, ()),
         ("L3_fail", "L", "paper", 3, 9.0, (40, 41, 90)),
         ("U2_3d", "U", "3d", 2, 8.0, (60,)))


def online_outputs(flight, site_name, seed, t_max_s, fail_steps, idle=False, consistency=True) -> dict:
    """Every output of the online tracker on one simulated case, as arrays
    (``idle``: with calls of :meth:`OnlineTracker.catch_up` between pushes;
    ``consistency``: with the consistency re-solve, as by default)."""
    site, f, rng = Scenario(flight, site_name, seed).build()
    meas, _, _ = simulate_dopplers(site, f, rng, DopplerSimConfig())
    keep = meas.t_s <= t_max_s
    meas = DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])
    cfg = resolve_noise(dataclasses.replace(BackendConfig(), background_units=200), capture=False)
    if not consistency:
        cfg = dataclasses.replace(cfg, consistency_check_s=0.0)

    def fail(step):
        if step in fail_steps:
            raise RuntimeError("simulated failure")

    tr = OnlineTracker(site, cfg, fail_hook=fail)
    for i, b in enumerate(batches_from_measurements(meas)):
        tr.push(b)
        if idle and i % 3 == 0 and tr.pending:
            tr.catch_up()  # a live consumer's idle time between batches: only when, never what
    res, _ = tr.finish(smooth=False)
    out = {"t_s": res.t_s, "p": res.position_m, "v": res.velocity_mps, "cov": res.covariance_m2,
           "hpl": res.hpl_m, "x_online": res.x_online, "work_units": res.steps["work_units"],
           "startup_s": np.array(res.startup_s),
           "alt_t": res.alternatives["t_s"], "alt_h": res.alternatives["hypothesis"],
           "alt_e": res.alternatives["emitted"], "alt_w": res.alternatives["weight"],
           "alt_p": res.alternatives["p"],
           "rebuild_t": np.array([r["t_s"] for r in res.rebuilds]),
           "rebuild_cost": np.array([r.get("cost", np.nan) for r in res.rebuilds], dtype=float),
           "hyp_cost": np.array([h.cost for h in res.hypotheses]),
           "hyp_best": np.array(res.hypothesis_best),
           # the background work's log (the start-up's own entry is newer than the reference)
           "task_steps": np.array([(t["first_step"], t["last_step"], t["units"]) for t in tr.tasks
                                   if t["kind"] != "start-up"]).reshape(-1, 3)}
    for i, h in enumerate(res.hypotheses):
        out[f"hyp{i}_x"] = h.x
    return out


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_online_outputs_equal_the_code_before(case):
    name, *args = case
    ref = np.load(REFERENCE)
    got = online_outputs(*args, idle=name == "V0")
    keys = sorted(k[len(name) + 1:] for k in ref.files if k.startswith(name + "/"))
    assert sorted(got) == keys
    # The smallest position sigma the old code emitted on this case, m.
    sigma_min_m = float(np.sqrt(np.nanmin(np.diagonal(ref[f"{name}/cov"], axis1=1, axis2=2))))
    widened = 0
    for k in keys:
        a, b = got[k], ref[f"{name}/{k}"]
        assert a.shape == b.shape, k
        if k == "cov":
            # at least the reference's: the difference is positive semi-definite
            # (to the reference's tolerance), and it is widened somewhere
            lam = np.linalg.eigvalsh(a - b)
            assert lam.min() >= -1e-3 * np.abs(b).max(), k
            widened += int(np.sum(lam.max(axis=1) > 1e-3 * sigma_min_m ** 2))
        elif k == "hpl":
            assert np.all(a >= b * (1 - 1e-3)), k
        elif k in CONTINUOUS:
            # The batch solves inside (start-up, re-checks) now factor a band
            # instead of a sparse LU (dtrack/backend/banded.py): the same
            # arithmetic in another order, so an LM run may stop one rounding
            # step apart at its tolerance.  The estimates then agree to a
            # thousandth of the smallest emitted sigma (measured: 3e-4 of it
            # at most, on the 3-D case), their covariances to 1e-3.
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * sigma_min_m, err_msg=k)
        else:
            # Decisions and logs (work units, rebuilds, hypotheses' times and
            # weights): equal to float rounding.
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=k)
    assert widened > 0


if __name__ == "__main__":
    arrays = {}
    for name, *args in CASES:
        arrays.update({f"{name}/{k}": v for k, v in online_outputs(*args, consistency=False).items()})
    np.savez_compressed(REFERENCE, **arrays)
    print(f"wrote {REFERENCE}: {len(arrays)} arrays")


def test_a_failed_sliced_start_up_hands_its_waiting_batches_on(monkeypatch):
    """A start-up solved in slices fails some pushes after its last batch; the
    batches pushed meanwhile start the next segment, as when the start-up
    fails in the push of its last batch (background_units = 0): the same
    segment left out and the same first causal instant."""
    from dtrack.backend.tracker import run_online
    from dtrack.errors import DtrackError, NumericalError
    site, f, rng = Scenario("V", "paper", 1).build()
    meas, _, _ = simulate_dopplers(site, f, rng, DopplerSimConfig())
    keep = meas.t_s <= 10.0
    meas = DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])
    complete = OnlineTracker._complete_startup

    def first_fails(self, init, t_start):
        calls.append(len(self._backlog))
        if len(calls) == 1:
            raise NumericalError("simulated start-up failure")
        return complete(self, init, t_start)

    monkeypatch.setattr(OnlineTracker, "_complete_startup", first_fails)
    # and with a gap (a segment's end) while the sliced start-up still runs: its
    # failure shows when the segment is finished, and the batches before the gap go on
    gapped = meas.t_s + np.where(meas.t_s > 4.5, 6.0, 0.0)
    for t_s in (meas.t_s, gapped):
        out = {}
        for units in (0, 1000):
            calls = []
            cfg = dataclasses.replace(BackendConfig(), background_units=units, estimate_noise=False,
                                      estimate_motion=False)
            m = DopplerMeasurements(t_s, meas.receiver, meas.doppler_hz)
            try:
                r = run_online(site, batches_from_measurements(m), cfg)
                got = ([d.span for d in r.dropped], float(r.online.t_s[0]), len(r.segments))
            except DtrackError as exc:  # every segment failed (the gapped case's first one is short)
                got = str(exc)
            out[units] = (got, calls)
        assert out[0][0] == out[1000][0]
        assert out[0][1] == [0] * len(out[0][1]) and out[1000][1][0] > 0  # sliced: batches waited


@pytest.mark.parametrize("flight,seed", [("V", 1), ("L", 4)])
def test_dead_reckoning_one_start_and_many_equal_the_general_solve(flight, seed):
    """A re-check continues a hypothesis by dead reckoning one start (scalar maths),
    the initialiser many (2 x 2 systems in closed form): both equal the
    straightforward fit (``einsum`` normal equations, ``numpy.linalg.solve``, every
    instant of every start), to rounding, over a whole flight and from the lead-in on."""
    from dtrack import geometry
    from dtrack.backend.graph import build_problem
    from dtrack.backend.initialiser import _instant_table, dead_reckon
    site, f, rng = Scenario(flight, "paper", seed).build()
    meas, _, _ = simulate_dopplers(site, f, rng, DopplerSimConfig())
    pr = build_problem(site, meas, resolve_noise(BackendConfig(), capture=False))
    starts = np.vstack([f.position_at(np.array([pr.grid.t0_s]))[:, :2] + [3.0, -2.0],
                        np.random.default_rng(seed).uniform(-200, 200, (4, 2))])
    table = _instant_table(pr)
    arrays = site.receiver_arrays()
    sigma, clip, dt = float(pr.sigma_hz[0]), pr.config.score_clip, pr.grid.step_s
    x_ref = np.zeros((len(starts), pr.n_states, 4))
    score_ref = np.zeros(len(starts))
    for c, p in enumerate(starts):
        p, v = p.copy(), np.zeros(2)
        for k, fk in enumerate(table):
            have = np.isfinite(fk)
            if have.sum() >= 2:
                _, grad = geometry.bistatic_range_gradient(geometry.lift_planar(p, pr.altitude_m),
                                                           arrays.illuminator_m[have], arrays.receiver_m[have])
                a = -grad[:, :2] / arrays.wavelength_m[have, None]
                v = np.linalg.solve(a.T @ a + 1e-6 * np.eye(2), a.T @ fk[have])
                score_ref[c] += np.minimum(((a @ v - fk[have]) / sigma) ** 2, clip).sum()
            x_ref[c, k] = np.r_[p, v]
            p = p + v * dt
    first = int(np.argmax(np.isfinite(table).sum(1) >= 2))
    for k in range(first - 1, -1, -1):  # the lead-in: the first fitted velocity, back-propagated
        x_ref[:, k, 2:] = x_ref[:, first, 2:]
        x_ref[:, k, :2] = x_ref[:, k + 1, :2] - x_ref[:, first, 2:] * dt
    x_many, score_many = dead_reckon(pr, starts)
    x_one, score_one = dead_reckon(pr, starts[:1])
    for x, score, ref, sref in ((x_many, score_many, x_ref, score_ref), (x_one, score_one, x_ref[:1], score_ref[:1])):
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        np.testing.assert_allclose(score, sref, rtol=1e-9)


def test_protection_levels_in_chunks_equal_one_pass(monkeypatch):
    """The causal protection levels are computed a chunk of estimates at a time (bounded
    temporaries on a long flight): the same levels, bit for bit, as in one pass, with
    rows of one mode and of several."""
    import dtrack.backend.online as online
    rng = np.random.default_rng(5)
    n = 300
    p = rng.normal(size=(n, 2))
    cov = np.einsum("nij,nkj->nik", *(2 * [rng.normal(size=(n, 2, 2))])) + 0.1 * np.eye(2)
    rows = np.sort(rng.choice(n, 120))
    weight, alt_p = rng.uniform(0.1, 1.0, len(rows)), p[rows] + rng.normal(0, 3.0, (len(rows), 2))
    monkeypatch.setattr(online, "_HPL_CHUNK", 10 * n)
    whole = online.causal_protection_levels(p, cov, rows, weight, alt_p)
    monkeypatch.setattr(online, "_HPL_CHUNK", 7)
    np.testing.assert_array_equal(online.causal_protection_levels(p, cov, rows, weight, alt_p), whole)
    assert np.all(np.isfinite(whole)) and np.all(whole > 0)


def test_releasing_the_stepping_state_keeps_the_final_track(monkeypatch):
    """``OnlineTracker.release`` (issue 15: the final smoothing runs without the
    smoother, the Dopplers' and the emitted columns beside it) drops nothing the
    smoothing or the result needs: the same tracks, covariances and verdict as
    with the tracker kept whole, on a case with outliers (the rejection's re-solve)."""
    from dtrack.backend.tracker import run_online
    site, f, rng = Scenario("L", "paper", 2).build()
    meas, _, _ = simulate_dopplers(site, f, rng, DopplerSimConfig(outlier_fraction=0.05))
    keep = meas.t_s <= 9.0
    meas = DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])
    cfg = BackendConfig()
    released = run_online(site, batches_from_measurements(meas), cfg)
    monkeypatch.setattr(OnlineTracker, "release", lambda self: None)
    kept = run_online(site, batches_from_measurements(meas), cfg)
    assert released.rejected == kept.rejected > 0
    for a, b in ((released.track, kept.track), (released.online, kept.online)):
        np.testing.assert_array_equal(a.position_m, b.position_m)
        np.testing.assert_array_equal(a.covariance_m2, b.covariance_m2)
    np.testing.assert_array_equal(released.online.hpl_m, kept.online.hpl_m)
    assert released.test.passed == kept.test.passed
