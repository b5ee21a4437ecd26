"""Known geometric models: rectangles (squares) and cuboids (paper section III).

Vertices are in the object frame, metres. A rectangular face is always listed
in the paper's label order (vertices 1-4 of Fig. 4): vertex 1 is a corner,
vertices 2 and 3 are its neighbours along the sides ``a`` and ``b``, and vertex 4
is opposite vertex 1, so that ``P_4 = P_2 + P_3 - P_1``. Hence in triplet
(1, 2, 3): ``d12 = a``, ``d13 = b`` and ``d23 = sqrt(a^2 + b^2)``.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._checks import check_face_points, check_shape

Array = jax.Array

#: Zero-based indices of the paper's triplets of a rectangular face.
TRIPLET_123 = (0, 1, 2)
TRIPLET_124 = (0, 1, 3)
#: The six vertex pairs of a four-vertex face, in a fixed order.
FACE_PAIRS = tuple(itertools.combinations(range(4), 2))


@dataclasses.dataclass(frozen=True)
class Rectangle:
    """A rectangle of sides ``a`` (along x) and ``b`` (along y), metres, centred at
    the origin of its frame in the plane z = 0. A frozen pytree (``a, b`` traced)."""

    a: Array | float
    b: Array | float

    def vertices(self) -> Array:
        """(4, 3) vertices in the paper's label order 1, 2, 3, 4."""
        a = jnp.asarray(self.a) / 2
        b = jnp.asarray(self.b) / 2
        zero = jnp.zeros_like(a)
        return jnp.stack(
            [
                jnp.stack([-a, -b, zero]),
                jnp.stack([a, -b, zero]),
                jnp.stack([-a, b, zero]),
                jnp.stack([a, b, zero]),
            ]
        )

    def distances(self, triplet: tuple[int, int, int] = TRIPLET_123) -> Array:
        """(3,) = (d_ij, d_ik, d_jk) for the zero-based vertex ``triplet`` (i, j, k)."""
        return triplet_distances(self.vertices(), triplet)

    def pair_distances(self) -> Array:
        """(6,) distances of :data:`FACE_PAIRS`."""
        return pair_distances(self.vertices(), FACE_PAIRS)


jax.tree_util.register_dataclass(Rectangle, data_fields=["a", "b"], meta_fields=[])


def square(side: Array | float = 0.02) -> Rectangle:
    """A square of side ``side`` metres; the paper's target is ``square(0.02)``."""
    return Rectangle(side, side)


@dataclasses.dataclass(frozen=True)
class PlanarPoints:
    """``n >= 4`` known points of a planar target (a marker board), ``p_o`` (n, 3)
    [m] in its frame with ``z = 0`` (the plane), in a fixed order: the model of
    :func:`jaxservo.depth_from_plane`, and a vision episode's ``face_model`` when
    the target has more than the four vertices of a face. A frozen pytree
    (``p_o`` traced)."""

    p_o: Array

    def vertices(self) -> Array:
        """(n, 3) the points [m], as :meth:`Rectangle.vertices` (one model API)."""
        return jnp.asarray(self.p_o)


jax.tree_util.register_dataclass(PlanarPoints, data_fields=["p_o"], meta_fields=[])


# Cuboid vertex k = i + 2 j + 4 l sits at ((i - 1/2) a, (j - 1/2) b, (l - 1/2) c).
# Each face: (corner, neighbour, neighbour, opposite) so that v4 = v2 + v3 - v1,
# and (v2 - v1) x (v3 - v1) is the outward normal.
_CUBOID_FACES = np.array(
    [
        (0, 2, 1, 3),  # z = -c/2, outward -z
        (4, 5, 6, 7),  # z = +c/2, outward +z
        (0, 1, 4, 5),  # y = -b/2, outward -y
        (2, 6, 3, 7),  # y = +b/2, outward +y
        (0, 4, 2, 6),  # x = -a/2, outward -x
        (1, 3, 5, 7),  # x = +a/2, outward +x
    ]
)


@dataclasses.dataclass(frozen=True)
class Cuboid:
    """A cuboid of sides ``a, b, c`` (along x, y, z), metres, centred at its origin."""

    a: Array | float
    b: Array | float
    c: Array | float

    def vertices(self) -> Array:
        """(8, 3) vertices; vertex ``i + 2 j + 4 l`` has coordinates
        ``((i - 1/2) a, (j - 1/2) b, (l - 1/2) c)``."""
        sides = jnp.stack([jnp.asarray(self.a), jnp.asarray(self.b), jnp.asarray(self.c)])
        bits = jnp.asarray([[(k >> n) & 1 for n in range(3)] for k in range(8)], sides.dtype)
        return (bits - 0.5) * sides[None, :]

    @staticmethod
    def faces() -> np.ndarray:
        """(6, 4) vertex indices of the faces, each in the paper's label order."""
        return _CUBOID_FACES.copy()

    def face_vertices(self, face: int) -> Array:
        """(4, 3) object-frame vertices of ``face`` in label order."""
        return self.vertices()[_CUBOID_FACES[face]]

    def face(self, face: int) -> Rectangle:
        """The rectangle of ``face``: ``a = |v2 - v1|``, ``b = |v3 - v1|``."""
        v = self.face_vertices(face)
        return Rectangle(jnp.linalg.norm(v[1] - v[0]), jnp.linalg.norm(v[2] - v[0]))

    def face_normal(self, face: int) -> Array:
        """(3,) outward unit normal of ``face`` in the object frame."""
        v = self.face_vertices(face)
        n = jnp.cross(v[1] - v[0], v[2] - v[0])
        return n / jnp.linalg.norm(n)


