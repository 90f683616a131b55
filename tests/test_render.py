"""`jpbf render` with matplotlib: markers one spacing across at any image size, colour limits
robust to outliers or given, the image size and dpi asked, the title, the walls drawn, and
videos that play in simulated time. Bad options are one error line."""

import math

import numpy as np
import pytest

import jpbf
from jpbf import cli
from jpbf.viz.render import Style, colour_limits, draw, render_frame, video_timing


@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    # Saved every 2 steps of 0.004 s: 125 frames per simulated second.
    scene = jpbf.load("dam_break_2d", {"steps": 12, "output.save_every": 2})
    path = tmp_path_factory.mktemp("render") / "run.h5"
    jpbf.run(scene, path, progress=False)
    return path


def _pixels(fig):
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].astype(int)


def _to_pixel(fig, ax, xy):
    """Image (row, column) of data point `xy`."""
    x, y = ax.transData.transform(xy)
    return int(round(fig.canvas.get_width_height()[1] - y)), int(round(x))


@pytest.mark.parametrize("size", [(640, 400), (1600, 1000)])
def test_markers_one_spacing_across_tile_the_fluid_at_rest(run2d, size):
    """Discs one spacing across on a square lattice of that spacing cover π/4 of it: what
    the image shows inside the block at rest, at a small and a large image alike."""
    with jpbf.Trajectory(run2d) as traj:
        fig = draw(traj, 0, Style(size=size, dpi=100))
        x = traj.frame(0)["position"][~traj.static]
        spacing = float(traj.attrs["spacing"])
    ax = fig.axes[0]
    image = _pixels(fig)
    lo, hi = x.min(axis=0) + 2 * spacing, x.max(axis=0) - 2 * spacing
    (r0, c0), (r1, c1) = _to_pixel(fig, ax, (lo[0], hi[1])), _to_pixel(fig, ax, (hi[0], lo[1]))
    inside = image[r0:r1, c0:c1]
    assert inside.shape[0] > 20 and inside.shape[1] > 20
    # At rest every speed is 0: viridis' first colour, green 1 of 255 on white, so the green
    # channel's darkening is the covered fraction, antialiased edges included.
    covered = float(np.mean((255 - inside[:, :, 1]) / 254))
    assert covered == pytest.approx(math.pi / 4, abs=0.05)


def test_colour_limits_leave_outliers_out_or_follow_clim(run2d):
    speeds = np.r_[np.linspace(0.0, 1.0, 1001), 1e3]  # one particle flung away
    lo, hi = colour_limits(speeds)
    assert lo == pytest.approx(0.01, abs=2e-3) and hi == pytest.approx(0.99, abs=2e-3)
    assert colour_limits(np.zeros(10)) == (0.0, 1.0)  # a fluid at rest
    with jpbf.Trajectory(run2d) as traj:
        frame = traj.frame(-1)
        fluid = ~traj.static
        speed = np.linalg.norm(frame["velocity"][fluid], axis=1)
        auto = draw(traj, -1, Style(size=(400, 250)))
        fixed = draw(traj, -1, Style(size=(400, 250), clim=(0.2, 0.4)))

    def mapped(fig):
        return next(c for c in fig.axes[0].collections if c.get_array() is not None)

    np.testing.assert_allclose(mapped(auto).get_clim(), np.percentile(speed, [1, 99]), rtol=1e-6)
    assert mapped(fixed).get_clim() == (0.2, 0.4)
    assert fixed.axes[1].get_label() == "<colorbar>"
    assert (speed.min() < 0.2, speed.max() > 0.4) == (True, True)
    assert mapped(fixed).colorbar.extend == "both"  # the scale says it clips both ends


def test_png_has_the_size_asked_the_title_and_the_walls(run2d, tmp_path):
    import imageio.v3 as iio

    for size, dpi in (((640, 400), 80.0), ((900, 560), 200.0)):
        png = tmp_path / f"f{dpi:.0f}.png"
        argv = ["render", str(run2d), "--png", str(png), "--size", "x".join(map(str, size))]
        assert cli.main(argv + ["--dpi", str(dpi)]) == 0
        assert iio.imread(png).shape[:2] == size[::-1]
    with jpbf.Trajectory(run2d) as traj:
        style = Style(size=(800, 500), title="{scene}: frame {frame}, {time:.3f} s, step {step}")
        fig = draw(traj, 2, style)
        assert fig.axes[0].get_title() == "dam_break_2d: frame 2, 0.016 s, step 4"
        lo, hi = np.asarray(traj.attrs["domain_min"]), np.asarray(traj.attrs["domain_max"])
    image = _pixels(fig)
    ax = fig.axes[0]
    # The right and top walls are drawn dark where no particle is near them.
    for point in ((hi[0], 0.5 * (lo[1] + hi[1])), (0.5 * (lo[0] + hi[0]), hi[1])):
        row, column = _to_pixel(fig, ax, point)
        assert image[row - 1 : row + 2, column - 1 : column + 2].min() < 100


