"""Front end: SigMF captures to bistatic Doppler measurements.

Pipeline per receiver (see ``docs/frontend.md``): ECA clutter cancellation
over the whole window (:mod:`.cancel`), zero-delay CAF over Doppler
(:mod:`.caf`), CA-CFAR with line rejection and sub-bin peaks (:mod:`.detect`),
gated Kalman tracking and RTS smoothing of the Doppler (:mod:`.kalman`), all
driven hop by hop with bounded memory by :mod:`.stream`.
"""

from dtrack.frontend.config import FrontendConfig
from dtrack.frontend.stream import (FrontendResult, Spectrogram, StreamRecord, process_capture,
                                    stream_capture)

__all__ = ["FrontendConfig", "FrontendResult", "Spectrogram", "StreamRecord", "process_capture",
           "stream_capture"]
