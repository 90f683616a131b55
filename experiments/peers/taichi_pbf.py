"""A Position Based Fluids step in Taichi (Macklin & Müller 2013), the peer of jpbf's step in
experiments/bench_peers.py. Imported only inside the peers venv (`taichi` is not one of jpbf's
dependencies).

The same formulas as jpbf/solver.py (3D, no static particles, no vorticity):

    x* = clamp(x + dt (v + dt g))                                        predict, box
    neighbours: |x*_i − x*_j| < h, found once on x* and kept for the whole step
    4 × (Jacobi):
        ρ_i   = m W(0) + Σ_j m W_ij                                      poly6
        λ_i   = −max(ρ_i/ρ0 − 1, 0) / (|Σ_j V ∇W_ij|² + Σ_j |V ∇W_ij|² + ε)   spiky ∇, V = m/ρ0
        Δp_i  = (1/ρ0) Σ_j (m λ_i + m λ_j + m s_corr,ij) ∇W_ij,  s_corr = −k h² (W_ij/W(Δq h))^n
        x*    = clamp(x* + Δp)
    v = (x* − x)/dt,  v_i += c Σ_j V (v_j − v_i) W_ij  (XSPH at the final x*, same neighbours)
    x = x*

ε is given (jpbf: relaxation × G0, G0 = Σ_k |∇_k C|² inside the rest lattice) and so is the
mass (jpbf: ρ0 / Σ_j W_poly6 over the seeding lattice): bench_peers passes jpbf's values.
Coincident pairs (r ≤ 1e-6 h) get the full-magnitude gradient in jpbf's hashed direction.

Neighbour search is the usual Taichi PBF pattern (the `pbf2d` example, in 3D): a uniform grid
of cells at least h wide over the tank, rebuilt every step; each particle is appended to its
cell's bucket (fixed capacity, atomic counter), then each particle scans the 27 cells around it
into a fixed-capacity neighbour list. Both capacities are generous (64; the rest lattice has 26
neighbours within h = 2 spacings); the peaks seen are reported, and `overflowed` says whether
any neighbour was lost.

Each pass computes the pair geometry twice (once for λ, once for Δp), as the Taichi examples
do; jpbf's native pass stores it between the two phases instead. The arithmetic per pair is
otherwise the same.
"""

from __future__ import annotations

import math

import numpy as np
import taichi as ti

COINCIDENT = 1e-6  # jpbf.solver._COINCIDENT


