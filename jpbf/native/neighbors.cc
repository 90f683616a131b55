// Cell-grid neighbour search for jpbf, called from JAX through the XLA FFI (CPU).
//
// In:  positions [B..., N, dim] (f32 or f64); attributes: lo, cell_size (dim doubles),
//      counts (dim int64 cell counts), h2 (squared kernel radius).
// Out: idx [B..., N, K] int32, each row the neighbours j != i with |x_i - x_j|^2 < h2,
//      padded with N; max_count [B...] int32, the most neighbours any particle had (a value
//      above K means rows were truncated: the caller's overflow flag).
//
// The cell grid is grid.h's. The search runs over the sorted order (neighbouring particles
// share cache lines) on several threads.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

#include "grid.h"
#include "threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jpbf::Grid;

template <typename T, int DIM>
int32_t SearchOne(const T* x, int64_t n, int64_t k, const Grid& grid, T h2, int32_t* idx) {
  const jpbf::CellSort<T, DIM> cells(x, n, grid);
  const int32_t pad = static_cast<int32_t>(n);
  const double reach = std::sqrt(static_cast<double>(h2)) * (1.0 + 1e-3);
  auto search = [&](int64_t first, int64_t last, int32_t* most) {
    int32_t local_most = 0;
    std::vector<int32_t> hits;  // sorted slots of accepted candidates, before truncation to K
    std::vector<T> distances;   // squared distances of one run's candidates
    for (int64_t p = first; p < last; ++p) {
      const int64_t count = cells.Neighbours(p, h2, reach, hits, 0, distances);
      int32_t* row = idx + static_cast<int64_t>(cells.Particle(p)) * k;
      const int64_t kept = std::min<int64_t>(count, k);
      for (int64_t s = 0; s < kept; ++s) row[s] = cells.Particle(hits[s]);
      for (int64_t s = kept; s < k; ++s) row[s] = pad;
      local_most = std::max(local_most, static_cast<int32_t>(count));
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
