"""Pictures of trajectory frames (matplotlib, headless): PNG stills and MP4 videos.

Fluid particles are coloured by speed or density (ρ/ρ0) on one colour scale for the whole
video: its 1st to 99th percentile over the frames drawn, so that a few fast particles do not
wash the rest out (arrows on the colour bar say the scale clips), or the limits given. Static
particles are grey (in 3D faint, so the fluid inside a container shows), particles a scene
event has disabled are not drawn, and the domain's walls are outlined. A marker is one
particle spacing across at the scale the view draws the domain, so a fluid at rest reads as a
continuum at any image size. With `surface=True` (3D), the fluid's surface from
`jpbf.io.surface.reconstruct` is drawn instead of the fluid particles, shaded by its normals.
The camera (3D) is matplotlib's elevation/azimuth in degrees, y up.

Videos play in simulated time unless a frame rate is given: a trajectory saved every 0.02 s
plays at 50 fps, and one saved more often than `MAX_FPS` allows plays every n-th frame.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

DEFAULT_CAMERA = (22.0, -60.0)
DEFAULT_TITLE = "{scene}  t = {time:.3f} s  (step {step})"
CLIP_PERCENTILES = (1.0, 99.0)
MAX_FPS = 60.0


@dataclasses.dataclass(frozen=True)
class Style:
    """How a frame is drawn.

    Attributes:
      color: "speed" or "density" (ρ/ρ0).
      surface: draw the fluid's surface instead of its particles (3D).
      camera: (elevation, azimuth) in degrees (3D); None: `DEFAULT_CAMERA`.
      clim: colour limits (low, high); None: `CLIP_PERCENTILES` of the values drawn.
      size: image size in pixels (width, height).
      dpi: pixels per inch: the size of text and lines against the image.
      title: a format string of {scene}, {time}, {step} and {frame}; None: `DEFAULT_TITLE`.
    """

    color: str = "speed"
    surface: bool = False
    camera: tuple[float, float] | None = None
    clim: tuple[float, float] | None = None
    size: tuple[int, int] = (1280, 800)
    dpi: float = 150.0
    title: str | None = None


def _values(frame, attrs, color):
    if color == "speed":
        return np.linalg.norm(frame["velocity"], axis=1), "speed (m/s)"
    if color == "density":
        return frame["density"] / attrs["rest_density"], "ρ/ρ0"
    raise ValueError(f"color must be 'speed' or 'density', got {color!r}")


def colour_limits(values) -> tuple[float, float]:
    """`CLIP_PERCENTILES` of `values`, widened where they would be one number."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(values, CLIP_PERCENTILES))
    if hi <= lo:  # one value: a range about it (0 to 1 for a fluid at rest)
        return (lo - 0.5 * abs(lo), hi + 0.5 * abs(hi)) if hi else (0.0, 1.0)
    return lo, hi


def title_text(template: str | None, attrs, frame, k: int) -> str:
    """The title of frame `k`: `template` (see `Style.title`) filled in."""
    return (template or DEFAULT_TITLE).format(
        scene=attrs.get("scene_name", ""),
        time=float(frame["time"]),
        step=int(frame["step"]),
        frame=k,
    )


def video_timing(times, fps: float | None = None) -> tuple[int, float]:
    """(stride, fps) of a video of frames at simulated `times`: with `fps` given, every frame
    at that rate; else the rate that plays in simulated time, every `stride`-th frame where
    that rate would pass `MAX_FPS`."""
    if fps is not None:
        return 1, float(fps)
    gaps = np.diff(np.asarray(times, np.float64))
    gaps = gaps[gaps > 0]
    if gaps.size == 0:
        return 1, 20.0
    real_time = 1.0 / float(np.median(gaps))
    stride = max(1, math.ceil(real_time / MAX_FPS - 1e-9))
    return stride, real_time / stride


def _box_edges(lo, hi):
    """The 12 edges of the box [lo, hi] (3D) as pairs of corners, or its 4 sides (2D)."""
    dim = len(lo)
    corners = np.array(
        [[(hi if (c >> d) & 1 else lo)[d] for d in range(dim)] for c in range(2**dim)]
    )
    return [
        (corners[a], corners[b])
        for a in range(2**dim)
        for b in range(a + 1, 2**dim)
        if bin(a ^ b).count("1") == 1
    ]


