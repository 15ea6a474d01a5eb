"""Variable keys of the dtrack factor graph, built in one place.

State ``k`` of the grid has a position ``P(k)`` and a velocity ``V(k)``
(GTSAM's ``symbol_shorthand``); nothing else in dtrack builds keys.
"""

from __future__ import annotations

from gtsam.symbol_shorthand import P as _P
from gtsam.symbol_shorthand import V as _V


def P(k: int) -> int:
    """Key of the position of state ``k``."""
    return _P(int(k))


def V(k: int) -> int:
    """Key of the velocity of state ``k``."""
    return _V(int(k))
