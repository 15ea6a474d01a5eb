"""The objects every layer passes on: measurements, detections, truth, tracks.

Where it sits: the front end yields :class:`MeasurementBatch` objects (one
instant's Dopplers) and returns :class:`DopplerMeasurements` tables, the back
end consumes either and returns a :class:`Track`, and the readers and writers
of :mod:`dtrack.io.tables` turn the same objects into the CSV files of the
contract (``shared/capture-format.md``).  This module imports nothing else of
dtrack, so every layer can import it.

- :class:`MeasurementBatch`: the Dopplers of all receivers stamped at one instant;
- :class:`DopplerMeasurements`: a table of Dopplers (``dopplers.csv``), built
  from batches by :meth:`DopplerMeasurements.from_batches` (the one converter)
  and split into batches by :func:`batches_from_measurements`;
- :class:`Detections`: every echo the front end saw, several per receiver and
  instant (``detections.csv``, contract 1.1);
- :class:`Truth`: the true trajectory (``truth.csv``);
- :class:`Track`: estimates with their position covariance (``track.csv``);
- :class:`Tracks`: one track per mover, by target id (``tracks.csv``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Iterator

import numpy as np

if TYPE_CHECKING:
    from scipy.interpolate import CubicSpline


@dataclass
class MeasurementBatch:
    """The Dopplers of one instant (possibly none).

    Attributes
    ----------
    t_s : float
        The instant (centre of the integration windows), s.
    receiver : sequence of str
        Receiver ids, one per Doppler.
    doppler_hz : ndarray, shape (m,)
    snr_db : ndarray, shape (m,), or None
    """

    t_s: float
    receiver: list
    doppler_hz: np.ndarray
    snr_db: np.ndarray | None = None

    def __len__(self):
        return len(self.doppler_hz)


@dataclass
class DopplerMeasurements:
    """Doppler measurements of several receivers, in time order.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Centre of each measurement's integration window, s.
    receiver : ndarray of str, shape (n,)
        Receiver id of each row.
    doppler_hz : ndarray, shape (n,)
    snr_db : ndarray, shape (n,), or None
    """

    t_s: np.ndarray
    receiver: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray | None = None

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.receiver = np.asarray(self.receiver, dtype=str)
        self.doppler_hz = np.asarray(self.doppler_hz, dtype=float)
        if self.snr_db is not None:
            self.snr_db = np.asarray(self.snr_db, dtype=float)
        order = np.lexsort((self.receiver, self.t_s))
        self.t_s, self.receiver, self.doppler_hz = self.t_s[order], self.receiver[order], self.doppler_hz[order]
        if self.snr_db is not None:
            self.snr_db = self.snr_db[order]

    def __len__(self):
        return len(self.t_s)

    @classmethod
    def from_batches(cls, batches: Iterable[MeasurementBatch]) -> "DopplerMeasurements":
        """The table of a sequence of batches (empty batches contribute nothing).

        ``snr_db`` is kept when every non-empty batch has it, else left out.
        """
        batches = [b for b in batches if len(b)]
        with_snr = all(b.snr_db is not None for b in batches)
        if not batches:
            return cls(np.zeros(0), np.zeros(0, dtype=str), np.zeros(0), np.zeros(0))
        return cls(np.concatenate([np.full(len(b), b.t_s) for b in batches]),
                   np.concatenate([np.asarray(b.receiver, dtype=str) for b in batches]),
                   np.concatenate([np.asarray(b.doppler_hz, dtype=float) for b in batches]),
                   np.concatenate([np.asarray(b.snr_db, dtype=float) for b in batches])
                   if with_snr else None)

    def select(self, keep) -> "DopplerMeasurements":
        """The rows where the boolean mask ``keep`` is true."""
        return DopplerMeasurements(self.t_s[keep], self.receiver[keep], self.doppler_hz[keep],
                                   None if self.snr_db is None else self.snr_db[keep])

    def receiver_indices(self, receiver_ids) -> np.ndarray:
        """Index of each row's receiver in ``receiver_ids`` (site order)."""
        lookup = {r: i for i, r in enumerate(receiver_ids)}
        return np.array([lookup[r] for r in self.receiver], dtype=int)

    def for_receiver(self, receiver_id: str):
        """``(t_s, doppler_hz)`` of one receiver."""
        mask = self.receiver == receiver_id
        return self.t_s[mask], self.doppler_hz[mask]