def _points_per_metre(ax, dim, centre, extent):
    """Screen points per metre of the view at `centre` (drawn figure): in 3D, the scale of
    lengths across the line of sight, from the projected axes (the squared projections of
    three orthonormal vectors sum to twice the squared scale)."""
    fig = ax.figure
    to_points = 72.0 / fig.dpi
    if dim == 2:
        (x0, _), (x1, _) = ax.transData.transform([[0.0, 0.0], [1.0, 0.0]])
        return abs(x1 - x0) * to_points
    from mpl_toolkits.mplot3d import proj3d

    projection = ax.get_proj()

    def screen(p):
        x, y, _ = proj3d.proj_transform(p[0], p[2], p[1], projection)  # y up
        return ax.transData.transform((x, y))

    step = 1e-3 * extent
    origin = screen(centre)
    squared = sum(float(np.sum((screen(centre + step * e) - origin) ** 2)) for e in np.eye(3))
    return math.sqrt(squared / 2.0) / step * to_points


def _axis_ticks(ax, extents) -> None:
    """Ticks on a 3D axes' x, y, z at round numbers, fewer on a short axis (its share of the
    longest): six on the longest, two at least, so that a thin axis's labels do not run
    into each other."""
    from matplotlib.ticker import MaxNLocator

    longest = float(np.max(extents))
    for axis, extent in zip((ax.xaxis, ax.yaxis, ax.zaxis), extents):
        bins = max(2, int(round(5 * float(extent) / longest)))
        axis.set_major_locator(MaxNLocator(bins, steps=[1, 2, 2.5, 5, 10]))


