"""Time-to-collision between the ego and other road users, at constant velocities."""

from __future__ import annotations

import numpy as np

NO_CONFLICT_TTC = 10.0
"""TTC reported when no road user is on a collision course within the horizon [s]."""


def time_to_collision(
    ego_position: np.ndarray,
    ego_velocity: np.ndarray,
    ego_heading: float,
    ego_half_extent: tuple[float, float],
    positions: np.ndarray,
    velocities: np.ndarray,
    headings: np.ndarray,
    half_extents: np.ndarray,
    horizon: float = NO_CONFLICT_TTC,
) -> tuple[float, int]:
    """Earliest time at which a road user's footprint meets the ego's, both at constant velocity.

    Footprints are approximated in the ego frame by an ellipse whose semi-axes are the summed
    half-lengths and half-widths (the other's projected onto the ego axes), so a car beside the
    ego in the next lane is not a conflict while a car ahead in the same lane is.

    Returns ``(ttc, index)``: ``ttc`` in seconds (``horizon`` if none), ``index`` of the most
    critical road user (-1 if none). ``half_extents`` is ``(N, 2)``: half length, half width.
    """
    if len(positions) == 0:
        return horizon, -1
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    to_ego = np.array([[c, s], [-s, c]])
    rel_p = (positions - ego_position) @ to_ego.T
    rel_v = (velocities - ego_velocity) @ to_ego.T
    phi = headings - ego_heading
    cos_p, sin_p = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    hx = ego_half_extent[0] + half_extents[:, 0] * cos_p + half_extents[:, 1] * sin_p
    hy = ego_half_extent[1] + half_extents[:, 0] * sin_p + half_extents[:, 1] * cos_p
    p = rel_p / np.stack([hx, hy], axis=1)
    v = rel_v / np.stack([hx, hy], axis=1)
    a = np.einsum("ij,ij->i", v, v)
    b = 2.0 * np.einsum("ij,ij->i", p, v)
    cc = np.einsum("ij,ij->i", p, p) - 1.0
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    ttc = np.where((disc >= 0) & (a > 1e-9) & (t >= 0), t, np.inf)
    ttc = np.where(cc <= 0, 0.0, ttc)
    index = int(np.argmin(ttc))
    best = float(ttc[index])
    if best >= horizon:
        return horizon, -1
    return best, index
