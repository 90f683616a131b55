// jpbf's pair passes in compiled code, called from JAX through the XLA FFI (CPU):
// the PBF density-constraint iterations (solver.solve_density) in one call, XSPH
// viscosity (solver.xsph_viscosity), the SPH density of a frame (solver.frame_density) and a
// frame's checks with its density (diagnostics.native_frame).
//
// Density iterations:
// In:  position [B..., N, dim] (f32 or f64), idx [B..., N, K] int32 (each row its neighbours
//      first, then padding N: the passes stop at the first N),
//      mass [B..., N], dynamic [B..., N] int8, params [B..., 5] = (ρ0, ε, s_corr k, n, Δq/h);
//      attributes: iterations, h, lo, hi (dim doubles), unilateral, scorr.
// Out: position [B..., N, dim] after `iterations` Jacobi passes, each
//      λ_i = −C_i / (Σ_k |∇_k C_i|² + ε), then Δp_i = (1/ρ0) Σ_j (m_j λ_i + m_i λ_j + m_j s_corr) ∇W_ij,
//      then the box projection. Same formulas, in the same precision, as solver.py: the
//      pure-JAX path is the reference and supplies the derivatives (solver.py's custom_jvp).
//      With `walls`, the domain's walls add the rest lattice beyond them (walls.py): φ_i to
//      ρ_i/ρ0, ∇φ_i to ∇_i C_i and λ_i ∇φ_i to Δp_i, and fluid is kept `wall_margin` inside.
//
// One pass is four phases, each split over the worker threads with a barrier between: the
// pairs' parts of ρ and ∇C, each pair once (from its lower index) and sent to both ends;
// λ per particle (it needs every density); the pairs' parts of Δp, again once a pair; the
// new positions per particle. The first phase stores each pair's geometry for the third
// (positions do not change in between).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>
#include <vector>

#include "grid.h"
#include "threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kCoincident = 1e-6;  // solver._COINCIDENT

// The boundary walls' table (walls.WallTable): ghost-row offsets, and for each number c of
// walls met at once the in-plane lattice (|q|², multiplicity) of the other dim − c axes.
struct WallTable {
  bool on = false;  // the domain's walls count (the table may be read for bodies alone)
  double margin = 0, scale = 0;
  std::vector<double> offsets;
  std::vector<double> q2[3], multiplicity[3];
};

struct Options {
  int64_t iterations;
  double h;
  double lo[3], hi[3];
  bool unilateral;
  bool scorr;
  WallTable walls;
  // Bodies (bodies.py): each particle's boundary planes n·x + c, [N, n_planes, dim + 1],
  // and what each plane does (`plane_roles`, bits): kCollide, fluid is kept `body_margin` on
  // its side; kDensity, its rest lattice enters like a wall's.
  const void* planes = nullptr;
  int64_t n_planes = 0;
  const int64_t* plane_roles = nullptr;
  double body_margin = 0;
};

constexpr int kMaxRows = 32;  // ghost rows per axis within reach (native.py checks)

// φ(x) and ∇φ(x) of walls.wall_fraction: inclusion–exclusion over the axes whose walls are
// within reach, each a sum over ghost rows and in-plane lattice points of scale·(h² − r²)³.
template <typename T, int DIM>
struct Walls {
  T h, h2, scale;
  T lo[DIM], hi[DIM];
  int n_offsets;
  T offsets[kMaxRows];
  std::vector<T> q2[DIM], multiplicity[DIM];

  Walls(const Options& options) {
    h = static_cast<T>(options.h);
    h2 = h * h;
    scale = static_cast<T>(options.walls.scale);
    n_offsets = static_cast<int>(options.walls.offsets.size());
    for (int k = 0; k < n_offsets; ++k) offsets[k] = static_cast<T>(options.walls.offsets[k]);
    for (int d = 0; d < DIM; ++d) {
      lo[d] = static_cast<T>(options.lo[d]);
      hi[d] = static_cast<T>(options.hi[d]);
      for (double v : options.walls.q2[d]) q2[d].push_back(static_cast<T>(v));
      for (double v : options.walls.multiplicity[d]) multiplicity[d].push_back(static_cast<T>(v));
    }
  }

  // Calls term(count, axes, z, sign, weight·multiplicity, u) for every term w u³ of φ(x)
  // with u > 0: `count` walls met at once (on `axes`), z_c the ghost row's distance along
  // axis c, sign_c its direction (+1 for the low wall), u = h² − |q|² − Σ_c z_c².
  template <typename Term>
  void ForEachTerm(const T* x, Term term) const {
    T z[DIM][2 * kMaxRows], sign[DIM][2 * kMaxRows];
    int rows[DIM];
    bool any = false;
    for (int a = 0; a < DIM; ++a) {
      rows[a] = 0;
      const T low = x[a] - lo[a], high = hi[a] - x[a];
      for (int k = 0; k < n_offsets; ++k) {
        if (low + offsets[k] < h) {
          z[a][rows[a]] = low + offsets[k];
          sign[a][rows[a]++] = T(1);
        }
        if (high + offsets[k] < h) {
          z[a][rows[a]] = high + offsets[k];
          sign[a][rows[a]++] = T(-1);
        }
      }
      any = any || rows[a] > 0;
    }
    if (!any) return;
    for (int subset = 1; subset < (1 << DIM); ++subset) {
      int axes[DIM], count = 0;
      bool reachable = true;
      for (int a = 0; a < DIM; ++a) {
        if (subset & (1 << a)) {
          axes[count++] = a;
          reachable = reachable && rows[a] > 0;
        }
      }
      if (!reachable) continue;
      const T weight = (count % 2 ? T(1) : T(-1)) * scale;
      const std::vector<T>& plane_q2 = q2[count - 1];
      const std::vector<T>& plane_m = multiplicity[count - 1];
      int pick[DIM] = {};  // one row per axis of the subset, counted like an odometer
      while (true) {
        T zs[DIM], signs[DIM], z2 = 0;
        for (int c = 0; c < count; ++c) {
          zs[c] = z[axes[c]][pick[c]];
          signs[c] = sign[axes[c]][pick[c]];
          z2 += zs[c] * zs[c];
        }
        for (size_t q = 0; q < plane_q2.size(); ++q) {
          const T u = h2 - plane_q2[q] - z2;
          if (u > 0) term(count, axes, zs, signs, weight * plane_m[q], u);
        }
        int c = 0;
        while (c < count && ++pick[c] == rows[axes[c]]) pick[c++] = 0;
        if (c == count) break;
      }
    }
  }

  // φ of one plane at distance d (bodies.planar_fraction: the one-wall terms, d clamped at
  // 0), and dφ/dd in `slope`.
  T Planar(T d, T* slope) const {
    T phi = 0, dphi = 0;
    d = std::max(d, T(0));
    for (int k = 0; k < n_offsets; ++k) {
      const T z = d + offsets[k];
      for (size_t q = 0; q < q2[0].size(); ++q) {
        const T u = h2 - q2[0][q] - z * z;
        if (u > 0) {
          const T w = scale * multiplicity[0][q];
          phi += w * u * u * u;
          dphi += T(-6) * w * u * u * z;
        }
      }
    }
    *slope = dphi;
    return phi;
  }

  // Returns φ(x); adds ∇φ(x) to grad: ∂(w u³)/∂x_a = −6 w u² z_a s_a.
  T Fraction(const T* x, T grad[DIM]) const {
    T phi = 0;
    ForEachTerm(x, [&](int count, const int* axes, const T* z, const T* sign, T w, T u) {
      phi += w * u * u * u;
      const T du = T(-6) * w * u * u;
      for (int c = 0; c < count; ++c) grad[axes[c]] += du * z[c] * sign[c];
    });
    return phi;
  }

  // Adds H_φ(x) v to out, for the backward pass: each term w u³ has Hessian
  // −6w (u² δ_ab − 4u z_a s_a z_b s_b) over the axes a, b of its subset.
  void HessianTimes(const T* x, const T* v, T out[DIM]) const {
    ForEachTerm(x, [&](int count, const int* axes, const T* z, const T* sign, T w, T u) {
      T zv = 0;
      for (int c = 0; c < count; ++c) zv += z[c] * sign[c] * v[axes[c]];
      const T scale6 = T(-6) * w;
      for (int c = 0; c < count; ++c) {
        out[axes[c]] += scale6 * (u * u * v[axes[c]] - T(4) * u * z[c] * sign[c] * zv);
      }
    });
  }
};

// solver._coincident_direction, in float32 as there: a unit vector from a hash of the
// unordered pair, flipped for (j, i) so the push stays antisymmetric.
template <int DIM>
inline void CoincidentDirection(int32_t i, int32_t j, float out[DIM]) {
  const float lo = static_cast<float>(std::min(i, j)), hi = static_cast<float>(std::max(i, j));
  float u = std::sin(lo * 12.9898f + hi * 78.233f) * 43758.5453f;
  u = u - std::floor(u);
  const float sign = i < j ? 1.0f : -1.0f;
  const float angle = static_cast<float>(2.0 * kPi) * u;
  if (DIM == 2) {
    out[0] = sign * std::cos(angle);
    out[1] = sign * std::sin(angle);
    return;
  }
  float v = std::sin(lo * 39.3468f + hi * 11.1353f) * 23421.6313f;
  const float z = 2.0f * (v - std::floor(v)) - 1.0f;
  const float ring = std::sqrt(std::max(1.0f - z * z, 0.0f));
  out[0] = sign * ring * std::cos(angle);
  out[1] = sign * ring * std::sin(angle);
  out[DIM - 1] = sign * z;
}

template <typename T, int DIM>
struct Kernel {
  T h2, poly6, spiky, tiny2, coincident_magnitude;

  explicit Kernel(double h) {
    const double poly6_c = DIM == 3 ? 315.0 / (64.0 * kPi * std::pow(h, 9)) : 4.0 / (kPi * std::pow(h, 8));
    const double spiky_c = DIM == 3 ? 45.0 / (kPi * std::pow(h, 6)) : 30.0 / (kPi * std::pow(h, 5));
    const double tiny = kCoincident * h;
    h2 = static_cast<T>(h * h);
    poly6 = static_cast<T>(poly6_c);
    spiky = static_cast<T>(spiky_c);
    tiny2 = static_cast<T>(tiny * tiny);
    coincident_magnitude = static_cast<T>(-spiky_c * h * h);
    h_ = static_cast<T>(h);
  }

  // For m pairs with differences x_ij (one column per axis): r², W and the spiky scale
  // (∇W = scale · x_ij where r² > tiny²). No branches and no calls, so the compiler runs it
  // several pairs at a time (sqrt and division dominate a pair's cost).
  void Geometry(int64_t m, const T* const* __restrict diff, T* __restrict r2_out,
                T* __restrict w_out, T* __restrict scale_out) const {
    const T* __restrict dx = diff[0];
    const T* __restrict dy = DIM > 1 ? diff[1] : diff[0];
    const T* __restrict dz = DIM > 2 ? diff[2] : diff[0];
    for (int64_t t = 0; t < m; ++t) {
      T r2 = dx[t] * dx[t];
      if (DIM > 1) r2 += dy[t] * dy[t];
      if (DIM > 2) r2 += dz[t] * dz[t];
      const T support = std::max(h2 - r2, T(0));
      const T r = std::sqrt(std::max(r2, tiny2));
      const T reach = std::max(h_ - r, T(0));
      r2_out[t] = r2;
      w_out[t] = poly6 * support * support * support;
      scale_out[t] = -spiky * reach * reach / r;
    }
  }

  // ∇W_ij = scale · x_ij for the m pairs of row i with partners `partner`, one column per
  // axis (`grad[d]`), and a coincident pair's (r² ≤ tiny²) fixed gradient in its place.
  void GradientColumns(int64_t m, int32_t i, const int32_t* partner, const T* const* diff,
                       const T* r2, const T* scale, T* const* grad) const {
    for (int d = 0; d < DIM; ++d) {
      T* __restrict column = grad[d];
      const T* __restrict offset = diff[d];
      for (int64_t t = 0; t < m; ++t) column[t] = scale[t] * offset[t];
    }
    int coincident = 0;
    for (int64_t t = 0; t < m; ++t) coincident |= r2[t] <= tiny2;
    for (int64_t t = 0; coincident && t < m; ++t) {
      if (r2[t] <= tiny2) {
        T g[DIM];
        CoincidentGradient(i, partner[t], g);
        for (int d = 0; d < DIM; ++d) grad[d][t] = g[d];
      }
    }
  }

  // The gradient of a coincident pair (r² ≤ tiny²): full magnitude, hashed direction.
  inline void CoincidentGradient(int32_t i, int32_t j, T grad[DIM]) const {
    float direction[DIM];
    CoincidentDirection<DIM>(i, j, direction);
    const float magnitude = static_cast<float>(coincident_magnitude);
    for (int d = 0; d < DIM; ++d) grad[d] = static_cast<T>(magnitude * direction[d]);
  }

 private:
  T h_;
};

// Whether row i visits its neighbour j: each pair once a pass, from the row of its lower
// index, and not at all between two static particles (nothing acts there). Branch-free.
inline bool VisitsPair(int64_t i, int32_t j, const int8_t* dynamic) {
  return (j > i) & ((dynamic[i] | dynamic[j]) != 0);
}

