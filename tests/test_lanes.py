"""Lane nodes against hand-computed positions on the default divided highway.

Default geometry: lanes 4 m wide, a 2 m divider on y = 0, so lane centres are at
y = 3 (eastbound lane 0), 7 (eastbound lane 1), -3 and -7 (westbound), road 1000 m long.
"""
from __future__ import annotations

import numpy as np
import pytest

from envs.road import RoadGeometry, build_network
from saber_sim.lanes import LaneGraph


@pytest.fixture(scope="module")
def graph() -> LaneGraph:
    return LaneGraph(build_network(RoadGeometry()), block=5.0)


def test_eastbound_fast_lane_has_right_node_only(graph):
    n = graph.nodes(np.array([[12.3, 3.4]]))
    assert n.lane_index[0] == ("e0", "e1", 0)
    np.testing.assert_allclose(n.front[0], [15.0, 3.0])
    assert n.front_ok[0] and not n.left_ok[0] and n.right_ok[0]
    np.testing.assert_allclose(n.left[0], [0.0, 0.0])
    np.testing.assert_allclose(n.right[0], [15.0, 7.0])


def test_eastbound_slow_lane_has_left_node_only(graph):
    n = graph.nodes(np.array([[12.3, 6.0]]))
    assert n.lane_index[0] == ("e0", "e1", 1)
    np.testing.assert_allclose(n.front[0], [15.0, 7.0])
    np.testing.assert_allclose(n.left[0], [15.0, 3.0])
    assert n.left_ok[0] and not n.right_ok[0]


def test_westbound_nodes_point_west_and_never_cross_the_divider(graph):
    n = graph.nodes(np.array([[987.7, -3.2], [987.7, -6.5]]))
    assert n.lane_index == [("w0", "w1", 0), ("w0", "w1", 1)]
    # s = 1000 - 987.7 = 12.3 on the westbound lanes -> next block at s = 15, x = 985
    np.testing.assert_allclose(n.front, [[985.0, -3.0], [985.0, -7.0]])
    np.testing.assert_allclose(n.right[0], [985.0, -7.0])
    np.testing.assert_allclose(n.left[1], [985.0, -3.0])
    assert list(n.left_ok) == [False, True] and list(n.right_ok) == [True, False]


def test_block_boundary_goes_to_the_next_block(graph):
    n = graph.nodes(np.array([[15.0, 3.0]]))
    np.testing.assert_allclose(n.front[0], [20.0, 3.0])


def test_wrong_way_car_near_divider_keeps_the_lane_it_occupies(graph):
    """highway-env's heading-weighted lookup puts an eastbound-heading car at y = -1.4 on the
    eastbound carriageway; by position it is in westbound lane 0."""
    pos = np.array([500.0, -1.4])
    assert graph.network.get_closest_lane_index(pos, heading=0.0)[:2] == ("e0", "e1")
    n = graph.nodes(pos[None])
    assert n.lane_index[0] == ("w0", "w1", 0)
    # westbound s = 500 -> next block s = 505 -> x = 495
    np.testing.assert_allclose(n.front[0], [495.0, -3.0])


def test_off_road_vehicle_gets_the_nearest_lane(graph):
    n = graph.nodes(np.array([[300.0, 14.0], [300.0, -20.0]]))
    assert n.lane_index == [("e0", "e1", 1), ("w0", "w1", 1)]
    # westbound s = 1000 - 300 = 700 -> next block s = 705 -> x = 295
    np.testing.assert_allclose(n.front, [[305.0, 7.0], [295.0, -7.0]])


def test_vectorised_nodes_equal_one_by_one(graph):
    rng = np.random.default_rng(0)
    pos = np.column_stack([rng.uniform(0, 1000, 50), rng.uniform(-12, 12, 50)])
    together = graph.nodes(pos)
    for k, p in enumerate(pos):
        alone = graph.nodes(p[None])
        assert alone.lane_index[0] == together.lane_index[k]
        np.testing.assert_allclose(alone.front[0], together.front[k])
        np.testing.assert_allclose(alone.right[0], together.right[k])


def test_invalid_block_is_rejected():
    with pytest.raises(ValueError, match="block"):
        LaneGraph(build_network(RoadGeometry()), block=0.0)


def test_vectorised_lookup_agrees_with_the_scalar_one_behaviours_use(graph):
    from policies.control import lane_by_position

    rng = np.random.default_rng(1)
    pos = np.column_stack([rng.uniform(-20, 1020, 200), rng.uniform(-15, 15, 200)])
    rows = graph.occupied(pos)
    assert [graph.indexes[r] for r in rows] == [lane_by_position(graph.network, p) for p in pos]
