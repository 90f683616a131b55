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

//
// This header holds what the kernels' files share (passes.cc, passes_vjp.cc, xsph.cc,
// frame.cc): the walls' table, the kernels, the pair visits, and the calls' argument checks.
#pragma once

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

namespace jpbf_pairs {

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

// The plane roles' bits (bodies.COLLIDE, bodies.DENSITY).
constexpr int64_t kCollide = 1, kDensity = 2;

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
    *slope = 0;
    if (d >= h) return 0;  // every row at z ≥ d ≥ h (the offsets are ≥ 0): no term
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

  // The bodies' density planes at x (bodies.boundary_terms): adds each plane's φ_b(d) to
  // *phi and φ_b'(d) n to grad, in the planes' order. `planes`: x's n_planes planes
  // (n, c), each [DIM + 1]; only those whose role has the kDensity bit count.
  void AddPlanes(const T* x, const T* planes, int64_t n_planes, const int64_t* roles, T* phi,
                 T grad[DIM]) const {
    for (int64_t b = 0; b < n_planes; ++b) {
      if (!(roles[b] & kDensity)) continue;
      const T* plane = planes + b * (DIM + 1);
      T distance = plane[DIM], slope;
      for (int d = 0; d < DIM; ++d) distance += plane[d] * x[d];
      *phi += Planar(distance, &slope);
      for (int d = 0; d < DIM; ++d) grad[d] += slope * plane[d];
    }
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

// Sizes of a call on positions [B..., N, dim] with neighbour lists [B..., N, K].
struct Particles {
  int64_t batch, n, dim, k;
};

// Reads the sizes; an error when positions are not [..., N, 2|3] or idx is not int32.
inline ffi::Error ReadSizes(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx, Particles* p) {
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
inline ffi::Error ReadBoxCall(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx,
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
inline ffi::Error ReadWallTable(int64_t dim, double wall_margin, double wall_scale,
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

// The options of a density-solve call, from its attributes; an error where they do not fit.
inline ffi::Error ReadSolveOptions(const ffi::AnyBuffer& position, const ffi::AnyBuffer& idx,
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

// A frame pass's attributes after its box (and grid): the walls' table, the surface test and
// the body planes' roles, then its outputs (ρ without the walls, φ, the number density, bulk), in its handlers' order.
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
      .template Attr<ffi::Span<const int64_t>>("plane_roles")
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::AnyBuffer>()
      .template Ret<ffi::Buffer<ffi::S8>>();
}

// The FFI handlers' dispatch on the positions' precision: `run(T{})` for float32 or float64.
template <typename Run>
ffi::Error ByPrecision(ffi::DataType type, Run&& run) {
  if (type == ffi::F32) return run(0.0f);
  if (type == ffi::F64) return run(0.0);
  return ffi::Error::InvalidArgument("positions must be float32 or float64");
}

}  // namespace jpbf_pairs