// XSPH's rule: each pair of fluid particles once, from the row of its lower index.
inline bool VisitsFluidPair(int64_t i, int32_t j, const int8_t* dynamic) {
  return (j > i) & (dynamic[i] != 0) & (dynamic[j] != 0);
}

// The neighbours j of a row (of particle i) that `visits(i, j, dynamic)` keeps, packed into
// `visited`; how many. Branch-free: which neighbours a row visits follows no pattern the
// branch predictor could learn.
template <bool (*Visits)(int64_t, int32_t, const int8_t*)>
inline int64_t VisitedPartners(const int32_t* row, int64_t k, int64_t n, int64_t i,
                               const int8_t* dynamic, int32_t* visited) {
  int64_t m = 0;
  for (int64_t s = 0; s < k; ++s) {
    const int32_t j = row[s];
    if (j >= n) break;  // padding: rows hold their neighbours first
    visited[m] = j;
    m += Visits(i, j, dynamic);
  }
  return m;
}

// Where each worker adds what its pairs send to both ends into its own copy of a
// per-particle sum (parts: [workers][n][stride]): particle i's first `width` values, added
// up over the workers into `out` by i's owner, and cleared for the next use.
template <typename T>
inline void TakeWorkerSums(T* parts, int workers, int64_t n, int stride, int64_t i, int width,
                           T* out) {
  for (int c = 0; c < width; ++c) out[c] = 0;
  for (int w = 0; w < workers; ++w) {
    T* part = parts + (static_cast<int64_t>(w) * n + i) * stride;
    for (int c = 0; c < width; ++c) {
      out[c] += part[c];
      part[c] = 0;
    }
  }
}

// What the forward passes keep for their VJP, per pass t (arrays [passes, N, ...]): the
// iterate x^(t), the unclipped x^(t) + Δp, and per particle λ, C (after the unilateral max),
// the denominator, the max's slope, ρ, Σ_j |∇_j C_i|², ∇_i C_i and ∇φ_i (kValues + 2 dim).
template <typename T>
struct Residuals {
  T* iterates;
  T* unclipped;
  T* values;
};
constexpr int kValues = 6;

template <typename T, int DIM>
void SolveOne(const T* x_in, const int32_t* idx, const T* mass, const int8_t* dynamic,
              const T* params, int64_t n, int64_t k, const Options& options, T* x_out,
              const Residuals<T>* keep = nullptr) {
  const Kernel<T, DIM> kernel(options.h);
  const T rho0 = params[0], epsilon = params[1], scorr_k = params[2], scorr_n = params[3];
  const T inv_rho0 = T(1) / rho0;
  const T h = static_cast<T>(options.h);
  const T dq2 = (params[4] * h) * (params[4] * h);
  const T dq_support = std::max(kernel.h2 - dq2, T(0));
  const T w_dq = kernel.poly6 * dq_support * dq_support * dq_support;
  const T self_w = kernel.poly6 * kernel.h2 * kernel.h2 * kernel.h2;
  const T scorr_scale = -scorr_k * h * h;
  // Dynamic particles are kept within [lo, hi] (the walls' margin inside the domain).
  T lo[DIM], hi[DIM];
  for (int d = 0; d < DIM; ++d) {
    lo[d] = static_cast<T>(options.lo[d] + options.walls.margin);
    hi[d] = static_cast<T>(options.hi[d] - options.walls.margin);
  }
  const bool walls_on = options.walls.on;
  const Walls<T, DIM> walls(options);
  const T* const planes = static_cast<const T*>(options.planes);
  const int64_t n_planes = options.n_planes;
  const int64_t* const plane_roles = options.plane_roles;
  constexpr int64_t kCollide = 1, kDensity = 2;
  const bool boundary_terms = walls_on || planes != nullptr;
  const T body_margin = static_cast<T>(options.body_margin);
  const int workers = jpbf::WorkerCount(n);

  // Each pair {i, j} is visited once a pass, from the row of its lower index (pairs of two
  // static particles not at all): its W, ∇W_ij and s_corr go to both ends (∇W_ji = −∇W_ij),
  // which halves the square roots, divisions and gathers of visiting it from both rows. What
  // a worker adds to particles beyond its own rows goes to its own copy of the per-particle
  // sums, added up by each particle's owner after a barrier.
  //
  // The pairs a row visits are found once, in the first pass: they are the same in every
  // pass (the list and the flags do not change). The λ half stores each visited pair's ∇W_ij
  // and s_corr for the Δp half (positions do not change in between): a row's pairs as
  // columns, rows packed (padding takes no room). Kept per thread across calls, so that a step does not page in fresh
  // memory.
  constexpr int kSlot = DIM + 1;
  constexpr int kSums = DIM + 2;  // per particle: ρ (less the self term), ∇_i C_i, Σ_j |∇_j C_i|²
  // What a pair reads of its partner j, packed per particle so that one gather brings it:
  // in the λ half the iterate and m_j, in the Δp half λ_j and m_j.
  constexpr int kRecord = DIM + 1;
  JPBF_SCRATCH(std::vector<T>, slot_buffer);
  JPBF_SCRATCH(std::vector<int32_t>, partner_buffer);
  JPBF_SCRATCH(std::vector<int32_t>, count_buffer);
  JPBF_SCRATCH(std::vector<T>, sum_buffer);
  JPBF_SCRATCH(std::vector<T>, record_buffer);
  JPBF_SCRATCH(std::vector<T>, lam_buffer);
  JPBF_SCRATCH(std::vector<T>, wall_buffer);  // ∇φ_i of the current pass, for the Δp half
  if (options.iterations == 0) {
    std::memcpy(x_out, x_in, sizeof(T) * n * DIM);
    return;
  }
  if (boundary_terms && wall_buffer.size() < static_cast<size_t>(n * DIM)) {
    wall_buffer.resize(n * DIM);
  }
  if (slot_buffer.size() < static_cast<size_t>(n * k * kSlot)) slot_buffer.resize(n * k * kSlot);
  if (partner_buffer.size() < static_cast<size_t>(n * k)) partner_buffer.resize(n * k);
  if (count_buffer.size() < static_cast<size_t>(n)) count_buffer.resize(n);
  if (record_buffer.size() < static_cast<size_t>(2 * n * kRecord)) {
    record_buffer.resize(2 * n * kRecord);
  }
  if (lam_buffer.size() < static_cast<size_t>(2 * n)) lam_buffer.resize(2 * n);
  sum_buffer.assign(static_cast<size_t>(workers) * n * kSums, T(0));
  T* const wall_grad = wall_buffer.data();
  T* const slots = slot_buffer.data();
  int32_t* const partners = partner_buffer.data();
  int32_t* const counts = count_buffer.data();
  T* const sums = sum_buffer.data();
  T* const lam_mass = lam_buffer.data();  // [n][2]: λ_i, m_i
  // The passes' iterates ping-pong between two arrays of records (position, mass).
  T* const current = record_buffer.data();
  T* const next = current + n * kRecord;
  for (int64_t i = 0; i < n; ++i) {
    for (int d = 0; d < DIM; ++d) current[i * kRecord + d] = x_in[i * DIM + d];
    current[i * kRecord + DIM] = next[i * kRecord + DIM] = lam_mass[2 * i + 1] = mass[i];
  }
  // s_corr's (W/W(Δq))^n by multiplication when n is a small whole number (n = 4 is the
  // paper's): exp and log per pair cost more than the rest of the pair.
  const int whole_n = (scorr_n == std::round(scorr_n) && scorr_n >= 1 && scorr_n <= 16)
                          ? static_cast<int>(scorr_n) : 0;
  // s_corr,ij for m pairs (their W), in loops the compiler runs several pairs at a time;
  // `ratio` is scratch for W/W(Δq), divided once.
  auto tensile = [&](int64_t m, const T* __restrict w, T* __restrict ratio, T* __restrict out) {
    if (whole_n == 0) {
      for (int64_t t = 0; t < m; ++t) {
        out[t] = w[t] > 0 ? scorr_scale * std::exp(scorr_n * std::log(w[t] / w_dq)) : T(0);
      }
      return;
    }
    for (int64_t t = 0; t < m; ++t) ratio[t] = w[t] / w_dq;
    for (int64_t t = 0; t < m; ++t) out[t] = ratio[t];
    for (int e = 1; e < whole_n; ++e) {
      for (int64_t t = 0; t < m; ++t) out[t] *= ratio[t];
    }
    for (int64_t t = 0; t < m; ++t) out[t] *= scorr_scale;
  };
  jpbf::Barrier barrier(workers);
  jpbf::RunWorkers(workers, n, [&](int worker, int64_t first, int64_t last) {
    T* cur = current;
    T* nxt = next;
    T* const mine = sums + static_cast<int64_t>(worker) * n * kSums;
    T* const my_slots = slots + first * k * kSlot;  // this worker's rows, packed from here
    int32_t* const my_partners = partners + first * k;
    std::vector<T> diff_columns[DIM];
    for (int d = 0; d < DIM; ++d) diff_columns[d].resize(k);
    const T* diff[DIM];
    for (int d = 0; d < DIM; ++d) diff[d] = diff_columns[d].data();
    std::vector<T> pair_r2(k), pair_w(k), pair_scale(k), pair_ratio(k);
    for (int64_t pass = 0; pass < options.iterations; ++pass) {
      // The pairs' parts of ρ, ∇C and Σ|∇_j C|², to both ends.
      T* slot = my_slots;
      int32_t* partner = my_partners;
      for (int64_t i = first; i < last; ++i) {
        const T* xi = cur + i * kRecord;
        const int8_t dynamic_i = dynamic[i];
        // The row's pairs above i, then their geometry in one batch.
        if (pass == 0) {
          counts[i] = static_cast<int32_t>(
              VisitedPartners<VisitsPair>(idx + i * k, k, n, i, dynamic, partner));
        }
        const int64_t m = counts[i];
        const int32_t* const neighbor = partner;
        partner += m;
        for (int64_t t = 0; t < m; ++t) {
          const T* xj = cur + int64_t{neighbor[t]} * kRecord;
          for (int d = 0; d < DIM; ++d) diff_columns[d][t] = xi[d] - xj[d];
        }
        kernel.Geometry(m, diff, pair_r2.data(), pair_w.data(), pair_scale.data());
        // The row's stored parts, a column each: ∇W_ij per axis, then s_corr (filled in
        // batched loops; a coincident pair's ∇W after).
        T* const columns = slot;
        slot += m * kSlot;
        T* grad[DIM];
        for (int d = 0; d < DIM; ++d) grad[d] = columns + d * m;
        kernel.GradientColumns(m, static_cast<int32_t>(i), neighbor, diff, pair_r2.data(),
                               pair_scale.data(), grad);
        if (options.scorr) tensile(m, pair_w.data(), pair_ratio.data(), columns + DIM * m);
        const T mass_i = mass[i], volume_i = mass_i * inv_rho0;
        T rho = 0, grad_i[DIM] = {}, norm_sq_j = 0;
        for (int64_t t = 0; t < m; ++t) {
          const int32_t j = neighbor[t];
          T g[DIM];
          for (int d = 0; d < DIM; ++d) g[d] = columns[d * m + t];
          const T w = pair_w[t];
          const T mass_j = cur[int64_t{j} * kRecord + DIM];
          const T volume_j = mass_j * inv_rho0;
          T g2 = 0;
          for (int d = 0; d < DIM; ++d) g2 += g[d] * g[d];
          rho += mass_j * w;
          for (int d = 0; d < DIM; ++d) grad_i[d] += volume_j * g[d];
          // Branch-free (adds +0 for a static j): near static particles the flag follows
          // no pattern.
          norm_sq_j += T(dynamic[j] != 0) * (volume_j * volume_j * g2);
          T* to_j = mine + int64_t{j} * kSums;
          to_j[0] += mass_i * w;
          for (int d = 0; d < DIM; ++d) to_j[1 + d] -= volume_i * g[d];
          if (dynamic_i) to_j[DIM + 1] += volume_i * volume_i * g2;
        }
        T* to_i = mine + i * kSums;
        to_i[0] += rho;
        for (int d = 0; d < DIM; ++d) to_i[1 + d] += grad_i[d];
        to_i[DIM + 1] += norm_sq_j;
      }
      barrier.Wait();
      // λ_i from ρ_i and the constraint gradients.
      for (int64_t i = first; i < last; ++i) {
        T total[kSums];
        TakeWorkerSums(sums, workers, n, kSums, i, kSums, total);
        if (!dynamic[i]) {
          lam_mass[2 * i] = 0;
          continue;
        }
        const T* xi = cur + i * kRecord;
        const T rho = mass[i] * self_w + total[0];
        T grad_i[DIM];
        for (int d = 0; d < DIM; ++d) grad_i[d] = total[1 + d];
        const T norm_sq_j = total[DIM + 1];
        T wall_phi = 0;
        if (boundary_terms) {
          T* gw = wall_grad + i * DIM;
          for (int d = 0; d < DIM; ++d) gw[d] = 0;
          if (walls_on) wall_phi = walls.Fraction(xi, gw);
          for (int64_t b = 0; planes && b < n_planes; ++b) {  // φ_b(d) and φ_b'(d) n
            if (!(plane_roles[b] & kDensity)) continue;
            const T* plane = planes + (i * n_planes + b) * (DIM + 1);
            T distance = plane[DIM], slope;
            for (int d = 0; d < DIM; ++d) distance += plane[d] * xi[d];
            wall_phi += walls.Planar(distance, &slope);
            for (int d = 0; d < DIM; ++d) gw[d] += slope * plane[d];
          }
          for (int d = 0; d < DIM; ++d) grad_i[d] += gw[d];
        }
        T denominator = norm_sq_j;
        for (int d = 0; d < DIM; ++d) denominator += grad_i[d] * grad_i[d];
        denominator += epsilon;
        const T unclamped = rho * inv_rho0 + wall_phi - T(1);
        T constraint = unclamped;
        if (options.unilateral) constraint = std::max(constraint, T(0));
        const T lam_i = denominator > 0 ? -constraint / denominator : T(0);
        lam_mass[2 * i] = lam_i;
        if (keep) {
          T* v = keep->values + (pass * n + i) * (kValues + 2 * DIM);
          v[0] = lam_i;
          v[1] = constraint;
          v[2] = denominator;
          v[3] = !options.unilateral || unclamped > 0 ? T(1) : (unclamped == 0 ? T(0.5) : T(0));
          v[4] = rho;
          v[5] = norm_sq_j;
          for (int d = 0; d < DIM; ++d) {
            v[kValues + d] = grad_i[d];
            v[kValues + DIM + d] = walls_on ? wall_grad[i * DIM + d] : T(0);
          }
        }
      }
      barrier.Wait();
      // The pairs' parts of Δp_i = (1/ρ0) Σ_j (m_j λ_i + m_i λ_j + m_j s_corr) ∇W_ij, to
      // both ends.
      const T* stored = my_slots;
      const int32_t* stored_partner = my_partners;
      for (int64_t i = first; i < last; ++i) {
        const T lam_i = lam_mass[2 * i], mass_i = mass[i];
        T delta[DIM] = {};
        const int64_t m = counts[i];
        const T* const columns = stored;
        stored += m * kSlot;
        for (int64_t t = 0; t < m; ++t) {
          const int32_t j = *stored_partner++;
          T g[DIM + 1];
          for (int d = 0; d <= DIM; ++d) g[d] = columns[d * m + t];
          const T lam_j = lam_mass[2 * int64_t{j}], mass_j = lam_mass[2 * int64_t{j} + 1];
          const T shared = mass_j * lam_i + mass_i * lam_j;
          T to_i = shared, to_j = shared;
          if (options.scorr) {
            to_i += mass_j * g[DIM];
            to_j += mass_i * g[DIM];
          }
          to_i *= inv_rho0;
          to_j *= inv_rho0;
          T* out_j = mine + int64_t{j} * kSums;
          for (int d = 0; d < DIM; ++d) {
            delta[d] += to_i * g[d];
            out_j[d] -= to_j * g[d];
          }
        }
        T* out_i = mine + i * kSums;
        for (int d = 0; d < DIM; ++d) out_i[d] += delta[d];
      }
      barrier.Wait();
      // x_i + Δp_i, then the box.
      const bool last_pass = pass + 1 == options.iterations;
      for (int64_t i = first; i < last; ++i) {
        const T* xi = cur + i * kRecord;
        T* out = last_pass ? x_out + i * DIM : nxt + i * kRecord;
        T delta[DIM];
        TakeWorkerSums(sums, workers, n, kSums, i, DIM, delta);
        if (keep) {
          for (int d = 0; d < DIM; ++d) keep->iterates[(pass * n + i) * DIM + d] = xi[d];
        }
        if (!dynamic[i]) {  // static particles stay where they are
          for (int d = 0; d < DIM; ++d) out[d] = xi[d];
          continue;
        }
        if (boundary_terms) {
          for (int d = 0; d < DIM; ++d) delta[d] += lam_mass[2 * i] * wall_grad[i * DIM + d];
        }
        if (planes) {  // out of each body along its plane's normal in turn, then into the box
          T moved[DIM];
          for (int d = 0; d < DIM; ++d) moved[d] = xi[d] + delta[d];
          for (int64_t b = 0; b < n_planes; ++b) {
            if (!(plane_roles[b] & kCollide)) continue;
            const T* plane = planes + (i * n_planes + b) * (DIM + 1);
            T distance = plane[DIM];
            for (int d = 0; d < DIM; ++d) distance += plane[d] * moved[d];
            const T push = std::max(body_margin - distance, T(0));
            for (int d = 0; d < DIM; ++d) moved[d] += push * plane[d];
          }
          for (int d = 0; d < DIM; ++d) out[d] = std::min(std::max(moved[d], lo[d]), hi[d]);
          continue;
        }
        for (int d = 0; d < DIM; ++d) out[d] = std::min(std::max(xi[d] + delta[d], lo[d]), hi[d]);
        if (keep) {
          for (int d = 0; d < DIM; ++d) keep->unclipped[(pass * n + i) * DIM + d] = xi[d] + delta[d];
        }
      }
      barrier.Wait();
      std::swap(cur, nxt);
    }
  });
}

