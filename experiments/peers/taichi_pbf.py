"""A Position Based Fluids step in Taichi (Macklin & Müller 2013), the peer of jpbf's step in
experiments/bench_peers.py. Imported only inside the peers venv (`taichi` is not one of jpbf's
dependencies).

Written the way Taichi's own PBF example (`python/taichi/examples/simulation/pbf2d.py`,
k-ye) writes it, in 3D: fields placed on `ti.root` with positions, old positions and
velocities packed per particle; a kernel (`prologue`) for the prediction, one for the cell
buckets and neighbour lists (the example's prologue holds both; `density()` reuses the
search); one (`substep`) per Jacobi iteration with its λ, Δp and apply loops; one
(`epilogue`) for the velocity update and XSPH. The search is the example's: a uniform grid of
cells at least h wide, each particle appended to its cell's bucket by an atomic counter, then
each particle scans the 27 cells around it into a fixed-capacity list, rebuilt every step. No
global atomics in the loops: the peak bucket and list sizes are kept per cell and per
particle and reduced only when asked (`capacity_report`).

The same formulas as jpbf/physics/solver.py (3D, no static particles, no vorticity):

    x* = clamp(x + dt (v + dt g))                                        predict, box
    neighbours: |x*_i − x*_j| < h, found once on x* and kept for the whole step
    4 × (Jacobi):
        ρ_i   = m W(0) + Σ_j m W_ij                                      poly6
        λ_i   = −max(ρ_i/ρ0 − 1, 0) / (|Σ_j V ∇W_ij|² + Σ_j |V ∇W_ij|² + ε)   spiky ∇, V = m/ρ0
        Δp_i  = (1/ρ0) Σ_j (m λ_i + m λ_j + m s_corr,ij) ∇W_ij,  s_corr = −k h² (W_ij/W(Δq h))^n
        x*    = clamp(x* + Δp)
    v = (x* − x)/dt,  v_i += c Σ_j V (v_j − v_i) W_ij  (XSPH at the final x*, same neighbours)
    x = x*

Where it departs from the example, it does so for jpbf's formulas, not for speed: the search
radius is h (the example's 1.05 h lists more pairs), poly6 is taken of r² (no square root),
s_corr has jpbf's k h² scale, the constraint is unilateral, the box is enforced after every
iteration (as jpbf's pass does), and XSPH is on (the example's 2D demo has none).

ε is given (jpbf: relaxation × G0, G0 = Σ_k |∇_k C|² inside the rest lattice) and so is the
mass (jpbf: ρ0 / Σ_j W_poly6 over the seeding lattice): bench_peers passes jpbf's values.
Coincident pairs (r ≤ 1e-6 h) get the full-magnitude gradient in jpbf's hashed direction.
"""

from __future__ import annotations

import math

import numpy as np
import taichi as ti

COINCIDENT = 1e-6  # jpbf.physics.solver._COINCIDENT


