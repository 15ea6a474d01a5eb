r"""The one bistatic geometry of dtrack.

Every part of dtrack that needs a path length, a Doppler or their derivatives
(the simulators, the GTSAM factors, the initialiser, the bound, the tests)
calls this module, so the sign convention lives in one place.

Conventions
-----------
Positions are 3-D ENU metres, arrays of shape ``(..., 3)``; all functions
broadcast over the leading axes (instants, receivers).  For 2-D tracking at a
known altitude the caller keeps z fixed and uses the x, y columns of the
Jacobians (:func:`planar`).

With target ``p``, velocity ``v``, illuminator ``t``, receiver ``r`` and
wavelength ``lam = c / carrier_hz``:

.. math::

    R(p) = \rho(p - t) + \rho(p - r), \qquad
    f = -\frac{1}{\lambda} (u_{tx} + u_{rx}) \cdot v

where ``u_tx = (p - t) / rho(p - t)`` and ``u_rx = (p - r) / rho(p - r)``.
A target that shortens the bistatic path has a positive Doppler (the format
doc's convention).

Behaviour next to a node
------------------------
``rho(d) = sqrt(|d|^2 + eps^2)`` with ``eps = NODE_SMOOTHING_M`` (1 mm) instead
of ``|d|``.  Beyond a few centimetres this differs from the Euclidean norm by
less than ``eps^2 / (2 |d|)`` (25 nm at 20 m); at a receiver or illuminator it
is smooth, ``u`` shrinks to zero and every value and Jacobian stays finite.
The Jacobians given here are the exact derivatives of this definition, so they
agree with numerical derivatives everywhere, on a node included.

The CAF of a window of length ``T`` measures the mean Doppler over the window,
the chord of the path length (:func:`window_mean_doppler_hz`):

.. math::

    \bar f = -\frac{R(p(t + T/2)) - R(p(t - T/2))}{\lambda T}
"""

from __future__ import annotations

import numpy as np

#: Speed of light in vacuum, m/s.
C_MPS = 299_792_458.0

#: Length below which the distance to a node is smoothed, m (see module doc).
NODE_SMOOTHING_M = 1e-3


def wavelength_m(carrier_hz):
    """Wavelength ``c / carrier_hz`` in metres."""
    return C_MPS / np.asarray(carrier_hz, dtype=float)


def _smoothed_offset(position_m, node_m):
    """Offset ``d = p - node``, smoothed norm ``rho`` and ``u = d / rho``."""
    d = np.asarray(position_m, dtype=float) - np.asarray(node_m, dtype=float)
    rho = np.sqrt(np.einsum("...i,...i->...", d, d) + NODE_SMOOTHING_M**2)
    return d, rho, d / rho[..., None]


def bistatic_range_m(position_m, illuminator_m, receiver_m):
    """Bistatic path length ``R = rho(p - t) + rho(p - r)``.

    Parameters
    ----------
    position_m, illuminator_m, receiver_m : array_like, shape (..., 3)
        Target, illuminator and receiver positions (ENU, m); broadcast.

    Returns
    -------
    ndarray, shape (...)
        Path length illuminator -> target -> receiver, m.
    """
    _, rho_tx, _ = _smoothed_offset(position_m, illuminator_m)
    _, rho_rx, _ = _smoothed_offset(position_m, receiver_m)
    return rho_tx + rho_rx


def bistatic_range_gradient(position_m, illuminator_m, receiver_m):
    """Path length and its gradient ``dR/dp = u_tx + u_rx``.

    Returns
    -------
    range_m : ndarray, shape (...)
    gradient : ndarray, shape (..., 3)
        Dimensionless (m per m).
    """
    _, rho_tx, u_tx = _smoothed_offset(position_m, illuminator_m)
    _, rho_rx, u_rx = _smoothed_offset(position_m, receiver_m)
    return rho_tx + rho_rx, u_tx + u_rx


def bistatic_doppler_hz(position_m, velocity_mps, illuminator_m, receiver_m, wavelength_m):
    """Instantaneous bistatic Doppler ``f = -(u_tx + u_rx) . v / lam``.

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        Target position, m.
    velocity_mps : array_like, shape (..., 3)
        Target velocity, m/s.
    illuminator_m, receiver_m : array_like, shape (..., 3)
        Node positions, m.
    wavelength_m : array_like, shape (...)
        Carrier wavelength, m.

    Returns
    -------
    ndarray, shape (...)
        Doppler, Hz (positive when the bistatic path shortens).
    """
    _, grad = bistatic_range_gradient(position_m, illuminator_m, receiver_m)
    v = np.asarray(velocity_mps, dtype=float)
    return -np.einsum("...i,...i->...", grad, v) / np.asarray(wavelength_m, dtype=float)


