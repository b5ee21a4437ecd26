import jax.numpy as jnp
import numpy as np
import pytest

from jaxservo.geometry import (
    FACE_PAIRS,
    TRIPLET_123,
    TRIPLET_124,
    Cuboid,
    Rectangle,
    square,
    triplet_distances,
)


def test_rectangle_labels_and_distances():
    r = Rectangle(0.03, 0.02)
    v = np.asarray(r.vertices())
    np.testing.assert_allclose(v[3], v[1] + v[2] - v[0])  # P4 = P2 + P3 - P1
    np.testing.assert_allclose(v.mean(axis=0), 0.0, atol=1e-15)
    np.testing.assert_allclose(r.distances(TRIPLET_123), [0.03, 0.02, np.hypot(0.03, 0.02)])
    np.testing.assert_allclose(r.distances(TRIPLET_124), [0.03, np.hypot(0.03, 0.02), 0.02])
    d6 = np.asarray(r.pair_distances())
    assert len(FACE_PAIRS) == 6
    for (i, j), dij in zip(FACE_PAIRS, d6, strict=True):
        assert np.isclose(np.linalg.norm(v[i] - v[j]), dij)


def test_square_is_the_paper_target():
    s = square()
    np.testing.assert_allclose(s.distances(), [0.02, 0.02, 0.02 * np.sqrt(2)])


@pytest.mark.parametrize("face", range(6))
def test_cuboid_faces(face):
    c = Cuboid(0.05, 0.03, 0.02)
    verts = np.asarray(c.vertices())
    assert verts.shape == (8, 3)
    fv = np.asarray(c.face_vertices(face))
    np.testing.assert_allclose(fv[3], fv[1] + fv[2] - fv[0], atol=1e-15)
    e1, e2 = fv[1] - fv[0], fv[2] - fv[0]
    assert abs(e1 @ e2) < 1e-15  # right angle at vertex 1
    n = np.asarray(c.face_normal(face))
    assert n @ fv.mean(axis=0) > 0  # outward
    assert np.allclose((fv - fv[0]) @ n, 0.0)  # planar
    rect = c.face(face)
    np.testing.assert_allclose(
        triplet_distances(jnp.asarray(fv), TRIPLET_123), rect.distances(TRIPLET_123), atol=1e-15
    )


def test_cuboid_faces_cover_every_vertex_three_times():
    counts = np.bincount(Cuboid.faces().ravel(), minlength=8)
    np.testing.assert_array_equal(counts, 3)
