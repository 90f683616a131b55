// Cell-grid neighbour search for jpbf, called from JAX through the XLA FFI (CPU).
//
// In:  positions [B..., N, dim] (f32 or f64); attributes: lo, cell_size (dim doubles),
//      counts (dim int64 cell counts), h2 (squared kernel radius).
// Out: idx [B..., N, K] int32, each row the neighbours j != i with |x_i - x_j|^2 < h2,
//      padded with N; max_count [B...] int32, the most neighbours any particle had (a value
//      above K means rows were truncated: the caller's overflow flag).
//
// Particles are counting-sorted into cells (x fastest; any cell size, the caller picks it),
// so the cells along x that a particle's reach [x - h, x + h] touches are one contiguous run
// of the sorted order: one run per row of cells in the y-z plane, rows farther than h from
// the particle dropped (3^(dim-1) runs at cells of h). The search runs over the sorted order
// (neighbouring particles share cache lines) on several threads; the sort itself is one
// O(N + cells) pass.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

#include "threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Grid {
  int dim;
  double lo[3];
  double size[3];
  int64_t counts[3];
};

// Clamped cell coordinate; positions outside the domain (or NaN) land in a border cell.
// Monotone in x, so the cells of x - h and x + h bracket every neighbour's cell.
inline int64_t CellCoordinate(double x, double lo, double size, int64_t count) {
  double c = std::floor((x - lo) / size);
  if (!(c >= 0.0)) return 0;
  if (c > static_cast<double>(count - 1)) return count - 1;
  return static_cast<int64_t>(c);
}

template <typename T, int DIM>
int32_t SearchOne(const T* x, int64_t n, int64_t k, const Grid& grid, T h2, int32_t* idx) {
  const int64_t cx = grid.counts[0];
  const int64_t cy = DIM > 1 ? grid.counts[1] : 1;
  const int64_t cz = DIM > 2 ? grid.counts[2] : 1;
  const int64_t n_cells = cx * cy * cz;

  // Counting sort by linear cell index (stable: equal cells keep index order).
  std::vector<int64_t> cell(n);
  std::vector<int64_t> start(n_cells + 1, 0);
  for (int64_t i = 0; i < n; ++i) {
    int64_t linear = 0, stride = 1;
    for (int d = 0; d < DIM; ++d) {
      linear += stride * CellCoordinate(x[i * DIM + d], grid.lo[d], grid.size[d], grid.counts[d]);
      stride *= grid.counts[d];
    }
    cell[i] = linear;
    ++start[linear + 1];
  }
  for (int64_t c = 0; c < n_cells; ++c) start[c + 1] += start[c];
  std::vector<int64_t> fill(start.begin(), start.end() - 1);
  std::vector<int32_t> order(n);
  std::vector<T> sorted[DIM];  // one column per axis: the candidate loop vectorises
  for (int d = 0; d < DIM; ++d) sorted[d].resize(n);
  for (int64_t i = 0; i < n; ++i) {
    int64_t slot = fill[cell[i]]++;
    order[slot] = static_cast<int32_t>(i);
    for (int d = 0; d < DIM; ++d) sorted[d][slot] = x[i * DIM + d];
  }

  const int32_t pad = static_cast<int32_t>(n);
  // Candidates lie within `reach` of x_i along every axis: a hair over h, so that float
  // rounding of a cell index can never drop a pair the distance test would accept.
  const double reach = std::sqrt(static_cast<double>(h2)) * (1.0 + 1e-3);
  auto search = [&](int64_t first, int64_t last, int32_t* most) {
    int32_t local_most = 0;
    std::vector<int32_t> hits;  // sorted slots of accepted candidates, before truncation to K
    std::vector<T> distances;  // squared distances of one run's candidates
    constexpr int kMaxRows = 64;  // rows of cells: up to 6^(dim-1) at cells down to h/2
    int64_t runs[kMaxRows][2];
    for (int64_t p = first; p < last; ++p) {
      const int32_t i = order[p];
      T xi[DIM];
      for (int d = 0; d < DIM; ++d) xi[d] = sorted[d][p];
      // Per axis, the cells that [x_i - reach, x_i + reach] touches.
      int64_t c_lo[3] = {0, 0, 0}, c_hi[3] = {0, 0, 0};
      for (int d = 0; d < DIM; ++d) {
        c_lo[d] = CellCoordinate(xi[d] - reach, grid.lo[d], grid.size[d], grid.counts[d]);
        c_hi[d] = CellCoordinate(xi[d] + reach, grid.lo[d], grid.size[d], grid.counts[d]);
      }
      // Rows (y, z) whose cells are farther than reach from x_i in the y-z plane are
      // skipped (corner rows). Border cells reach to infinity.
      auto gap = [&](int d, int64_t c) {
        const double x = xi[d];
        const double below = grid.lo[d] + c * grid.size[d], above = below + grid.size[d];
        if (x < below && c > 0) return below - x;
        if (x > above && c < grid.counts[d] - 1) return x - above;
        return 0.0;
      };
      int n_runs = 0;
      int64_t candidates = 0;
      for (int64_t z = c_lo[2]; z <= c_hi[2]; ++z) {
        const double gz = DIM > 2 ? gap(2, z) : 0.0;
        for (int64_t y = c_lo[1]; y <= c_hi[1]; ++y) {
          const double gy = DIM > 1 ? gap(1, y) : 0.0;
          if (gy * gy + gz * gz >= reach * reach) continue;
          const int64_t base = (z * cy + y) * cx;
          runs[n_runs][0] = start[base + c_lo[0]];
          runs[n_runs][1] = start[base + c_hi[0] + 1];
          candidates += runs[n_runs][1] - runs[n_runs][0];
          ++n_runs;
        }
      }
      if (static_cast<int64_t>(hits.size()) < candidates) hits.resize(candidates);
      if (static_cast<int64_t>(distances.size()) < candidates) distances.resize(candidates);
      int32_t* hit = hits.data();
      int32_t count = 0;
      for (int r = 0; r < n_runs; ++r) {
        const int64_t begin = runs[r][0], length = runs[r][1] - runs[r][0];
        // Same arithmetic as the JAX backends (sum of squared differences in T), so a pair
        // on the cut-off is decided the same way; one loop for a run's distances, which
        // the compiler runs several candidates at a time, then one that keeps the hits
        // (branch-free: most candidates fail).
        T* __restrict d2 = distances.data();
        for (int64_t t = 0; t < length; ++t) {
          T sum = 0;
          for (int d = 0; d < DIM; ++d) {
            const T delta = xi[d] - sorted[d][begin + t];
            sum += delta * delta;
          }
          d2[t] = sum;
        }
        for (int64_t t = 0; t < length; ++t) {
          hit[count] = static_cast<int32_t>(begin + t);
          count += (d2[t] < h2) & (begin + t != p);
        }
      }
      int32_t* row = idx + static_cast<int64_t>(i) * k;
      const int64_t kept = std::min<int64_t>(count, k);
      for (int64_t s = 0; s < kept; ++s) row[s] = order[hit[s]];
      for (int64_t s = kept; s < k; ++s) row[s] = pad;
      local_most = std::max(local_most, count);
    }
    *most = local_most;
  };

  const int workers = jpbf::WorkerCount(n);
  std::vector<int32_t> most(workers, 0);
  jpbf::RunWorkers(workers, n, [&](int w, int64_t first, int64_t last) { search(first, last, &most[w]); });
  return *std::max_element(most.begin(), most.end());
}

