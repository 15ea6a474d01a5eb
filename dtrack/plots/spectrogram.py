"""Time-Doppler maps of the front end (the seed's Figs. 5 and 6)."""

from __future__ import annotations

import numpy as np

from dtrack.io.atomic import save_figure


def plot_spectrogram(path_png, spectrogram, detections, smoothed, receiver_id, truth_doppler=None,
                     assigned=None):
    """Draw one receiver's time-Doppler map with its Dopplers on top.

    Parameters
    ----------
    path_png : path-like
        Output PNG.
    spectrogram : dtrack.frontend.Spectrogram
        ``t_s`` (n,), ``doppler_hz`` (m,), ``power_db`` (n, m) over the noise floor.
    detections : (t_s, doppler_hz) arrays
        Detected Dopplers (before smoothing), drawn as dots.
    smoothed : (t_s, doppler_hz) arrays
        The front end's output, drawn as a line.
    receiver_id : str
    truth_doppler : (t_s, doppler_hz) arrays, optional
        True window-mean Doppler, drawn dashed.
    assigned : (t_s, doppler_hz, target, colours, primary), optional
        Every echo with the target it was assigned to: drawn instead of
        ``detections``, coloured by mover (:func:`dtrack.plots.echoes.draw_assigned_echoes`).
    """
    # A bare Figure on the Agg canvas: no pyplot (its import and figure
    # manager cost about as much as drawing the figure).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = spectrogram
    # Fixed margins instead of tight_layout (which draws the whole figure once
    # more to measure it), fast PNG compression: the three figures of a
    # capture cost less than its processing (issue 14).
    fig = Figure(figsize=(9, 5), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    fig.subplots_adjust(left=0.08, right=0.95, bottom=0.1, top=0.93)
    if len(s.t_s):
        dt = s.t_s[1] - s.t_s[0] if len(s.t_s) > 1 else 0.05
        df = s.doppler_hz[1] - s.doppler_hz[0]
        extent = (s.t_s[0] - dt / 2, s.t_s[-1] + dt / 2, s.doppler_hz[0] - df / 2, s.doppler_hz[-1] + df / 2)
        vmax = float(np.nanpercentile(s.power_db, 99.9))
        im = ax.imshow(s.power_db.T, origin="lower", aspect="auto", extent=extent, cmap="viridis",
                       vmin=0.0, vmax=max(vmax, 10.0), interpolation="nearest")
        fig.colorbar(im, ax=ax, label="CAF power over noise floor (dB)", fraction=0.05, pad=0.01)
    if truth_doppler is not None:
        ax.plot(truth_doppler[0], truth_doppler[1], "--", color="white", lw=1.0, label="truth (window mean)")
    if assigned is not None:
        from dtrack.plots.echoes import draw_assigned_echoes
        draw_assigned_echoes(ax, *assigned[:4], primary=assigned[4])
    elif detections is not None and len(detections[0]):
        ax.plot(detections[0], detections[1], ".", color="red", ms=2.5, label="detections")
    if smoothed is not None and len(smoothed[0]):
        ax.plot(smoothed[0], smoothed[1], ".", color="orange", ms=1.5, label="smoothed track")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("bistatic Doppler (Hz)")
    ax.set_title(f"receiver {receiver_id}: time-Doppler map")
    if len(s.doppler_hz):
        ax.set_ylim(s.doppler_hz[0], s.doppler_hz[-1])
    ax.legend(loc="upper right", fontsize=8, framealpha=0.6)
    save_figure(fig, path_png, pil_kwargs={"compress_level": 1})


def write_spectrograms(out_dir, capture_dir, result, window_s, protected=(), assignment=None):
    """One ``spectrogram_<receiver>.png`` per receiver of a front-end result.

    Draws the detections the tracker associated (``result.raw``), the smoothed
    output (``result.measurements``) and, when the capture has a truth.csv,
    the true window-mean Doppler.  ``out_dir`` is a folder or a run's
    :class:`~dtrack.io.outputs.OutputSet`; the receiver id enters the file
    name through :func:`dtrack.io.strict.safe_name` (``rx/1`` ->
    ``spectrogram_rx_1-<hash>.png``), so no id can name a path outside it.
    With ``assignment``, ``(detections, target, tracks)``: every echo
    (``detections.csv``), the target id the multi-target tracker gave each
    (-1: none) and its :class:`~dtrack.types.Tracks`, the echoes are drawn
    coloured by mover instead.

    Returns
    -------
    list of str
        The files written (where they are once the set is committed).
    """
    from pathlib import Path

    from dtrack.evaluate.scoring import true_window_mean_doppler_hz, truth_covers_windows
    from dtrack.io.atomic import check_not_input
    from dtrack.io.outputs import OutputSet
    from dtrack.io.site import read_site
    from dtrack.io.strict import safe_name
    from dtrack.io.tables import read_truth

    capture_dir = Path(capture_dir)
    site = read_site(capture_dir / "site.json")
    truth = read_truth(capture_dir / "truth.csv") if (capture_dir / "truth.csv").exists() else None
    written = []
    taken = set()
    if not isinstance(out_dir, OutputSet):
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    for i, rid in enumerate(site.receiver_ids):
        spec = result.spectrogram[rid]
        td = None
        if truth is not None and len(spec.t_s):
            t = spec.t_s[truth_covers_windows(truth, spec.t_s, window_s, tol_s=0.0)]
            td = (t, true_window_mean_doppler_hz(site, truth, t, np.full(len(t), i), window_s))
        name = f"spectrogram_{safe_name(rid, taken)}.png"
        if isinstance(out_dir, OutputSet):
            path, final = out_dir.path(name), out_dir.final(name)
        else:
            path = final = Path(out_dir) / name
            check_not_input(path, protected)
        assigned = None
        if assignment is not None:
            from dtrack.plots.echoes import track_colours
            det, target, tracks = assignment
            mine = det.receiver == rid
            assigned = (det.t_s[mine], det.doppler_hz[mine], np.asarray(target)[mine],
                        track_colours(tracks.ids, tracks.primary), tracks.primary)
        plot_spectrogram(path, spec, result.raw.for_receiver(rid), result.measurements.for_receiver(rid), rid, td,
                         assigned)
        written.append(str(final))
    return written
