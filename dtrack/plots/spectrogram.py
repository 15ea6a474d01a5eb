"""Time-Doppler maps of the front end (the seed's Figs. 5 and 6)."""

from __future__ import annotations

import numpy as np

from dtrack.plots.png import save_canvas_png


class SpectrogramFigure:
    """One figure that draws every receiver's time-Doppler map in turn.

    Building a matplotlib figure (axes, colour bar, tick objects, text
    layouts) costs about as much as drawing it; the receivers of a capture
    share their axes' extents, so one figure is built and only its image,
    lines, limits and title change from one receiver to the next (issue 14:
    the figures cost less than the processing).  A bare ``Figure`` on the
    Agg canvas: no pyplot (its import and figure manager cost as much
    again); fixed margins instead of ``tight_layout`` (which draws the whole
    figure once more to measure it); the canvas's pixels written as PNG
    directly (:mod:`dtrack.plots.png`: no per-row filter search).
    """

    def __init__(self, one_off: bool = False):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=(9, 5), dpi=110)
        FigureCanvasAgg(self.fig)
        self.ax = ax = self.fig.add_subplot()
        self.fig.subplots_adjust(left=0.08, right=0.95, bottom=0.1, top=0.93)
        self.image = None
        self.one_off = one_off   # drawn once: artists of its own may be added
        self.truth, = ax.plot([], [], "--", color="white", lw=1.0, label="truth (window mean)")
        self.detections, = ax.plot([], [], ".", color="red", ms=2.5, label="detections")
        self.smoothed, = ax.plot([], [], ".", color="orange", ms=1.5, label="smoothed track")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("bistatic Doppler (Hz)")

    def draw(self, path_png, spectrogram, detections, smoothed, receiver_id, truth_doppler=None,
             assigned=None):
        """Draw one receiver's map with its Dopplers on top into ``path_png``
        (the parameters of :func:`plot_spectrogram`)."""
        s, ax = spectrogram, self.ax
        if (assigned is not None and not self.one_off) or (not len(s.t_s) and self.image is not None):
            # Artists of their own (echoes by mover), or no map and so no
            # colour bar: a figure of its own.
            SpectrogramFigure(one_off=True).draw(path_png, spectrogram, detections, smoothed, receiver_id,
                                                 truth_doppler, assigned)
            return
        if assigned is not None:
            from dtrack.plots.echoes import draw_assigned_echoes
            draw_assigned_echoes(ax, *assigned[:4], primary=assigned[4])
            detections = None
        if len(s.t_s):
            dt = s.t_s[1] - s.t_s[0] if len(s.t_s) > 1 else 0.05
            df = s.doppler_hz[1] - s.doppler_hz[0]
            extent = (s.t_s[0] - dt / 2, s.t_s[-1] + dt / 2, s.doppler_hz[0] - df / 2, s.doppler_hz[-1] + df / 2)
            vmax = max(float(np.nanpercentile(s.power_db, 99.9)), 10.0)
            if self.image is None:
                self.image = ax.imshow(s.power_db.T, origin="lower", aspect="auto", extent=extent,
                                       cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
                self.fig.colorbar(self.image, ax=ax, label="CAF power over noise floor (dB)", fraction=0.05,
                                  pad=0.01)
            else:
                self.image.set_data(s.power_db.T)
                self.image.set_extent(extent)
                self.image.set_clim(0.0, vmax)
        shown = []
        for line, data in ((self.truth, truth_doppler), (self.detections, detections), (self.smoothed, smoothed)):
            have = data is not None and len(data[0]) > 0 and (line is not self.truth or truth_doppler is not None)
            line.set_data(data[0] if have else [], data[1] if have else [])
            line.set_visible(have)
            if have:
                shown.append(line)
        ax.relim(visible_only=True)
        ax.autoscale_view()
        ax.set_title(f"receiver {receiver_id}: time-Doppler map")
        if len(s.doppler_hz):
            ax.set_ylim(s.doppler_hz[0], s.doppler_hz[-1])
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        if assigned is not None:
            shown = shown[:1] + [line for line in ax.lines if line.get_label().startswith(("target", "no mover"))] \
                + shown[1:]
        ax.legend(handles=shown, loc="upper right", fontsize=8, framealpha=0.6)
        save_canvas_png(self.fig, path_png)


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
    SpectrogramFigure(one_off=True).draw(path_png, spectrogram, detections, smoothed, receiver_id, truth_doppler,
                                         assigned)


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
    figure = SpectrogramFigure()
    for i, rid in enumerate(site.receiver_ids):
        spec = result.spectrogram[rid]
        td = None
        if truth is not None and len(spec.t_s):
            from dtrack.evaluate.truth_doppler import true_window_mean_doppler_hz, truth_covers_windows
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
        figure.draw(path, spec, result.raw.for_receiver(rid), result.measurements.for_receiver(rid), rid, td,
                    assigned)
        written.append(str(final))
    return written
