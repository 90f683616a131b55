// A frame's density (solver.frame_density) and checks (diagnostics.native_frame), on the
// search's lists or on neighbours the pass finds itself.
#include "pairs.h"

namespace {

using namespace jpbf_pairs;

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
// mode the constraint runs. `planes` (or null): each particle's boundary planes of the bodies,
// [N, n_planes, DIM + 1] (bodies.Planes); those whose role has the density bit add their
// φ_b(d) and φ_b'(d) n to the walls' (bodies.boundary_terms), as the density passes do.
template <typename T, int DIM>
struct FrameTerms {
  const T* x;
  const T* mass;
  const int8_t* dynamic;
  const T* planes;
  const int64_t n_planes;
  const int64_t* plane_roles;
  const Kernel<T, DIM> kernel;
  const Walls<T, DIM> walls;
  const T self_w, scale, inv_moment, threshold;
  T *rho, *phi, *number;
  int8_t* surface;

  FrameTerms(const T* x, const T* mass, const int8_t* dynamic, const T* planes,
             const Options& options, double moment_scale, double surface_offset, T* rho, T* phi,
             T* number, int8_t* surface)
      : x(x), mass(mass), dynamic(dynamic), planes(planes), n_planes(options.n_planes),
        plane_roles(options.plane_roles), kernel(options.h), walls(options),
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
    T wall = walls.Fraction(xi, grad);
    if (planes) walls.AddPlanes(xi, planes + i * n_planes * (DIM + 1), n_planes, plane_roles,
                                &wall, grad);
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
void FrameOne(const T* x, const int32_t* idx, const T* mass, const int8_t* dynamic,
              const T* planes, int64_t n, int64_t k, const Options& options, double moment_scale, double surface_offset,
              T* rho, T* phi, T* number, int8_t* bulk) {
  std::vector<int8_t> surface(n);
  const FrameTerms<T, DIM> terms(x, mass, dynamic, planes, options, moment_scale, surface_offset,
                                 rho, phi, number, surface.data());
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
void FrameSearchOne(const T* x, const T* mass, const int8_t* dynamic, const T* planes, int64_t n,
                    const Options& options, const jpbf::Grid& grid, T h2, double moment_scale,
                    double surface_offset, T* rho, T* phi, T* number, int8_t* bulk) {
  const jpbf::CellSort<T, DIM> cells(x, n, grid);
  const double reach = std::sqrt(static_cast<double>(h2)) * (1.0 + 1e-3);  // as the search's
  std::vector<int8_t> surface(n);
  const FrameTerms<T, DIM> terms(x, mass, dynamic, planes, options, moment_scale, surface_offset,
                                 rho, phi, number, surface.data());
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

// A frame pass's body planes: [..., N, P, dim + 1] in the positions' dtype with one role each,
// or empty (no bodies: P = 0).
ffi::Error ReadPlanes(const ffi::AnyBuffer& planes, ffi::Span<const int64_t> plane_roles,
                      ffi::DataType type, int64_t batch, int64_t n, int64_t dim,
                      Options* options) {
  options->n_planes = 0;
  options->plane_roles = plane_roles.begin();
  if (planes.element_count() == 0) return ffi::Error::Success();
  if (planes.element_type() != type)
    return ffi::Error::InvalidArgument("planes must have the positions' dtype");
  const int64_t per = batch * n * (dim + 1);
  if (per == 0 || planes.element_count() % static_cast<size_t>(per) != 0)
    return ffi::Error::InvalidArgument("planes must be [..., N, P, dim + 1]");
  options->n_planes = static_cast<int64_t>(planes.element_count() / per);
  if (static_cast<int64_t>(plane_roles.size()) != options->n_planes)
    return ffi::Error::InvalidArgument("plane_roles must give one role per plane");
  return ffi::Error::Success();
}

ffi::Error FrameImpl(ffi::AnyBuffer position, ffi::AnyBuffer idx, ffi::AnyBuffer mass,
                     ffi::AnyBuffer dynamic, ffi::AnyBuffer planes, double h, ffi::Span<const double> lo,
                     ffi::Span<const double> hi, double wall_scale,
                     ffi::Span<const double> wall_offsets, ffi::Span<const double> wall_q2,
                     ffi::Span<const double> wall_multiplicity, ffi::Span<const int64_t> wall_terms,
                     double moment_scale, double surface_offset, ffi::Span<const int64_t> plane_roles,
                     ffi::Result<ffi::AnyBuffer> rho,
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
  if (ffi::Error error = ReadPlanes(planes, plane_roles, type, batch, n, dim, &options);
      error.failure()) {
    return error;
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? FrameOne<T, 2> : FrameOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      const T* body_planes = options.n_planes == 0 ? nullptr
          : planes.typed_data<T>() + b * n * options.n_planes * (dim + 1);
      one(position.typed_data<T>() + b * n * dim, idx.typed_data<int32_t>() + b * n * k,
          mass.typed_data<T>() + b * n, dynamic.typed_data<int8_t>() + b * n, body_planes, n, k,
          options,
          moment_scale, surface_offset, rho->typed_data<T>() + b * n,
          phi->typed_data<T>() + b * n, number->typed_data<T>() + b * n,
          bulk->typed_data() + b * n);
    }
    return ffi::Error::Success();
  };
  return ByPrecision(type, run);
}

ffi::Error FrameSearchImpl(ffi::AnyBuffer position, ffi::AnyBuffer mass, ffi::AnyBuffer dynamic,
                           ffi::AnyBuffer planes, double h, double h2, ffi::Span<const double> lo,
                           ffi::Span<const double> hi, ffi::Span<const double> cell_lo,
                           ffi::Span<const double> cell_size, ffi::Span<const int64_t> cell_counts,
                           double wall_scale, ffi::Span<const double> wall_offsets,
                           ffi::Span<const double> wall_q2,
                           ffi::Span<const double> wall_multiplicity,
                           ffi::Span<const int64_t> wall_terms, double moment_scale,
                           double surface_offset, ffi::Span<const int64_t> plane_roles,
                           ffi::Result<ffi::AnyBuffer> rho,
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
  if (ffi::Error error = ReadPlanes(planes, plane_roles, type, batch, n, dim, &options);
      error.failure()) {
    return error;
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  auto run = [&](auto zero) -> ffi::Error {
    using T = decltype(zero);
    auto one = dim == 2 ? FrameSearchOne<T, 2> : FrameSearchOne<T, 3>;
    for (int64_t b = 0; b < batch; ++b) {
      const T* body_planes = options.n_planes == 0 ? nullptr
          : planes.typed_data<T>() + b * n * options.n_planes * (dim + 1);
      one(position.typed_data<T>() + b * n * dim, mass.typed_data<T>() + b * n,
          dynamic.typed_data<int8_t>() + b * n, body_planes, n, options, grid, static_cast<T>(h2),
          moment_scale, surface_offset, rho->typed_data<T>() + b * n,
          phi->typed_data<T>() + b * n, number->typed_data<T>() + b * n,
          bulk->typed_data() + b * n);
    }
    return ffi::Error::Success();
  };
  return ByPrecision(type, run);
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
  return ByPrecision(type, run);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfDensity, DensityImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Attr<double>("h")
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfFrameSearch, FrameSearchImpl,
                              FrameTail(ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // dynamic
                                  .Arg<ffi::AnyBuffer>()  // the bodies' planes (or empty)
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
                                  .Arg<ffi::AnyBuffer>()  // the bodies' planes (or empty)
                                  .Attr<double>("h")
                                  .Attr<ffi::Span<const double>>("lo")
                                  .Attr<ffi::Span<const double>>("hi")));
