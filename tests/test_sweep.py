"""Batched sweeps: members equal their own runs, padding is inert, failures stay with their
member."""

import json
import os
import subprocess
import sys
import textwrap

import h5py
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

import jpbf
from jpbf import scene as sc
from jpbf.studies import sweep

STEPS, EVERY = 20, 10


def solo(scene):
    """A member run on its own: the reference for the batched one."""
    built = jpbf.build(scene, dtype="float64")
    sim = jpbf.simulator_for(built.config)
    frames = list(sim.frames(built.params, built.state, scene.steps, scene.save_every))
    return frames[-1].state, frames


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    raw = box_scene(2, spacing=0.025)
    raw["steps"] = STEPS
    raw["output"] = {"save_every": EVERY}
    path = tmp_path_factory.mktemp("sweep") / "box.toml"
    path.write_text(sc.dump_toml(raw))
    return str(path)


def test_grid_parsing_and_members():
    grid = sweep.parse_grid(["solver.iterations=1,2", "physics.gravity=[0,-9.81],[1.5,-9.81]"])
    assert grid == [("solver.iterations", [1, 2]), ("physics.gravity", [[0, -9.81], [1.5, -9.81]])]
    assert len(sweep.members(grid)) == 4
    assert sweep.members(grid)[1] == {"solver.iterations": 1, "physics.gravity": [1.5, -9.81]}
    for bad in (["solver.dt"], ["=1,2"], ["solver.dt=1", "solver.dt=2"]):
        with pytest.raises(sc.SceneError):
            sweep.parse_grid(bad)


def test_batched_members_equal_their_own_runs_and_padding_is_inert(scene_file):
    # Viscosity values (non-zero: 0 switches XSPH off, another Config) share one compilation;
    # the second fluid box has fewer particles, so that member is padded with inert entries to
    # the group's size.
    grid = sweep.parse_grid(["physics.viscosity=0.05,0.2", "fluid.0.max=[0.2,0.2],[0.2,0.15]"])
    results = sweep.sweep(scene_file, grid, precision="float64")
    assert [r.status for r in results] == ["ok"] * 4
    assert len({r.group for r in results}) == 1
    counts = {r.particles for r in results}
    assert len(counts) == 2
    for r in results:
        final, frames = solo(sc.load(scene_file, r.values))
        n = final.position.shape[0]
        np.testing.assert_allclose(r.final_state.position[:n], final.position, atol=1e-10)
        np.testing.assert_allclose(r.final_state.velocity[:n], final.velocity, atol=1e-9)
        # The pads never moved and carry no mass.
        pads = np.asarray(r.final_state.static)[n:]
        assert pads.all() and np.all(np.asarray(r.final_state.mass)[n:] == 0)
        assert r.density_error_mean == pytest.approx(
            np.mean([f.density_error_mean for f in frames]), rel=1e-6
        )
        assert r.steps == STEPS and r.wall_seconds_per_simulated_second > 0
    # Viscosity changed the outcome (a sweep that ignored its values would fail here).
    assert not np.allclose(results[0].final_state.position, results[2].final_state.position)


def test_a_failed_member_is_marked_and_the_others_go_on(scene_file):
    built = jpbf.build(sc.load(scene_file), dtype="float64")
    params = [built.params, built.params.replace(dt=jnp.nan), built.params.replace(viscosity=0.1)]
    outs = sweep.run_group(built.config, params, [built.state] * 3, STEPS, EVERY)
    assert [o["status"] for o in outs] == ["ok", "non_finite", "ok"]
    assert outs[1]["failed_step"] == 1
    assert np.isnan(outs[1]["density_error_mean"]) and np.isfinite(outs[0]["density_error_mean"])
    good, _ = solo(sc.load(scene_file))
    np.testing.assert_allclose(outs[0]["final_state"].position, good.position, atol=1e-10)
    # The failed member keeps its last finite state.
    assert np.all(np.isfinite(outs[1]["final_state"].position))


def test_front_error_against_an_exact_curve():
    data = np.array([[0.5, 1.4], [1.0, 1.8], [2.0, 2.6], [9.0, 9.0]])
    a, g, dt = 0.1, 9.81, 0.01
    scale = np.sqrt(2 * g / a)
    steps = np.arange(1, 30)
    T = steps * dt * scale
    x = a * (1 + 0.8 * T)  # Z = 1 + 0.8 T: hits the first three points exactly ...
    front = np.stack([steps, x], 1)
    assert sweep.front_error(front, dt, a, g, 0.0, data[:3]) == pytest.approx(0.0, abs=1e-12)
    # ... and a shifted curve is off by the shift; points past the far wall are left out.
    assert sweep.front_error(front + [0, 0.05 * a], dt, a, g, 0.0, data) == pytest.approx(
        0.05, rel=1e-9
    )
    assert np.isnan(
        sweep.front_error(front, dt, a, g, 0.0, data, x_end=a * 1.3)
    )  # wall before any point


