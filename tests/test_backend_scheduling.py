"""The online tracker's heavy work runs in bounded, deterministic slices (issues 9, 13, 14).

Counted, never timed (speed is measured in bench/): the states linearised or
costed per step, the work on the emitting path, and the identity of the
track when the machine is made slower in different places.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from dtrack.backend.config import BackendConfig
from dtrack.backend.graph import Problem
from dtrack.backend.noise import resolve_noise
from dtrack.backend.online import OnlineTracker
from dtrack.backend.slices import Sliced, drain, lm_units
from dtrack.sim import DopplerSimConfig, Scenario, simulate_dopplers
from dtrack.types import DopplerMeasurements, batches_from_measurements

BUDGET = 200


@pytest.fixture(scope="module")
def case():
    # V seed 0: near-tied start-up modes, so re-checks, the re-initialisation
    # and a switch or re-seed all happen in the first seconds
    s, f, rng = Scenario("V", "paper", 0).build()
    meas, _, _ = simulate_dopplers(s, f, rng, DopplerSimConfig())
    keep = meas.t_s <= 9.0
    return s, DopplerMeasurements(meas.t_s[keep], meas.receiver[keep], meas.doppler_hz[keep])


def _config(units):
    return resolve_noise(dataclasses.replace(BackendConfig(), background_units=units), capture=False)


def _run(site, meas, units, monkeypatch=None, slow=None):
    """Run the tracker to its end (a start-up solved in slices lets batches
    wait: :meth:`OnlineTracker.finish` steps them); count the states
    linearised/costed per step and on the emitting path."""
    per_step, on_path, largest = {}, [0], [0]
    state = {"step": None, "emitting": False}
    if monkeypatch is not None:
        step_batch = OnlineTracker._step_batch

        def stepping(self, batch):
            # a step: its emitting path until on_emit, then its background work
            state["step"], state["emitting"] = self._step + 1, True
            try:
                return step_batch(self, batch)
            finally:
                state["step"], state["emitting"] = None, False

        monkeypatch.setattr(OnlineTracker, "_step_batch", stepping)
        lin, cost = Problem.linearize, Problem.cost

        def counted(fn, name):
            def wrapper(self, *a, **k):
                if slow == name:
                    time.sleep(0.002)
                if state["step"] is not None:
                    per_step[state["step"]] = per_step.get(state["step"], 0) + self.n_states
                    largest[0] = max(largest[0], self.n_states)
                    if state["emitting"]:
                        on_path[0] += 1
                return fn(self, *a, **k)
            return wrapper

        monkeypatch.setattr(Problem, "linearize", counted(lin, "linearize"))
        # (the banded LM linearises as block rows, and a trial by its linearisation)
        monkeypatch.setattr(Problem, "linearize_blocks", counted(Problem.linearize_blocks, "linearize"))
        monkeypatch.setattr(Problem, "cost", counted(cost, "cost"))

    def emitted():
        state["emitting"] = False

    tr = OnlineTracker(site, _config(units), on_emit=emitted)
    for b in batches_from_measurements(meas):
        tr.push(b)
    tr.finish(smooth=False)
    return tr, per_step, on_path[0], largest[0]


def test_lm_generator_is_the_blocking_solver(case):
    """levenberg_marquardt is lm_steps drained: the same numbers, units per piece."""
    from dtrack.backend.batch import levenberg_marquardt, lm_steps
    from dtrack.backend.graph import build_problem
    site, meas = case
    pr = build_problem(site, meas, _config(BUDGET))
    x0 = np.zeros((pr.n_states, 4)) + np.r_[1.0, 2.0, 0.5, -0.5]
    units = list(lm_steps(pr, x0, max_iterations=5))
    assert set(units) == {lm_units(pr.n_states)}
    a = levenberg_marquardt(pr, x0, max_iterations=5)
    b = drain(lm_steps(pr, x0, max_iterations=5))
    assert np.array_equal(a.x, b.x) and a.cost == b.cost and a.iterations == b.iterations


def test_sliced_budget_and_result():
    def work():
        for _ in range(10):
            yield 7
        return "done"

    t = Sliced(work())
    assert t.advance(20) == 21 and not t.done      # stops at the first piece past the budget
    while not t.done:
        t.advance(20)
    assert t.result == "done" and t.units == 70 and t.largest == 7
    u = Sliced(work())
    assert u.advance(0) == 70 and u.done           # 0: no bound


def test_work_per_step_is_bounded_and_off_the_emitting_path(case, monkeypatch):
    site, meas = case
    tr, per_step, on_path, largest = _run(site, meas, BUDGET, monkeypatch)
    background = [t for t in tr.tasks if t["kind"] != "start-up"]
    assert background, "the case must exercise the background work"
    # the work was split over several steps, and some steps did work
    assert max(t["last_step"] - t["first_step"] for t in background) >= 5
    # the start-up's solve was split over several pushes too
    assert [t["slices"] for t in tr.tasks if t["kind"] == "start-up"][0] > 1
    # nothing heavy before a step's estimate is emitted
    assert on_path == 0
    # per step: the background budget, the consistency re-solves' own budget, plus at
    # most one piece of each kind in progress (a piece: one linearisation or trial of
    # the largest problem; kinds: a re-check or start-up, a consistency re-solve)
    bound = BUDGET + _config(BUDGET).consistency_units + 3 * largest
    assert max(per_step.values()) <= bound, (max(per_step.values()), bound)
    units = tr.emitted["work_units"][1:]
    pieces = max(t["largest_piece"] for t in background)
    assert np.nanmax(units) <= BUDGET + 2 * pieces
    # the unbounded baseline does a whole re-check in one step
    monkeypatch.undo()
    tr0, per_step0, _, _ = _run(site, meas, 0, monkeypatch)
    assert all(t["first_step"] == t["last_step"] for t in tr0.tasks)
    assert [t["slices"] for t in tr0.tasks if t["kind"] == "start-up"] == [1]
    assert max(per_step0.values()) > 4 * bound


def test_same_track_whatever_the_speed(case, monkeypatch):
    """Slowing different parts of the machine changes nothing: adoption is counted in work
    (the start-up's slices and when waiting batches are stepped follow the time; the track does not)."""
    site, meas = case
    runs = []
    for slow in ("linearize", "cost"):
        tr, _, _, _ = _run(site, meas, BUDGET, monkeypatch, slow=slow)
        monkeypatch.undo()
        runs.append(tr)
    a, b = runs
    for col in ("t_s", "p", "v", "cov", "work_units"):
        assert np.array_equal(a.emitted[col], b.emitted[col]), col
    assert [(t["kind"], t["first_step"], t["last_step"], t["units"]) for t in a.tasks] == \
        [(t["kind"], t["first_step"], t["last_step"], t["units"]) for t in b.tasks]
    assert [r["t_s"] for r in a.rebuilds] == [r["t_s"] for r in b.rebuilds]


def test_bounded_reseed_keeps_the_track_and_its_covariance(case):
    """A re-seed rebuilds the smoother on the last reseed_span_s with the history as the
    prior of its first state: onto the same trajectory, the estimates and their
    covariance go on as without it (the straddling Dopplers left out only lose
    information), and its cost does not grow with the flight."""
    site, meas = case
    cfg = _config(0)
    a, b = OnlineTracker(site, cfg), OnlineTracker(site, cfg)
    batches = list(batches_from_measurements(meas))
    for i, batch in enumerate(batches):
        a.push(batch)
        b.push(batch)
        if i == len(batches) // 2:
            n = b._n_added
            b._reseed(b._coasted(n))
            span = int(np.ceil(max(cfg.reseed_span_s, cfg.lag_s + cfg.window_s) / b.grid.step_s))
            assert b._window_first >= n - span - 1 > 0     # a window, not the whole history
    half = len(batches) // 2
    pa, pb = a.emitted["p"][half + 2:], b.emitted["p"][half + 2:]
    ca, cb = a.emitted["cov"][half + 2:], b.emitted["cov"][half + 2:]
    sigma = np.sqrt(np.trace(ca, axis1=1, axis2=2))
    assert np.all(np.linalg.norm(pa - pb, axis=1) <= 0.5 * sigma + 0.05)
    ratio = np.trace(cb, axis1=1, axis2=2) / np.trace(ca, axis1=1, axis2=2)
    assert ratio.min() >= 0.9, ratio.min()   # not overconfident
    assert ratio.max() <= 3.0, ratio.max()   # and the history is not thrown away
