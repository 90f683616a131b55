// The cell grid of jpbf's native neighbour search, shared by the search (neighbors.cc) and
// the frame pass that searches for itself (passes.cc, passes_vjp.cc, xsph.cc, frame.cc; pairs.h).
//
// Particles are counting-sorted into cells (x fastest; any cell size, the caller picks it),
// so the cells along x that a particle's reach [x - h, x + h] touches are one contiguous run
// of the sorted order: one run per row of cells in the y-z plane, rows farther than h from
// the particle dropped (3^(dim-1) runs at cells of h). The sort is one O(N + cells) pass.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <type_traits>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace jpbf {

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
class CellSort {
 public:
  // Counting sort by linear cell index (stable: equal cells keep index order).
  CellSort(const T* x, int64_t n, const Grid& grid) : grid_(grid), order_(n) {
    const int64_t n_cells = grid.counts[0] * (DIM > 1 ? grid.counts[1] : 1) *
                            (DIM > 2 ? grid.counts[2] : 1);
    std::vector<int64_t> cell(n);
    start_.assign(n_cells + 1, 0);
    for (int64_t i = 0; i < n; ++i) {
      int64_t linear = 0, stride = 1;
      for (int d = 0; d < DIM; ++d) {
        linear += stride * CellCoordinate(x[i * DIM + d], grid.lo[d], grid.size[d], grid.counts[d]);
        stride *= grid.counts[d];
      }
      cell[i] = linear;
      ++start_[linear + 1];
    }
    for (int64_t c = 0; c < n_cells; ++c) start_[c + 1] += start_[c];
    std::vector<int64_t> fill(start_.begin(), start_.end() - 1);
    for (int d = 0; d < DIM; ++d) sorted_[d].resize(n);
    for (int64_t i = 0; i < n; ++i) {
      int64_t slot = fill[cell[i]]++;
      order_[slot] = static_cast<int32_t>(i);
      for (int d = 0; d < DIM; ++d) sorted_[d][slot] = x[i * DIM + d];
    }
  }

  // The particle in sorted slot p.
  int32_t Particle(int64_t p) const { return order_[p]; }