jax.tree_util.register_dataclass(Cuboid, data_fields=["a", "b", "c"], meta_fields=[])


def triplet_distances(points: Array, triplet: tuple[int, int, int]) -> Array:
    """(3,) pairwise distances (d_ij, d_ik, d_jk) of ``points[(i, j, k)]``, (n, 3)."""
    if len(tuple(triplet)) != 3:
        raise ValueError(f"triplet_distances: triplet must be 3 vertex indices, got {triplet!r}")
    i, j, k = triplet
    return _pair_distances("triplet_distances", points, ((i, j), (i, k), (j, k)))


def pair_distances(points: Array, pairs) -> Array:
    """(len(pairs),) distances ``|p_i - p_j|`` of ``points`` (n, 3); ``pairs`` a
    sequence of (i, j) indices in ``[0, n)``."""
    return _pair_distances("pair_distances", points, pairs)


def _pair_distances(where: str, points: Array, pairs) -> Array:
    n = check_shape(where, "points", points, (None, 3))[0]
    idx = np.asarray(pairs)
    if idx.ndim != 2 or idx.shape[1] != 2 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"{where}: pairs must be (i, j) index pairs, got {pairs!r}")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"{where}: pair indices must be in [0, {n}) for {n} points, got {pairs!r}")
    diff = points[idx[:, 0]] - points[idx[:, 1]]
    sq = jnp.sum(diff * diff, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)  # finite gradient at 0


class Target(NamedTuple):
    """The servoed face of a known object: its four vertices in the object frame
    (paper label order) and the rectangle they form (for the depth solver).

    ``p_o`` (4, 3) [m] lists vertices 1-4 in the paper's label order: 1 a
    corner, 2 and 3 its neighbours, 4 opposite 1, so ``P4 = P2 + P3 - P1``
    (docs/conventions.md); ``face`` has ``a = |P2 - P1|``, ``b = |P3 - P1|``.
    Build it with :meth:`of_points`, :meth:`of_rectangle` or :meth:`of_cuboid`,
    which check this (``ValueError`` otherwise, e.g. for vertices in a cyclic
    order round the face, 3 and 4 swapped); the rollouts check it again when the
    target is concrete (not traced). The plain constructor checks nothing (it
    is also the pytree's, called with traced leaves).
    """

    p_o: Array  # (4, 3) [m]
    face: Rectangle

    @staticmethod
    def of_points(p_o: Array, face: Rectangle | None = None) -> Target:
        """A target from its four object-frame vertices ``p_o`` (4, 3) [m] in the
        paper's label order, and the rectangle they form (default: the one of
        sides ``|P2 - P1|``, ``|P3 - P1|``). Raises ``ValueError`` if ``p_o`` is
        not a rectangle in that order, or does not match ``face``
        (concrete values only; traced ones are not inspected)."""
        check_face_points("Target.of_points", "p_o", p_o, face)
        if face is None:
            p = jnp.asarray(p_o)
            face = Rectangle(jnp.linalg.norm(p[1] - p[0]), jnp.linalg.norm(p[2] - p[0]))
        return Target(p_o, face)

    @staticmethod
    def of_rectangle(face: Rectangle) -> Target:
        """A planar target: the rectangle itself, centred in its object frame."""
        p_o = face.vertices()
        check_face_points("Target.of_rectangle", "face.vertices()", p_o, face)
        return Target(p_o, face)

    @staticmethod
    def of_cuboid(cuboid: Cuboid, face: int) -> Target:
        """Face ``face`` (an int in [0, 6)) of a cuboid (vertices from
        :meth:`Cuboid.face_vertices`)."""
        if isinstance(face, bool) or not isinstance(face, int | np.integer) or not 0 <= face < 6:
            raise ValueError(f"Target.of_cuboid: face must be an int in [0, 6), got {face!r}")
        p_o, rect = cuboid.face_vertices(face), cuboid.face(face)
        check_face_points("Target.of_cuboid", "cuboid.face_vertices(face)", p_o, rect)
        return Target(p_o, rect)