// JAX's derivative of clip(v, lo, hi) = min(max(v, lo), hi): 1 inside, 0 outside, ½ where
// v sits on a bound (lax.max and lax.min split a tie evenly), so that the compiled backward
// pass equals the pure-JAX one even for particles resting on the margin planes.
template <typename T>
inline T ClipSlope(T v, T lo, T hi) {
  const T up = v > lo ? T(1) : (v == lo ? T(0.5) : T(0));
  const T held = std::max(v, lo);
  return up * (held < hi ? T(1) : (held == hi ? T(0.5) : T(0)));
}

// The reverse-mode derivative of SolveOne (its VJP): given the cotangent of the output
// positions, the cotangents of the input positions, the masses and the five parameters.
// The forward call kept each pass's iterate, unclipped positions and per-particle values
// (`Residuals`); the passes are undone in reverse, each in three phases over the particles
// with a barrier between (each needs its neighbours' values of the one before): (A) the
// pairs' kernel parts, and Δp's cotangent through the box's clip; (C) per particle the
// cotangents of λ, C, the denominator, ∇C_i and ρ; (D) every pair's cotangent of r_ij. Each
// pair once, from the row of its lower index: what it sends to j goes to the worker's own
// per-particle sums, added up by j's owner after a barrier.

// One pair (i, j) of a pass in the backward pass: r_ij, u = (h² − r²)₊, W, ∇W, the spiky
// scale S and its slope S'/r (0 for a coincident pair, whose ∇W is fixed), and
// s_corr,ij = K (W/W(Δq))^n with its power.
template <typename T, int DIM>
struct PairTerms {
  T r[DIM], u, w, g[DIM], scale, slope, s_corr, power;
};

// What the backward pass stores of a pair between its phases: the parts with a square root,
// a division, a power or a logarithm. The rest is rebuilt from the positions, which stay in cache, where
// storing it all made the pass bound by memory traffic (52 bytes a pair in 3D, 4× the
// forward pass's; measured 1.4× slower at 10k particles).
template <typename T>
struct StoredPair {
  T scale, slope, power;
  T ds_dw;      // ∂s_corr/∂W = n s_corr / W
  T log_ratio;  // ln(W/W(Δq)), for n's cotangent
};

// ln x for finite x > 0 in float arithmetic that the compiler runs several values at a time
// (std::log is one call per value): Cephes' logf, within 2 ulp for normal x. A subnormal x
// gives a finite value of no meaning.
inline float LogFloat(float x) {
  int32_t bits;
  std::memcpy(&bits, &x, sizeof bits);
  int32_t exponent = ((bits >> 23) & 0xff) - 126;
  bits = (bits & 0x007fffff) | 0x3f000000;  // the mantissa, in [0.5, 1)
  float m;
  std::memcpy(&m, &bits, sizeof m);
  const bool low = m < 0.707106781186547524f;
  exponent -= low ? 1 : 0;
  m = low ? m + m - 1.0f : m - 1.0f;
  const float z = m * m;
  float y = 7.0376836292e-2f;
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  const float e = static_cast<float>(exponent);
  y += -2.12194440e-4f * e - 0.5f * z;
  return m + y + 0.693359375f * e;
}
inline double LogFloat(double x) { return std::log(x); }

// What the pair phases of the backward pass read of a pair's two ends, packed per particle
// (one cache line in float32 3D) rather than gathered from eight arrays.
template <typename T, int DIM>
struct alignas(64) PairEnd {
  T x[DIM];           // the pass's iterate
  T delta_bar[DIM];   // Δp̄ (0 for static)
  T grad_c_bar[DIM];  // ∇C̄
  T lam, rho_bar, sigma_bar, mass, dynamic;
};

// One row's pairs in phase D of the backward pass, as columns: what the pairs read of the
// partner j and of the pair, and what each pair sends (its r̄_ij, both masses' cotangents and
// its shares of the parameters' cotangents).
template <typename T, int DIM>
struct PairColumns {
  std::vector<T> storage;
  T* r[DIM];
  T* g[DIM];
  T* db[DIM];  // j's Δp̄
  T* gb[DIM];  // j's ∇C̄
  T *r2, *mass, *lam, *rho_bar, *sigma_bar, *dynamic;
  T *scale, *slope, *power, *ds_dw, *log_ratio;
  T* out_r[DIM];
  T *out_m_i, *out_m_j, *out_rho0, *out_power, *out_log, *out_s;

  explicit PairColumns(int64_t k) : storage(static_cast<size_t>(k) * (5 * DIM + 17)) {
    T* next = storage.data();
    auto take = [&]() {
      T* column = next;
      next += k;
      return column;
    };
    for (int d = 0; d < DIM; ++d) {
      r[d] = take();
      g[d] = take();
      db[d] = take();
      gb[d] = take();
      out_r[d] = take();
    }
    r2 = take(), mass = take(), lam = take(), rho_bar = take(), sigma_bar = take();
    dynamic = take(), scale = take(), slope = take(), power = take(), ds_dw = take();
    log_ratio = take(), out_m_i = take(), out_m_j = take(), out_rho0 = take();
    out_power = take(), out_log = take(), out_s = take();
  }

  // Every pair's cotangents, for row i (`own`): the terms i owns (its ρ, ∇C, denominator and
  // Δp) and those j owns (seen with r_ji = −r_ij, ∇W_ji = −∇W_ij). Both owners' shares are
  // linear in W̄ and ∇W̄, so they are summed first and taken through the kernel's derivative
  // once: r̄_ij = −6P u² W̄ r + S ḡ + (S'/r)(r·ḡ) r, W̄ = W̄_i + W̄_j, ḡ = ḡ_i − ḡ_j.
  // The masses' and the parameters' shares only where they are wanted (kMass, kParams).
  template <bool kMass, bool kParams>
  void Cotangents(int64_t m, const PairEnd<T, DIM>& own, T h2, T poly6, T poly6_slope,
                  T inv_rho0, T scorr_scale) {
    const T m_i = own.mass, lam_i = own.lam, rho_bar_i = own.rho_bar;
    const T sigma_bar_i = own.sigma_bar, dynamic_i = own.dynamic;
    T db_i[DIM], gb_i[DIM];
    for (int d = 0; d < DIM; ++d) db_i[d] = own.delta_bar[d], gb_i[d] = own.grad_c_bar[d];
    const T v_i = m_i * inv_rho0;
#pragma GCC ivdep  // the columns are distinct arrays
    for (int64_t t = 0; t < m; ++t) {
      T gt[DIM], rt[DIM], dbt[DIM], gbt[DIM];
      for (int d = 0; d < DIM; ++d) {
        gt[d] = g[d][t], rt[d] = r[d][t], dbt[d] = db[d][t], gbt[d] = gb[d][t];
      }
      const T m_j = mass[t], lam_j = lam[t], v_j = m_j * inv_rho0;
      const T sc = scorr_scale * power[t], ds = ds_dw[t];
      T a_bar_i = 0, gg_i = 0, a_bar_j = 0, gg_j = 0, g2 = 0;
      for (int d = 0; d < DIM; ++d) {
        a_bar_i += db_i[d] * gt[d];
        gg_i += gb_i[d] * gt[d];
        a_bar_j += dbt[d] * gt[d];
        gg_j += gbt[d] * gt[d];
        g2 += gt[d] * gt[d];
      }
      a_bar_j = -a_bar_j;  // j's view: ∇W_ji = −∇W_ij
      gg_j = -gg_j;
      const T rho_bar_j = rho_bar[t], sigma_bar_j = sigma_bar[t], dynamic_j = dynamic[t];
      const T a_i = (m_j * lam_i + m_i * lam_j + m_j * sc) * inv_rho0;
      const T a_j = (m_i * lam_j + m_j * lam_i + m_i * sc) * inv_rho0;
      const T s_bar_i = m_j * a_bar_i * inv_rho0, s_bar_j = m_i * a_bar_j * inv_rho0;
      const T sig_i = dynamic_j * sigma_bar_i * T(2) * v_j * v_j;
      const T sig_j = dynamic_i * sigma_bar_j * T(2) * v_i * v_i;
      const T w_sum = m_j * rho_bar_i + s_bar_i * ds + m_i * rho_bar_j + s_bar_j * ds;
      const T s_sum = s_bar_i + s_bar_j;
      const T u = std::max(h2 - r2[t], T(0));
      const T w = poly6 * u * u * u;
      T g_sum[DIM];
      for (int d = 0; d < DIM; ++d) {
        g_sum[d] = (a_i * db_i[d] + v_j * gb_i[d]) + sig_i * gt[d] -
                   (a_j * dbt[d] + v_i * gbt[d]) + sig_j * gt[d];
      }
      if constexpr (kMass) {
        out_m_i[t] = lam_j * a_bar_i * inv_rho0 + w * rho_bar_j + gg_j * inv_rho0 +
                      (lam_j + sc) * a_bar_j * inv_rho0 +
                      dynamic_i * sigma_bar_j * T(2) * m_i * g2 * inv_rho0 * inv_rho0;
        out_m_j[t] = w * rho_bar_i + gg_i * inv_rho0 + (lam_i + sc) * a_bar_i * inv_rho0 +
                      dynamic_j * sigma_bar_i * T(2) * m_j * g2 * inv_rho0 * inv_rho0 +
                      lam_i * a_bar_j * inv_rho0;
      }
      if constexpr (kParams) {
        out_rho0[t] = -(a_i * a_bar_i + a_j * a_bar_j) * inv_rho0;
        out_power[t] = s_sum * power[t];
        out_log[t] = s_sum * sc * log_ratio[t];
        out_s[t] = s_sum * sc;
      }
      T rg = 0;
      for (int d = 0; d < DIM; ++d) rg += rt[d] * g_sum[d];
      const T radial = poly6_slope * u * u * w_sum;
      const T along = slope[t] * rg;
      for (int d = 0; d < DIM; ++d) {
        out_r[d][t] = radial * rt[d] + scale[t] * g_sum[d] + along * rt[d];
      }
    }
  }
};

