// Cell-grid neighbour search for jpbf, called from JAX through the XLA FFI (CPU).
//
// In:  positions [B..., N, dim] (f32 or f64); attributes: lo, cell_size (dim doubles),
//      counts (dim int64 cell counts), h2 (squared kernel radius).
// Out: idx [B..., N, K] int32, each row the neighbours j != i with |x_i - x_j|^2 < h2,
//      padded with N; max_count [B...] int32, the most neighbours any particle had (a value
//      above K means rows were truncated: the caller's overflow flag).
//
// The cell grid is grid.h's. The search runs over the sorted order (neighbouring particles
// share cache lines) on several threads, and tests each pair once.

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
  const int workers = jpbf::WorkerCount(n);
  // Each pair is tested once, from its lower sorted slot (grid.h's `Received`): every slot
  // finds its neighbours above it, then writes itself into their rows and them after all
  // its row receives. The rows are those of searching each slot's whole neighbourhood, to
  // the bit, for half the distance tests.
  JPBF_SCRATCH(std::vector<int32_t>, above_buffer);  // [n][k]: a slot's neighbours above it
  JPBF_SCRATCH(std::vector<int32_t>, above_counts);  // [n], before truncation to k
  JPBF_SCRATCH(jpbf::Received, received_buffer);
  if (above_buffer.size() < static_cast<size_t>(n * k)) above_buffer.resize(n * k);
  if (above_counts.size() < static_cast<size_t>(n)) above_counts.resize(n);
  received_buffer.Reset(workers, n);
  int32_t* const above = above_buffer.data();  // (borrowed: the workers take pointers)
  int32_t* const counts = above_counts.data();
  jpbf::Received& received = received_buffer;
  std::vector<int32_t> most(workers, 0);
  jpbf::Barrier barrier(workers);
  jpbf::RunWorkers(workers, n, [&](int w, int64_t first, int64_t last) {
    std::vector<int32_t> hits;
    std::vector<T> distances;
    for (int64_t p = first; p < last; ++p) {
      const int64_t count = cells.Neighbours(p, h2, reach, hits, 0, distances, p + 1);
      std::copy(hits.begin(), hits.begin() + std::min<int64_t>(count, k), above + p * k);
      for (int64_t s = 0; s < count; ++s) received.Count(w, hits[s]);
      counts[p] = static_cast<int32_t>(count);
    }
    barrier.Wait();
    received.StartWriting(w);
    int32_t local_most = 0;
    for (int64_t p = first; p < last; ++p) {
      const int32_t particle = cells.Particle(p);
      const int64_t count = counts[p];
      const int32_t* row_above = above + p * k;
      if (count > k) {  // an overflowing row (the list will be redone bigger): found again
        cells.Neighbours(p, h2, reach, hits, 0, distances, p + 1);
        row_above = hits.data();
      }
      for (int64_t s = 0; s < count; ++s) {
        const int32_t q = row_above[s];
        const int32_t slot = received.NextSlot(w, q);
        if (slot < k) idx[static_cast<int64_t>(cells.Particle(q)) * k + slot] = particle;
      }
      const int64_t below = received.Below(p);
      int32_t* row = idx + static_cast<int64_t>(particle) * k;
      const int64_t end = std::min<int64_t>(below + count, k);
      for (int64_t s = below; s < end; ++s) row[s] = cells.Particle(row_above[s - below]);
      for (int64_t s = std::max(end, below); s < k; ++s) row[s] = pad;
      local_most = std::max(local_most, static_cast<int32_t>(below + count));
    }
    most[w] = local_most;
  });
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

// Whether this CPU (and its operating system) runs AVX2 code: jpbf/native/__init__.py asks
// the library built for every CPU before it loads the one built with -mavx2.
extern "C" int JpbfCpuHasAvx2() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") ? 1 : 0;
#else
  return 0;
#endif
}
