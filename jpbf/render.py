"""Pictures of trajectory frames (matplotlib, headless): PNG stills and MP4 videos.

Fluid particles are coloured by speed or density (ρ/ρ0) on one colour scale for the whole
video; static particles are grey (in 3D faint, so the fluid inside a container shows), and
particles a scene event has disabled are not drawn. With `surface=True` (3D), the fluid's
surface from `jpbf.surface.reconstruct` is drawn instead of the fluid particles, shaded by
its normals. The camera (3D) is matplotlib's elevation/azimuth in degrees, y up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEFAULT_CAMERA = (22.0, -60.0)


def _values(frame, attrs, color):
    if color == "speed":
        return np.linalg.norm(frame["velocity"], axis=1), "speed (m/s)"
    if color == "density":
        return frame["density"] / attrs["rest_density"], "ρ/ρ0"
    raise ValueError(f"color must be 'speed' or 'density', got {color!r}")


def draw(
    traj,
    k: int,
    color: str = "speed",
    surface: bool = False,
    camera=None,
    limits=None,
    surface_method: str = "sph",
):
    """A matplotlib Figure of frame `k` of an open `Trajectory`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jpbf.surface import flags

    frame = traj.frame(k)
    attrs = traj.attrs
    static, active = flags(traj, float(frame["time"]))
    x = frame["position"]
    value, label = _values(frame, attrs, color)
    fluid = ~static & active
    static = static & active
    dim = int(attrs["dim"])
    vmin, vmax = limits if limits is not None else (None, None)
    fig = plt.figure(figsize=(9, 5.5), dpi=110)
    title = f"{attrs.get('scene_name', '')}  t = {frame['time']:.3f} s  (step {frame['step']})"
    size = 4.0 if fluid.sum() < 20000 else 1.5
    if dim == 2:
        ax = fig.add_subplot(111)
        ax.scatter(*x[static].T, s=size, c="0.6", marker="s", linewidths=0)
        sc = ax.scatter(
            *x[fluid].T, s=size, c=value[fluid], cmap="viridis", linewidths=0, vmin=vmin, vmax=vmax
        )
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
        ax.scatter(
            *x[static][:, order].T, s=size, c="0.45", alpha=0.12, linewidths=0, depthshade=False
        )
        sc = None
        if surface and fluid.any():
            from mpl_toolkits.mplot3d.art3d import Poly3DCollection

            from jpbf.surface import reconstruct

            mesh = reconstruct(
                x[fluid],
                float(attrs["spacing"]),
                surface_method,
                kernel_radius=float(attrs["kernel_radius"]),
            ).mesh
            if len(mesh.faces):
                light = np.array([0.3, 0.4, 0.85])
                shade = 0.35 + 0.65 * np.clip(mesh.face_normals[:, order] @ light, 0, 1)
                colours = np.c_[0.15 * shade, 0.45 * shade, 0.95 * shade, np.full(len(shade), 0.85)]
                ax.add_collection3d(
                    Poly3DCollection(mesh.triangles[:, :, order], facecolors=colours, linewidths=0)
                )
        else:
            sc = ax.scatter(
                *x[fluid][:, order].T,
                s=size,
                c=value[fluid],
                cmap="viridis",
                linewidths=0,
                vmin=vmin,
                vmax=vmax,
            )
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
        elev, azim = camera or DEFAULT_CAMERA
        ax.view_init(elev=elev, azim=azim)
    if sc is not None:
        fig.colorbar(sc, ax=ax, label=label, shrink=0.7)
    ax.set_title(title)
    return fig


def render_frame(
    traj, k: int, png, color: str = "speed", surface: bool = False, camera=None
) -> Path:
    """Draw frame `k` of an open `Trajectory` to `png`."""
    import matplotlib.pyplot as plt

    fig = draw(traj, k, color, surface, camera)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, bbox_inches="tight")
    plt.close(fig)
    return png


def render_video(
    traj,
    frames,
    mp4,
    color: str = "speed",
    surface: bool = False,
    camera=None,
    fps: int = 20,
    report=None,
) -> Path:
    """Write the chosen frames of an open `Trajectory` to an MP4 (imageio + ffmpeg), one video
    frame each, on one colour scale (the range over the chosen frames)."""
    import imageio.v2 as imageio
    import matplotlib.pyplot as plt

    values = [_values(traj.frame(k), traj.attrs, color)[0] for k in frames]
    fluid = ~traj.static
    pooled = np.concatenate([v[fluid] for v in values]) if fluid.any() else np.zeros(1)
    limits = (float(np.min(pooled)), float(np.max(pooled)) or 1.0)
    mp4 = Path(mp4)
    mp4.parent.mkdir(parents=True, exist_ok=True)
    tmp = mp4.with_name(mp4.name + ".tmp.mp4")
    shape = None
    with imageio.get_writer(
        tmp, fps=fps, codec="libx264", quality=7, macro_block_size=16
    ) as writer:
        for n, k in enumerate(frames):
            fig = draw(traj, k, color, surface, camera, limits)
            if shape is not None:
                fig.set_size_inches(*shape)
            fig.canvas.draw()
            shape = shape or tuple(fig.get_size_inches())
            image = np.asarray(fig.canvas.buffer_rgba())[:, :, :3]
            plt.close(fig)
            # libx264 wants even sizes: pad to a multiple of 16.
            h, w = image.shape[:2]
            image = np.pad(image, ((0, (-h) % 16), (0, (-w) % 16), (0, 0)), constant_values=255)
            writer.append_data(image)
            if report:
                report(n, k)
    tmp.replace(mp4)
    return mp4
