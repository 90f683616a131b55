"""Pictures of trajectory frames (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def render_frame(traj, k: int, png, color: str = "speed") -> Path:
    """Draw frame `k` of an open `Trajectory` to `png`: fluid coloured by speed or density
    (ρ/ρ0), static particles in grey. 3D scenes are drawn in perspective, y up."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = traj.frame(k)
    attrs = traj.attrs
    static = traj.static
    x = frame["position"]
    if color == "speed":
        value, label = np.linalg.norm(frame["velocity"], axis=1), "speed (m/s)"
    elif color == "density":
        value, label = frame["density"] / attrs["rest_density"], "ρ/ρ0"
    else:
        raise ValueError(f"color must be 'speed' or 'density', got {color!r}")
    fluid = ~static
    dim = int(attrs["dim"])
    fig = plt.figure(figsize=(9, 5.5), dpi=110)
    title = f"{attrs.get('scene_name', '')}  t = {frame['time']:.3f} s  (step {frame['step']})"
    size = 4.0 if fluid.sum() < 20000 else 1.5
    if dim == 2:
        ax = fig.add_subplot(111)
        ax.scatter(*x[static].T, s=size, c="0.6", marker="s", linewidths=0)
        sc = ax.scatter(*x[fluid].T, s=size, c=value[fluid], cmap="viridis", linewidths=0)
        if "domain_min" in attrs:
            ax.set_xlim(attrs["domain_min"][0], attrs["domain_max"][0])
            ax.set_ylim(attrs["domain_min"][1], attrs["domain_max"][1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    else:
        ax = fig.add_subplot(111, projection="3d")
        # matplotlib's z axis is up: show the scene's y (gravity) as up.
        order = [0, 2, 1]
        ax.scatter(*x[static][:, order].T, s=size, c="0.6", alpha=0.15, linewidths=0)
        sc = ax.scatter(*x[fluid][:, order].T, s=size, c=value[fluid], cmap="viridis", linewidths=0)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_zlabel("y (m)")
        lo, hi = x.min(axis=0), x.max(axis=0)
        if "domain_min" in attrs:
            lo, hi = np.asarray(attrs["domain_min"]), np.asarray(attrs["domain_max"])
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[2], hi[2])
            ax.set_zlim(lo[1], hi[1])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-3)[order])
        ax.view_init(elev=22, azim=-60)
    fig.colorbar(sc, ax=ax, label=label, shrink=0.7)
    ax.set_title(title)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, bbox_inches="tight")
    plt.close(fig)
    return png
