"""PNG files from a drawn figure's pixels, written directly (zlib, no filter).

matplotlib's ``savefig`` hands the pixels to Pillow, whose encoder chooses a
filter per row (five trial filters) before compressing: for a 990 x 550
spectrogram about 28 ms of a figure's 115, against 9 ms here for the same
pixels (and a smaller file: the time-Doppler map is made of runs of equal
pixels, which zlib finds without a filter).  The file is a plain RGBA PNG
(colour type 6, 8 bits) with the figure's resolution (``pHYs``); any PNG
reader gives back exactly the canvas's pixels (tested).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from dtrack.io.atomic import open_atomic

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def png_bytes(rgba, dpi: float | None = None, level: int = 1) -> bytes:
    """An RGBA image as the bytes of a PNG file.

    Parameters
    ----------
    rgba : ndarray of uint8, shape (height, width, 4)
        Rows top to bottom (a canvas's ``buffer_rgba()``).
    dpi : float, optional
        Resolution to record (``pHYs``, pixels per metre), dots per inch.
    level : int
        zlib level (1: fast; the files are small anyway).

    Returns
    -------
    bytes
    """
    a = np.asarray(rgba)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 4:
        raise ValueError(f"expected an (h, w, 4) uint8 image, got {a.dtype} {a.shape}")
    h, w, _ = a.shape
    rows = np.empty((h, 1 + 4 * w), np.uint8)
    rows[:, 0] = 0                                    # filter type 0 (none) on every row
    rows[:, 1:] = a.reshape(h, 4 * w)
    out = [_SIGNATURE, _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))]
    if dpi:
        ppm = int(round(dpi / 0.0254))
        out.append(_chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)))
    out += [_chunk(b"IDAT", zlib.compress(rows.tobytes(), level)), _chunk(b"IEND", b"")]
    return b"".join(out)


def save_canvas_png(fig, path, protected=()):
    """Draw ``fig`` on its Agg canvas and write its pixels to ``path`` as PNG, atomically.

    The same pixels as matplotlib's own PNG output (``savefig``) for a figure
    without transparency (tested for the spectrograms); returns ``path``.
    """
    canvas = fig.canvas
    canvas.draw()
    data = png_bytes(np.asarray(canvas.buffer_rgba()), dpi=fig.dpi)
    with open_atomic(path, "wb", protected) as fh:
        fh.write(data)
    return path
