"""The public API's input checks (issue 15, section 5): trace-time shape errors
that name the argument, Camera's static fields, valid = False for bad values
(non-finite or far-outside pixels, bad intrinsics), the face's vertex order
(object points and image labels), and the detector's "partly outside" reason."""

from __future__ import annotations

import functools
import itertools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo import arm as arm_mod
from jaxservo import detect
from jaxservo.depth import MAX_OUTSIDE
from jaxservo.joint_control import PIGains, PIState

from ._problems import face_solver, project

CAM = js.flea3()
FACE = js.square(0.02)
UV4 = np.array([[600.0, 480.0], [700.0, 490.0], [610.0, 580.0], [710.0, 590.0]])
D3 = np.asarray(FACE.distances())
EYE = np.eye(3)


def _episode(**kw) -> js.Episode:
    p_c = np.asarray(FACE.vertices()) + [0.0, 0.0, 0.3]
    fields = dict(
        R_w_c=jnp.eye(3),
        t_w_c=jnp.array([0.01, -0.01, -0.32]),
        R_w_o=jnp.eye(3),
        t_w_o=jnp.zeros(3),
        uv_star=js.project(CAM, jnp.asarray(p_c)),
        z_star=jnp.asarray(p_c[:, 2]),
        interaction="current",
        depth_source="estimated",
        gain=js.constant_gain(1.0),
        noise_px=jnp.asarray(0.0),
        rounding=jnp.asarray(True),
        z_const=jnp.asarray(0.3),
    )
    fields.update(kw)
    return js.Episode(**fields)


# ---------------------------------------------------------------------------
# Shapes: (function name, argument name, expected pattern, call with a bad value).
# A pattern is a tuple of sizes, optionally after "..." (broadcast leading axes).