def test_jpbf_sweep_writes_one_row_per_member(scene_file, tmp_path, capsys):
    from jpbf import cli

    out = tmp_path / "sweep"
    args = [
        "sweep",
        scene_file,
        "--grid",
        "solver.iterations=1,3",
        "--grid",
        "solver.dt=0.004,0.008",
        "--reference",
        "solver.iterations=12",
        "--precision",
        "float64",
        "--quiet",
        "--out",
        str(out),
    ]
    assert cli.main(args) == 0, capsys.readouterr().err
    text = (out / "sweep.csv").read_text().splitlines()
    assert text[0].startswith("member,solver.iterations,solver.dt,group,status")
    assert len(text) == 5
    with h5py.File(out / "sweep.h5") as f:
        assert f.attrs["format"] == "jpbf-sweep"
        assert list(f["solver.iterations"][:]) == [1, 1, 3, 3]
        assert [s.decode() for s in f["status"][:]] == ["ok"] * 4
        err = f["density_error_mean"][:]
        dist = f["reference_distance"][:]
        groups = f["group"][:]
    assert list(groups) == [0, 0, 1, 1]  # iterations change the Config; dt is a traced value
    assert err[2] < err[0] and err[3] < err[1]  # more iterations, less compression
    assert np.all(np.isfinite(dist[[0, 2]]))  # same dt as the reference (the scene's own)
    assert np.all(np.isnan(dist[[1, 3]]))  # other dt, other end time (fixed steps): not compared
    # Never overwritten without --force; bad keys are one-line errors.
    assert cli.main(args) == 2
    assert "pass --force" in capsys.readouterr().err
    assert (
        cli.main(
            ["sweep", scene_file, "--grid", "solver.iteratons=1", "--out", str(tmp_path / "x")]
        )
        == 2
    )
    assert "did you mean" in capsys.readouterr().err
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    assert cli.main(["sweep", scene_file, "--grid", "solver.dt=0.004", "--out", str(a_file)]) == 2
    assert "is a file" in capsys.readouterr().err and a_file.read_text() == "keep me"
    for bad in ("solver.dt", "solver.dt=-1", "solver.dt=abc", "fluid.5.max=[1,1]"):
        assert cli.main(["sweep", scene_file, "--grid", bad, "--out", str(tmp_path / "y")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "y").exists() or not any((tmp_path / "y").iterdir())


@pytest.mark.skipif(sys.platform == "win32", reason="XLA host device flag")
def test_sharded_across_four_host_devices_equals_one_device(scene_file, tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(
        textwrap.dedent(f"""
        import json, jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        from jpbf.studies import sweep
        from jpbf import scene as sc
        import jpbf
        assert len(jax.devices()) == 4
        built = jpbf.build(sc.load({scene_file!r}), dtype="float64")
        params = [built.params.replace(viscosity=v) for v in (0.0, 0.05, 0.1)]
        placed = sweep._shard(jpbf.simulate.rollout.stack(params + params[:1]), jax.devices())
        devices = len(placed.viscosity.sharding.device_set)
        four = sweep.run_group(built.config, params, [built.state] * 3, {STEPS}, {EVERY})
        one = sweep.run_group(
            built.config, params, [built.state] * 3, {STEPS}, {EVERY}, devices=jax.devices()[:1]
        )
        diff = max(
            float(np.max(np.abs(a["final_state"].position - b["final_state"].position)))
            for a, b in zip(four, one)
        )
        print(json.dumps(
            {{"devices": devices, "diff": diff, "status": [o["status"] for o in four]}}
        ))
        """)
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["devices"] == 4
    assert report["status"] == ["ok"] * 3
    assert report["diff"] < 1e-12


def test_presets_trade_cost_for_compression_and_apply_before_set(capsys, tmp_path):
    from jpbf import cli
    from jpbf.scene import presets

    known = presets.presets()
    assert {"fast", "balanced", "accurate"} <= set(known)
    # Measured here, not read back from presets.json: the same dam break (coarse, 0.2 s)
    # under each preset; each costs more iterations and compresses less than the one before.
    errors, iterations = [], []
    for name in ("fast", "balanced", "accurate"):
        scene = jpbf.load(
            "dam_break_2d",
            {**presets.preset_overrides(name), "particles.spacing": 0.02, "duration": 0.2},
        )
        summary = jpbf.run(scene, tmp_path / f"{name}.h5", progress=False)
        errors.append(summary.density_error_mean)
        iterations.append(scene.data["solver"]["iterations"] / scene.data["solver"]["dt"])
    assert iterations[0] < iterations[1] < iterations[2]  # iterations per simulated second
    assert errors[0] > errors[1] > errors[2], errors
    args = cli._parser().parse_args(
        ["run", "dam_break_2d", "--preset", "fast", "--set", "solver.dt=0.001"]
    )
    overrides = cli._overrides(args)
    assert overrides["solver.iterations"] == known["fast"]["keys"]["solver.iterations"]
    assert overrides["solver.dt"] == 0.001  # --set wins over the preset
    assert cli.main(["run", "dam_break_2d", "--preset", "quick"]) == 2
    assert "unknown preset 'quick'" in capsys.readouterr().err


@pytest.mark.float32
def test_the_reference_takes_physical_keys_only(scene_file, monkeypatch):
    # A grid over substeps must not give the reference the member's substeps (a member at
    # dt 0.004 with 4 substeps would be its own reference), while viscosity is the problem.
    asked = []

    def record(scene_source, overrides, reference, precision):
        asked.append({**overrides, **reference})
        return None, None, -1.0  # another end time: no distance is computed

    monkeypatch.setattr(sweep, "_reference_run", record)
    grid = sweep.parse_grid(
        ["solver.substeps=1,2", "physics.viscosity=0.05,0.2", "particles.spacing=0.025"]
    )
    sweep.sweep(scene_file, grid, precision="float32", reference={"solver.dt": 0.002})
    assert sorted(a["physics.viscosity"] for a in asked) == [
        0.05,
        0.2,
    ]  # one reference per viscosity
    assert all(
        "solver.substeps" not in a and a["particles.spacing"] == 0.025 and a["solver.dt"] == 0.002
        for a in asked
    )


@pytest.mark.parametrize(
    "bad", ["physics.viscosity=", "physics.no_such_key=1,2", "solver.dt=-0.001,0.002"]
)
def test_a_bad_grid_is_one_error_line_and_makes_no_directory(scene_file, tmp_path, capsys, bad):
    from jpbf import cli

    out = tmp_path / "never"
    assert cli.main(["sweep", scene_file, "--grid", bad, "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert not out.exists()


def test_sweep_progress_off_a_terminal_is_a_line_per_tenth(scene_file, tmp_path, capsys):
    from jpbf import cli

    args = [
        "sweep",
        scene_file,
        "--grid",
        "physics.viscosity=0.05,0.2",
        "--steps",
        "40",
        "--set",
        "output.save_every=1",
        "--out",
        str(tmp_path / "s"),
    ]
    assert cli.main(args) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("group")]
    assert 5 <= len(lines) <= 11, lines  # one group, a chunk per step: a line every 4 steps


@pytest.mark.float32
def test_a_member_whose_lists_cannot_be_repaired_is_marked_overflow(scene_file, monkeypatch):
    # No repair allowed: the member under 300 g packs denser than its lists hold; the other
    # member of the same batch is untouched by it.
    monkeypatch.setattr(sweep, "MAX_REALLOCATIONS", 0)
    grid = sweep.parse_grid(["physics.gravity=[0,-9.81],[0,-3000]"])
    calm, packed = sweep.sweep(scene_file, grid, precision="float32")
    assert (calm.status, packed.status) == ("ok", "overflow")
    assert packed.failed_step == 0 and calm.failed_step == -1
    assert np.all(np.isfinite(np.asarray(packed.final_state.position)))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DISTRIBUTED_WORKER = """
import json, sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(sys.argv[1], num_processes=int(sys.argv[2]), process_id=int(sys.argv[3]))
jax.config.update("jax_enable_x64", True)
from jpbf.studies import sweep
results = sweep.sweep(sys.argv[4], sweep.parse_grid([sys.argv[5]]), precision="float64",
                      devices=jax.devices())
if jax.process_index() == 0:
    json.dump({"devices": jax.device_count(), "processes": jax.process_count(),
               "status": [r.status for r in results],
               "positions": [r.final_state.position.tolist() for r in results]},
              open(sys.argv[6], "w"))
"""


def test_a_sweep_over_two_processes_equals_one_process(scene_file, tmp_path):
    # Two processes joined by jax.distributed (CPU collectives over gloo), one device each:
    # the batch of four members is sharded over both, and the results gathered on each.
    script = tmp_path / "worker.py"
    script.write_text(DISTRIBUTED_WORKER)
    grid = "physics.viscosity=0.02,0.05,0.1,0.2"
    out = tmp_path / "distributed.json"
    address = f"127.0.0.1:{_free_port()}"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    workers = [
        subprocess.Popen(
            [sys.executable, str(script), address, "2", str(rank), scene_file, grid, str(out)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for rank in range(2)
    ]
    for worker in workers:
        _, err = worker.communicate(timeout=600)
        assert worker.returncode == 0, err[-3000:]
    report = json.loads(out.read_text())
    assert report["processes"] == 2 and report["devices"] == 2
    assert report["status"] == ["ok"] * 4
    alone = sweep.sweep(scene_file, sweep.parse_grid([grid]), precision="float64")
    for member, result in zip(report["positions"], alone):
        np.testing.assert_allclose(member, result.final_state.position, rtol=0, atol=1e-12)
    # The members differ from each other, so equality is not a coincidence of one result.
    assert np.max(np.abs(np.subtract(report["positions"][0], report["positions"][3]))) > 1e-4
