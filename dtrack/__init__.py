"""dtrack: passive drone tracking from the bistatic Doppler of LTE downlinks.

Pipeline: ``io`` (site.json, SigMF captures, CSV contracts) -> ``frontend``
(cancellation, CAF, CFAR, Doppler track) -> ``backend`` (GTSAM factor graph,
initialiser, bound) -> ``evaluate`` / ``plots``.  ``geometry`` is the one
source of the bistatic geometry; ``sim`` makes test cases.
"""

__version__ = "0.1.0"
