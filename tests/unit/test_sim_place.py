"""``SimWorld.place_along_airway`` (the kinematic pose for pictures) against the slow
reference it replaced: the same chain within ``PLACE_TOLERANCE_M``-sized errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bris.services.sim.airway import load_spec
from bris.services.sim.world import PLACE_TOLERANCE_M, SimWorld, _ChainPath, _solve_chain_base

#: Nodes agree with the reference to this (m): the tip's arc is solved to PLACE_TOLERANCE_M.
NODE_TOLERANCE_M = 1e-8


def _reference_walk(
    path: np.ndarray, base_s: float, lengths: np.ndarray
) -> tuple[np.ndarray, float]:
    """The previous chain walk: each node by bisection on its path segment."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate(([0.0], np.cumsum(seg)))
    incisor = float(arc[int(np.argmin(np.linalg.norm(path, axis=1)))])
    s = base_s + incisor
    node = np.array([np.interp(s, arc, path[:, k]) for k in range(3)])
    nodes = [node]
    index = int(np.searchsorted(arc, s))
    for length in lengths:
        while index < len(path) - 1 and np.linalg.norm(path[index] - node) < length:
            index += 1
        a, b = path[max(index - 1, 0)], path[index]
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if np.linalg.norm(a + mid * (b - a) - node) < length:
                lo = mid
            else:
                hi = mid
        node = a + lo * (b - a)
        if np.linalg.norm(node - nodes[-1]) < 0.5 * length:
            direction = nodes[-1] - nodes[-2] if len(nodes) > 1 else np.array([-1.0, 0, 0])
            node = nodes[-1] + length * direction / np.linalg.norm(direction)
        nodes.append(node)
        s = float(arc[max(index - 1, 0)] + lo * seg[min(max(index - 1, 0), len(seg) - 1)])
    return np.array(nodes), s - incisor


def _reference_nodes(world: SimWorld, target_m: float, path: np.ndarray) -> np.ndarray:
    """The previous search: 60 bisections of the base's arc."""
    total = float(world.centreline_m()[1][-1])
    lengths = np.diff(world.centreline_m()[1])
    low, high = target_m - total - 0.05, target_m - 0.5 * total
    nodes = np.empty((0, 3))
    for _ in range(60):
        base = 0.5 * (low + high)
        nodes, reached = _reference_walk(path, base, lengths)
        if reached < target_m:
            low = base
        else:
            high = base
    return nodes


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(load_spec("standard"), seed=0)


@pytest.mark.parametrize("where", ["mid-trachea", "right-bronchus"])
def test_the_fast_pose_matches_the_reference(world: SimWorld, where: str) -> None:
    g = world.geometry
    branch = "main" if where == "mid-trachea" else "right_bronchus"
    chain = world._chain_path(branch)
    if branch == "main":
        tip_s, target = 0.5 * (g.trachea_start_s_m + g.carina_s_m), None
    else:
        tip_s = 0.02
        nearest = int(np.argmin(np.linalg.norm(chain.path - g.branch(branch).point(tip_s), axis=1)))
        target = float(chain.arc[nearest]) - chain.incisor
    goal = tip_s if target is None else target
    link_s = world.centreline_m()[1]
    fast = _solve_chain_base(chain, goal, np.diff(link_s), float(link_s[-1]))
    assert np.max(np.abs(fast - _reference_nodes(world, goal, chain.path))) < NODE_TOLERANCE_M
    # and the pose itself: the joints put the chain's nodes there (to their own fit)
    world.place_along_airway(tip_s, branch)  # type: ignore[arg-type]
    nodes, _ = world.centreline_m()
    assert np.max(np.linalg.norm(nodes - fast, axis=1)) < 1e-5
    if branch == "main":
        assert world.locate(nodes[-1]).s_m == pytest.approx(tip_s, abs=0.0011)  # 1 mm samples


def test_the_closed_form_walk_equals_the_bisection_walk(world: SimWorld) -> None:
    chain = world._chain_path("oesophagus")
    lengths = np.diff(world.centreline_m()[1])
    for base in (-0.2, -0.05, 0.0, 0.03):
        fast, fast_s = chain.walk(base, lengths)
        slow, slow_s = _reference_walk(chain.path, base, lengths)
        assert np.max(np.abs(fast - slow)) < 1e-9
        assert math.isclose(fast_s, slow_s, abs_tol=1e-9)


def test_a_pose_is_repeatable_and_independent_of_the_one_before(world: SimWorld) -> None:
    g = world.geometry
    world.place_along_airway(g.carina_s_m - 0.02)
    first = world.centreline_m()[0].copy()
    world.place_along_airway(g.glottis_s_m - 0.01)
    world.place_along_airway(g.carina_s_m - 0.02)
    assert np.array_equal(world.centreline_m()[0], first)
    assert PLACE_TOLERANCE_M <= 1e-9
    assert isinstance(world._chain_path("main"), _ChainPath)