_PI = (PIGains(np.ones(6), np.ones(6)), PIState(np.zeros(6)))
CASES = [
    ("depth_from_face", "uv", (4, 2), lambda x: js.depth_from_face(CAM, x, FACE)),
    ("depth_from_face", "uv", (4, 2), lambda x: js.depth_from_face(CAM, x, FACE, method="paper")),
    ("depth_from_face", "visible", (4,), lambda x: js.depth_from_face(CAM, UV4, FACE, visible=x)),
    ("depth_from_face", "face.a", (), lambda x: js.depth_from_face(CAM, UV4, js.Rectangle(x, 0.02))),
    ("two_triplet_depths", "uv", (4, 2), lambda x: js.two_triplet_depths(CAM, x, FACE)),
    ("depth_from_triplet", "uv", (3, 2), lambda x: js.depth_from_triplet(CAM, x, D3)),
    ("depth_from_triplet", "d", (3,), lambda x: js.depth_from_triplet(CAM, UV4[:3], x)),
    ("depth_from_triplet", "z_prior", (3,), lambda x: js.depth_from_triplet(CAM, UV4[:3], D3, z_prior=x)),
    ("depth_from_triplet", "visible", (3,), lambda x: js.depth_from_triplet(CAM, UV4[:3], D3, visible=x)),
    ("triplet_from_rays", "m", (3, 3), lambda x: js.triplet_from_rays(x, D3)),
    ("newton_triplet", "m", (3, 3), lambda x: js.newton_triplet(np.ones(3), x, D3, 2)),
    ("newton_triplet", "z0", (3,), lambda x: js.newton_triplet(x, EYE, D3, 2)),
    ("refine_face", "m", (4, 3), lambda x: js.refine_face(np.ones(4), x, np.ones(6))),
    ("refine_face", "d6", (6,), lambda x: js.refine_face(np.ones(4), np.ones((4, 3)), x)),
    ("p3p_candidates", "m", (3, 3), lambda x: js.p3p_candidates(x, D3)),
    ("p3p_candidates", "d", (3,), lambda x: js.p3p_candidates(EYE, x)),
    ("project", "p_c", (..., 3), lambda x: js.project(CAM, x)),
    ("normalize", "uv", (..., 2), lambda x: js.normalize(CAM, x)),
    ("denormalize", "xy", (..., 2), lambda x: js.denormalize(CAM, x)),
    ("ray", "uv", (..., 2), lambda x: js.ray(CAM, x)),
    ("quantize", "uv", (..., 2), js.quantize),
    ("pixel_noise", "uv", (..., 2), lambda x: js.pixel_noise(jax.random.PRNGKey(0), x, 1.0)),
    ("in_view", "p_c", (..., 3), lambda x: js.in_view(CAM, x)),
    ("mujoco_to_camera", "x_mj", (..., 3), js.mujoco_to_camera),
    ("twist_mujoco_to_camera", "v_mj", (..., 6), js.twist_mujoco_to_camera),
    ("rotation_mujoco_to_camera", "R_w_mj", (..., 3, 3), js.rotation_mujoco_to_camera),
    ("so3_exp", "w", (3,), js.so3_exp),
    ("se3_exp", "xi", (6,), js.se3_exp),
    ("so3_log", "R", (3, 3), js.so3_log),
    ("transform_points", "R_a_b", (3, 3), lambda x: js.transform_points(x, np.zeros(3), np.ones((4, 3)))),
    ("transform_points", "t_a_b", (3,), lambda x: js.transform_points(EYE, x, np.ones((4, 3)))),
    ("face_points", "R_c_o", (3, 3), lambda x: js.face_points(FACE, x, np.zeros(3))),
    ("face_points", "t_c_o", (3,), lambda x: js.face_points(FACE, EYE, x)),
    ("saturate", "v", (6,), js.saturate),
    ("joint_velocity", "v", (6,), lambda x: js.joint_velocity(np.ones((6, 6)), x, w0=1e-3, damping_max=0.05)),
    ("pi_torque", "qd", (6,), lambda x: js.pi_torque(*_PI, np.zeros(6), x, np.zeros(6), 1.0, 1e-3)),
    ("rollout_camera", "episode.uv_star", (4, 2), lambda x: js.rollout_camera(
        CAM, FACE, _episode(uv_star=x), jax.random.PRNGKey(0), steps=2)),
    ("rollout_camera", "episode.R_w_c", (3, 3), lambda x: js.rollout_camera(
        CAM, FACE, _episode(R_w_c=x), jax.random.PRNGKey(0), steps=2)),
]  # fmt: skip


def _matches(shape, pattern) -> bool:
    if pattern and pattern[0] is Ellipsis:
        tail = pattern[1:]
        return len(shape) >= len(tail) and tuple(shape[len(shape) - len(tail) :]) == tail
    return tuple(shape) == tuple(pattern)


@settings(max_examples=150, deadline=None)
@given(case=st.sampled_from(CASES), shape=st.lists(st.integers(0, 5), max_size=4))
def test_wrong_shapes_raise_a_value_error_naming_the_argument(case, shape):
    fn, arg, pattern, call = case
    if _matches(shape, pattern):
        return
    with pytest.raises(ValueError, match=f"^{fn}: {arg} must have shape"):
        call(np.zeros(shape))


@pytest.mark.parametrize("fn", ["project", "quantize", "rotation_mujoco_to_camera", "so3_exp", "saturate"])
def test_right_shapes_pass_the_checks(fn):
    for name, _, pattern, call in CASES:
        if name == fn:
            call(np.ones(tuple(5 if d is Ellipsis else d for d in pattern)))  # no ValueError


