import os
import signal
import subprocess
import sys
import time

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

import jpbf
from jpbf import cli
from jpbf.physics import walls


@pytest.fixture(scope="module")
def small_scene():
    raw = box_scene(2)
    raw["steps"] = 60
    return jpbf.validate(raw)


@pytest.fixture(scope="module")
def complete_run(small_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full.h5"
    summary = jpbf.run(small_scene, out, precision="float64", progress=False)
    return out, summary


def test_trajectory_layout(complete_run, small_scene):
    out, summary = complete_run
    with h5py.File(out, "r") as f:
        a = f.attrs
        assert a["format"] == "jpbf-trajectory" and a["format_version"] == 2
        assert a["jpbf_version"] == jpbf.__version__
        assert jpbf.validate(jpbf.scene.parse(a["scene"])).data == small_scene.data
        assert a["dim"] == 2 and a["dt"] == small_scene.dt and a["complete"]
        assert a["kernel_radius"] == small_scene.kernel_radius and a["rest_density"] == 1000.0
        n = f["particles/static"].shape[0]
        assert f["particles/static"].dtype == bool and f["particles/mass"].shape == (n,)
        frames = f["frames"]
        count = 1 + 60 // 10
        assert list(frames["step"][:]) == list(range(0, 61, 10))
        np.testing.assert_allclose(frames["time"][:], frames["step"][:] * small_scene.dt)
        assert frames["position"].shape == (count, n, 2) and frames["velocity"].shape == (
            count,
            n,
            2,
        )
        assert frames["density"].shape == (count, n)
        assert frames["density_error_mean"].shape == (count,) == frames["density_error_max"].shape
        assert summary.frames_written == count


def test_stored_density_is_the_sph_density_of_the_stored_positions(complete_run):
    out, _ = complete_run
    import reference

    data = jpbf.read(out)
    x, rho = data["position"][-1], data["density"][-1]
    d2 = np.sum((x[:, None] - x[None]) ** 2, -1)
    brute = np.sum(data["mass"][None] * reference.poly6(d2, data["attrs"]["kernel_radius"], 2), 1)
    # Plus the walls' ghost lattice (jpbf.physics.walls, tested against brute force in test_walls).
    built = jpbf.build(jpbf.validate(jpbf.scene.parse(data["attrs"]["scene"])))
    wall_fraction = jax.jit(walls.wall_fraction, static_argnums=1)  # one compilation
    brute = brute + 1000.0 * np.asarray(wall_fraction(jnp.asarray(x), built.config)[0])
    np.testing.assert_allclose(rho, brute, rtol=1e-10)
    # Every dataset comes back, the groups too: the scene's named boxes, masks over particles.
    assert data["groups"].keys() == built.groups.keys() and data["groups"]
    for name, mask in data["groups"].items():
        np.testing.assert_array_equal(mask, built.groups[name])
    fluid = ~data["static"]
    compression = np.maximum(brute[fluid] / 1000.0 - 1, 0)
    assert data["density_error_mean"][-1] == pytest.approx(compression.mean(), rel=1e-8)
    assert data["density_error_max"][-1] == pytest.approx(compression.max(), rel=1e-8)


def test_existing_output_is_never_overwritten_without_force(complete_run, small_scene, capsys):
    out, _ = complete_run
    before = out.read_bytes()
    with pytest.raises(FileExistsError):
        jpbf.run(small_scene, out, precision="float64", progress=False)
    code = cli.main(["run", "dam_break_2d", "--out", str(out)])
    assert code == 2 and "--force" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_a_file_another_run_is_writing_is_not_overwritten_even_with_force(
    complete_run, small_scene, tmp_path, capsys
):
    """HDF5 truncates a file it creates before it checks the file's lock: a second `--force`
    run on the path a running one writes destroyed the first run's frames and then failed.
    The second run must refuse, in one line, and leave the file whole."""
    from jpbf.io import Trajectory

    out = tmp_path / "busy.h5"
    out.write_bytes(complete_run[0].read_bytes())
    with Trajectory(out) as traj:
        before = np.asarray(traj.series("position"))
    holder = subprocess.Popen(  # a running writer: holds the file open to write, locked
        [
            sys.executable,
            "-c",
            f"import h5py, time; f = h5py.File({str(out)!r}, 'a'); print('open', flush=True); "
            "time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(jpbf.errors.TrajectoryError, match="being written by another run"):
            jpbf.run(small_scene, out, precision="float64", progress=False, force=True)
        code = cli.main(["run", "dam_break_2d", "--out", str(out), "--force", "--steps", "2"])
        err = capsys.readouterr().err
        assert code == 2 and "being written by another run" in err and len(err.splitlines()) == 1
    finally:
        holder.kill()
        holder.wait()
    with Trajectory(out) as traj:  # every frame still there (the holder's open flag aside)
        np.testing.assert_array_equal(np.asarray(traj.series("position")), before)


def test_a_damaged_trajectory_is_one_error_line(complete_run, tmp_path, capsys):
    """A file whose metadata is damaged (h5py raises RuntimeError reading it, not OSError)."""
    out = tmp_path / "damaged.h5"
    data = bytearray(complete_run[0].read_bytes())
    heap = data.find(b"HEAP")  # the root group's local heap: its names become unreadable
    data[heap : heap + 4] = b"XXXX"
    out.write_bytes(bytes(data))
    code = cli.main(["info", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err


def test_info_and_render(complete_run, tmp_path, capsys):
    out, _ = complete_run
    assert cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "complete    True" in text and "frames      7" in text
    png = tmp_path / "frame.png"
    assert cli.main(["render", str(out), "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert cli.main(["render", str(out), "--frame", "99", "--png", str(tmp_path / "no.png")]) == 2


def _interrupt_at_append(monkeypatch, n):
    """Make the n-th frame write raise KeyboardInterrupt (as Ctrl-C would, mid-run)."""
    append = jpbf.TrajectoryWriter.append
    calls = {"n": 0}

    def interrupting(self, frame):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        append(self, frame)

    monkeypatch.setattr(jpbf.TrajectoryWriter, "append", interrupting)
    return lambda: monkeypatch.setattr(jpbf.TrajectoryWriter, "append", append)


def _run_interrupted(monkeypatch, scene, out, at: int):
    """Run `scene` into `out` (float64) with the `at`-th frame write interrupted."""
    restore = _interrupt_at_append(monkeypatch, at)
    with pytest.raises(KeyboardInterrupt):
        jpbf.run(scene, out, precision="float64", progress=False)
    restore()


def test_interrupted_run_resumes_to_the_uninterrupted_result(
    complete_run, small_scene, tmp_path, monkeypatch
):
    full, _ = complete_run
    out = tmp_path / "part.h5"
    _run_interrupted(monkeypatch, small_scene, out, at=4)
    partial = jpbf.read(out)
    assert partial["attrs"]["complete"] == False and list(partial["step"]) == [0, 10, 20]  # noqa: E712
    jpbf.run(small_scene, out, precision="float64", progress=False, resume=True)
    resumed, reference = jpbf.read(out), jpbf.read(full)
    assert resumed["attrs"]["complete"]
    assert list(resumed["step"]) == list(reference["step"])
    for name in ("position", "velocity", "density"):
        np.testing.assert_array_equal(resumed[name], reference[name])


def test_a_resumed_run_s_summary_covers_the_whole_run(
    complete_run, small_scene, tmp_path, monkeypatch
):
    """The density errors a resumed run reports are over all its frames, as the
    uninterrupted run's are, not over the resumed part alone."""
    _, reference = complete_run
    out = tmp_path / "part.h5"
    _run_interrupted(monkeypatch, small_scene, out, at=4)
    resumed = jpbf.run(small_scene, out, precision="float64", progress=False, resume=True)
    assert resumed.density_error_mean == pytest.approx(reference.density_error_mean, rel=1e-12)
    assert resumed.density_error_max == reference.density_error_max


def test_a_run_killed_before_its_first_frame_resumes_from_the_start(
    complete_run, small_scene, tmp_path, monkeypatch
):
    """A file that holds no frame yet (the run was killed while compiling) is finished by
    --resume from step 0, to the uninterrupted run's frames."""
    full, _ = complete_run
    out = tmp_path / "empty.h5"
    _run_interrupted(monkeypatch, small_scene, out, at=1)
    assert len(jpbf.read(out)["step"]) == 0
    jpbf.run(small_scene, out, precision="float64", progress=False, resume=True)
    resumed, reference = jpbf.read(out), jpbf.read(full)
    assert resumed["attrs"]["complete"]
    assert list(resumed["step"]) == list(reference["step"])
    np.testing.assert_array_equal(resumed["position"], reference["position"])


def test_resume_refuses_another_scene(small_scene, tmp_path, monkeypatch):
    out = tmp_path / "other.h5"
    raw = box_scene(2)
    raw["steps"] = 60
    raw["solver"]["iterations"] = 2
    _run_interrupted(monkeypatch, jpbf.validate(raw), out, at=3)
    with pytest.raises(jpbf.TrajectoryError, match="another scene"):
        jpbf.run(small_scene, out, precision="float64", progress=False, resume=True)


def _cli(*args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "jpbf.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


# SIGINT takes the same handler as SIGTERM: it runs in `make test-slow`.
@pytest.mark.parametrize(
    "sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM, signal.SIGKILL]
)
def test_killed_cli_run_leaves_a_readable_file_that_resumes(tmp_path, sig):
    out = tmp_path / "killed.h5"
    args = ["run", "dam_break_2d", "--steps", "250", "--out", str(out)]
    proc = _cli(*args)
    deadline = time.time() + 240
    seen = ""
    while time.time() < deadline:  # wait for the progress line of step 50 (a few frames in)
        line = proc.stderr.readline()
        seen += line
        if line.startswith("step ") and int(line.split()[1].split("/")[0]) >= 50:
            break
        if proc.poll() is not None:
            break
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if sig == signal.SIGKILL:  # no handler runs: the file holds what the last flush wrote
        assert proc.returncode == -signal.SIGKILL
    else:
        assert proc.returncode == 128 + sig, seen + err  # 130 for SIGINT, 143 for SIGTERM
        assert f"interrupted ({signal.Signals(sig).name})" in err
    info = subprocess.run(
        [sys.executable, "-m", "jpbf.cli", "info", str(out)], capture_output=True, text=True
    )
    assert info.returncode == 0 and "complete    False" in info.stdout
    partial = jpbf.read(out)
    if sig != signal.SIGKILL:  # the file says what stopped it
        assert partial["attrs"]["error"] == f"interrupted: {signal.Signals(sig).name}"
    assert 50 <= partial["step"][-1] < 250
    done = subprocess.run(
        [sys.executable, "-m", "jpbf.cli", *args[:-2], "--resume", str(out)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    final = jpbf.read(out)
    assert final["attrs"]["complete"] and final["step"][-1] == 250
    np.testing.assert_array_equal(final["position"][: len(partial["step"])], partial["position"])


def test_half_written_frame_is_not_counted_and_resume_trims_it(complete_run, tmp_path, small_scene):
    import shutil

    out = tmp_path / "torn.h5"
    shutil.copy(complete_run[0], out)
    with h5py.File(out, "a") as f:
        f.attrs["complete"] = False
        f.attrs["steps"] = 80
        frames = f["frames"]
        k = frames["step"].shape[0]
        for name in frames:  # a frame interrupted after every resize, before `step` was set
            frames[name].resize(k + 1, axis=0)
    with jpbf.Trajectory(out) as traj:
        assert traj.n_frames == k
    writer = jpbf.TrajectoryWriter.reopen(out)
    assert writer.file["frames/position"].shape[0] == k and writer.last_frame()[0] == 60
    writer.finish(complete=False)


def test_cli_output_that_cannot_be_written_is_one_error_line(tmp_path, capsys):
    target = tmp_path / "a_directory.h5"
    target.mkdir()
    code = cli.main(
        ["run", "dam_break_2d", "--steps", "1", "--out", str(target), "--force", "--quiet"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:")


@pytest.fixture(scope="module")
def bad_files(complete_run, tmp_path_factory):
    """Damaged, foreign and misplaced inputs, made from a good trajectory."""
    import shutil

    d = tmp_path_factory.mktemp("bad")
    good = complete_run[0]
    (d / "malformed.toml").write_text("dim = 2\n[domain\n")
    (d / "unknown.toml").write_text("dim = 2\nsteps = 3\nfoo = 1\n")
    (d / "wrongtype.toml").write_text('dim = "two"\n')
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00garbage")
    (d / "notes.txt").write_text("not HDF5")
    (d / "empty.h5").write_bytes(b"")
    (d / "dir.h5").mkdir()
    (d / "dir.toml").mkdir()
    (d / "afile").write_text("x")
    data = good.read_bytes()
    (d / "truncated.h5").write_bytes(data[: len(data) // 2])
    with h5py.File(d / "foreign.h5", "w") as f:
        f["x"] = 1

    def altered(name, change):
        shutil.copy(good, d / name)
        with h5py.File(d / name, "a") as f:
            change(f)

    altered("v1.h5", lambda f: f.attrs.__setitem__("format_version", 1))
    altered("vtext.h5", lambda f: f.attrs.__setitem__("format_version", "one"))
    altered("nomass.h5", lambda f: f.__delitem__("particles/mass"))

    def reshape(f):
        del f["frames/position"]
        f["frames/position"] = np.zeros((3, 2))

    altered("reshaped.h5", reshape)
    return d


# (argv with {d} for the folder of bad files and {good} a good trajectory, stderr part)
BAD_INPUT = [
    (["run", "no_such_scene"], "no built-in scene"),
    (["run", "{d}/malformed.toml"], "malformed TOML"),
    (["run", "{d}/unknown.toml"], "unknown key 'foo'"),
    (["run", "{d}/wrongtype.toml"], "must be an integer"),
    (["run", "{d}/binary.toml"], "cannot read scene file"),
    (["run", "{d}/missing.toml"], "not found"),
    (["run", "{d}/dir.toml"], "is a directory"),
    (["run", "dam_break_2d", "--set", "domain.min=[0]"], "must have 2 components"),
    (["run", "dam_break_2d", "--set", "solver.iterations=four"], "must be an integer"),
    (["run", "dam_break_2d", "--set", "solver.iteratons=4"], "did you mean 'iterations'"),
    (["run", "dam_break_2d", "--set", "fluid.3.min=[0,0]"], "no entry 3"),
    (["run", "dam_break_2d", "--set", "novalue"], "KEY=VALUE"),
    (["run", "dam_break_2d", "--steps", "-3"], "must be positive"),
    (["run", "dam_break_2d", "--steps", "many"], "invalid int"),
    (["run", "dam_break_2d", "--set", "particles.spacing=1e-7"], "would seed"),
    (
        [
            "run",
            "dam_break_2d",
            "--set",
            "domain.min=[1e4,1e4]",
            "--set",
            "domain.max=[10001.0,10001.0]",
            "--set",
            "fluid.0.min=[1e4,1e4]",
            "--set",
            "fluid.0.max=[10000.25,10000.5]",
        ],
        "float64",
    ),
    (["run", "dam_break_2d", "--out", "{d}/dir.h5"], "is a directory"),
    (["run", "dam_break_2d", "--out", "{d}/afile/x.h5"], "cannot make the directory"),
    (["run", "dam_break_2d", "--resume", "{d}/missing.h5"], "not found"),
    (["run", "dam_break_2d", "--resume", "{d}/notes.txt"], "not a readable HDF5 file"),
    (["run", "dam_break_2d", "--resume", "{good}"], "another scene"),
    (["run", "dam_break_2d", "--resume", "{d}/truncated.h5"], "not a readable HDF5 file"),
    (["info", "{d}/missing.h5"], "not found"),
    (["info", "{d}"], "is a directory"),
    (["info", "{d}/notes.txt"], "not a readable HDF5 file"),
    (["info", "{d}/empty.h5"], "not a readable HDF5 file"),
    (["info", "{d}/truncated.h5"], "not a readable HDF5 file"),
    (["info", "{d}/foreign.h5"], "not a jpbf trajectory"),
    (["info", "{d}/v1.h5"], "format version 1"),
    (["info", "{d}/vtext.h5"], "format version one"),
    (["info", "{d}/nomass.h5"], "lacks /particles/mass"),
    (["info", "{d}/reshaped.h5"], "damaged"),
    (["render", "{d}/reshaped.h5", "--png", "{d}/r.png"], "damaged"),
    (["render", "{d}/truncated.h5", "--png", "{d}/r.png"], "not a readable HDF5 file"),
    (["render", "{good}", "--png", "{d}/r.txt"], "must end in .png"),
    (["render", "{good}", "--png", "{d}/dir.h5", "--force"], "is a directory"),
    (["render", "{good}", "--png", "{d}/afile/r.png"], "cannot make the directory"),
    (["render", "{good}", "--frame", "99", "--png", "{d}/r.png"], "out of range"),
    (["render", "{good}", "--surface", "--png", "{d}/r.png"], "this trajectory is 2D"),
    (["render", "{good}", "--camera", "10", "--png", "{d}/r.png"], "--camera expects ELEV,AZIM"),
    (["scenes", "show", "no_such_scene"], "no built-in scene"),
    (
        [
            "fit",
            "{d}/missing.h5",
            "--scene",
            "dam_break_2d",
            "--params",
            "physics.viscosity",
            "--out",
            "{d}/f.json",
        ],
        "not found",
    ),
    (
        [
            "fit",
            "{good}",
            "--scene",
            "dam_break_2d",
            "--params",
            "physics.viscosity",
            "--out",
            "{d}/afile/f.json",
        ],
        "cannot make the directory",
    ),  # refused before fitting
    (
        [
            "fit",
            "{good}",
            "--scene",
            "dam_break_2d",
            "--params",
            "physics.viscosity",
            "--out",
            "{d}/dir.h5",
            "--force",
        ],
        "is a directory",
    ),
    (
        [
            "fit",
            "{d}/foreign.h5",
            "--scene",
            "dam_break_2d",
            "--params",
            "physics.viscosity",
            "--out",
            "{d}/f.json",
        ],
        "not a jpbf trajectory",
    ),
]


@pytest.mark.parametrize(
    "argv, expected",
    BAD_INPUT,
    ids=[" ".join(a[:2]) + f" [{i}]" for i, (a, _) in enumerate(BAD_INPUT)],
)
def test_bad_input_is_one_error_line_and_exit_2(bad_files, complete_run, capsys, argv, expected):
    argv = [a.format(d=bad_files, good=complete_run[0]) for a in argv]
    before = sorted(p.name for p in bad_files.iterdir())
    code = cli.main(argv)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error:"), captured.err
    assert expected in lines[0]
    assert "iteration" not in captured.out  # refused before any work
    assert sorted(p.name for p in bad_files.iterdir()) == before  # nothing written or removed


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_output_directory_without_permission_is_one_error_line(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    code = cli.main(
        ["run", "dam_break_2d", "--steps", "1", "--out", str(locked / "x.h5"), "--quiet"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "permission denied" in err[0]


def test_the_command_keeps_its_compiled_programs_and_a_second_run_is_the_same(
    tmp_path, monkeypatch
):
    # Two runs of one scene through the command, sharing a compilation cache: the first
    # writes its programs there, the second (which loads them) writes the same trajectory
    # to the bit. JPBF_CACHE_DIR=off turns the cache off.
    raw = box_scene(2, steps=20)
    scene = tmp_path / "scene.toml"
    scene.write_text(jpbf.scene.dump_toml(raw))
    cache = tmp_path / "cache"

    def run(out, where):
        env = {**os.environ, "JPBF_CACHE_DIR": str(where)}
        args = ["run", str(scene), "--out", str(out), "--quiet"]
        done = subprocess.run(
            [sys.executable, "-m", "jpbf.cli", *args], env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        return jpbf.read(out)

    first = run(tmp_path / "a.h5", cache)
    kept = sorted(p.name for p in cache.iterdir())
    assert any(name.startswith("jit_held_chunk") for name in kept), kept
    second = run(tmp_path / "b.h5", cache)
    np.testing.assert_array_equal(second["position"], first["position"])
    np.testing.assert_array_equal(second["velocity"], first["velocity"])
    assert sorted(p.name for p in cache.iterdir()) == kept
    monkeypatch.setenv("JPBF_CACHE_DIR", "off")
    assert cli.compilation_cache_dir() is None
    monkeypatch.delenv("JPBF_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.compilation_cache_dir() == str(tmp_path / "jpbf" / "xla")