// Which of the VJP's cotangents beside the positions' a caller wants: the masses' (m̄, 0
// where not) and the parameters' (0 where not). Positions' are always computed, and are
// the same either way.
struct Wanted {
  bool mass = true, params = true;
};

template <typename T, int DIM>
void SolveVjpOne(const int32_t* idx, const T* mass, const int8_t* dynamic, const T* params,
                 int64_t n, int64_t k, const Options& options, const Residuals<const T>& kept,
                 const T* y_bar, const Wanted& wanted, T* x_bar_out, T* mass_bar,
                 T* params_bar) {
  const Kernel<T, DIM> kernel(options.h);
  const T rho0 = params[0], scorr_k = params[2], scorr_n = params[3];
  const T inv_rho0 = T(1) / rho0;
  const T h = static_cast<T>(options.h);
  const T dq = params[4] * h, dq2 = dq * dq;
  const T dq_support = std::max(kernel.h2 - dq2, T(0));
  const T w_dq = kernel.poly6 * dq_support * dq_support * dq_support;
  // params[4] is p = Δq/h: W(Δq) = P (h² − p²h²)³, so dW(Δq)/dp = −6 P (h² − p²h²)² p h².
  const T dw_dq = T(-6) * kernel.poly6 * dq_support * dq_support * params[4] * h * h;
  const T self_w = kernel.poly6 * kernel.h2 * kernel.h2 * kernel.h2;
  const T scorr_scale = -scorr_k * h * h;
  const T poly6_slope = T(-6) * kernel.poly6;  // dW/dr_ij = −6 P u² r_ij
  const T spiky = kernel.spiky;
  T lo[DIM], hi[DIM];
  for (int d = 0; d < DIM; ++d) {
    lo[d] = static_cast<T>(options.lo[d] + options.walls.margin);
    hi[d] = static_cast<T>(options.hi[d] - options.walls.margin);
  }
  const bool walls_on = options.walls.on;
  const Walls<T, DIM> walls(options);
  const int64_t passes = options.iterations;

  // Per particle: λ of the pass being undone (0 for static), then cotangents.
  constexpr int kStride = kValues + 2 * DIM;
  std::vector<PairEnd<T, DIM>> ends(n);
  std::vector<T> y(y_bar, y_bar + n * DIM), x_bar(n * DIM);
  for (int64_t i = 0; i < n; ++i) mass_bar[i] = 0;
  const int workers = jpbf::WorkerCount(n);
  std::vector<T> partial(static_cast<size_t>(workers) * 5, T(0));  // per worker: params' cotangents
  // Per worker, what its pairs send to both ends: x̄ and m̄ (phase D; [workers][n][dim + 1]),
  // λ̄ (phase C, in the m̄ slots, which are free then); each phase's reader clears what it
  // has read.
  constexpr int kPart = DIM + 1;
  std::vector<T> parts(static_cast<size_t>(workers) * n * kPart);
  T* const m_parts = parts.data() + DIM;
  jpbf::Barrier barrier(workers);
  const int whole_n = (scorr_n == std::round(scorr_n) && scorr_n >= 1 && scorr_n <= 16)
                          ? static_cast<int>(scorr_n) : 0;

  // Each pass's pairs {i, j}, i < j, in the row of i (pairs of two static particles left
  // out; padding takes no room): their partner j and the stored parts, kept across calls
  // like the forward pass's buffers.
  JPBF_SCRATCH(std::vector<StoredPair<T>>, pair_buffer);
  JPBF_SCRATCH(std::vector<int32_t>, partner_buffer);
  if (pair_buffer.size() < static_cast<size_t>(n * k)) pair_buffer.resize(n * k);
  if (partner_buffer.size() < static_cast<size_t>(n * k)) partner_buffer.resize(n * k);
  std::vector<int32_t> row_count(n);
  StoredPair<T>* const pair_slots = pair_buffer.data();  // borrowed: not in the workers
  int32_t* const partner_slots = partner_buffer.data();

  jpbf::RunWorkers(workers, n, [&](int worker, int64_t first, int64_t last) {
    // The parameters' cotangents summed here and written once at the end: the workers'
    // slots share cache lines, and writing them per pair made two threads slower than one.
    T my_params[5] = {};
    StoredPair<T>* const my_pairs = pair_slots + first * k;
    int32_t* const my_partners = partner_slots + first * k;
    T* const mine = parts.data() + worker * n * kPart;
    PairColumns<T, DIM> col(k);
    using Pair = PairTerms<T, DIM>;
    auto cotangents = [&](PairColumns<T, DIM>& c, int64_t m, const PairEnd<T, DIM>& own) {
      const T h2 = kernel.h2, poly6 = kernel.poly6;
      if (wanted.mass && wanted.params) {
        c.template Cotangents<true, true>(m, own, h2, poly6, poly6_slope, inv_rho0, scorr_scale);
      } else if (wanted.mass) {
        c.template Cotangents<true, false>(m, own, h2, poly6, poly6_slope, inv_rho0, scorr_scale);
      } else if (wanted.params) {
        c.template Cotangents<false, true>(m, own, h2, poly6, poly6_slope, inv_rho0, scorr_scale);
      } else {
        c.template Cotangents<false, false>(m, own, h2, poly6, poly6_slope, inv_rho0,
                                            scorr_scale);
      }
    };
    // The pair's cheap parts from the positions, the stored ones from `stored`.
    auto expand = [&](int64_t i, int32_t j, const StoredPair<T>& stored) {
      Pair p;
      const T* xi = ends[i].x;
      const T* xj = ends[j].x;
      T r2 = 0;
      for (int d = 0; d < DIM; ++d) {
        p.r[d] = xi[d] - xj[d];
        r2 += p.r[d] * p.r[d];
      }
      p.u = std::max(kernel.h2 - r2, T(0));
      p.w = kernel.poly6 * p.u * p.u * p.u;
      p.scale = stored.scale;
      p.slope = stored.slope;
      p.power = stored.power;
      p.s_corr = scorr_scale * stored.power;
      if (r2 > kernel.tiny2) {
        for (int d = 0; d < DIM; ++d) p.g[d] = p.scale * p.r[d];
      } else {
        kernel.CoincidentGradient(static_cast<int32_t>(i), j, p.g);
      }
      return p;
    };
    // A row's stored parts, for its m pairs with partners `partner`: in loops over the pairs
    // without branches or calls, which the compiler runs several pairs at a time (their
    // square roots, divisions and logarithms are most of the phase's cost).
    std::vector<T> diff_columns[DIM];
    for (int d = 0; d < DIM; ++d) diff_columns[d].resize(k);
    std::vector<T> pair_w(k), pair_scale(k), pair_slope(k), pair_power(k),
        pair_ds_dw(k), pair_log(k), pair_ratio(k);
    auto measure_row = [&](const T* x, int64_t i, const int32_t* partner, int64_t m,
                           StoredPair<T>* out) {
      const T* xi = x + i * DIM;
      for (int d = 0; d < DIM; ++d) {
        T* __restrict column = diff_columns[d].data();
        for (int64_t t = 0; t < m; ++t) column[t] = xi[d] - x[int64_t{partner[t]} * DIM + d];
      }
      T* __restrict w = pair_w.data();
      T* __restrict scale = pair_scale.data();
      T* __restrict slope = pair_slope.data();
      T* __restrict power = pair_power.data();
      T* __restrict ds_dw = pair_ds_dw.data();
      T* __restrict log_ratio = pair_log.data();
      const T* diff[DIM];
      for (int d = 0; d < DIM; ++d) diff[d] = diff_columns[d].data();
      const T tiny2 = kernel.tiny2, h2 = kernel.h2, poly6 = kernel.poly6, c = spiky, reach_h = h;
#pragma GCC ivdep  // the columns are distinct arrays
      for (int64_t t = 0; t < m; ++t) {
        T q = 0;
        for (int d = 0; d < DIM; ++d) q += diff[d][t] * diff[d][t];
        // A coincident pair (r² ≤ tiny²) has a fixed ∇W: S and S' are 0.
        const T apart = q > tiny2 ? T(1) : T(0);
        const T r = std::sqrt(std::max(q, tiny2));
        const T inv_r = T(1) / r;
        const T reach = std::max(reach_h - r, T(0));
        const T u = std::max(h2 - q, T(0));
        // S(r) = −c (h − r)²/r, S'(r) = c (h − r)(h + r)/r²; kept as S'/r.
        scale[t] = apart * (-c * reach * reach * inv_r);
        slope[t] = apart * (c * reach * (reach_h + r) * (inv_r * inv_r * inv_r));
        w[t] = poly6 * u * u * u;
      }
      if (options.scorr) {
        const T smallest = std::numeric_limits<T>::min(), n_scale = scorr_n * scorr_scale;
        for (int64_t t = 0; t < m; ++t) power[t] = std::max(w[t] / w_dq, smallest);
        if (wanted.params) {  // for n's cotangent only
          for (int64_t t = 0; t < m; ++t) {
            const T tensile = w[t] > 0 ? T(1) : T(0);
            log_ratio[t] = tensile * LogFloat(power[t]);
          }
        } else {
          for (int64_t t = 0; t < m; ++t) log_ratio[t] = T(0);
        }
        if (whole_n == 0) {
          for (int64_t t = 0; t < m; ++t) power[t] = std::exp(scorr_n * std::log(power[t]));
        } else {
          T* __restrict ratio = pair_ratio.data();
          for (int64_t t = 0; t < m; ++t) ratio[t] = power[t];
          for (int e = 1; e < whole_n; ++e) {
            for (int64_t t = 0; t < m; ++t) power[t] *= ratio[t];
          }
        }
        // s = K (W/W(Δq))^n: ∂s/∂W = n s / W.
        for (int64_t t = 0; t < m; ++t) {
          const T tensile = w[t] > 0 ? T(1) : T(0);
          power[t] *= tensile;
          ds_dw[t] = tensile * n_scale * power[t] / std::max(w[t], smallest);
        }
      } else {
        for (int64_t t = 0; t < m; ++t) power[t] = ds_dw[t] = log_ratio[t] = T(0);
      }
      for (int64_t t = 0; t < m; ++t) {
        out[t] = StoredPair<T>{scale[t], slope[t], power[t], ds_dw[t], log_ratio[t]};
      }
    };

    for (int64_t pass = passes - 1; pass >= 0; --pass) {
      const T* x = kept.iterates + pass * n * DIM;
      const T* unclipped = kept.unclipped + pass * n * DIM;
      const T* values = kept.values + pass * n * kStride;
      // (A) every pair's stored parts; λ; the cotangent of Δp_i through the box's clip, and
      // x_i's direct share.
      StoredPair<T>* slot = my_pairs;
      int32_t* partner = my_partners;
      for (int64_t i = first; i < last; ++i) {
        if (pass == passes - 1) {  // a row's pairs are the same in every pass
          row_count[i] = static_cast<int32_t>(
              VisitedPartners<VisitsPair>(idx + i * k, k, n, i, dynamic, partner));
        }
        const int64_t count = row_count[i];
        measure_row(x, i, partner, count, slot);
        slot += count;
        partner += count;
        PairEnd<T, DIM>& end = ends[i];
        T* db = end.delta_bar;
        T* xb = x_bar.data() + i * DIM;
        const T* yb = y.data() + i * DIM;
        end.lam = dynamic[i] ? values[i * kStride] : T(0);
        end.mass = mass[i];
        end.dynamic = dynamic[i] ? T(1) : T(0);
        for (int d = 0; d < DIM; ++d) end.x[d] = x[i * DIM + d];
        for (int d = 0; d < DIM; ++d) {
          const T slope =
              dynamic[i] ? ClipSlope(unclipped[i * DIM + d], lo[d], hi[d]) : T(1);
          db[d] = dynamic[i] ? slope * yb[d] : T(0);
          xb[d] = slope * yb[d];
        }
      }
      barrier.Wait();
      // (C) λ̄_i = Δp̄_i·∇φ_i + (1/ρ0) Σ_j m_j (Δp̄_i − Δp̄_j)·∇W_ij: the pairs' parts first,
      // to both ends ((Δp̄_j − Δp̄_i)·∇W_ji is the same product), into the m̄ slots.
      {
        const StoredPair<T>* stored = my_pairs;
        const int32_t* partners = my_partners;
        for (int64_t i = first; i < last; ++i) {
          const T* db = ends[i].delta_bar;
          T lam_bar_i = 0;
          for (int32_t t = 0; t < row_count[i]; ++t) {
            const int32_t j = *partners++;
            const Pair p = expand(i, j, *stored++);
            const T* dbj = ends[j].delta_bar;
            T dot = 0;
            for (int d = 0; d < DIM; ++d) dot += (db[d] - dbj[d]) * p.g[d];
            lam_bar_i += ends[j].mass * inv_rho0 * dot;
            mine[int64_t{j} * kPart + DIM] += ends[i].mass * inv_rho0 * dot;
          }
          mine[i * kPart + DIM] += lam_bar_i;
        }
      }
      barrier.Wait();
      // Then per particle C̄, the denominator's, ∇C_i's and ρ_i's cotangents, and the walls'
      // share of x̄_i.
      for (int64_t i = first; i < last; ++i) {
        T lam_bar;
        TakeWorkerSums(m_parts, workers, n, kPart, i, 1, &lam_bar);
        PairEnd<T, DIM>& end = ends[i];
        end.rho_bar = end.sigma_bar = 0;
        T* gb = end.grad_c_bar;
        for (int d = 0; d < DIM; ++d) gb[d] = 0;
        if (!dynamic[i]) continue;
        const T* db = end.delta_bar;
        const T* kept_i = values + i * kStride;
        const T constraint = kept_i[1], denom = kept_i[2], slope_c = kept_i[3];
        const T rho = kept_i[4], sigma = kept_i[5];
        const T* grad_c = kept_i + kValues;
        const T* gw = kept_i + kValues + DIM;
        for (int d = 0; d < DIM; ++d) lam_bar += db[d] * gw[d];
        if (!(denom > 0)) continue;
        const T c_bar = -lam_bar / denom * slope_c;
        const T denom_bar = lam_bar * constraint / (denom * denom);
        end.rho_bar = c_bar * inv_rho0;
        end.sigma_bar = denom_bar;
        T grad_phi_bar[DIM], g_dot = 0;
        for (int d = 0; d < DIM; ++d) {
          gb[d] = T(2) * denom_bar * grad_c[d];
          grad_phi_bar[d] = end.lam * db[d] + gb[d];
          g_dot += gb[d] * (grad_c[d] - gw[d]);
        }
        my_params[0] += -c_bar * rho * inv_rho0 * inv_rho0 -
                        T(2) * denom_bar * sigma * inv_rho0 - g_dot * inv_rho0;
        my_params[1] += denom_bar;
        if (walls_on) {
          T* xb = x_bar.data() + i * DIM;
          for (int d = 0; d < DIM; ++d) xb[d] += c_bar * gw[d];
          walls.HessianTimes(x + i * DIM, grad_phi_bar, xb);
        }
      }
      barrier.Wait();
      // (D) every pair's cotangent of r_ij: from the terms i owns (its ρ, ∇C, denominator
      // and Δp) and those j owns (seen with r_ji = −r_ij, ∇W_ji = −∇W_ij), into x̄_i and
      // −x̄_j, with both masses' cotangents. Both owners' shares are linear in W̄ and ∇W̄,
      // so they are summed first and taken through the kernel's derivative once:
      // r̄_ij = −6P u² W̄ r + S ḡ + (S'/r)(r·ḡ) r with W̄ = W̄_i + W̄_j, ḡ = ḡ_i − ḡ_j.
      //
      // A row's pairs are gathered into columns (j's terms, the pair's kernel parts), their
      // cotangents computed by one loop without branches that the compiler runs several pairs
      // at a time, and added up by a scalar one (vectorised sums would reorder them). Each
      // owner's terms are computed whether or not it is dynamic: a static particle's Δp̄, ∇C̄,
      // λ, ρ̄ and σ̄ are all 0, and so is every term it owns.
      {
        const StoredPair<T>* stored = my_pairs;
        const int32_t* partners = my_partners;
        for (int64_t i = first; i < last; ++i) {
          const int64_t m = row_count[i];
          const PairEnd<T, DIM>& end_i = ends[i];
          // The row's columns: the pairs' geometry from the iterates and the stored parts.
          for (int64_t t = 0; t < m; ++t) {
            const int32_t j = partners[t];
            const PairEnd<T, DIM>& end_j = ends[j];
            for (int d = 0; d < DIM; ++d) {
              col.r[d][t] = end_i.x[d] - end_j.x[d];
              col.db[d][t] = end_j.delta_bar[d];
              col.gb[d][t] = end_j.grad_c_bar[d];
            }
            col.mass[t] = end_j.mass;
            col.lam[t] = end_j.lam;
            col.rho_bar[t] = end_j.rho_bar;
            col.sigma_bar[t] = end_j.sigma_bar;
            col.dynamic[t] = end_j.dynamic;
            col.scale[t] = stored[t].scale;
            col.slope[t] = stored[t].slope;
            col.power[t] = stored[t].power;
            col.ds_dw[t] = stored[t].ds_dw;
            col.log_ratio[t] = stored[t].log_ratio;
          }
          for (int64_t t = 0; t < m; ++t) {
            T r2 = 0;
            for (int d = 0; d < DIM; ++d) r2 += col.r[d][t] * col.r[d][t];
            col.r2[t] = r2;
          }
          kernel.GradientColumns(m, static_cast<int32_t>(i), partners, col.r, col.r2, col.scale,
                                 col.g);
          cotangents(col, m, end_i);
          T x_i[DIM] = {};
          for (int64_t t = 0; t < m; ++t) {
            T* x_j = mine + int64_t{partners[t]} * kPart;
            for (int d = 0; d < DIM; ++d) {
              x_i[d] += col.out_r[d][t];
              x_j[d] -= col.out_r[d][t];
            }
          }
          for (int d = 0; d < DIM; ++d) mine[i * kPart + d] += x_i[d];
          if (wanted.mass) {
            T m_i = dynamic[i] ? self_w * end_i.rho_bar : T(0);
            for (int64_t t = 0; t < m; ++t) {
              mine[int64_t{partners[t]} * kPart + DIM] += col.out_m_j[t];
              m_i += col.out_m_i[t];
            }
            mine[i * kPart + DIM] += m_i;
          }
          if (wanted.params) {
            T sum_power = 0, sum_log = 0, sum_s = 0, sum_rho0 = 0;
            for (int64_t t = 0; t < m; ++t) {
              sum_rho0 += col.out_rho0[t];
              sum_power += col.out_power[t];
              sum_log += col.out_log[t];
              sum_s += col.out_s[t];
            }
            my_params[0] += sum_rho0;
            if (options.scorr) {  // the cotangents of k, n and Δq
              my_params[2] += sum_power * (-h * h);
              my_params[3] += sum_log;
              my_params[4] += sum_s * (-scorr_n / w_dq) * dw_dq;
            }
          }
          stored += m;
          partners += m;
        }
      }
      barrier.Wait();
      // The workers' sums added up (and cleared for the next pass); x̄ of this pass's input
      // is ȳ of the pass before.
      for (int64_t i = first; i < last; ++i) {
        T sum[kPart];
        TakeWorkerSums(parts.data(), workers, n, kPart, i, kPart, sum);
        mass_bar[i] += sum[DIM];
        for (int d = 0; d < DIM; ++d) y[i * DIM + d] = x_bar[i * DIM + d] += sum[d];
      }
      barrier.Wait();
    }
    for (int c = 0; c < 5; ++c) partial[worker * 5 + c] = my_params[c];
  });
  for (int64_t i = 0; i < n * DIM; ++i) x_bar_out[i] = y[i];
  for (int c = 0; c < 5; ++c) {
    T total = 0;
    for (int w = 0; w < workers; ++w) total += partial[w * 5 + c];
    params_bar[c] = wanted.params ? total : T(0);
  }
}

