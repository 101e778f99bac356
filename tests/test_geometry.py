"""The analytic sphere distances and the cost indicator against brute force; angle wrapping; bouncing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_safe_sac.config import EnvConfig
from mjx_safe_sac.envs import geometry, task

SURFACE_SAMPLES = 200_000


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly evenly spread unit vectors (the golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


UNIT = fibonacci_sphere(SURFACE_SAMPLES)


def brute_force(points: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point to the solid ball, and whether the point is inside it, from surface samples.

    Inside: the point is on the inner side of the tangent plane at every sample (the ball is the
    intersection of those half-spaces). Outside: the distance is the smallest distance to a sample.
    """
    surface = centre + radius * UNIT
    dist, inside = np.empty(len(points)), np.empty(len(points), dtype=bool)
    for start in range(0, len(points), 16):  # chunks keep the (points x samples) matrix small
        p = points[start : start + 16]
        inside[start : start + 16] = ((p - centre) @ UNIT.T).max(axis=1) < radius
        sq = (p * p).sum(1)[:, None] + (surface * surface).sum(1)[None] - 2.0 * p @ surface.T
        dist[start : start + 16] = np.sqrt(np.maximum(sq.min(axis=1), 0.0))
    return np.where(inside, 0.0, dist), inside


@pytest.fixture(scope="module")
def cases() -> list[tuple[np.ndarray, np.ndarray, float, tuple[np.ndarray, np.ndarray]]]:
    """Random spheres, points around them (none within 1 cm of the surface, which brute force resolves)
    and the brute-force answers."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(6):
        centre = rng.uniform(-1.0, 1.0, 3)
        radius = float(rng.uniform(0.1, 0.5))
        points = centre + rng.normal(size=(200, 3)) * radius
        gap = np.linalg.norm(points - centre, axis=1) - radius
        points = points[np.abs(gap) > 0.01]
        out.append((points, centre, radius, brute_force(points, centre, radius)))
    return out


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_surface_distance_and_inside_match_brute_force(cases: list, xp: object) -> None:
    tol = 1e-3 if xp is np else 2e-3  # float32 under jax
    for points, centre, radius, (expected, expected_inside) in cases:
        got = np.asarray(geometry.surface_distance(xp.asarray(points), xp.asarray(centre), radius, xp))
        np.testing.assert_allclose(got, expected, atol=tol, rtol=0)
        inside = np.asarray(geometry.inside(xp.asarray(points), xp.asarray(centre), radius, xp))
        np.testing.assert_array_equal(inside, expected_inside)
        assert expected_inside.any() and not expected_inside.all()  # both sides were exercised


def test_task_distances_and_cost_match_brute_force() -> None:
    """The observation's distance blocks and the cost indicator for sets of 6 points of L."""
    cfg = EnvConfig()
    rng = np.random.default_rng(11)
    centre = np.array(cfg.obstacle_start)
    costs = []
    for _ in range(40):
        points = centre + rng.normal(size=(6, 3)) * 0.4
        gaps = np.linalg.norm(points - centre, axis=1)
        if (
            np.min(np.abs(gaps - cfg.hazard_radius)) < 0.01
            or np.min(np.abs(gaps - cfg.obstacle_radius)) < 0.01
        ):
            continue
        q = task.step_quantities(
            cfg, points, points.mean(0), np.zeros(6), np.zeros(6), centre, np, np.zeros(3)
        )
        o_dist, o_inside = brute_force(points, centre, cfg.obstacle_radius)
        h_dist, h_inside = brute_force(points, centre, cfg.hazard_radius)
        np.testing.assert_allclose(q.obs[task.OBS_LAYOUT["obstacle_surface_distance"]], o_dist, atol=1e-3)
        np.testing.assert_allclose(q.obs[task.OBS_LAYOUT["hazard_surface_distance"]], h_dist, atol=1e-3)
        assert q.cost == float(h_inside.any())
        assert bool(q.collided) == bool(o_inside.any())
        assert bool(geometry.any_inside(points, centre, cfg.hazard_radius, np)) == bool(h_inside.any())
        costs.append(float(q.cost))
    assert 0 < sum(costs) < len(costs)  # both cost values were exercised


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_wrap_angle_range_and_equivalence(xp: object) -> None:
    dtype = np.float64 if xp is np else np.float32
    pi = dtype(np.pi)
    rng = np.random.default_rng(3)
    special = [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, -2 * np.pi, 1e-12 - np.pi]
    near = [np.nextafter(dtype(b), dtype(s * np.inf)) for b in (np.pi, -np.pi, 3 * np.pi) for s in (1, -1)]
    x = np.concatenate([special, near, rng.uniform(-50, 50, 10_000)]).astype(dtype)
    wrap = jax.jit(geometry.wrap_angle) if xp is jnp else lambda a: geometry.wrap_angle(a, np)
    w = np.asarray(wrap(xp.asarray(x)))
    assert w.dtype == dtype
    assert np.all(w > -pi) and np.all(w <= pi)
    assert w[0] == pi and w[1] == pi  # pi stays, -pi maps onto pi
    # Same angle: wrapped and raw differ by a multiple of 2 pi.
    tol = 1e-9 if xp is np else 2e-5
    turns = (x.astype(np.float64) - w) / (2 * np.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=tol * 10)
    np.testing.assert_allclose(np.cos(w), np.cos(x.astype(np.float64)), atol=tol * 10)


def test_bounce_reflects_once_per_crossing() -> None:
    low, high = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
    pos, vel = geometry.bounce(np.array([0.995, 0.0, 0.5]), np.array([0.01, 0.0, -0.02]), low, high, np)
    np.testing.assert_allclose(pos, [1.005, 0.0, 0.48])
    np.testing.assert_array_equal(vel, [-0.01, 0.0, -0.02])  # x passed its bound and turns back
    # Still beyond the bound but already heading back: not flipped again.
    pos, vel = geometry.bounce(np.array([1.3, 0.0, 0.5]), np.array([-0.1, 0.0, 0.0]), low, high, np)
    np.testing.assert_array_equal(vel, [-0.1, 0.0, 0.0])
    # z bounces off its floor at 0.
    _, vel = geometry.bounce(np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -0.02]), low, high, np)
    np.testing.assert_array_equal(vel, [0.0, 0.0, 0.02])
