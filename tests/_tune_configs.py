"""Tuning configs shared by tests/test_tune.py and its background job."""

#: The camera backend: 3 s episodes (90 frames), real pixels, the adaptive gain
#: (3 parameters) from four poses; a 3 x 3 x 3 grid within a factor 2. The
#: least-squares face solver, so that the same config also runs in float32.
CAMERA = {
    "name": "test-camera-tune",
    "backend": "camera",
    "scenario": {
        "duration": 3.0,
        "rounding": False,
        "depth_method": "refine",
        "gain": {"l0": 1.0, "linf": 0.4, "l0_slope": 2.0},
    },
    "poses": {"offset_xy_m": 0.03, "offset_z_m": [-0.1, -0.02], "tilt_deg": 8.0, "roll_deg": [-30.0, 30.0]},
    "train_episodes": 4,
    "heldout_episodes": 4,
    "heldout_every": 4,  # steps 0, 4 and the last theta; the tuned gains chosen on them
    "gain_form": "adaptive",
    "tune_pi": "none",
    "gradient": "reverse",  # jax.grad with per-frame remat (the default is forward mode)
    "optimizer": {"steps": 8, "learning_rate": 0.2},
    "grid": {"points": 3, "span": 2.0, "batch": 9},
    # CMA-ES's population = the grid's batch: the grid, the random search and
    # CMA-ES share one compiled forward program.
    "baselines": {"cma_popsize": 9, "seed": 2},
    "seed": 3,
}

#: A smooth arm scenario: 0.5 s (15 frames, 495 physics steps), real pixels, no
#: twist saturation; two poses; the constant gain and the PI scale factors.
ARM = {
    "name": "test-arm-grad",
    "backend": "arm",
    "scenario": {
        "duration": 0.5,
        "rounding": False,
        "v_max": 1.0,
        "w_max_deg": 90.0,
        "gain": {"l0": 2.0, "linf": 2.0},
    },
    "poses": {"offset_xy_m": 0.02, "offset_z_m": [-0.05, -0.02], "tilt_deg": 5.0, "roll_deg": [-20.0, 20.0]},
    "train_episodes": 2,
    "heldout_episodes": 1,
    "tune_pi": "scale",
    "gradient": "reverse",
    "grid": {"points": 0},
    "seed": 1,
}

#: Four initial camera poses relative to the desired one (offset [m], rotation
#: vector [rad], desired camera frame), for comparing precisions on the same
#: episodes (jax.random draws differ between float32 and float64).
FIXED_POSES = (
    ((0.02, -0.01, -0.06), (0.05, -0.03, 0.3)),
    ((-0.015, 0.02, -0.08), (-0.04, 0.06, -0.4)),
    ((0.01, 0.015, -0.03), (0.02, 0.04, 0.5)),
    ((-0.02, -0.02, -0.05), (-0.06, -0.02, -0.2)),
)


def with_fixed_poses(sc, batch):
    """``batch`` (camera backend, 4 episodes) started from :data:`FIXED_POSES`."""
    import jax
    import jax.numpy as jnp

    from jaxservo.transforms import so3_exp

    dtype = sc.t_w_c_star.dtype
    off = jnp.asarray([p[0] for p in FIXED_POSES], dtype)
    rot = jnp.asarray([p[1] for p in FIXED_POSES], dtype)
    R = jax.vmap(lambda r: sc.R_w_c_star @ so3_exp(r))(rot)
    t = sc.t_w_c_star[None, :] + off @ sc.R_w_c_star.T
    eps = batch.episodes._replace(R_w_c=R, t_w_c=t)
    return batch._replace(episodes=eps, ok=jnp.ones_like(batch.ok))


#: CAMERA with the loop values tuned too (the continuity rate, both saturation
#: limits: each binds in some frames, so each has a gradient), the gain bounded,
#: a short run with the held-out loss every step and early stopping; run with a
#: custom loss. True depths in the current interaction matrix: no depth solver,
#: whose reverse mode would make the compile several times longer.
LOOP = {
    **CAMERA,
    "name": "test-camera-loop",
    "scenario": {
        **CAMERA["scenario"],
        "interaction": "current",
        "depth_source": "true",
        "v_max": 0.04,
        "w_max_deg": 15.0,
        "continuity_rate": 2.0,
        "gain": {"l0": 1.0, "linf": 1.0, "l0_slope": 0.0},
    },
    "gain_form": "constant",
    "gradient": "forward",  # run_tune in forward mode (CAMERA's runs reverse mode)
    "also_tune": ["continuity_rate", "v_max", "w_max_deg"],
    "bounds": [{"param": "lambda", "low": 0.5, "high": 4.0}, {"param": "v_max", "high": 0.08}],
    "optimizer": {"steps": 6, "learning_rate": 0.3},
    "heldout_every": 1,
    "early_stop": 2,
    "grid": {"points": 0, "span": 2.0, "batch": 9},
}