def test_video_timing_plays_in_simulated_time():
    assert video_timing(np.arange(11) * 0.02) == (1, pytest.approx(50.0))
    assert video_timing(np.arange(11) * 0.005) == (4, pytest.approx(50.0))  # 200/s: every 4th
    assert video_timing(np.arange(11) * 0.1, fps=24) == (1, 24.0)
    assert video_timing([0.0]) == (1, 20.0)  # one frame: no time to keep


def test_video_without_fps_plays_in_simulated_time(run2d, tmp_path):
    import imageio.v2 as imageio

    mp4 = tmp_path / "v.mp4"
    assert cli.main(["render", str(run2d), "--mp4", str(mp4), "--size", "320x208"]) == 0
    with jpbf.Trajectory(run2d) as traj:
        times = traj.series("time")
    saved_rate = 1.0 / float(times[1] - times[0])  # 125 frames per simulated second
    stride = math.ceil(saved_rate / 60)
    reader = imageio.get_reader(mp4)
    assert reader.get_meta_data()["fps"] == pytest.approx(saved_rate / stride, rel=1e-3)
    assert reader.count_frames() == len(range(0, len(times), stride))


@pytest.mark.parametrize(
    "option",
    [
        ["--clim", "1,0"],
        ["--clim", "a,b"],
        ["--size", "0x10"],
        ["--size", "big"],
        ["--dpi", "0"],
        ["--title", "{nope}"],
        ["--fps", "-1"],
    ],
)
def test_bad_render_options_are_one_error_line(run2d, tmp_path, capsys, option):
    png = tmp_path / "x.png"
    assert cli.main(["render", str(run2d), "--png", str(png), *option]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not png.exists()


def test_render_frame_writes_the_style_size(run2d, tmp_path):
    import imageio.v3 as iio

    with jpbf.Trajectory(run2d) as traj:
        png = render_frame(traj, 0, tmp_path / "a.png", Style(size=(333, 211), dpi=77))
    assert iio.imread(png).shape[:2] == (211, 333)


def test_3d_tick_labels_do_not_run_into_each_other(tmp_path):
    """A 3D run in a thin domain (0.6 × 0.3 × 0.06 m): on every axis the tick labels drawn
    do not overlap (they read "0.000.050.150.20.25" when each axis took six ticks)."""
    from matplotlib.transforms import Bbox

    raw = {
        "dim": 3,
        "steps": 2,
        "domain": {"min": [0.0, 0.0, 0.0], "max": [0.6, 0.3, 0.06]},
        "particles": {"spacing": 0.02},
        "fluid": [{"min": [0.0, 0.0, 0.0], "max": [0.2, 0.1, 0.06]}],
        "output": {"save_every": 2},
    }
    path = tmp_path / "thin.h5"
    jpbf.run(jpbf.validate(raw), path, progress=False)
    with jpbf.Trajectory(path) as traj:
        fig = draw(traj, 0, Style(size=(640, 400)))
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        boxes = [
            label.get_window_extent(renderer)
            for label in axis.get_ticklabels()
            if label.get_visible() and label.get_text()
        ]
        assert len(boxes) >= 2
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                overlap = Bbox.intersection(a, b)
                assert overlap is None or overlap.width * overlap.height < 1.0, axis


def test_implicit_bodies_are_drawn_where_their_motion_has_taken_them(tmp_path):
    """A static box is an implicit body (no particles): the picture draws it, filled grey, at
    the pose of the frame's time, and nothing where it was at the start."""
    scene = jpbf.validate(
        {
            "dim": 2,
            "steps": 20,
            "domain": {"min": [0.0, 0.0], "max": [1.0, 0.5]},
            "particles": {"spacing": 0.02},
            "fluid": [{"min": [0.0, 0.0], "max": [0.1, 0.1]}],
            "static": [{"name": "plate", "min": [0.5, 0.1], "max": [0.6, 0.2]}],
            "motion": [
                {"group": "plate", "keys": [{"t": 0.0}, {"t": 0.1, "translation": [0.1, 0.0]}]}
            ],
            "solver": {"dt": 0.005},
            "output": {"save_every": 20},
        }
    )
    path = tmp_path / "plate.h5"
    jpbf.run(scene, path, progress=False)
    with jpbf.Trajectory(path) as traj:
        assert not traj.frame(1)["position"].shape[0] > 25  # the plate has no particles
        fig = draw(traj, 1, Style(size=(800, 400), dpi=100))  # t = 0.1 s: moved by 0.1 m
    ax = fig.axes[0]
    pixels = _pixels(fig)
    inside_now = pixels[_to_pixel(fig, ax, (0.66, 0.15))]  # in the box at t = 0.1 only
    where_it_was = pixels[_to_pixel(fig, ax, (0.53, 0.15))]  # in the box at t = 0 only
    assert np.all(np.abs(inside_now - 209) <= 3), inside_now  # matplotlib's "0.82" grey
    assert np.all(where_it_was >= 250), where_it_was  # background