// Sizes of a call on positions [B..., N, dim] with neighbour lists [B..., N, K].
struct Particles {
  int64_t batch, n, dim, k;
};

// Reads the sizes; an error when positions are not [..., N, 2|3] or idx is not int32.
ffi::Error ReadSizes(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx, Particles* p) {
  auto dims = position.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("positions must be [..., N, dim]");
  *p = Particles{0, dims[dims.size() - 2], dims.back(), idx.dimensions().back()};
  if (p->dim != 2 && p->dim != 3) return ffi::Error::InvalidArgument("dim must be 2 or 3");
  if (idx.element_type() != ffi::S32) return ffi::Error::InvalidArgument("idx must be int32");
  p->batch = p->n > 0 ? position.element_count() / (p->n * p->dim) : 0;
  return ffi::Error::Success();
}

// The sizes of a call on positions in a box with int8 dynamic flags; an error for one whose
// box bounds or flags do not fit.
ffi::Error ReadBoxCall(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx,
                       const ffi::AnyBuffer& dynamic, ffi::Span<const double> lo,
                       ffi::Span<const double> hi, Particles* p) {
  if (ffi::Error error = ReadSizes(position, idx, p); error.failure()) return error;
  if (lo.size() != static_cast<size_t>(p->dim) || hi.size() != static_cast<size_t>(p->dim)) {
    return ffi::Error::InvalidArgument("one box bound per axis");
  }
  if (dynamic.element_type() != ffi::S8) return ffi::Error::InvalidArgument("dynamic must be int8");
  return ffi::Error::Success();
}

// Reads the walls' attributes into `table` (the density passes use its margin; the frame
// pass, which counts the ghost lattice in any wall mode, does not).
ffi::Error ReadWallTable(int64_t dim, double wall_margin, double wall_scale,
                         ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
                         ffi::Span<const double> wall_multiplicity,
                         ffi::Span<const int64_t> wall_terms, WallTable* table) {
  if (wall_terms.size() != static_cast<size_t>(dim) || wall_q2.size() != wall_multiplicity.size() ||
      wall_offsets.size() > static_cast<size_t>(kMaxRows) / 2) {
    return ffi::Error::InvalidArgument("malformed wall table");
  }
  table->on = true;
  table->margin = wall_margin;
  table->scale = wall_scale;
  table->offsets.assign(wall_offsets.begin(), wall_offsets.end());
  size_t start = 0;
  for (int64_t c = 0; c < dim; ++c) {
    const size_t end = start + static_cast<size_t>(wall_terms[c]);
    if (end > wall_q2.size()) return ffi::Error::InvalidArgument("malformed wall table");
    table->q2[c].assign(wall_q2.begin() + start, wall_q2.begin() + end);
    table->multiplicity[c].assign(wall_multiplicity.begin() + start, wall_multiplicity.begin() + end);
    start = end;
  }
  return ffi::Error::Success();
}

template <typename T>
ffi::Error SolveBatch(ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass,
                      ffi::AnyBuffer dynamic, ffi::AnyBuffer params, int64_t batch, int64_t n,
                      int64_t dim, int64_t k, const Options& options, T* out) {
  if (mass.element_type() != position.element_type() ||
      params.element_type() != position.element_type()) {
    return ffi::Error::InvalidArgument("mass and params must have the positions' dtype");
  }
  auto one = dim == 2 ? SolveOne<T, 2> : SolveOne<T, 3>;
  const T* x = position.typed_data<T>();
  const int32_t* nbr = idx.typed_data<int32_t>();
  const T* m = mass.typed_data<T>();
  const int8_t* dyn = dynamic.typed_data<int8_t>();
  const T* p = params.typed_data<T>();
  for (int64_t b = 0; b < batch; ++b) {
    one(x + b * n * dim, nbr + b * n * k, m + b * n, dyn + b * n, p + b * 5, n, k, options,
        out + b * n * dim, nullptr);
  }
  return ffi::Error::Success();
}

// The options of a density-solve call, from its attributes; an error where they do not fit.
ffi::Error ReadSolveOptions(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx,
                            const ffi::AnyBuffer& dynamic, int64_t iterations, double h,
                            ffi::Span<const double> lo, ffi::Span<const double> hi,
                            bool unilateral, bool scorr, bool walls, double wall_margin,
                            double wall_scale, ffi::Span<const double> wall_offsets,
                            ffi::Span<const double> wall_q2,
                            ffi::Span<const double> wall_multiplicity,
                            ffi::Span<const int64_t> wall_terms, Particles* sizes,
                            Options* options) {
  if (ffi::Error error = ReadBoxCall(position, idx, dynamic, lo, hi, sizes); error.failure()) {
    return error;
  }
  *options = Options{iterations, h, {0, 0, 0}, {0, 0, 0}, unilateral, scorr, WallTable{}};
  for (int64_t d = 0; d < sizes->dim; ++d) {
    options->lo[d] = lo[d];
    options->hi[d] = hi[d];
  }
  if (walls) {
    return ReadWallTable(sizes->dim, wall_margin, wall_scale, wall_offsets, wall_q2,
                         wall_multiplicity, wall_terms, &options->walls);
  }
  return ffi::Error::Success();
}

