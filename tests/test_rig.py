"""Central camera choice and camera tree, on distance matrices and on images."""

import numpy as np
import pytest
import skimage.data

from jaxrig import features as ft
from jaxrig import rig

INF = np.inf


def test_central_is_the_middle_of_a_three_camera_row():
    # left - middle - right: the outer pair does not overlap.
    d = np.array([[0, 0.8, INF], [0.8, 0, 0.9], [INF, 0.9, 0]])
    assert rig.central_camera(d) == 1
    tree = rig.build_tree(d)
    assert tree.central == 1 and tree.parent == (1, -1, 1) and tree.layer == (1, 0, 1)
    assert tree.order[0] == 1


def test_central_on_images_with_known_middle_camera():
    img = skimage.data.astronaut()
    # Three side-by-side crops; the middle one overlaps both outer ones, which share nothing.
    views = [img[100:340, 0:220], img[100:340, 146:366], img[100:340, 292:512]]
    feats = [ft.extract(v) for v in views]
    dist, _ = ft.match_distance_matrix(feats)
    assert np.isfinite(dist[0, 1]) and np.isfinite(dist[1, 2]) and dist[0, 2] == INF
    assert rig.central_camera(dist) == 1
    assert rig.build_tree(dist).parent == (1, -1, 1)


def test_tree_with_non_overlapping_pairs_has_two_layers():
    # Chain 0 - 1 - 2 - 3 - 4 (only neighbours overlap): central 2, then 1 and 3, then 0 and 4.
    k = 5
    d = np.full((k, k), INF)
    np.fill_diagonal(d, 0)
    for i in range(k - 1):
        d[i, i + 1] = d[i + 1, i] = 0.5 + 0.01 * i
    tree = rig.build_tree(d)
    assert tree.central == 2
    assert tree.parent == (1, 2, -1, 2, 3)
    assert tree.layer == (2, 1, 0, 1, 2)
    assert tree.order[:1] == (2,) and set(tree.order[1:3]) == {1, 3}
    assert len(tree.layer_roots) == 3 and tree.layer_roots[0] == 2


def test_parent_is_the_closest_camera_of_the_previous_layer():
    d = np.array([
        [0, 0.5, 0.6, INF],
        [0.5, 0, INF, 0.9],
        [0.6, INF, 0, 0.7],
        [INF, 0.9, 0.7, 0],
    ])
    tree = rig.build_tree(d)
    assert tree.central == 0
    assert tree.parent[3] == 2  # 2 is closer to 3 than 1 is


def test_unconnected_camera_raises_or_is_dropped():
    d = np.array([[0, 0.5, INF], [0.5, 0, INF], [INF, INF, 0]])
    with pytest.raises(rig.RigError, match="rear"):
        rig.build_tree(d, names=["front", "left", "rear"])
    with pytest.warns(UserWarning, match="rear"):
        tree = rig.build_tree(d, names=["front", "left", "rear"], drop_unconnected=True)
    assert tree.dropped == (2,) and tree.parent[2] == rig.DROPPED


def test_single_camera():
    tree = rig.build_tree(np.zeros((1, 1)))
    assert tree.central == 0 and tree.parent == (-1,) and tree.order == (0,)
