"""Figures of an arm run (the equivalents of the paper's Figs. 6-9) as PNG files.

Kept out of the numerical core: it takes numpy arrays (an :class:`ArmRollout`
converted with ``np.asarray``) and writes files. Uses matplotlib's Agg backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

VERTEX_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
    return path


def arm_figures(history, uv_star: np.ndarray, image_size: tuple[int, int], out: str | Path) -> list[Path]:
    """Write Figs. 6-9 and a pixel/depth error figure into ``out``; returns the paths.

    ``history`` is an :class:`jaxservo.sim_arm.ArmHistory` of numpy arrays.
    """
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    h = history
    t = h.t
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    for i in range(4):
        ax.plot(h.uv[:, i, 0], h.uv[:, i, 1], color=VERTEX_COLORS[i], lw=1.2, label=f"vertex {i + 1}")
        ax.plot(*h.uv[0, i], "o", color=VERTEX_COLORS[i], ms=5)
        ax.plot(*uv_star[i], "x", color="k", ms=8)
    ax.set_xlim(0, image_size[0])
    ax.set_ylim(image_size[1], 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title("Fig. 6: feature trajectories in the image (o start, x desired)")
    ax.legend(loc="best", fontsize=8)
    paths.append(_save(fig, out / "fig6_image_trajectories.png"))

    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    p = h.p_ee
    ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.5)
    ax.scatter(*p[0], color="tab:green", label="start")
    ax.scatter(*p[-1], color="tab:red", label="end")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Fig. 7: end-effector trajectory (robot frame)")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig7_end_effector_trajectory.png"))

    for name, sl, unit, scale, title in (
        (
            "fig8_translational_velocity.png",
            slice(0, 3),
            "mm/s",
            1e3,
            "Fig. 8: end-effector translational velocity",
        ),
        (
            "fig9_angular_velocity.png",
            slice(3, 6),
            "deg/s",
            180 / np.pi,
            "Fig. 9: end-effector angular velocity",
        ),
    ):
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        for j, axis in enumerate("xyz"):
            ax.plot(t, h.v_ee[:, sl][:, j] * scale, label=axis)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"[{unit}]")
        ax.set_title(title + " (robot frame)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(_save(fig, out / name))

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True)
    a1.semilogy(t, np.maximum(h.pixel_error, 1e-3))
    a1.set_ylabel("largest vertex error [px]")
    a1.grid(alpha=0.3)
    rel = 100 * (h.z_est - h.z_true) / h.z_true
    for i in range(4):
        a2.plot(t, rel[:, i], color=VERTEX_COLORS[i], lw=0.8, label=f"vertex {i + 1}")
    a2.set_ylabel("depth error [%]")
    a2.set_xlabel("t [s]")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8, ncol=4)
    paths.append(_save(fig, out / "errors.png"))
    return paths