def test_shape_errors_name_related_sizes_and_happen_under_jit_and_vmap():
    with pytest.raises(ValueError, match=r"^interaction_matrix: Z must have shape \(n,\), n = 4, got \(3,\)"):
        js.interaction_matrix(np.zeros((4, 2)), np.ones(3))
    with pytest.raises(ValueError, match=r"^pinv_apply: e must have shape \(2n,\), 2n = 8, got \(6,\)"):
        js.pinv_apply(np.ones((8, 6)), np.ones(6))
    with pytest.raises(ValueError, match="^estimated_interaction: z_star must have shape"):
        z = np.ones(4)
        js.estimated_interaction(
            1, np.zeros((4, 2)), np.zeros((4, 2)), z_true=z, z_est=z, z_star=z[:3], z_const=0.3
        )
    with pytest.raises(ValueError, match="^pair_distances: pair indices must be in"):
        js.pair_distances(np.zeros((4, 3)), ((0, 4),))
    with pytest.raises(ValueError, match=r"^solve_ik: q_seed must have shape \(6,\)"):
        fake = type("A", (), {"nv": 6})()
        arm_mod.solve_ik(fake, EYE, np.zeros(3), np.zeros(5))
    # Under vmap the function sees one item: a batch of (3, 2) pixels is refused
    # as one (3, 2), at trace time, and a batch of (4, 2) passes.
    f = jax.jit(jax.vmap(lambda u: js.depth_from_face(CAM, u, FACE).z))
    with pytest.raises(ValueError, match=r"^depth_from_face: uv must have shape \(4, 2\), got \(3, 2\)"):
        f(jnp.zeros((5, 3, 2)))
    with pytest.raises(ValueError, match="^rollout_camera: steps must be a positive int"):
        js.rollout_camera(CAM, FACE, _episode(), jax.random.PRNGKey(0), steps=0)


# ---------------------------------------------------------------------------
# Camera.


@pytest.mark.parametrize("field,value", [("width", 0), ("height", -5), ("width", 640.0), ("height", True)])
def test_camera_rejects_non_positive_or_non_int_sizes(field, value):
    with pytest.raises(ValueError, match=f"^Camera: {field} must be a positive int"):
        js.Camera(1000.0, 1000.0, 319.5, 239.5, **{field: value})


def test_camera_stays_a_pytree():
    cam = js.Camera(1000.0, 1000.0, 319.5, 239.5, width=np.int64(640), height=480)
    leaves, tree = jax.tree_util.tree_flatten(cam)
    odd = jax.tree_util.tree_unflatten(tree, [object()] * len(leaves))
    assert (odd.width, odd.height) == (640, 480)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * 3), cam)
    xy = jax.jit(jax.vmap(lambda c: js.normalize(c, jnp.array([319.5, 239.5]))))(batch)
    np.testing.assert_array_equal(xy, 0.0)


# ---------------------------------------------------------------------------
# Bad values: valid = False and finite outputs (compiled once per solver).


@functools.cache
def _solver(kind):
    if kind == "triplet":
        return jax.jit(lambda c, u: js.depth_from_triplet(c, u[:3], js.square().distances()))
    return jax.jit(lambda c, u: js.depth_from_face(c, u, js.square(), method=kind))


_BAD_PIXEL = [np.nan, np.inf, -np.inf, 1e30, -1e12, 1280 * (MAX_OUTSIDE + 2)]
_BAD_CAMERA = [("fx", -2264.0), ("fy", -1.0), ("fx", 0.0), ("fy", np.nan), ("cx", np.inf), ("cy", np.nan)]


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(["refine", "paper", "triplet"]),
    what=st.one_of(
        st.tuples(st.just("pixel"), st.integers(0, 2), st.integers(0, 1), st.sampled_from(_BAD_PIXEL)),
        st.tuples(st.just("camera"), st.sampled_from(_BAD_CAMERA)),
    ),
)
def test_bad_values_give_invalid_finite_results(kind, what):
    cam, uv = CAM, UV4.copy()
    if what[0] == "pixel":
        uv[what[1], what[2]] = what[3]
    else:
        k = dict(fx=CAM.fx, fy=CAM.fy, cx=CAM.cx, cy=CAM.cy)
        k[what[1][0]] = jnp.asarray(what[1][1], jnp.float64)
        cam = js.Camera(**k)
    r = _solver(kind)(cam, jnp.asarray(uv))
    assert not bool(r.valid), what
    for leaf in (r.z, r.p_c, r.candidates):
        assert bool(jnp.all(jnp.isfinite(leaf))), (what, leaf)
    good = _solver(kind)(CAM, jnp.asarray(UV4))  # the same program accepts the good input
    assert bool(good.valid)