template <typename T>
ffi::Error SearchBatch(const T* x, int64_t batch, int64_t n, int64_t k, const Grid& grid,
                       double h2, int32_t* idx, int32_t* max_count) {
  auto one = grid.dim == 1 ? SearchOne<T, 1> : grid.dim == 2 ? SearchOne<T, 2> : SearchOne<T, 3>;
  for (int64_t b = 0; b < batch; ++b) {
    max_count[b] = one(x + b * n * grid.dim, n, k, grid, static_cast<T>(h2), idx + b * n * k);
  }
  return ffi::Error::Success();
}

ffi::Error NeighborsImpl(ffi::AnyBuffer position, ffi::Span<const double> lo,
                         ffi::Span<const double> cell_size, ffi::Span<const int64_t> counts,
                         double h2, ffi::Result<ffi::Buffer<ffi::S32>> idx,
                         ffi::Result<ffi::Buffer<ffi::S32>> max_count) {
  auto dims = position.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("positions must be [..., N, dim]");
  const int64_t dim = dims.back();
  const int64_t n = dims[dims.size() - 2];
  if (dim < 1 || dim > 3 || lo.size() != static_cast<size_t>(dim) ||
      cell_size.size() != static_cast<size_t>(dim) || counts.size() != static_cast<size_t>(dim)) {
    return ffi::Error::InvalidArgument("grid attributes must have one entry per dimension (1-3)");
  }
  const int64_t k = idx->dimensions().back();
  const int64_t batch = n > 0 ? position.element_count() / (n * dim) : 0;
  Grid grid{static_cast<int>(dim), {0, 0, 0}, {1, 1, 1}, {1, 1, 1}};
  for (int64_t d = 0; d < dim; ++d) {
    if (counts[d] < 1 || !(cell_size[d] > 0)) {
      return ffi::Error::InvalidArgument("cell counts and sizes must be positive");
    }
    grid.lo[d] = lo[d];
    grid.size[d] = cell_size[d];
    grid.counts[d] = counts[d];
  }
  if (n == 0 || batch == 0) return ffi::Error::Success();
  switch (position.element_type()) {
    case ffi::F32:
      return SearchBatch<float>(position.typed_data<float>(), batch, n, k, grid, h2,
                                idx->typed_data(), max_count->typed_data());
    case ffi::F64:
      return SearchBatch<double>(position.typed_data<double>(), batch, n, k, grid, h2,
                                 idx->typed_data(), max_count->typed_data());
    default:
      return ffi::Error::InvalidArgument("positions must be float32 or float64");
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfNeighbors, NeighborsImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Attr<ffi::Span<const double>>("lo")
                                  .Attr<ffi::Span<const double>>("cell_size")
                                  .Attr<ffi::Span<const int64_t>>("counts")
                                  .Attr<double>("h2")
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