def batches_from_measurements(measurements: DopplerMeasurements) -> Iterator[MeasurementBatch]:
    """Group a measurement table into per-instant batches, in time order."""
    t = measurements.t_s
    if len(t) == 0:
        return
    # rows are sorted by time; split where the stamp changes
    edges = np.flatnonzero(np.diff(t) > 1e-9) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, len(t)]):
        yield MeasurementBatch(float(t[lo]), list(measurements.receiver[lo:hi]),
                               measurements.doppler_hz[lo:hi].copy(),
                               None if measurements.snr_db is None else measurements.snr_db[lo:hi].copy())


@dataclass
class Detections:
    """Every echo the front end detected: zero, one or several per receiver and instant.

    Unlike :class:`DopplerMeasurements` (one Doppler per receiver and instant,
    the drone's), several rows may share a receiver and an instant: which echo
    belongs to which mover is the tracker's job.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Centre of each detection's integration window, s; non-decreasing.
    receiver : ndarray of str, shape (n,)
    doppler_hz : ndarray, shape (n,)
    snr_db : ndarray, shape (n,)
        CAF power over the CFAR noise estimate at the detection, dB.
    """

    t_s: np.ndarray
    receiver: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.receiver = np.asarray(self.receiver, dtype=str)
        self.doppler_hz = np.asarray(self.doppler_hz, dtype=float)
        self.snr_db = np.asarray(self.snr_db, dtype=float)
        n = len(self.t_s)
        if not len(self.receiver) == len(self.doppler_hz) == len(self.snr_db) == n:
            raise ValueError("Detections: columns of different lengths")
        # time order, and within one instant the file's (or the producer's) order
        order = np.argsort(self.t_s, kind="stable")
        self.t_s, self.receiver = self.t_s[order], self.receiver[order]
        self.doppler_hz, self.snr_db = self.doppler_hz[order], self.snr_db[order]

    def __len__(self):
        return len(self.t_s)

    def for_receiver(self, receiver_id: str):
        """``(t_s, doppler_hz, snr_db)`` of one receiver."""
        mask = self.receiver == receiver_id
        return self.t_s[mask], self.doppler_hz[mask], self.snr_db[mask]


@dataclass
class Truth:
    """Ground-truth trajectory: ``t_s`` (n,) and ``position_m`` (n, 2 or 3)."""

    t_s: np.ndarray
    position_m: np.ndarray

    @property
    def dim(self) -> int:
        return self.position_m.shape[1]

    def spline(self) -> CubicSpline:
        """The true path between the rows: a cubic spline of ``position_m`` over ``t_s``.

        The one interpolation of the truth that the bound, the evaluation and
        the plots all use (velocity: its first derivative).
        """
        from scipy.interpolate import CubicSpline  # here: SciPy's interpolate costs 0.2-0.6 s to import
        return CubicSpline(self.t_s, self.position_m, axis=0)


@dataclass
class Track:
    """A tracker's output: estimates with position covariance.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
    position_m : ndarray, shape (n, d), d = 2 or 3
    velocity_mps : ndarray, shape (n, d)
    covariance_m2 : ndarray, shape (n, d, d)
        Position covariance.
    extra : dict of str to ndarray
        Further columns (``latency_ms`` of the online track, say), written after
        the contract's columns.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    covariance_m2: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return self.position_m.shape[1]


@dataclass
class Tracks:
    """Every mover a multi-target tracker followed (``tracks.csv``, contract 1.1).

    Attributes
    ----------
    tracks : dict of int to Track
        One track per target id (ids stable for as long as the mover is followed).
    primary : int or None
        The id of the track judged to be the drone (``track.csv``), or None.
    """

    tracks: dict
    primary: int | None = None

    def __len__(self):
        return len(self.tracks)

    @property
    def ids(self) -> list:
        return sorted(self.tracks)