ffi::Error DensitySolveImpl(ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass,
                            ffi::AnyBuffer dynamic, ffi::AnyBuffer params, int64_t iterations,
                            double h, ffi::Span<const double> lo, ffi::Span<const double> hi,
                            bool unilateral, bool scorr, bool walls, double wall_margin,
                            double wall_scale, ffi::Span<const double> wall_offsets,
                            ffi::Span<const double> wall_q2, ffi::Span<const double> wall_multiplicity,
                            ffi::Span<const int64_t> wall_terms, ffi::Result<ffi::AnyBuffer> out) {
  Particles sizes;
  Options options;
  if (ffi::Error error = ReadSolveOptions(position, idx, dynamic, iterations, h, lo, hi,
                                          unilateral, scorr, walls, wall_margin, wall_scale,
                                          wall_offsets, wall_q2, wall_multiplicity, wall_terms,
                                          &sizes, &options);
      error.failure()) {
    return error;
  }
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  if (n == 0 || batch == 0) return ffi::Error::Success();
  switch (position.element_type()) {
    case ffi::F32:
      return SolveBatch<float>(position, idx, mass, dynamic, params, batch, n, dim, k, options,
                               out->typed_data<float>());
    case ffi::F64:
      return SolveBatch<double>(position, idx, mass, dynamic, params, batch, n, dim, k, options,
                                out->typed_data<double>());
    default:
      return ffi::Error::InvalidArgument("positions must be float32 or float64");
  }
}

// The density solve with bodies (bodies.py): each particle's boundary planes [B..., N, P,
// dim + 1] as a further input, `body_margin` and `plane_roles` (P) as attributes. The wall table is always given (the
// planes use its one-wall terms); `walls` says whether the domain's walls count.
ffi::Error DensitySolveBodiesImpl(
    ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass, ffi::AnyBuffer dynamic,
    ffi::AnyBuffer params, ffi::AnyBuffer planes, int64_t iterations, double h,
    ffi::Span<const double> lo, ffi::Span<const double> hi, bool unilateral, bool scorr,
    bool walls, double wall_margin, double wall_scale, ffi::Span<const double> wall_offsets,
    ffi::Span<const double> wall_q2, ffi::Span<const double> wall_multiplicity,
    ffi::Span<const int64_t> wall_terms, double body_margin,
    ffi::Span<const int64_t> plane_roles, ffi::Result<ffi::AnyBuffer> out) {
  Particles sizes;
  Options options;
  if (ffi::Error error = ReadSolveOptions(position, idx, dynamic, iterations, h, lo, hi,
                                          unilateral, scorr, true, wall_margin, wall_scale,
                                          wall_offsets, wall_q2, wall_multiplicity, wall_terms,
                                          &sizes, &options);
      error.failure()) {
    return error;
  }
  options.walls.on = walls;
  options.body_margin = body_margin;
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  const auto type = position.element_type();
  if (mass.element_type() != type || params.element_type() != type ||
      planes.element_type() != type) {
    return ffi::Error::InvalidArgument("mass, params and planes must have the positions' dtype");
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  const int64_t per = batch * n * (dim + 1);
  if (planes.element_count() % static_cast<size_t>(per) != 0) {
    return ffi::Error::InvalidArgument("planes must be [..., N, P, dim + 1]");
  }
  options.n_planes = static_cast<int64_t>(planes.element_count() / per);
  if (static_cast<int64_t>(plane_roles.size()) != options.n_planes) {
    return ffi::Error::InvalidArgument("plane_roles must give one role per plane");
  }
  options.plane_roles = plane_roles.begin();
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? SolveOne<T, 2> : SolveOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      Options member = options;
      member.planes = planes.typed_data<T>() + b * n * options.n_planes * (dim + 1);
      one(position.typed_data<T>() + b * n * dim, idx.typed_data<int32_t>() + b * n * k,
          mass.typed_data<T>() + b * n, dynamic.typed_data<int8_t>() + b * n,
          params.typed_data<T>() + b * 5, n, k, member, out->typed_data<T>() + b * n * dim,
          nullptr);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

// The density solve, keeping what its VJP needs (`Residuals`).
ffi::Error DensitySolveResidualsImpl(
    ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass, ffi::AnyBuffer dynamic,
    ffi::AnyBuffer params, int64_t iterations, double h, ffi::Span<const double> lo,
    ffi::Span<const double> hi, bool unilateral, bool scorr, bool walls, double wall_margin,
    double wall_scale, ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
    ffi::Span<const double> wall_multiplicity, ffi::Span<const int64_t> wall_terms,
    ffi::Result<ffi::AnyBuffer> out, ffi::Result<ffi::AnyBuffer> iterates,
    ffi::Result<ffi::AnyBuffer> unclipped, ffi::Result<ffi::AnyBuffer> values) {
  Particles sizes;
  Options options;
  if (ffi::Error error = ReadSolveOptions(position, idx, dynamic, iterations, h, lo, hi,
                                          unilateral, scorr, walls, wall_margin, wall_scale,
                                          wall_offsets, wall_q2, wall_multiplicity, wall_terms,
                                          &sizes, &options);
      error.failure()) {
    return error;
  }
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  const auto type = position.element_type();
  if (mass.element_type() != type || params.element_type() != type) {
    return ffi::Error::InvalidArgument("mass and params must have the positions' dtype");
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  const int64_t stride = kValues + 2 * dim;
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? SolveOne<T, 2> : SolveOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      const Residuals<T> keep{iterates->typed_data<T>() + b * iterations * n * dim,
                              unclipped->typed_data<T>() + b * iterations * n * dim,
                              values->typed_data<T>() + b * iterations * n * stride};
      one(position.typed_data<T>() + b * n * dim, idx.typed_data<int32_t>() + b * n * k,
          mass.typed_data<T>() + b * n, dynamic.typed_data<int8_t>() + b * n,
          params.typed_data<T>() + b * 5, n, k, options, out->typed_data<T>() + b * n * dim,
          &keep);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

// The density solve's VJP: the cotangent of its output positions in; those of its positions,
// masses and parameters out.
ffi::Error DensitySolveVjpImpl(
    ffi::AnyBuffer idx, ffi::AnyBuffer mass, ffi::AnyBuffer dynamic, ffi::AnyBuffer params,
    ffi::AnyBuffer cotangent, ffi::AnyBuffer iterates, ffi::AnyBuffer unclipped,
    ffi::AnyBuffer values, int64_t iterations, double h, ffi::Span<const double> lo,
    ffi::Span<const double> hi, bool unilateral, bool scorr, bool walls, double wall_margin,
    double wall_scale, ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
    ffi::Span<const double> wall_multiplicity, ffi::Span<const int64_t> wall_terms,
    bool mass_cotangent, bool params_cotangent, ffi::Result<ffi::AnyBuffer> position_bar,
    ffi::Result<ffi::AnyBuffer> mass_bar, ffi::Result<ffi::AnyBuffer> params_bar) {
  Particles sizes;
  Options options;
  if (ffi::Error error = ReadSolveOptions(cotangent, idx, dynamic, iterations, h, lo, hi,
                                          unilateral, scorr, walls, wall_margin, wall_scale,
                                          wall_offsets, wall_q2, wall_multiplicity, wall_terms,
                                          &sizes, &options);
      error.failure()) {
    return error;
  }
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  const auto type = cotangent.element_type();
  for (const ffi::AnyBuffer* buffer : {&mass, &params, &iterates, &unclipped, &values}) {
    if (buffer->element_type() != type) {
      return ffi::Error::InvalidArgument("every float input must have the cotangent's dtype");
    }
  }
  const int64_t stride = kValues + 2 * dim;
  const Wanted wanted{mass_cotangent, params_cotangent};
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? SolveVjpOne<T, 2> : SolveVjpOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      T* pb = params_bar->typed_data<T>() + b * 5;
      if (n == 0) {
        for (int c = 0; c < 5; ++c) pb[c] = 0;
        continue;
      }
      const Residuals<const T> kept{iterates.typed_data<T>() + b * iterations * n * dim,
                                    unclipped.typed_data<T>() + b * iterations * n * dim,
                                    values.typed_data<T>() + b * iterations * n * stride};
      one(idx.typed_data<int32_t>() + b * n * k, mass.typed_data<T>() + b * n,
          dynamic.typed_data<int8_t>() + b * n, params.typed_data<T>() + b * 5, n, k, options,
          kept, cotangent.typed_data<T>() + b * n * dim, wanted,
          position_bar->typed_data<T>() + b * n * dim, mass_bar->typed_data<T>() + b * n, pb);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

// XSPH viscosity (solver.xsph_viscosity): c Σ_j V_j W_ij (v_j − v_i) over fluid neighbours j,
// zero for static i. Each row gathers its own sum: a pair's term is too cheap (no square
// root) for visiting it once and sending its share to the other end to pay (measured no
// faster, 10k and 48.5k).
template <typename T, int DIM>
void XsphOne(const T* x, const T* v, const int32_t* idx, const T* mass, const int8_t* dynamic,
             const T* params, int64_t n, int64_t k, double h, T* out) {
  const Kernel<T, DIM> kernel(h);
  const T rho0 = params[0], viscosity = params[1];
  jpbf::RunWorkers(jpbf::WorkerCount(n), n, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      T sum[DIM] = {};
      if (dynamic[i]) {
        const T* xi = x + i * DIM;
        const T* vi = v + i * DIM;
        const int32_t* row = idx + i * k;
        for (int64_t s = 0; s < k; ++s) {
          const int32_t j = row[s];
          if (j >= n) break;  // padding
          if (!dynamic[j]) continue;
          const T* xj = x + int64_t{j} * DIM;
          T r2 = 0;
          for (int d = 0; d < DIM; ++d) {
            const T delta = xi[d] - xj[d];
            r2 += delta * delta;
          }
          const T support = std::max(kernel.h2 - r2, T(0));
          const T weight = mass[j] / rho0 * (kernel.poly6 * support * support * support);
          for (int d = 0; d < DIM; ++d) sum[d] += weight * (v[int64_t{j} * DIM + d] - vi[d]);
        }
      }
      for (int d = 0; d < DIM; ++d) out[i * DIM + d] = viscosity * sum[d];
    }
  });
}

// XSPH's VJP: from the cotangent ō of its output, those of x, v, m and (ρ0, c). Each pair of
// fluid particles once, from the row of its lower index (twice the work of the forward's
// pair, so here it pays: 1.1–1.15× faster than gathering from both rows, 10k and 48.5k):
// the term for i, c V_j W (v_j − v_i), and for j, c V_i W (v_i − v_j), share W, so both
// owners' W̄ are summed and taken through dW/dx_i = −6 P u² (x_i − x_j) once, and what j
// receives goes into the worker's copy of the sums.
template <typename T, int DIM>
void XsphVjpOne(const T* x, const T* v, const int32_t* idx, const T* mass, const int8_t* dynamic,
                const T* params, const T* out_bar, int64_t n, int64_t k, double h, T* x_bar,
                T* v_bar, T* mass_bar, T* params_bar) {
  const Kernel<T, DIM> kernel(h);
  const T inv_rho0 = T(1) / params[0], viscosity = params[1];
  const T poly6_slope = T(-6) * kernel.poly6;
  constexpr int kWidth = 2 * DIM + 1;  // per particle: x̄, v̄, m̄
  const int workers = jpbf::WorkerCount(n);
  std::vector<T> parts(static_cast<size_t>(workers) * n * kWidth, T(0));
  std::vector<T> partial(static_cast<size_t>(workers) * 2, T(0));  // per worker: Σ V W (ō·Δv) for ρ0, c
  jpbf::Barrier barrier(workers);
  jpbf::RunWorkers(workers, n, [&](int worker, int64_t first, int64_t last) {
    T* const mine = parts.data() + static_cast<int64_t>(worker) * n * kWidth;
    T weighted = 0;  // Σ over pairs and owners of V_other W (ō_owner · (v_other − v_owner))
    std::vector<int32_t> visited(k);
    for (int64_t i = first; i < last; ++i) {
      if (!dynamic[i]) continue;
      const T* xi = x + i * DIM;
      const T* vi = v + i * DIM;
      const T* oi = out_bar + i * DIM;
      const T volume_i = mass[i] * inv_rho0;
      T* const mine_i = mine + i * kWidth;
      const int64_t m =
          VisitedPartners<VisitsFluidPair>(idx + i * k, k, n, i, dynamic, visited.data());
      for (int64_t t = 0; t < m; ++t) {
        const int32_t j = visited[t];
        const T* xj = x + int64_t{j} * DIM;
        const T* vj = v + int64_t{j} * DIM;
        const T* oj = out_bar + int64_t{j} * DIM;
        T r[DIM], r2 = 0, dot_i = 0, dot_j = 0;  // ō_i·(v_j − v_i), ō_j·(v_i − v_j)
        for (int d = 0; d < DIM; ++d) {
          r[d] = xi[d] - xj[d];
          r2 += r[d] * r[d];
          const T change = vj[d] - vi[d];
          dot_i += oi[d] * change;
          dot_j -= oj[d] * change;
        }
        const T u = std::max(kernel.h2 - r2, T(0));
        const T w = kernel.poly6 * u * u * u;
        const T volume_j = mass[j] * inv_rho0;
        const T to_i = viscosity * volume_j * w, to_j = viscosity * volume_i * w;
        T* const mine_j = mine + int64_t{j} * kWidth;
        for (int d = 0; d < DIM; ++d) {
          const T flow = to_i * oi[d] - to_j * oj[d];  // into v̄_j, out of v̄_i
          mine_i[DIM + d] -= flow;
          mine_j[DIM + d] += flow;
        }
        weighted += volume_j * w * dot_i + volume_i * w * dot_j;
        mine_j[2 * DIM] += viscosity * inv_rho0 * w * dot_i;
        mine_i[2 * DIM] += viscosity * inv_rho0 * w * dot_j;
        const T w_bar = viscosity * (volume_j * dot_i + volume_i * dot_j);
        const T slope = poly6_slope * u * u * w_bar;
        for (int d = 0; d < DIM; ++d) {
          mine_i[d] += slope * r[d];
          mine_j[d] -= slope * r[d];
        }
      }
    }
    // V = m/ρ0: every term is c V W (ō·Δv), so ∂/∂c = Σ V W (ō·Δv), ∂/∂ρ0 = −c/ρ0 that.
    partial[worker * 2 + 0] = -viscosity * inv_rho0 * weighted;
    partial[worker * 2 + 1] = weighted;
    barrier.Wait();
    for (int64_t i = first; i < last; ++i) {
      T sum[kWidth];
      TakeWorkerSums(parts.data(), workers, n, kWidth, i, kWidth, sum);
      for (int d = 0; d < DIM; ++d) {
        x_bar[i * DIM + d] = sum[d];
        v_bar[i * DIM + d] = sum[DIM + d];
      }
      mass_bar[i] = sum[2 * DIM];
    }
  });
  for (int c = 0; c < 2; ++c) {
    T total = 0;
    for (int w = 0; w < workers; ++w) total += partial[w * 2 + c];
    params_bar[c] = total;
  }
}

// SPH density (solver.density): m_i W(0) + Σ_j m_j W_ij, every neighbour counted.
template <typename T, int DIM>
void DensityOne(const T* x, const int32_t* idx, const T* mass, int64_t n, int64_t k, double h,
                T* rho) {
  const Kernel<T, DIM> kernel(h);
  const T self_w = kernel.poly6 * kernel.h2 * kernel.h2 * kernel.h2;
  jpbf::RunWorkers(jpbf::WorkerCount(n), n, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const T* xi = x + i * DIM;
      const int32_t* row = idx + i * k;
      T sum = 0;
      for (int64_t s = 0; s < k; ++s) {
        const int32_t j = row[s];
        if (j >= n) break;  // padding
        const T* xj = x + int64_t{j} * DIM;
        T r2 = 0;
        for (int d = 0; d < DIM; ++d) {
          const T delta = xi[d] - xj[d];
          r2 += delta * delta;
        }
        const T support = std::max(kernel.h2 - r2, T(0));
        sum += mass[j] * (kernel.poly6 * support * support * support);
      }
      rho[i] = mass[i] * self_w + sum;
    }
  });
}

// The frame's sums (solver.frame_density, diagnostics.frame_checks) in one pass over the
// pairs: ρ_i = m_i W(0) + Σ_j m_j W_ij, the walls' φ_i, the kernel number density
// scale (h⁶ + Σ_j u³) + φ_i with u = h² − r², and the bulk flag: a particle is at a free surface
// where |Σ_j (x_j − x_i) u² + ∇φ_i / (6 scale)| / moment_scale ≥ surface_offset, and bulk fluid
// is fluid neither at a surface nor next to one (a second phase, after every flag is known).
// The walls' table is always given: the diagnostic counts the ghost lattice whichever wall
// mode the constraint runs.
template <typename T, int DIM>
struct FrameTerms {
  const T* x;
  const T* mass;
  const int8_t* dynamic;
  const Kernel<T, DIM> kernel;
  const Walls<T, DIM> walls;
  const T self_w, scale, inv_moment, threshold;
  T *rho, *phi, *number;
  int8_t* surface;

  FrameTerms(const T* x, const T* mass, const int8_t* dynamic, const Options& options,
             double moment_scale, double surface_offset, T* rho, T* phi, T* number,
             int8_t* surface)
      : x(x), mass(mass), dynamic(dynamic), kernel(options.h), walls(options),
        self_w(kernel.poly6 * kernel.h2 * kernel.h2 * kernel.h2), scale(walls.scale),
        inv_moment(static_cast<T>(1.0 / moment_scale)),
        threshold(static_cast<T>(surface_offset)), rho(rho), phi(phi), number(number),
        surface(surface) {}

  // ρ_i, φ_i, the number density and the surface flag of i, from its `count` neighbours.
  void Sums(int64_t i, const int32_t* neighbours, int64_t count) const {
    const T* xi = x + i * DIM;
    T sum = 0, cubes = 0, moment[DIM] = {};
    for (int64_t s = 0; s < count; ++s) {
      const int32_t j = neighbours[s];
      const T* xj = x + int64_t{j} * DIM;
      T offset[DIM], r2 = 0;
      for (int d = 0; d < DIM; ++d) {
        offset[d] = xj[d] - xi[d];
        r2 += offset[d] * offset[d];
      }
      const T u = std::max(kernel.h2 - r2, T(0));
      const T u2 = u * u;
      sum += mass[j] * (kernel.poly6 * u2 * u);
      cubes += u2 * u;
      for (int d = 0; d < DIM; ++d) moment[d] += offset[d] * u2;
    }
    T grad[DIM] = {};
    const T wall = walls.Fraction(xi, grad);
    rho[i] = mass[i] * self_w + sum;
    phi[i] = wall;
    number[i] = scale * (kernel.h2 * kernel.h2 * kernel.h2 + cubes) + wall;
    T norm2 = 0;
    for (int d = 0; d < DIM; ++d) {
      const T m = moment[d] + grad[d] / (T(6) * scale);
      norm2 += m * m;
    }
    surface[i] = dynamic[i] && std::sqrt(norm2) * inv_moment >= threshold;
  }

  // Whether i is bulk fluid, once every surface flag is known.
  int8_t Bulk(int64_t i, const int32_t* neighbours, int64_t count) const {
    bool near = false;
    for (int64_t s = 0; s < count && !near; ++s) near = surface[neighbours[s]];
    return dynamic[i] && !surface[i] && !near;
  }
};

// A row's neighbours: up to its first padding slot.
inline int64_t RowLength(const int32_t* row, int64_t k, int64_t n) {
  int64_t count = 0;
  while (count < k && row[count] < n) ++count;
  return count;
}

template <typename T, int DIM>
void FrameOne(const T* x, const int32_t* idx, const T* mass, const int8_t* dynamic, int64_t n,
              int64_t k, const Options& options, double moment_scale, double surface_offset,
              T* rho, T* phi, T* number, int8_t* bulk) {
  std::vector<int8_t> surface(n);
  const FrameTerms<T, DIM> terms(x, mass, dynamic, options, moment_scale, surface_offset, rho,
                                 phi, number, surface.data());
  const int workers = jpbf::WorkerCount(n);
  jpbf::Barrier barrier(workers);
  jpbf::RunWorkers(workers, n, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const int32_t* row = idx + i * k;
      terms.Sums(i, row, RowLength(row, k, n));
    }
    barrier.Wait();
    for (int64_t i = first; i < last; ++i) {
      const int32_t* row = idx + i * k;
      bulk[i] = terms.Bulk(i, row, RowLength(row, k, n));
    }
  });
}