@ti.data_oriented
class TaichiPBF:
    """One fluid in a box; `step()` advances it by dt. Call `ti.init` before building one."""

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
        # (W/W(Δq))^n by multiplication for a small whole n (n = 4 is the paper's), as jpbf's
        # native pass.
        self.whole_n = int(scorr_n) if scorr_n == round(scorr_n) and 1 <= scorr_n <= 16 else 0
        self.w_dq = self.poly6_c * (self.h2 - (scorr_dq * self.h) ** 2) ** 3
        self.gravity = ti.Vector([float(g) for g in gravity])
        self.lo = ti.Vector([float(v) for v in lo])
        self.hi = ti.Vector([float(v) for v in hi])
        # Cells at least h wide (jpbf.neighbors._cell_grid): a neighbour is never two cells away.
        extent = np.asarray(hi, float) - np.asarray(lo, float)
        counts = np.maximum(np.floor(extent / (self.h * (1 + 1e-4))).astype(int), 1)
        self.grid_shape = tuple(int(c) for c in counts)
        self.cell_size = ti.Vector([float(e / c) for e, c in zip(extent, counts)])
        self.grid_max = ti.Vector([c - 1 for c in self.grid_shape])
        self.cell_capacity = int(cell_capacity)
        self.neighbor_capacity = int(neighbor_capacity)

        self.x = ti.Vector.field(3, ti.f32, n)  # positions; x* during a step
        self.x_old = ti.Vector.field(3, ti.f32, n)  # positions at the start of the step
        self.v = ti.Vector.field(3, ti.f32, n)
        self.v_new = ti.Vector.field(3, ti.f32, n)
        self.delta = ti.Vector.field(3, ti.f32, n)
        self.lam = ti.field(ti.f32, n)
        self.rho = ti.field(ti.f32, n)
        self.cell_count = ti.field(ti.i32, self.grid_shape)
        self.cell_particles = ti.field(ti.i32, self.grid_shape + (self.cell_capacity,))
        self.neighbor_count = ti.field(ti.i32, n)
        self.neighbors = ti.field(ti.i32, (n, self.neighbor_capacity))
        self.peak_cell = ti.field(ti.i32, ())  # most particles seen in one cell
        self.peak_neighbors = ti.field(ti.i32, ())  # most neighbours seen by one particle
        self.x.from_numpy(position)
        self.v.fill(0.0)

    # ------------------------------------------------------------------ pair terms

    @ti.func
    def cell_of(self, p):
        c = ti.cast(ti.floor((p - self.lo) / self.cell_size), ti.i32)
        return ti.math.clamp(c, 0, self.grid_max)

    @ti.func
    def poly6(self, r2):
        s = ti.max(self.h2 - r2, 0.0)
        return self.poly6_c * s * s * s

    @ti.func
    def coincident_direction(self, i, j):
        """jpbf.solver._coincident_direction: a unit vector from a hash of the unordered pair,
        flipped for (j, i)."""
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
    def spiky_gradient(self, d, r2, i, j):
        g = ti.Vector([0.0, 0.0, 0.0])
        if r2 > self.tiny2:
            r = ti.sqrt(r2)
            reach = ti.max(self.h - r, 0.0)
            g = (-self.spiky_c * reach * reach / r) * d
        else:
            g = self.coincident_magnitude * self.coincident_direction(i, j)
        return g

    @ti.func
    def tensile(self, w):
        """m s_corr,ij for a pair with poly6 value w > 0."""
        ratio = w / self.w_dq
        power = 1.0
        if ti.static(self.whole_n > 0):
            power = ratio
            for _ in ti.static(range(self.whole_n - 1)):
                power *= ratio
        else:
            power = ti.exp(self.scorr_n * ti.log(ratio))
        return self.mass * self.scorr_scale * power

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def predict(self):
        for i in self.x:
            v = self.v[i] + self.dt * self.gravity
            self.v[i] = v
            self.x_old[i] = self.x[i]
            self.x[i] = ti.math.clamp(self.x[i] + self.dt * v, self.lo, self.hi)

    @ti.kernel
    def search(self):
        """Bucket the particles into cells, then list each one's neighbours within h."""
        for c in ti.grouped(self.cell_count):
            self.cell_count[c] = 0
        for i in self.x:
            c = self.cell_of(self.x[i])
            slot = ti.atomic_add(self.cell_count[c], 1)
            if slot < self.cell_capacity:
                self.cell_particles[c, slot] = i
            ti.atomic_max(self.peak_cell[None], slot + 1)
        for i in self.x:
            xi = self.x[i]
            home = self.cell_of(xi)
            count = 0
            for offset in ti.static(ti.grouped(ti.ndrange((-1, 2), (-1, 2), (-1, 2)))):
                c = home + offset
                if (
                    0 <= c[0] <= self.grid_max[0]
                    and 0 <= c[1] <= self.grid_max[1]
                    and 0 <= c[2] <= self.grid_max[2]
                ):
                    for slot in range(ti.min(self.cell_count[c], self.cell_capacity)):
                        j = self.cell_particles[c, slot]
                        if j != i and (xi - self.x[j]).norm_sqr() < self.h2:
                            if count < self.neighbor_capacity:
                                self.neighbors[i, count] = j
                            count += 1
            self.neighbor_count[i] = ti.min(count, self.neighbor_capacity)
            ti.atomic_max(self.peak_neighbors[None], count)

    @ti.kernel
    def density_pass(self):
        """One Jacobi pass: λ from every density, then Δp from every λ, then the box."""
        for i in self.x:
            xi = self.x[i]
            rho = self.mass * self.self_w
            grad_i = ti.Vector([0.0, 0.0, 0.0])
            norm_sq_j = 0.0
            for s in range(self.neighbor_count[i]):
                j = self.neighbors[i, s]
                d = xi - self.x[j]
                r2 = d.norm_sqr()
                if r2 < self.h2:
                    rho += self.mass * self.poly6(r2)
                    g = self.volume * self.spiky_gradient(d, r2, i, j)
                    grad_i += g
                    norm_sq_j += g.norm_sqr()
            self.rho[i] = rho
            constraint = rho / self.rho0 - 1.0
            if ti.static(self.unilateral):
                constraint = ti.max(constraint, 0.0)
            denominator = grad_i.norm_sqr() + norm_sq_j + self.epsilon
            lam = 0.0
            if denominator > 0:
                lam = -constraint / denominator
            self.lam[i] = lam
        for i in self.x:
            xi = self.x[i]
            lam_i = self.lam[i]
            delta = ti.Vector([0.0, 0.0, 0.0])
            for s in range(self.neighbor_count[i]):
                j = self.neighbors[i, s]
                d = xi - self.x[j]
                r2 = d.norm_sqr()
                if r2 < self.h2:
                    coefficient = self.mass * (lam_i + self.lam[j])
                    if ti.static(self.scorr):
                        coefficient += self.tensile(self.poly6(r2))
                    delta += (coefficient / self.rho0) * self.spiky_gradient(d, r2, i, j)
            self.delta[i] = delta
        for i in self.x:
            self.x[i] = ti.math.clamp(self.x[i] + self.delta[i], self.lo, self.hi)

    @ti.kernel
    def update_velocity(self):
        """v = (x* − x)/dt, then XSPH over the step's neighbours at the final x*."""
        for i in self.x:
            self.v[i] = (self.x[i] - self.x_old[i]) / self.dt
        for i in self.x:
            xi, vi = self.x[i], self.v[i]
            change = ti.Vector([0.0, 0.0, 0.0])
            for s in range(self.neighbor_count[i]):
                j = self.neighbors[i, s]
                r2 = (xi - self.x[j]).norm_sqr()
                if r2 < self.h2:
                    change += (self.volume * self.poly6(r2)) * (self.v[j] - vi)
            self.v_new[i] = vi + self.xsph * change
        for i in self.v:
            self.v[i] = self.v_new[i]

    @ti.kernel
    def measure_density(self):
        """ρ_i at the current positions over the current neighbour list (self included)."""
        for i in self.x:
            xi = self.x[i]
            rho = self.mass * self.self_w
            for s in range(self.neighbor_count[i]):
                j = self.neighbors[i, s]
                rho += self.mass * self.poly6((xi - self.x[j]).norm_sqr())
            self.rho[i] = rho

    # ------------------------------------------------------------------ host side

    def step(self):
        """One PBF step (asynchronous: `ti.sync()` to wait for it)."""
        self.predict()
        self.search()
        for _ in range(self.iterations):
            self.density_pass()
        self.update_velocity()

    def density(self) -> np.ndarray:
        """SPH density at the current positions (a fresh neighbour search)."""
        self.search()
        self.measure_density()
        return self.rho.to_numpy()

    def positions(self) -> np.ndarray:
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        return self.v.to_numpy()

    def capacity_report(self) -> dict:
        peak_cell, peak_neighbors = int(self.peak_cell[None]), int(self.peak_neighbors[None])
        return {
            "cell_capacity": self.cell_capacity,
            "peak_cell": peak_cell,
            "neighbor_capacity": self.neighbor_capacity,
            "peak_neighbors": peak_neighbors,
            "overflowed": peak_cell > self.cell_capacity or peak_neighbors > self.neighbor_capacity,
        }