@ti.data_oriented
class TaichiPBF:
    """One fluid in a box; `step()` advances it by dt. Call `ti.init` before building one
    (its fields are placed on `ti.root`, as the example's: one simulator per `ti.init`)."""

    def __init__(
        self,
        position,
        *,
        mass,
        h,
        dt,
        rest_density,
        epsilon,
        gravity,
        lo,
        hi,
        iterations=4,
        scorr_k=0.01,
        scorr_n=4.0,
        scorr_dq=0.2,
        xsph=0.01,
        unilateral=True,
        cell_capacity=64,
        neighbor_capacity=64,
    ):
        position = np.asarray(position, np.float32)
        self.n = n = len(position)
        self.h = float(h)
        self.h2 = self.h * self.h
        self.dt = float(dt)
        self.mass = float(mass)
        self.rho0 = float(rest_density)
        self.volume = self.mass / self.rho0
        self.epsilon = float(epsilon)
        self.iterations = int(iterations)
        self.unilateral = bool(unilateral)
        self.xsph = float(xsph)
        self.poly6_c = 315.0 / (64.0 * math.pi * self.h**9)
        self.spiky_c = 45.0 / (math.pi * self.h**6)
        self.self_w = self.poly6_c * self.h**6
        self.tiny2 = (COINCIDENT * self.h) ** 2
        self.coincident_magnitude = -self.spiky_c * self.h * self.h
        self.scorr = scorr_k > 0
        self.scorr_scale = -float(scorr_k) * self.h * self.h
        self.scorr_n = float(scorr_n)
        # (W/W(Δq))^n by multiplication for a small whole n, as the example's pow(x, 4).
        self.whole_n = int(scorr_n) if scorr_n == round(scorr_n) and 1 <= scorr_n <= 16 else 0
        self.w_dq = self.poly6_c * (self.h2 - (scorr_dq * self.h) ** 2) ** 3
        self.gravity = ti.Vector([float(g) for g in gravity])
        self.lo = ti.Vector([float(v) for v in lo])
        self.hi = ti.Vector([float(v) for v in hi])
        # Cells at least h wide: a neighbour is never two cells away.
        extent = np.asarray(hi, float) - np.asarray(lo, float)
        counts = np.maximum(np.floor(extent / (self.h * (1 + 1e-4))).astype(int), 1)
        self.grid_shape = tuple(int(c) for c in counts)
        self.cell_recpr = ti.Vector([float(c / e) for e, c in zip(extent, counts)])
        self.grid_max = ti.Vector([c - 1 for c in self.grid_shape])
        self.cell_capacity = int(cell_capacity)
        self.neighbor_capacity = int(neighbor_capacity)

        self.x_old = ti.Vector.field(3, ti.f32)
        self.x = ti.Vector.field(3, ti.f32)  # x* during a step
        self.v = ti.Vector.field(3, ti.f32)
        self.lam = ti.field(ti.f32)
        self.delta = ti.Vector.field(3, ti.f32)  # Δp, then the XSPH change
        self.rho = ti.field(ti.f32)
        self.grid_num_particles = ti.field(ti.i32)
        self.grid2particles = ti.field(ti.i32)
        self.grid_peak = ti.field(ti.i32)  # most particles a cell was given, this run
        self.particle_num_neighbors = ti.field(ti.i32)
        self.particle_neighbors = ti.field(ti.i32)
        self.neighbor_peak = ti.field(ti.i32)  # most neighbours a particle had, this run
        ti.root.dense(ti.i, n).place(self.x_old, self.x, self.v)
        grid = ti.root.dense(ti.ijk, self.grid_shape)
        grid.place(self.grid_num_particles, self.grid_peak)
        grid.dense(ti.l, self.cell_capacity).place(self.grid2particles)
        lists = ti.root.dense(ti.i, n)
        lists.place(self.particle_num_neighbors, self.neighbor_peak)
        lists.dense(ti.j, self.neighbor_capacity).place(self.particle_neighbors)
        ti.root.dense(ti.i, n).place(self.lam, self.delta, self.rho)
        self.x.from_numpy(position)
        self.v.fill(0.0)

    # ------------------------------------------------------------------ pair terms

    @ti.func
    def get_cell(self, p):
        c = ti.cast(ti.floor((p - self.lo) * self.cell_recpr), ti.i32)
        return ti.math.clamp(c, 0, self.grid_max)

    @ti.func
    def is_in_grid(self, c):
        return (
            0 <= c[0] <= self.grid_max[0]
            and 0 <= c[1] <= self.grid_max[1]
            and 0 <= c[2] <= self.grid_max[2]
        )

    @ti.func
    def poly6_value(self, r2):
        s = ti.max(self.h2 - r2, 0.0)
        return self.poly6_c * s * s * s

    @ti.func
    def coincident_direction(self, i, j):
        """jpbf.physics.solver._coincident_direction: a unit vector from a hash of the unordered
        pair, flipped for (j, i)."""
        lo = ti.cast(ti.min(i, j), ti.f32)
        hi = ti.cast(ti.max(i, j), ti.f32)
        u = ti.sin(lo * 12.9898 + hi * 78.233) * 43758.5453
        u = u - ti.floor(u)
        sign = ti.select(i < j, 1.0, -1.0)
        angle = 2.0 * math.pi * u
        w = ti.sin(lo * 39.3468 + hi * 11.1353) * 23421.6313
        z = 2.0 * (w - ti.floor(w)) - 1.0
        ring = ti.sqrt(ti.max(1.0 - z * z, 0.0))
        return sign * ti.Vector([ring * ti.cos(angle), ring * ti.sin(angle), z])

    @ti.func
    def spiky_gradient(self, r, r2, i, j):
        result = ti.Vector([0.0, 0.0, 0.0])
        if r2 > self.tiny2:
            r_len = ti.sqrt(r2)
            x = ti.max(self.h - r_len, 0.0)
            result = r * (-self.spiky_c * x * x / r_len)
        else:
            result = self.coincident_magnitude * self.coincident_direction(i, j)
        return result

    @ti.func
    def compute_scorr(self, r2):
        """m s_corr,ij (Eq. 13 with jpbf's k h² scale)."""
        x = self.poly6_value(r2) / self.w_dq
        power = 1.0
        if ti.static(self.whole_n > 0):
            power = x
            for _ in ti.static(range(self.whole_n - 1)):
                power *= x
        else:
            power = ti.exp(self.scorr_n * ti.log(x))
        return self.mass * self.scorr_scale * power

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def prologue(self):
        # save old positions, apply gravity within the box
        for i in self.x:
            self.x_old[i] = self.x[i]
            v = self.v[i] + self.dt * self.gravity
            self.v[i] = v
            self.x[i] = ti.math.clamp(self.x[i] + self.dt * v, self.lo, self.hi)

    @ti.kernel
    def find_neighbors(self):
        """The example's search, on the current positions: buckets, then lists within h."""
        # clear the cell buckets
        for c in ti.grouped(self.grid_num_particles):
            self.grid_num_particles[c] = 0
        # update the grid
        for i in self.x:
            cell = self.get_cell(self.x[i])
            offs = ti.atomic_add(self.grid_num_particles[cell], 1)
            if offs < self.cell_capacity:
                self.grid2particles[cell, offs] = i
        for c in ti.grouped(self.grid_num_particles):
            self.grid_peak[c] = ti.max(self.grid_peak[c], self.grid_num_particles[c])
        # find particle neighbours
        for i in self.x:
            pos_i = self.x[i]
            cell = self.get_cell(pos_i)
            nb_i = 0
            for offs in ti.static(ti.grouped(ti.ndrange((-1, 2), (-1, 2), (-1, 2)))):
                cell_to_check = cell + offs
                if self.is_in_grid(cell_to_check):
                    for s in range(
                        ti.min(self.grid_num_particles[cell_to_check], self.cell_capacity)
                    ):
                        j = self.grid2particles[cell_to_check, s]
                        if j != i and (pos_i - self.x[j]).norm_sqr() < self.h2:
                            if nb_i < self.neighbor_capacity:
                                self.particle_neighbors[i, nb_i] = j
                            nb_i += 1
            self.particle_num_neighbors[i] = ti.min(nb_i, self.neighbor_capacity)
            self.neighbor_peak[i] = ti.max(self.neighbor_peak[i], nb_i)

    @ti.kernel
    def substep(self):
        # λ_i (Eq. 8–11)
        for i in self.x:
            pos_i = self.x[i]
            grad_i = ti.Vector([0.0, 0.0, 0.0])
            sum_gradient_sqr = 0.0
            rho = self.mass * self.self_w
            for s in range(self.particle_num_neighbors[i]):
                j = self.particle_neighbors[i, s]
                pos_ji = pos_i - self.x[j]
                r2 = pos_ji.norm_sqr()
                grad_j = self.volume * self.spiky_gradient(pos_ji, r2, i, j)
                grad_i += grad_j
                sum_gradient_sqr += grad_j.dot(grad_j)
                rho += self.mass * self.poly6_value(r2)
            self.rho[i] = rho
            density_constraint = rho / self.rho0 - 1.0
            if ti.static(self.unilateral):
                density_constraint = ti.max(density_constraint, 0.0)
            sum_gradient_sqr += grad_i.dot(grad_i)
            self.lam[i] = -density_constraint / (sum_gradient_sqr + self.epsilon)
        # Δp_i (Eq. 12, 14)
        for i in self.x:
            pos_i = self.x[i]
            lambda_i = self.lam[i]
            pos_delta_i = ti.Vector([0.0, 0.0, 0.0])
            for s in range(self.particle_num_neighbors[i]):
                j = self.particle_neighbors[i, s]
                pos_ji = pos_i - self.x[j]
                r2 = pos_ji.norm_sqr()
                coefficient = self.mass * (lambda_i + self.lam[j])
                if ti.static(self.scorr):
                    coefficient += self.compute_scorr(r2)
                pos_delta_i += coefficient * self.spiky_gradient(pos_ji, r2, i, j)
            self.delta[i] = pos_delta_i / self.rho0
        # apply Δp, within the box
        for i in self.x:
            self.x[i] = ti.math.clamp(self.x[i] + self.delta[i], self.lo, self.hi)

    @ti.kernel
    def epilogue(self):
        # update velocities
        for i in self.x:
            self.v[i] = (self.x[i] - self.x_old[i]) / self.dt
        # XSPH over the step's neighbours at the final x*
        for i in self.x:
            pos_i, vel_i = self.x[i], self.v[i]
            change = ti.Vector([0.0, 0.0, 0.0])
            for s in range(self.particle_num_neighbors[i]):
                j = self.particle_neighbors[i, s]
                r2 = (pos_i - self.x[j]).norm_sqr()
                change += (self.volume * self.poly6_value(r2)) * (self.v[j] - vel_i)
            self.delta[i] = self.xsph * change
        for i in self.v:
            self.v[i] += self.delta[i]

    @ti.kernel
    def measure_density(self):
        """ρ_i at the current positions over the current neighbour list (self included)."""
        for i in self.x:
            pos_i = self.x[i]
            rho = self.mass * self.self_w
            for s in range(self.particle_num_neighbors[i]):
                j = self.particle_neighbors[i, s]
                rho += self.mass * self.poly6_value((pos_i - self.x[j]).norm_sqr())
            self.rho[i] = rho

    # ------------------------------------------------------------------ host side

    def step(self):
        """One PBF step (asynchronous: `ti.sync()` to wait for it)."""
        self.prologue()
        self.find_neighbors()
        for _ in range(self.iterations):
            self.substep()
        self.epilogue()

    def density(self) -> np.ndarray:
        """SPH density at the current positions (a fresh neighbour search)."""
        self.find_neighbors()
        self.measure_density()
        return self.rho.to_numpy()

    def positions(self) -> np.ndarray:
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        return self.v.to_numpy()

    def capacity_report(self) -> dict:
        peak_cell = int(self.grid_peak.to_numpy().max())
        peak_neighbors = int(self.neighbor_peak.to_numpy().max())
        return {
            "cell_capacity": self.cell_capacity,
            "peak_cell": peak_cell,
            "neighbor_capacity": self.neighbor_capacity,
            "peak_neighbors": peak_neighbors,
            "overflowed": peak_cell > self.cell_capacity or peak_neighbors > self.neighbor_capacity,
        }