def test_pixels_outside_the_image_within_the_margin_stay_valid():
    """Vertices outside the image, but within MAX_OUTSIDE image sizes of it, are
    still solved (the caller masks them with ``visible``)."""
    P = np.asarray(FACE.vertices()) + [0.31, 0.0, 0.35]  # centre 2000 px right of the principal point
    uv = project(P[None])[0]
    assert uv[:, 0].min() > CAM.width
    assert bool(_solver("refine")(CAM, jnp.asarray(np.round(uv))).valid)
    assert bool(_solver("paper")(CAM, jnp.asarray(np.round(uv))).valid)


# ---------------------------------------------------------------------------
# Vertex order: object points and image labels.


def test_target_checks_the_label_order():
    p = np.asarray(FACE.vertices())
    js.Target.of_points(p)  # the model's order
    np.testing.assert_allclose(js.Target.of_points(p).face.a, 0.02)
    with pytest.raises(ValueError, match=r"^Target.of_points: p_o must list .*P4 = P2 \+ P3 - P1"):
        js.Target.of_points(p[[0, 1, 3, 2]])  # cyclic order round the square
    with pytest.raises(ValueError, match="not perpendicular"):
        js.Target.of_points(p + np.array([[0, 0, 0], [0, 0.005, 0], [0, 0, 0], [0, 0.005, 0]]))
    with pytest.raises(ValueError, match="but the face has"):
        js.Target.of_points(p, js.square(0.03))
    with pytest.raises(ValueError, match=r"must have shape \(4, 3\)"):
        js.Target.of_points(p[:3])
    box = js.Cuboid(0.03, 0.02, 0.01)
    for k in range(6):
        js.Target.of_cuboid(box, k)
    with pytest.raises(ValueError, match="face must be an int in"):
        js.Target.of_cuboid(box, 6)
    # Traced points are not inspected (the constructor must keep tracing).
    out = jax.jit(lambda q: js.Target.of_points(q).p_o)(jnp.asarray(p[[0, 1, 3, 2]]))
    assert out.shape == (4, 3)
    with pytest.raises(ValueError, match=r"^rollout_camera: target.p_o must list"):
        js.rollout_camera(CAM, js.Target(p[[0, 1, 3, 2]], FACE), _episode(), jax.random.PRNGKey(0), steps=2)


_CYCLE = (0, 1, 3, 2)


def _label_permutations():
    """(permutation, consistent) for the 24 orders: ``uv[perm]`` relabels the
    corners. Those of the square's symmetry group (rotations and reflections of
    the label cycle 1 -> 2 -> 4 -> 3) are consistent with the model; the other
    16 are not."""
    out = []
    for perm in itertools.permutations(range(4)):
        cyc = [perm[i] for i in _CYCLE]  # the true corners in the model's cycle
        k = cyc.index(0)
        cyc = cyc[k:] + cyc[:k]
        out.append((perm, tuple(cyc) in ((0, 1, 3, 2), (0, 2, 3, 1))))
    return out