  // Writes to hits[at...] the sorted slots q ≥ `from` of slot p's neighbours
  // (|x_p − x_q|² < h2, q ≠ p), in ascending order (runs come in the order of their cells),
  // growing `hits` where it is too short (what lies beyond the count is scratch);
  // `distances` is scratch. Candidates lie within `reach` of x_p along every axis: a hair
  // over h, so that float rounding of a cell index can never drop a pair the distance test
  // would accept. Returns how many.
  int64_t Neighbours(int64_t p, T h2, double reach, std::vector<int32_t>& hits, int64_t at,
                     std::vector<T>& distances, int64_t from = 0) const {
    const T* column[DIM];
    T xi[DIM];
    for (int d = 0; d < DIM; ++d) {
      column[d] = sorted_[d].data();
      xi[d] = column[d][p];
    }
    // Per axis, the cells that [x_i - reach, x_i + reach] touches.
    int64_t c_lo[3] = {0, 0, 0}, c_hi[3] = {0, 0, 0};
    for (int d = 0; d < DIM; ++d) {
      c_lo[d] = CellCoordinate(xi[d] - reach, grid_.lo[d], grid_.size[d], grid_.counts[d]);
      c_hi[d] = CellCoordinate(xi[d] + reach, grid_.lo[d], grid_.size[d], grid_.counts[d]);
    }
    // Rows (y, z) whose cells are farther than reach from x_i in the y-z plane are skipped
    // (corner rows). Border cells reach to infinity.
    auto gap = [&](int d, int64_t c) {
      const double x = xi[d];
      const double below = grid_.lo[d] + c * grid_.size[d], above = below + grid_.size[d];
      if (x < below && c > 0) return below - x;
      if (x > above && c < grid_.counts[d] - 1) return x - above;
      return 0.0;
    };
    // Rows of cells: up to 6^(dim-1) at cells down to h/2, on the stack; more (smaller
    // cells) on the heap, so that no cell size writes past the array.
    constexpr int kMaxRows = 64;
    int64_t stack_runs[kMaxRows][2];
    std::vector<int64_t> heap_runs;
    int64_t (*runs)[2] = stack_runs;
    const int64_t rows = (DIM > 1 ? c_hi[1] - c_lo[1] + 1 : 1) * (DIM > 2 ? c_hi[2] - c_lo[2] + 1 : 1);
    if (rows > kMaxRows) {
      heap_runs.resize(2 * rows);
      runs = reinterpret_cast<int64_t(*)[2]>(heap_runs.data());
    }
    runs[0][0] = runs[0][1] = 0;  // the particle's own row of cells is always one
    const int64_t cx = grid_.counts[0], cy = DIM > 1 ? grid_.counts[1] : 1;
    int n_runs = 0;
    int64_t candidates = 0;
    for (int64_t z = c_lo[2]; z <= c_hi[2]; ++z) {
      const double gz = DIM > 2 ? gap(2, z) : 0.0;
      for (int64_t y = c_lo[1]; y <= c_hi[1]; ++y) {
        const double gy = DIM > 1 ? gap(1, y) : 0.0;
        if (gy * gy + gz * gz >= reach * reach) continue;
        const int64_t base = (z * cy + y) * cx;
        runs[n_runs][0] = start_[base + c_lo[0]];
        runs[n_runs][1] = start_[base + c_hi[0] + 1];
        candidates += runs[n_runs][1] - runs[n_runs][0];
        ++n_runs;
      }
    }
    // (A block of kLanes may write up to kLanes - 1 slots past the last hit.)
    const int64_t needed = at + candidates + kLanes;
    if (static_cast<int64_t>(hits.size()) < needed) {
      hits.resize(std::max<int64_t>(2 * static_cast<int64_t>(hits.size()), needed));
    }
    if (static_cast<int64_t>(distances.size()) < candidates) distances.resize(candidates);
    int32_t* __restrict hit = hits.data() + at;
    int64_t count = 0;
    for (int r = 0; r < n_runs; ++r) {
      const int64_t begin = std::max(runs[r][0], from), length = runs[r][1] - begin;
      if (length <= 0) continue;
      // Same arithmetic as the JAX backends (sum of squared differences in T), so a pair on
      // the cut-off is decided the same way. Blocks of candidates first where the machine
      // has them, then one loop for the rest's distances, which the compiler runs several
      // candidates at a time, and one that keeps the hits (branch-free: most fail).
      const int64_t blocked = KeepBlocks(xi, column, h2, p, begin, length, hit, count);
      T* __restrict d2 = distances.data();
      for (int64_t t = blocked; t < length; ++t) {
        T sum = 0;
        for (int d = 0; d < DIM; ++d) {
          const T delta = xi[d] - column[d][begin + t];
          sum += delta * delta;
        }
        d2[t] = sum;
      }
      for (int64_t t = blocked; t < length; ++t) {
        hit[count] = static_cast<int32_t>(begin + t);
        count += (d2[t] < h2) & (begin + t != p);
      }
    }
    return count;
  }

 private:
#if defined(__SSE2__)
  static constexpr int kLanes = 4;
  // For each 4-bit mask of kept lanes, the lanes kept, in order (the rest: don't care).
  struct KeptLanes {
    alignas(16) int32_t lanes[16][4];
    int8_t count[16];
    constexpr KeptLanes() : lanes(), count() {
      for (int mask = 0; mask < 16; ++mask) {
        int kept = 0;
        for (int lane = 0; lane < 4; ++lane) {
          if (mask & (1 << lane)) lanes[mask][kept++] = lane;
        }
        count[mask] = static_cast<int8_t>(kept);
      }
    }
  };
  static constexpr KeptLanes kKept{};