def bistatic_doppler_jacobians(position_m, velocity_mps, illuminator_m, receiver_m, wavelength_m):
    """Doppler and its Jacobians with respect to position and velocity.

    .. math::

        \\frac{\\partial f}{\\partial p} = -\\frac{1}{\\lambda}
            \\left[\\frac{I - u_{tx} u_{tx}^T}{\\rho_{tx}}
                 + \\frac{I - u_{rx} u_{rx}^T}{\\rho_{rx}}\\right] v,
        \\qquad
        \\frac{\\partial f}{\\partial v} = -\\frac{1}{\\lambda}(u_{tx} + u_{rx})

    (``d u / d p = (I - u u^T) / rho`` holds exactly for the smoothed norm.)

    Returns
    -------
    doppler_hz : ndarray, shape (...)
    d_position : ndarray, shape (..., 3)
        Hz per m.
    d_velocity : ndarray, shape (..., 3)
        Hz per (m/s).
    """
    v = np.asarray(velocity_mps, dtype=float)
    lam = np.asarray(wavelength_m, dtype=float)[..., None]
    _, rho_tx, u_tx = _smoothed_offset(position_m, illuminator_m)
    _, rho_rx, u_rx = _smoothed_offset(position_m, receiver_m)
    d_velocity = -(u_tx + u_rx) / lam
    doppler = np.einsum("...i,...i->...", d_velocity, v)

    def projected(u, rho):
        # (I - u u^T) v / rho without forming the 3x3 matrix
        return (v - u * np.einsum("...i,...i->...", u, v)[..., None]) / rho[..., None]

    d_position = -(projected(u_tx, rho_tx) + projected(u_rx, rho_rx)) / lam
    return doppler, d_position, d_velocity


def window_mean_doppler_hz(start_position_m, end_position_m, illuminator_m, receiver_m,
                           wavelength_m, window_s):
    """Mean Doppler over an integration window: the chord of the path length.

    ``f_mean = -(R(p_end) - R(p_start)) / (lam T)``, what a CAF window of
    length ``T`` measures; it differs from the instantaneous Doppler at the
    window's centre wherever the velocity or the geometry changes inside it.

    Parameters
    ----------
    start_position_m, end_position_m : array_like, shape (..., 3)
        Target at the window's start and end, m.
    illuminator_m, receiver_m : array_like, shape (..., 3)
    wavelength_m : array_like, shape (...)
    window_s : float or array_like
        Window length ``T``, s (> 0).

    Returns
    -------
    ndarray, shape (...)
        Mean Doppler, Hz.
    """
    r_start = bistatic_range_m(start_position_m, illuminator_m, receiver_m)
    r_end = bistatic_range_m(end_position_m, illuminator_m, receiver_m)
    scale = np.asarray(wavelength_m, dtype=float) * np.asarray(window_s, dtype=float)
    return -(r_end - r_start) / scale


def window_mean_doppler_jacobians(start_position_m, end_position_m, illuminator_m, receiver_m,
                                  wavelength_m, window_s):
    """Mean Doppler and its Jacobians with respect to both window ends.

    .. math::

        \\frac{\\partial \\bar f}{\\partial p_{end}} = -\\frac{u_{tx}(p_{end}) + u_{rx}(p_{end})}{\\lambda T},
        \\qquad
        \\frac{\\partial \\bar f}{\\partial p_{start}} = +\\frac{u_{tx}(p_{start}) + u_{rx}(p_{start})}{\\lambda T}

    Returns
    -------
    doppler_hz : ndarray, shape (...)
    d_start : ndarray, shape (..., 3)
        Hz per m.
    d_end : ndarray, shape (..., 3)
        Hz per m.
    """
    r_start, g_start = bistatic_range_gradient(start_position_m, illuminator_m, receiver_m)
    r_end, g_end = bistatic_range_gradient(end_position_m, illuminator_m, receiver_m)
    scale = (np.asarray(wavelength_m, dtype=float) * np.asarray(window_s, dtype=float))
    doppler = -(r_end - r_start) / scale
    return doppler, g_start / scale[..., None], -g_end / scale[..., None]


def planar(jacobian):
    """The x, y columns of a Jacobian over 3-D position or velocity.

    For tracking at a known altitude z is a constant, so its column drops out.
    """
    return np.asarray(jacobian)[..., :2]


def lift_planar(xy_m, altitude_m):
    """Append a fixed altitude to 2-D positions: ``(..., 2) -> (..., 3)``."""
    xy = np.asarray(xy_m, dtype=float)
    z = np.broadcast_to(np.asarray(altitude_m, dtype=float), xy.shape[:-1])
    return np.concatenate([xy, z[..., None]], axis=-1)


def lift_planar_velocity(vxy_mps):
    """Append a zero vertical speed to 2-D velocities: ``(..., 2) -> (..., 3)``."""
    v = np.asarray(vxy_mps, dtype=float)
    return np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