def draw(traj, k: int, style: Style = Style(), limits=None, surface_method: str = "sph"):
    """A matplotlib Figure of frame `k` of an open `Trajectory`; `limits` (colour) override
    `style.clim` (a video passes its own)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jpbf.io.surface import flags
    from jpbf.viz.bodies import shapes_at

    frame = traj.frame(k)
    attrs = traj.attrs
    static, active = flags(traj, float(frame["time"]))
    x = frame["position"]
    value, label = _values(frame, attrs, style.color)
    fluid = ~static & active
    static = static & active
    dim = int(attrs["dim"])
    limits = limits or style.clim or colour_limits(value[fluid])
    width, height = style.size
    fig = plt.figure(figsize=(width / style.dpi, height / style.dpi), dpi=style.dpi)
    fig.set_layout_engine("constrained")
    if "domain_min" in attrs:
        lo, hi = np.asarray(attrs["domain_min"], float), np.asarray(attrs["domain_max"], float)
    else:
        lo, hi = x.min(axis=0), x.max(axis=0)
    colour = dict(cmap="viridis", vmin=limits[0], vmax=limits[1], linewidths=0)
    scatters, sc = [], None
    shapes = shapes_at(attrs, float(frame["time"]), step=2)
    if dim == 2:
        ax = fig.add_subplot(111)
        for a, b in _box_edges(lo, hi):
            ax.plot(*np.c_[a, b], color="0.25", lw=1.2, solid_capstyle="projecting")
        for polygons in shapes:  # implicit bodies: filled where closed, their outline drawn
            for polygon in polygons:
                if np.allclose(polygon[0], polygon[-1]) or len(polygon) == 4:
                    ax.fill(*polygon.T, color="0.82", zorder=0.5, lw=0)
                ax.plot(*np.r_[polygon, polygon[:1]].T, color="0.45", lw=0.8, zorder=0.6)
        scatters.append(ax.scatter(*x[static].T, c="0.6", marker="s", linewidths=0))
        sc = ax.scatter(*x[fluid].T, c=value[fluid], **colour)
        scatters.append(sc)
        margin = 0.02 * float(np.max(hi - lo))
        ax.set_xlim(lo[0] - margin, hi[0] + margin)
        ax.set_ylim(lo[1] - margin, hi[1] + margin)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    else:
        ax = fig.add_subplot(111, projection="3d")
        # matplotlib's z axis is up: show the scene's y (gravity) as up.
        order = [0, 2, 1]
        for a, b in _box_edges(lo, hi):
            ax.plot(*np.c_[a, b][order], color="0.25", lw=0.8)
        scatters.append(
            ax.scatter(*x[static][:, order].T, c="0.45", alpha=0.12, linewidths=0, depthshade=False)
        )
        if shapes:  # implicit bodies: their surfaces, grey and see-through
            from mpl_toolkits.mplot3d.art3d import Poly3DCollection

            for vertices, faces in shapes:
                ax.add_collection3d(
                    Poly3DCollection(
                        vertices[faces][:, :, order], facecolors=(0.55, 0.55, 0.55, 0.12), lw=0
                    )
                )
        if style.surface and fluid.any():
            from mpl_toolkits.mplot3d.art3d import Poly3DCollection

            from jpbf.io.surface import reconstruct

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
            sc = ax.scatter(*x[fluid][:, order].T, c=value[fluid], **colour)
            scatters.append(sc)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_zlabel("y (m)")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[2], hi[2])
        ax.set_zlim(lo[1], hi[1])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-3)[order])
        _axis_ticks(ax, (hi - lo)[order])
        elev, azim = style.camera or DEFAULT_CAMERA
        ax.view_init(elev=elev, azim=azim)
    if sc is not None:
        shown = value[fluid]
        extend = {
            (False, False): "neither",
            (True, False): "min",
            (False, True): "max",
            (True, True): "both",
        }[(bool(np.any(shown < limits[0])), bool(np.any(shown > limits[1])))]
        fig.colorbar(sc, ax=ax, label=label, shrink=0.7, extend=extend)
    ax.set_title(title_text(style.title, attrs, frame, k))
    # A marker one spacing across at the scale the layout gives the domain (at least half a
    # point, so that a far view still shows its particles).
    fig.canvas.draw()
    diameter = float(attrs["spacing"]) * _points_per_metre(
        ax, dim, 0.5 * (lo + hi), float(np.max(hi - lo))
    )
    for scatter in scatters:
        scatter.set_sizes([max(diameter, 0.5) ** 2])
    return fig


def _image(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3]


def render_frame(traj, k: int, png, style: Style = Style()) -> Path:
    """Draw frame `k` of an open `Trajectory` to `png`, `style.size` pixels."""
    import matplotlib.pyplot as plt

    fig = draw(traj, k, style)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=style.dpi)
    plt.close(fig)
    return png


def render_video(traj, frames, mp4, style: Style = Style(), fps: float = 20.0, report=None) -> Path:
    """Write the chosen frames of an open `Trajectory` to an MP4 (imageio + ffmpeg) at `fps`,
    one video frame each, on one colour scale: `style.clim`, or the percentiles over all the
    chosen frames. `video_timing` picks frames and rate that play in simulated time."""
    import imageio.v2 as imageio
    import matplotlib.pyplot as plt

    limits = style.clim
    if limits is None:
        fluid = ~traj.static
        values = [_values(traj.frame(k), traj.attrs, style.color)[0][fluid] for k in frames]
        limits = colour_limits(np.concatenate(values) if values else np.zeros(1))
    mp4 = Path(mp4)
    mp4.parent.mkdir(parents=True, exist_ok=True)
    tmp = mp4.with_name(mp4.name + ".tmp.mp4")
    with imageio.get_writer(
        tmp, fps=fps, codec="libx264", quality=7, macro_block_size=16
    ) as writer:
        for n, k in enumerate(frames):
            fig = draw(traj, k, style, limits)
            image = _image(fig)
            plt.close(fig)
            # libx264 wants sizes in whole macro blocks: pad to a multiple of 16.
            h, w = image.shape[:2]
            image = np.pad(image, ((0, (-h) % 16), (0, (-w) % 16), (0, 0)), constant_values=255)
            writer.append_data(image)
            if report:
                report(n, k)
    tmp.replace(mp4)
    return mp4