  // Float candidates [begin, begin + length) four at a time: their squared distances, a
  // mask of those kept, and the kept slots written in order with one store (a table turns
  // the mask into lane numbers). The same sums and comparisons as the scalar loops, so the
  // same pairs. Returns how many candidates it did (a multiple of 4; the rest are the
  // caller's). Doubles: none.
  static int64_t KeepBlocks(const T* xi, const T* const* column, T h2, int64_t p, int64_t begin,
                            int64_t length, int32_t* __restrict hit, int64_t& count) {
    if constexpr (!std::is_same_v<T, float>) {
      return 0;
    } else {
      __m128 centre[DIM];
      for (int d = 0; d < DIM; ++d) centre[d] = _mm_set1_ps(xi[d]);
      const __m128 limit = _mm_set1_ps(h2);
      const __m128i self = _mm_set1_epi32(static_cast<int32_t>(p));
      __m128i slot = _mm_add_epi32(_mm_set1_epi32(static_cast<int32_t>(begin)),
                                   _mm_setr_epi32(0, 1, 2, 3));
      int64_t t = 0;
      for (; t + 4 <= length; t += 4) {
        __m128 sum = _mm_setzero_ps();
        for (int d = 0; d < DIM; ++d) {
          const __m128 delta = _mm_sub_ps(centre[d], _mm_loadu_ps(column[d] + begin + t));
          sum = _mm_add_ps(sum, _mm_mul_ps(delta, delta));
        }
        const __m128 other = _mm_castsi128_ps(_mm_cmpeq_epi32(slot, self));
        const int mask = _mm_movemask_ps(_mm_andnot_ps(other, _mm_cmplt_ps(sum, limit)));
        const __m128i lanes =
            _mm_load_si128(reinterpret_cast<const __m128i*>(kKept.lanes[mask]));
        _mm_storeu_si128(reinterpret_cast<__m128i*>(hit + count),
                         _mm_add_epi32(_mm_shuffle_epi32(slot, 0), lanes));
        count += kKept.count[mask];
        slot = _mm_add_epi32(slot, _mm_set1_epi32(4));
      }
      return t;
    }
  }
#else
  static constexpr int kLanes = 1;
  static int64_t KeepBlocks(const T*, const T* const*, T, int64_t, int64_t, int64_t, int32_t*,
                            int64_t&) {
    return 0;
  }
#endif

  const Grid grid_;
  std::vector<int64_t> start_;
  std::vector<int32_t> order_;
  std::vector<T> sorted_[DIM];  // one column per axis: the candidate loop vectorises
};

// Each pair once, for the search and the frame pass: every sorted slot finds its
// neighbours above it (`Neighbours` from p + 1) and writes itself into their rows, so that a
// row is its neighbours below, then above, in the grid's order. What a row receives is
// counted per worker ([workers][n]): worker w writes into row q after the workers before it,
// whose slots all lie below its own. Kept by the caller across calls (`Reset` per call).
class Received {
 public:
  size_t CapacityBytes() const {
    return counts_.capacity() * sizeof(int32_t) + next_.capacity() * sizeof(int32_t);
  }
  void Reset(int workers, int64_t n) {
    workers_ = workers;
    n_ = n;
    counts_.assign(static_cast<size_t>(workers) * n, 0);
    next_.resize(static_cast<size_t>(workers) * n);
  }
  // Worker w's slot is a neighbour below q (each worker counts before any writes).
  void Count(int w, int32_t q) { ++counts_[w * n_ + q]; }
  // Once all have counted: how many neighbours below it row q has.
  int64_t Below(int64_t q) const { return Before(workers_, q); }
  // Once all have counted, worker w's first slot in every row (worker w only).
  void StartWriting(int w) {
    for (int64_t q = 0; q < n_; ++q) next_[w * n_ + q] = Before(w, q);
  }
  // Where in row q worker w writes its next slot.
  int32_t NextSlot(int w, int32_t q) { return next_[w * n_ + q]++; }

 private:
  int32_t Before(int w, int64_t q) const {
    int32_t sum = 0;
    for (int v = 0; v < w; ++v) sum += counts_[v * n_ + q];
    return sum;
  }

  int workers_ = 0;
  int64_t n_ = 0;
  std::vector<int32_t> counts_, next_;
};

// What a borrowed `Received` holds (threads.h's `Scratch`).
inline size_t ScratchBytes(const Received& received) { return received.CapacityBytes(); }

}  // namespace jpbf