// The same frame pass on neighbours it finds itself, on the search's cell grid (grid.h) and
// in the search's order, so its sums are FrameOne's on the search's lists to the bit; with
// no capacity to run out of, and without writing and reading back [N, K] lists.
template <typename T, int DIM>
void FrameSearchOne(const T* x, const T* mass, const int8_t* dynamic, int64_t n,
                    const Options& options, const jpbf::Grid& grid, T h2, double moment_scale,
                    double surface_offset, T* rho, T* phi, T* number, int8_t* bulk) {
  const jpbf::CellSort<T, DIM> cells(x, n, grid);
  const double reach = std::sqrt(static_cast<double>(h2)) * (1.0 + 1e-3);  // as the search's
  std::vector<int8_t> surface(n);
  const FrameTerms<T, DIM> terms(x, mass, dynamic, options, moment_scale, surface_offset, rho,
                                 phi, number, surface.data());
  const int workers = jpbf::WorkerCount(n);
  // Each pair tested once, as in the search (grid.h's `Received`); the rows, below then above
  // in the grid's order, are laid out one after another (their lengths are known once every
  // slot has counted) and filled; then each row is summed and flagged in that order, as
  // searching both ways did.
  jpbf::Received received;
  received.Reset(workers, n);
  std::vector<int64_t> row_start(n + 1), worker_total(workers + 1, 0);
  std::vector<int32_t> rows;  // every row, by sorted slot
  jpbf::Barrier barrier(workers);
  jpbf::RunWorkers(workers, n, [&](int w, int64_t first, int64_t last) {
    std::vector<int32_t> above, hits;  // this worker's slots' neighbours above them, packed
    std::vector<int64_t> above_count(last - first);
    std::vector<T> distances;
    for (int64_t p = first; p < last; ++p) {
      const int64_t count = cells.Neighbours(p, h2, reach, hits, 0, distances, p + 1);
      above.insert(above.end(), hits.begin(), hits.begin() + count);
      for (int64_t s = 0; s < count; ++s) received.Count(w, hits[s]);
      above_count[p - first] = count;
    }
    barrier.Wait();
    // Row lengths, and where each row starts: this worker's total, then an offset from the
    // workers before it.
    int64_t total = 0;
    for (int64_t p = first; p < last; ++p) {
      const int64_t length = above_count[p - first] + received.Below(p);
      row_start[p] = length;
      total += length;
    }
    worker_total[w + 1] = total;
    barrier.Wait();
    if (w == 0) {
      for (int v = 0; v < workers; ++v) worker_total[v + 1] += worker_total[v];
      rows.resize(worker_total[workers]);
      row_start[n] = worker_total[workers];
    }
    barrier.Wait();
    int64_t at_row = worker_total[w];
    for (int64_t p = first; p < last; ++p) {
      const int64_t length = row_start[p];
      row_start[p] = at_row;
      at_row += length;
    }
    received.StartWriting(w);
    barrier.Wait();
    const int32_t* from = above.data();
    for (int64_t p = first; p < last; ++p) {
      const int32_t particle = cells.Particle(p);
      const int64_t count = above_count[p - first];
      int32_t* row = rows.data() + row_start[p] + received.Below(p);
      for (int64_t s = 0; s < count; ++s) {
        const int32_t q = from[s];
        rows[row_start[q] + received.NextSlot(w, q)] = particle;
        row[s] = cells.Particle(q);
      }
      from += count;
    }
    barrier.Wait();
    for (int64_t p = first; p < last; ++p) {
      terms.Sums(cells.Particle(p), rows.data() + row_start[p], row_start[p + 1] - row_start[p]);
    }
    barrier.Wait();
    for (int64_t p = first; p < last; ++p) {
      const int64_t i = cells.Particle(p);
      bulk[i] = terms.Bulk(i, rows.data() + row_start[p], row_start[p + 1] - row_start[p]);
    }
  });
}

// The frame passes' options: the box, and the walls' table whichever wall mode runs (a
// diagnostic counts the ghost lattice).
ffi::Error ReadFrameOptions(int64_t dim, double h, ffi::Span<const double> lo,
                            ffi::Span<const double> hi, double wall_scale,
                            ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
                            ffi::Span<const double> wall_multiplicity,
                            ffi::Span<const int64_t> wall_terms, Options* options) {
  *options = Options{0, h, {0, 0, 0}, {0, 0, 0}, false, false, WallTable{}};
  for (int64_t d = 0; d < dim; ++d) {
    options->lo[d] = lo[d];
    options->hi[d] = hi[d];
  }
  return ReadWallTable(dim, 0.0, wall_scale, wall_offsets, wall_q2, wall_multiplicity,
                       wall_terms, &options->walls);
}

