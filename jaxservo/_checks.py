"""Trace-time input checks of the public functions (private).

Shapes are static under ``jit`` and ``vmap`` (under ``vmap`` a function sees one
item), so these checks are pure Python on ``jnp.shape``: they run while tracing,
cost nothing in the compiled program and change no number. They raise
``ValueError`` naming the function, the argument and the expected shape.
"""

from __future__ import annotations

import jax
import numpy as np

#: Relative tolerance of :func:`check_face_points` (a fraction of the longest side).
FACE_POINTS_RTOL = 1e-6


def _fmt(shape) -> str:
    parts = ["..." if d is Ellipsis else str(d) if d is not None else "_" for d in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_shape(where: str, name: str, x, shape, dims: dict | None = None) -> tuple[int, ...]:
    """Check ``jnp.shape(x)`` against ``shape``; return the shape.

    ``shape`` is a tuple of ints (that size), ``None`` (any size), strings (a
    named size: bound on first use in ``dims``, which several calls may share,
    and required equal afterwards), and may start with ``...`` (any leading
    axes, for functions that broadcast). ``x = None`` (an optional argument not
    given) passes. Raises ``ValueError("where: name must have shape ..., got ...")``.
    """
    if x is None:
        return ()
    actual = tuple(np.shape(x))
    leading = len(shape) > 0 and shape[0] is Ellipsis
    spec = tuple(shape[1:]) if leading else tuple(shape)
    dims = {} if dims is None else dims
    ok = len(actual) >= len(spec) if leading else len(actual) == len(spec)
    tail = actual[len(actual) - len(spec) :] if ok else ()
    bound = {}
    if ok:
        for want, got in zip(spec, tail, strict=True):
            if isinstance(want, str):
                have = bound.get(want, dims.get(want))
                if have is None:
                    bound[want] = got
                elif have != got:
                    ok = False
            elif want is not None and want != got:
                ok = False
    if not ok:
        named = [d for d in spec if isinstance(d, str) and d in dims]
        extra = "".join(f", {d} = {dims[d]}" for d in dict.fromkeys(named))
        raise ValueError(f"{where}: {name} must have shape {_fmt(shape)}{extra}, got {actual}")
    dims.update(bound)
    return actual


def check_positive_int(where: str, name: str, value) -> None:
    """``value`` is a Python (or NumPy) int above 0, not a bool."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer) or value <= 0:
        raise ValueError(f"{where}: {name} must be a positive int, got {value!r}")


def is_concrete(*xs) -> bool:
    """All of ``xs`` are concrete values (not tracers), so they can be inspected in Python."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def check_face_points(where: str, name: str, p_o, face=None) -> None:
    """Four object points (4, 3) of a rectangular face in the paper's label order.

    Checks the shape, then, when the values are concrete (not traced): that they
    are finite, that ``P4 = P2 + P3 - P1`` (vertex 4 is opposite vertex 1), that
    the sides 1-2 and 1-3 are perpendicular and non-zero (a rectangle), and, if
    ``face`` (a :class:`jaxservo.Rectangle`) is given with concrete sides, that
    ``|P2 - P1| = a`` and ``|P3 - P1| = b``; each to :data:`FACE_POINTS_RTOL`
    of the longest side (or 64 ulps of the points' dtype, if larger: float32).
    Traced values are not inspected.
    """
    check_shape(where, name, p_o, (4, 3))
    if not is_concrete(p_o):
        return
    dtype = np.asarray(p_o).dtype
    rtol = (
        max(FACE_POINTS_RTOL, 64 * float(np.finfo(dtype).eps))
        if np.issubdtype(dtype, np.floating)
        else FACE_POINTS_RTOL
    )
    p = np.asarray(p_o, np.float64)
    order = (
        "in the paper's label order: 1 a corner, 2 and 3 its neighbours, 4 opposite 1, "
        "so that P4 = P2 + P3 - P1 (docs/conventions.md)"
    )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: {name} must be finite, got {p.tolist()}")
    a_vec, b_vec = p[1] - p[0], p[2] - p[0]
    a, b = float(np.linalg.norm(a_vec)), float(np.linalg.norm(b_vec))
    size = max(a, b)
    tol = rtol * size
    if min(a, b) <= tol:
        raise ValueError(
            f"{where}: {name} must be a rectangle's vertices {order}; sides 1-2 and 1-3 are {a}, {b}"
        )
    gap = float(np.linalg.norm(p[3] - (p[1] + p[2] - p[0])))
    if gap > tol:
        raise ValueError(
            f"{where}: {name} must list a rectangle's vertices {order}; |P4 - (P2 + P3 - P1)| = {gap:.3g} m "
            "(vertices 3 and 4 swapped? a cyclic order round the face is 1, 2, 4, 3)"
        )
    if abs(float(a_vec @ b_vec)) > tol * size:
        raise ValueError(
            f"{where}: {name} must be a rectangle's vertices {order}; sides 1-2 and 1-3 are not perpendicular"
        )
    if face is not None and is_concrete(face.a, face.b):
        fa, fb = float(np.asarray(face.a)), float(np.asarray(face.b))
        if abs(fa - a) > tol or abs(fb - b) > tol:
            raise ValueError(
                f"{where}: {name} has sides |P2 - P1| = {a:.6g}, |P3 - P1| = {b:.6g} m but the face has "
                f"a = {fa:.6g}, b = {fb:.6g} m"
            )