@pytest.mark.tier2
@pytest.mark.parametrize("method", ["refine", "paper"])
def test_inconsistent_labels_are_flagged(method):
    """The paper's setting (FLEA3, 2 cm square, 0.15-0.8 m, tilt up to 1 rad,
    integer pixels plus up to 1 px of noise): ViSP's cyclic order (model vertices
    3 and 4 swapped) is flagged in >= 99 % of the views where its depths would be
    off by more than 1 % (measured: all of them, and still 99.9 % at 1.4 rad);
    so is every other labelling inconsistent with the square, and consistent
    ones stay valid."""
    perms = _label_permutations()
    n = 100 * len(perms)  # one batch size: one compile
    P, _ = js.sample_face_points(jax.random.PRNGKey(15), n, CAM, FACE, depth_range=(0.15, 0.8), max_tilt=1.0)
    P = np.asarray(P)
    rng = np.random.default_rng(15)
    uv = np.round(project(P)) + rng.uniform(0, 1, (len(P), 1, 1)) * rng.standard_normal(P[..., :2].shape)
    solve = face_solver(jnp.float64, method)
    side = jnp.full(len(P), 0.02)
    correct = solve(jnp.asarray(uv), side)
    assert float(jnp.mean(correct.valid)) > 0.99
    swapped = solve(jnp.asarray(uv[:, [0, 1, 3, 2]]), side)
    err = np.abs(np.asarray(swapped.z) / P[:, [0, 1, 3, 2], 2] - 1).max(axis=1)
    wrong = err > 0.01
    assert wrong.sum() > 0.9 * len(P)  # the swap matters in nearly every view
    assert np.mean(~np.asarray(swapped.valid)[wrong]) >= 0.99
    # All 24 orders on 100 views: the 16 inconsistent ones are all flagged.
    assert sum(c for _, c in perms) == 8
    views = uv[:100]
    batch = np.concatenate([views[:, list(p)] for p, _ in perms])
    r = solve(jnp.asarray(batch), jnp.full(len(batch), 0.02))
    valid = np.asarray(r.valid).reshape(len(perms), -1)
    for (perm, consistent), v in zip(perms, valid, strict=True):
        assert v.mean() > 0.97 if consistent else not v.any(), (perm, v.mean())


def test_camera_rollout_flags_a_traced_target_in_cyclic_order():
    """A target built inside the compiled program is not inspected, but the
    depth solver flags every step."""
    p, ep = jnp.asarray(FACE.vertices()), _episode()
    run = jax.jit(lambda q: js.rollout_camera(CAM, js.Target(q, FACE), ep, jax.random.PRNGKey(0), steps=3))
    assert bool(jnp.all(run(p).history.z_valid))
    assert not bool(jnp.any(run(p[jnp.array([0, 1, 3, 2])]).history.z_valid))


# ---------------------------------------------------------------------------
# Detection: partly outside the image vs no candidate.


def _image(quad=None, size=(1280, 1024)):
    img = np.full((size[1], size[0]), 220, np.uint8)
    if quad is not None:
        cv2.fillPoly(img, [np.round(np.asarray(quad) * 16).astype(np.int32)], 25, cv2.LINE_AA, shift=4)
    return img


def test_detector_says_when_the_square_is_partly_outside():
    square = np.array([[0.0, 0.0], [150.0, 10.0], [140.0, 160.0], [-10.0, 150.0]])  # a cycle
    assert detect.PARTLY_OUTSIDE != detect.NO_CANDIDATE
    for shift, reason in (
        ((-60.0, 300.0), detect.PARTLY_OUTSIDE),  # cut by the left border
        ((1200.0, 950.0), detect.PARTLY_OUTSIDE),  # cut at the bottom-right corner
        ((11.0, 400.0), detect.PARTLY_OUTSIDE),  # inside, 1 px from the border
    ):
        det = detect.detect_square(_image(square + shift))
        assert not det.ok and det.reason == reason, (shift, det.reason)
        assert np.isnan(det.uv).all()
    for img in (_image(), np.zeros((1024, 1280), np.uint8), _image(square[:, ::-1] * 0.05 + 500)):
        det = detect.detect_square(img)  # blank, all dark, too small
        assert not det.ok and det.reason == detect.NO_CANDIDATE, det.reason
    det = detect.detect_square(_image(square + [400.0, 300.0]))
    assert not det.ok and det.reason.startswith("vertex 1 not identified")  # found, no marker