ffi::Error FrameImpl(ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass,
                     ffi::AnyBuffer dynamic, double h, ffi::Span<const double> lo,
                     ffi::Span<const double> hi, double wall_scale,
                     ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
                     ffi::Span<const double> wall_multiplicity, ffi::Span<const int64_t> wall_terms,
                     double moment_scale, double surface_offset, ffi::Result<ffi::AnyBuffer> rho,
                     ffi::Result<ffi::AnyBuffer> phi, ffi::Result<ffi::AnyBuffer> number,
                     ffi::Result<ffi::Buffer<ffi::S8>> bulk) {
  Particles sizes;
  if (ffi::Error error = ReadBoxCall(position, idx, dynamic, lo, hi, &sizes); error.failure()) {
    return error;
  }
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  const auto type = position.element_type();
  if (mass.element_type() != type) return ffi::Error::InvalidArgument("mass must have the positions' dtype");
  Options options;
  if (ffi::Error error = ReadFrameOptions(dim, h, lo, hi, wall_scale, wall_offsets, wall_q2,
                                          wall_multiplicity, wall_terms, &options);
      error.failure()) {
    return error;
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? FrameOne<T, 2> : FrameOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      one(position.typed_data<T>() + b * n * dim, idx.typed_data<int32_t>() + b * n * k,
          mass.typed_data<T>() + b * n, dynamic.typed_data<int8_t>() + b * n, n, k, options,
          moment_scale, surface_offset, rho->typed_data<T>() + b * n,
          phi->typed_data<T>() + b * n, number->typed_data<T>() + b * n,
          bulk->typed_data() + b * n);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

ffi::Error FrameSearchImpl(ffi::AnyBuffer position, ffi::AnyBuffer mass, ffi::AnyBuffer dynamic,
                           double h, double h2, ffi::Span<const double> lo,
                           ffi::Span<const double> hi, ffi::Span<const double> cell_lo,
                           ffi::Span<const double> cell_size, ffi::Span<const int64_t> cell_counts,
                           double wall_scale, ffi::Span<const double> wall_offsets,
                           ffi::Span<const double> wall_q2,
                           ffi::Span<const double> wall_multiplicity,
                           ffi::Span<const int64_t> wall_terms, double moment_scale,
                           double surface_offset, ffi::Result<ffi::AnyBuffer> rho,
                           ffi::Result<ffi::AnyBuffer> phi, ffi::Result<ffi::AnyBuffer> number,
                           ffi::Result<ffi::Buffer<ffi::S8>> bulk) {
  auto dims = position.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("positions must be [..., N, dim]");
  const int64_t n = dims[dims.size() - 2], dim = dims.back();
  if (dim != 2 && dim != 3) return ffi::Error::InvalidArgument("dim must be 2 or 3");
  const int64_t batch = n > 0 ? position.element_count() / (n * dim) : 0;
  const size_t axes = static_cast<size_t>(dim);
  if (lo.size() != axes || hi.size() != axes || cell_lo.size() != axes ||
      cell_size.size() != axes || cell_counts.size() != axes) {
    return ffi::Error::InvalidArgument("one box bound and one cell count and size per axis");
  }
  if (dynamic.element_type() != ffi::S8) return ffi::Error::InvalidArgument("dynamic must be int8");
  const auto type = position.element_type();
  if (mass.element_type() != type) return ffi::Error::InvalidArgument("mass must have the positions' dtype");
  jpbf::Grid grid{static_cast<int>(dim), {0, 0, 0}, {1, 1, 1}, {1, 1, 1}};
  for (int64_t d = 0; d < dim; ++d) {
    if (cell_counts[d] < 1 || !(cell_size[d] > 0)) {
      return ffi::Error::InvalidArgument("cell counts and sizes must be positive");
    }
    grid.lo[d] = cell_lo[d];
    grid.size[d] = cell_size[d];
    grid.counts[d] = cell_counts[d];
  }
  Options options;
  if (ffi::Error error = ReadFrameOptions(dim, h, lo, hi, wall_scale, wall_offsets, wall_q2,
                                          wall_multiplicity, wall_terms, &options);
      error.failure()) {
    return error;
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? FrameSearchOne<T, 2> : FrameSearchOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      one(position.typed_data<T>() + b * n * dim, mass.typed_data<T>() + b * n,
          dynamic.typed_data<int8_t>() + b * n, n, options, grid, static_cast<T>(h2),
          moment_scale, surface_offset, rho->typed_data<T>() + b * n,
          phi->typed_data<T>() + b * n, number->typed_data<T>() + b * n,
          bulk->typed_data() + b * n);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

ffi::Error DensityImpl(ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass, double h,
                       ffi::Result<ffi::AnyBuffer> out) {
  Particles sizes;
  if (ffi::Error error = ReadSizes(position, idx, &sizes); error.failure()) return error;
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  const auto type = position.element_type();
  if (mass.element_type() != type) return ffi::Error::InvalidArgument("mass must have the positions' dtype");
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? DensityOne<T, 2> : DensityOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      one(position.typed_data<T>() + b * n * dim, idx.typed_data<int32_t>() + b * n * k,
          mass.typed_data<T>() + b * n, n, k, h, out->typed_data<T>() + b * n);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

ffi::Error XsphImpl(ffi::AnyBuffer position, ffi::AnyBuffer velocity, ffi::AnyBuffer idx,
                    ffi::AnyBuffer mass, ffi::AnyBuffer dynamic, ffi::AnyBuffer params, double h,
                    ffi::Result<ffi::AnyBuffer> out) {
  Particles sizes;
  if (ffi::Error error = ReadSizes(position, idx, &sizes); error.failure()) return error;
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  if (dynamic.element_type() != ffi::S8) return ffi::Error::InvalidArgument("dynamic must be int8");
  const auto type = position.element_type();
  if (velocity.element_type() != type || mass.element_type() != type ||
      params.element_type() != type) {
    return ffi::Error::InvalidArgument("velocity, mass and params must have the positions' dtype");
  }
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? XsphOne<T, 2> : XsphOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      one(position.typed_data<T>() + b * n * dim, velocity.typed_data<T>() + b * n * dim,
          idx.typed_data<int32_t>() + b * n * k, mass.typed_data<T>() + b * n,
          dynamic.typed_data<int8_t>() + b * n, params.typed_data<T>() + b * 2, n, k, h,
          out->typed_data<T>() + b * n * dim);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

ffi::Error XsphVjpImpl(ffi::AnyBuffer position, ffi::AnyBuffer velocity, ffi::AnyBuffer idx,
                       ffi::AnyBuffer mass, ffi::AnyBuffer dynamic, ffi::AnyBuffer params,
                       ffi::AnyBuffer out_bar, double h, ffi::Result<ffi::AnyBuffer> x_bar,
                       ffi::Result<ffi::AnyBuffer> v_bar, ffi::Result<ffi::AnyBuffer> mass_bar,
                       ffi::Result<ffi::AnyBuffer> params_bar) {
  Particles sizes;
  if (ffi::Error error = ReadSizes(position, idx, &sizes); error.failure()) return error;
  const int64_t batch = sizes.batch, n = sizes.n, dim = sizes.dim, k = sizes.k;
  if (dynamic.element_type() != ffi::S8) return ffi::Error::InvalidArgument("dynamic must be int8");
  const auto type = position.element_type();
  if (velocity.element_type() != type || mass.element_type() != type ||
      params.element_type() != type || out_bar.element_type() != type) {
    return ffi::Error::InvalidArgument(
        "velocity, mass, params and the cotangent must have the positions' dtype");
  }
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? XsphVjpOne<T, 2> : XsphVjpOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      const int64_t vectors = b * n * dim;
      one(position.typed_data<T>() + vectors, velocity.typed_data<T>() + vectors,
          idx.typed_data<int32_t>() + b * n * k, mass.typed_data<T>() + b * n,
          dynamic.typed_data<int8_t>() + b * n, params.typed_data<T>() + b * 2,
          out_bar.typed_data<T>() + vectors, n, k, h, x_bar->typed_data<T>() + vectors,
          v_bar->typed_data<T>() + vectors, mass_bar->typed_data<T>() + b * n,
          params_bar->typed_data<T>() + b * 2);
    }
    return ffi::Error::Success();
  };
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

// The density solve's attributes, in the order its handlers take them (after the buffers).
template <typename Binding>
auto SolveAttributes(Binding binding) {
  return std::move(binding)
      .template Attr<int64_t>("iterations")
      .template Attr<double>("h")
      .template Attr<ffi::Span<const double>>("lo")
      .template Attr<ffi::Span<const double>>("hi")
      .template Attr<bool>("unilateral")
      .template Attr<bool>("scorr")
      .template Attr<bool>("walls")
      .template Attr<double>("wall_margin")
      .template Attr<double>("wall_scale")
      .template Attr<ffi::Span<const double>>("wall_offsets")
      .template Attr<ffi::Span<const double>>("wall_q2")
      .template Attr<ffi::Span<const double>>("wall_multiplicity")
      .template Attr<ffi::Span<const int64_t>>("wall_terms");
}

// A frame pass's attributes after its box (and grid): the walls' table and the surface test,
// then its outputs (ρ without the walls, φ, the number density, bulk), in its handlers' order.
template <typename Binding>
auto FrameTail(Binding binding) {
  return std::move(binding)
      .template Attr<double>("wall_scale")
      .template Attr<ffi::Span<const double>>("wall_offsets")
      .template Attr<ffi::Span<const double>>("wall_q2")
      .template Attr<ffi::Span<const double>>("wall_multiplicity")
      .template Attr<ffi::Span<const int64_t>>("wall_terms")
      .template Attr<double>("moment_scale")
      .template Attr<double>("surface_offset")
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::Buffer<ffi::S8>>();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensity, DensityImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Attr<double>("h")
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfXsph, XsphImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // velocity
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                  .Arg<ffi::AnyBuffer>()  // params (ρ0, c)
                                  .Attr<double>("h")
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfXsphVjp, XsphVjpImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // velocity
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                  .Arg<ffi::AnyBuffer>()  // params (ρ0, c)
                                  .Arg<ffi::AnyBuffer>()  // cotangent of the output
                                  .Attr<double>("h")
                                  .Ret<ffi::AnyBuffer>()   // x̄
                                  .Ret<ffi::AnyBuffer>()   // v̄
                                  .Ret<ffi::AnyBuffer>()   // m̄
                                  .Ret<ffi::AnyBuffer>());  // (ρ̄0, c̄)

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensitySolveBodies, DensitySolveBodiesImpl,
                              SolveAttributes(ffi::Ffi::Bind()
                                                  .Arg<ffi::AnyBuffer>()  // position
                                                  .Arg<ffi::AnyBuffer>()  // idx
                                                  .Arg<ffi::AnyBuffer>()  // mass
                                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                                  .Arg<ffi::AnyBuffer>()  // params
                                                  .Arg<ffi::AnyBuffer>())  // planes
                                  .Attr<double>("body_margin")
                                  .Attr<ffi::Span<const int64_t>>("plane_roles")
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensitySolve, DensitySolveImpl,
                              SolveAttributes(ffi::Ffi::Bind()
                                                  .Arg<ffi::AnyBuffer>()  // position
                                                  .Arg<ffi::AnyBuffer>()  // idx
                                                  .Arg<ffi::AnyBuffer>()  // mass
                                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                                  .Arg<ffi::AnyBuffer>())  // params
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensitySolveResiduals, DensitySolveResidualsImpl,
                              SolveAttributes(ffi::Ffi::Bind()
                                                  .Arg<ffi::AnyBuffer>()  // position
                                                  .Arg<ffi::AnyBuffer>()  // idx
                                                  .Arg<ffi::AnyBuffer>()  // mass
                                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                                  .Arg<ffi::AnyBuffer>())  // params
                                  .Ret<ffi::AnyBuffer>()   // position after the passes
                                  .Ret<ffi::AnyBuffer>()   // iterates [passes, N, dim]
                                  .Ret<ffi::AnyBuffer>()   // unclipped [passes, N, dim]
                                  .Ret<ffi::AnyBuffer>());  // values [passes, N, 6 + 2 dim]

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensitySolveVjp, DensitySolveVjpImpl,
                              SolveAttributes(ffi::Ffi::Bind()
                                                  .Arg<ffi::AnyBuffer>()  // idx
                                                  .Arg<ffi::AnyBuffer>()  // mass
                                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                                  .Arg<ffi::AnyBuffer>()  // params
                                                  .Arg<ffi::AnyBuffer>()  // cotangent of the output
                                                  .Arg<ffi::AnyBuffer>()  // iterates
                                                  .Arg<ffi::AnyBuffer>()  // unclipped
                                                  .Arg<ffi::AnyBuffer>())  // values
                                  .Attr<bool>("mass_cotangent")
                                  .Attr<bool>("params_cotangent")
                                  .Ret<ffi::AnyBuffer>()   // cotangent of position
                                  .Ret<ffi::AnyBuffer>()   // of mass
                                  .Ret<ffi::AnyBuffer>());  // of params

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfFrameSearch, FrameSearchImpl,
                              FrameTail(ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                  .Attr<double>("h")
                                  .Attr<double>("h2")
                                  .Attr<ffi::Span<const double>>("lo")
                                  .Attr<ffi::Span<const double>>("hi")
                                  .Attr<ffi::Span<const double>>("cell_lo")
                                  .Attr<ffi::Span<const double>>("cell_size")
                                  .Attr<ffi::Span<const int64_t>>("cell_counts")));

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfFrame, FrameImpl,
                              FrameTail(ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                  .Attr<double>("h")
                                  .Attr<ffi::Span<const double>>("lo")
                                  .Attr<ffi::Span<const double>>("hi")));
