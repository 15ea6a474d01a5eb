"""Echoes coloured by the mover they were assigned to (issue 10).

On a receiver's time-Doppler map (:mod:`dtrack.plots.spectrogram`) every
detection of ``detections.csv`` is drawn in the colour of the track
(``tracks.csv`` target id) the multi-target tracker assigned it to, the
colour that track has on the map (:mod:`dtrack.plots.trackmap`: the primary
target, the drone, first), and grey when no mover explains it (a false alarm).
"""

from __future__ import annotations

import numpy as np

#: Colour of the detections no mover explains.
UNASSIGNED_COLOUR = "0.6"


def track_colours(ids, primary=None) -> dict:
    """Colour of each target id as the track map draws it: the primary first, then the others in order.

    Parameters
    ----------
    ids : sequence of int
        The target ids of ``tracks.csv``.
    primary : int, optional
        The drone's id (drawn first on the map).

    Returns
    -------
    dict of int to str
        A matplotlib colour per id.
    """
    from dtrack.plots.trackmap import COLOURS

    ordered = ([primary] if primary in ids else []) + [k for k in ids if k != primary]
    return {int(k): COLOURS[i % len(COLOURS)] for i, k in enumerate(ordered)}


def draw_assigned_echoes(ax, t_s, doppler_hz, target, colours: dict, *, marker_size: float = 3.0,
                         primary=None, zorder: float = 3.0) -> None:
    """Draw detections coloured by the target each was assigned to, above the lines
    (matplotlib's default zorder is 2), so that no line hides which mover an echo went to.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    t_s, doppler_hz : ndarray, shape (n,)
        The detections (s, Hz).
    target : ndarray of int, shape (n,)
        Target id of each detection, -1 for one no mover explains.
    colours : dict of int to colour
        :func:`track_colours`; an id not in it is drawn unassigned.
    marker_size : float
        Dot size, points.
    primary : int, optional
        The drone's id, named so in the legend.
    zorder : float
        Drawing order of the dots.
    """
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(doppler_hz, dtype=float)
    target = np.asarray(target, dtype=int)
    known = np.isin(target, list(colours))
    if (~known).any():
        ax.plot(t[~known], f[~known], ".", color=UNASSIGNED_COLOUR, ms=marker_size, label="no mover",
                zorder=zorder)
    for k in colours:
        sel = target == k
        if sel.any():
            label = f"target {k}" + (" (drone)" if k == primary else "")
            ax.plot(t[sel], f[sel], ".", color=colours[k], ms=marker_size, label=label, zorder=zorder)
