"""Analytic distances between the arm's points and the obstacle spheres.

For a sphere the distance from a point to its surface is exact: ``max(|p - centre| - radius, 0)``
(0 inside). The original code used mesh vertices and nearest-neighbour search; this is the exact value.
Works on numpy and jax arrays alike (``xp`` is the array module).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np


def centre_distance(points: Any, centre: Any, xp: Any = jnp) -> Any:
    """Euclidean distance of each point (..., 3) to the centre (3,): shape (...)."""
    return xp.linalg.norm(points - centre, axis=-1)


def surface_distance(points: Any, centre: Any, radius: float, xp: Any = jnp) -> Any:
    """Distance from each point to a sphere's surface, 0 for points inside it: shape (...)."""
    return xp.maximum(centre_distance(points, centre, xp) - radius, 0.0)


def inside(points: Any, centre: Any, radius: float, xp: Any = jnp) -> Any:
    """Whether each point lies strictly inside the sphere: bool, shape (...)."""
    return centre_distance(points, centre, xp) < radius


def any_inside(points: Any, centre: Any, radius: float, xp: Any = jnp) -> Any:
    """Whether any of the points (n, 3) lies inside the sphere: the indicator the cost is made of."""
    return xp.any(inside(points, centre, radius, xp), axis=-1)


def wrap_angle(angle: Any, xp: Any = jnp) -> Any:
    """Wrap angles to (-pi, pi], as the paper's controller does."""
    wrapped = np.pi - xp.mod(np.pi - angle, 2 * np.pi)
    # Just above pi (odd multiples), pi - angle is a tiny negative number whose mod rounds up to 2 pi,
    # giving exactly -pi: fold that onto pi to keep the interval half-open.
    return xp.where(wrapped <= -np.pi, wrapped + 2 * np.pi, wrapped)


def bounce(position: Any, velocity: Any, low: Any, high: Any, xp: Any = jnp) -> tuple[Any, Any]:
    """Move a point one step and reflect each velocity component whose coordinate passed its bound.

    The reflection looks at the direction of travel too, so a centre that is still beyond its bound after
    reversing (a fast obstacle) is not flipped back and forth.
    """
    position = position + velocity
    passed = ((position > high) & (velocity > 0)) | ((position < low) & (velocity < 0))
    return position, xp.where(passed, -velocity, velocity)


def random_bounce(
    position: Any, velocity: Any, low: Any, high: Any, direction: Any, speed: Any, xp: Any = jnp
) -> tuple[Any, Any]:
    """Like ``bounce``, but a step that passes a bound redraws the velocity as ``speed * direction`` (a unit
    vector) with every component that would carry the centre further out of the box turned to point in.

    "Out" is read from the position, not only from the components that just passed: a centre beyond a bound
    (a fast obstacle reversing) is never sent further out by a redraw triggered on another axis. Flipping
    the sign of components is a reflection, so a direction uniform on the sphere becomes uniform on the
    inward half (or quarter, at an edge) of it.

    Several points at once: ``position``, ``velocity``, ``direction`` (K, 3) and ``speed`` (K,); each redraws
    on its own wall hits only.
    """
    position = position + velocity
    passed = ((position > high) & (velocity > 0)) | ((position < low) & (velocity < 0))
    drawn = xp.asarray(speed)[..., None] * direction
    inward = xp.where(position > high, -xp.abs(drawn), xp.where(position < low, xp.abs(drawn), drawn))
    return position, xp.where(xp.any(passed, axis=-1, keepdims=True), inward, velocity)


def orbit(position: Any, centre: Any, angle: float, xp: Any = jnp) -> tuple[Any, Any]:
    """Rotate a point about the vertical axis through ``centre`` by ``angle`` (one step of a circle at
    constant speed); returns (position, the step's displacement as the velocity). The rotation is exact,
    so the radius does not drift over a long run."""
    c, s = np.cos(angle), np.sin(angle)
    offset = position - centre
    x = c * offset[..., 0] - s * offset[..., 1]
    y = s * offset[..., 0] + c * offset[..., 1]
    moved = centre + xp.stack([x, y, offset[..., 2]], axis=-1)
    return moved, moved - position


def figure_eight(position: Any, centre: Any, radius: float, angle: float, xp: Any = jnp) -> tuple[Any, Any]:
    """One step along a figure of eight in the horizontal plane through ``centre``: two circles of
    ``radius`` touching at ``centre``, their centres ``radius`` either side of it along x. East of the
    crossing the point turns anticlockwise about the east circle's centre, west of it clockwise about the
    west one's, so both pass the crossing heading -y; a step that passes the crossing (y falls through
    centre's y within ``radius`` of it in x) is mirrored in x = centre's x onto the other circle, which
    carries on at the same speed. Returns (position, the step's displacement as the velocity).

    Stateless, like ``orbit``: the circle is read from the side of the crossing the point is on, and the
    rotation and the mirror keep it on its circle, so the path does not drift over a long run."""
    offset = position - centre
    east = offset[..., 0] >= 0
    side = xp.where(east, 1.0, -1.0)
    pivot_x = side * radius  # the current circle's centre, relative to the crossing
    turn = side * angle  # anticlockwise east, clockwise west
    c, s = xp.cos(turn), xp.sin(turn)
    dx, dy = offset[..., 0] - pivot_x, offset[..., 1]
    x = pivot_x + c * dx - s * dy
    y = s * dx + c * dy
    crossed = (offset[..., 1] > 0) & (y <= 0) & (xp.abs(x) < radius)
    x = xp.where(crossed, -x, x)
    moved = centre + xp.stack([x, y, offset[..., 2]], axis=-1)
    return moved, moved - position
