// A body's sampled distance field read at many points (`JpbfSampleField`): the trilinear
// (bilinear in 2D) interpolant, its own gradient, and the extension beyond the grid; and the
// sphere trace along moves that reads it (`JpbfTraceField`), with a density map's read at the
// moves' ends (`JpbfContactField`), the push out of a body along ∇D (`JpbfPushField`) and the
// leak count's test (`JpbfLeakField`). The same interpolant and trace
// as `jpbf.physics.bodies.sample_field` and `jpbf.physics.bodies.trace` (the pure-JAX references, which also
// give these calls their derivatives), the interpolant evaluated as nested lerps: equal to
// rounding.
//
// Inputs: values [*shape] (float32 or float64), the field's nodes; unsigned_cells, one byte per
// cell ([*(shape - 1)], or empty): where set, the cell's corners are read as |s| (the false sign
// flips of an open sheet's field, `jpbf.scene.meshes.unsigned_cells`); points [..., dim] in the
// field's dtype; active (the reads and the leak test), one byte per point or empty: where 0,
// the point is not read (a bound already answers it). Attributes: origin (dim numbers) and
// cell.
#include <cmath>
#include <cstdint>
#include <type_traits>
#include <vector>

#include "threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// max and min as jnp.maximum and jnp.minimum take them (a NaN propagates), inlined: std::fmax
// and std::fmin are library calls here (no -ffinite-math-only), seven of them a read.
template <typename T>
inline T Max(T a, T b) {
  return a < b ? b : a;
}
template <typename T>
inline T Min(T a, T b) {
  return b < a ? b : a;
}

// One field: its nodes, flags and grid, and the strides of its nodes and cells.
template <typename T, int D>
struct Field {
  static constexpr int kDim = D;
  const T* values;
  const uint8_t* unsigned_cells;  // or null
  const int64_t* shape;
  const double* origin;
  double cell;
  int64_t stride[D], cell_stride[D];
  T inverse_cell;

  Field(const T* values, const uint8_t* unsigned_cells, const int64_t* shape,
        const double* origin, double cell)
      : values(values), unsigned_cells(unsigned_cells), shape(shape), origin(origin),
        cell(cell), inverse_cell(T(1) / T(cell)) {  // multiplications: divisions were slow
    stride[D - 1] = 1;
    cell_stride[D - 1] = 1;
    for (int d = D - 2; d >= 0; --d) {
      stride[d] = stride[d + 1] * shape[d + 1];
      cell_stride[d] = cell_stride[d + 1] * (shape[d + 1] - 1);
    }
  }

  // Where a point falls: its cell's first node and cell, the fractions within it, and how far
  // beyond the grid it lies along each axis.
  struct Location {
    int64_t first, first_cell;
    T frac[D], beyond[D];
  };

  __attribute__((always_inline)) Location Locate(const T* p) const {
    Location where;
    T* frac = where.frac;
    T* beyond = where.beyond;
    int64_t base[D];
    for (int d = 0; d < D; ++d) {
      const T u = (p[d] - T(origin[d])) * inverse_cell;
      const T top = T(shape[d] - 1);
      const T inside = Min(Max(u, T(0)), top);
      beyond[d] = (u - inside) * T(cell);
      // inside ≥ 0: truncation is the floor (std::floor is a library call without SSE4.1)
      const int64_t cell_index = static_cast<int64_t>(inside);
      base[d] = cell_index < shape[d] - 2 ? cell_index : shape[d] - 2;
      frac[d] = inside - T(base[d]);
    }
    where.first = 0;
    where.first_cell = 0;
    for (int d = 0; d < D; ++d) {
      where.first += base[d] * stride[d];
      where.first_cell += base[d] * cell_stride[d];
    }
    return where;
  }

  // s at p, and (with `want_gradient`) the renormalised gradient into g. Inlined into each
  // loop: called, a read cost 1.6x (its latency chains could not overlap the next point's).
  __attribute__((always_inline)) T Sample(const T* p, bool want_gradient, T* g) const {
    return Interpolate(Locate(p), want_gradient, g);
  }

  // `Sample` at a point already located, on this field's grid or one with the same shape,
  // origin and cell (a body's density map beside its distance).
  __attribute__((always_inline)) T Interpolate(const Location& where, bool want_gradient,
                                               T* g) const {
    const T* frac = where.frac;
    const T* beyond = where.beyond;
    const int64_t first = where.first;
    const bool absolute = unsigned_cells != nullptr && unsigned_cells[where.first_cell] != 0;
    auto at = [&](int64_t offset) {
      const T value = values[first + offset];
      return absolute ? std::fabs(value) : value;
    };
    T s, slope[D];
    if constexpr (D == 3) {  // lerps along z, then y, then x; the slopes from the same terms
      const T fz = frac[2], fy = frac[1], fx = frac[0];
      const int64_t sx = stride[0], sy = stride[1];
      const T v000 = at(0), v001 = at(1), v010 = at(sy), v011 = at(sy + 1);
      const T v100 = at(sx), v101 = at(sx + 1), v110 = at(sx + sy), v111 = at(sx + sy + 1);
      const T z00 = v000 + fz * (v001 - v000), z01 = v010 + fz * (v011 - v010);
      const T z10 = v100 + fz * (v101 - v100), z11 = v110 + fz * (v111 - v110);
      const T y0 = z00 + fy * (z01 - z00), y1 = z10 + fy * (z11 - z10);
      s = y0 + fx * (y1 - y0);
      slope[0] = y1 - y0;
      slope[1] = (z01 - z00) + fx * ((z11 - z10) - (z01 - z00));
      const T d00 = v001 - v000, d01 = v011 - v010, d10 = v101 - v100, d11 = v111 - v110;
      const T e0 = d00 + fy * (d01 - d00), e1 = d10 + fy * (d11 - d10);
      slope[2] = e0 + fx * (e1 - e0);
    } else {
      const T fy = frac[1], fx = frac[0];
      const int64_t sx = stride[0];
      const T v00 = at(0), v01 = at(1), v10 = at(sx), v11 = at(sx + 1);
      const T y0 = v00 + fy * (v01 - v00), y1 = v10 + fy * (v11 - v10);
      s = y0 + fx * (y1 - y0);
      slope[0] = y1 - y0;
      slope[1] = (v01 - v00) + fx * ((v11 - v10) - (v01 - v00));
    }
    T beyond_sq = 0;
    for (int d = 0; d < D; ++d) beyond_sq += beyond[d] * beyond[d];
    const T sign = s < 0 ? T(-1) : T(1);
    T gap = 0;
    if (beyond_sq > 0) {  // beyond the grid: |s| grows by the distance to it
      gap = std::sqrt(beyond_sq);
      s += sign * gap;
    }
    if (!want_gradient) return s;
    T grad[D];  // in registers, `g` written once: building it in place stalled on reloads
    for (int d = 0; d < D; ++d) grad[d] = slope[d] * inverse_cell;
    if (beyond_sq > 0)
      for (int d = 0; d < D; ++d) grad[d] += sign * beyond[d] / gap;
    T length_sq = 0;
    for (int d = 0; d < D; ++d) length_sq += grad[d] * grad[d];
    const T scale = T(1) / Max(std::sqrt(length_sq), T(1e-12));
    for (int d = 0; d < D; ++d) g[d] = grad[d] * scale;
    return s;
  }
};

// How a body's distance D comes from the field's s (`jpbf.physics.bodies.distance`): an obstacle's
// D = s; a container's or a sheet's D = |s − middle| − half_thickness, its gradient turned
// to point away from the middle surface.
template <typename T>
struct Role {
  bool absolute;
  T middle, half_thickness;

  T Distance(T s, int dim, T* g) const {
    if (!absolute) return s;
    const T side = s < middle ? T(-1) : T(1);
    if (g != nullptr)
      for (int d = 0; d < dim; ++d) g[d] *= side;
    return side * (s - middle) - half_thickness;
  }
};

// Which points a call reads: all, or where `flags` (one byte per point, repeating when the
// points are batched and the flags are not) is set. A point not read gets 0 (s, ∇s) or 0
// (leaked): the caller knows its answer already (`jpbf.physics.bodies.Reach`).
struct Active {
  const uint8_t* flags = nullptr;  // null: every point
  int64_t count = 1;
  bool operator()(int64_t i) const { return flags == nullptr || flags[i % count] != 0; }
};

// The points split over the kernels' worker threads (threads.h; one below a few thousand).
template <typename T, int D>
void SampleAll(const Field<T, D>& field, const T* x, int64_t count, const Active& active,
               T* s_out, T* grad_out) {
  jpbf::RunWorkers(jpbf::WorkerCount(count), count, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      if (active(i)) {
        s_out[i] = field.Sample(x + i * D, true, grad_out + i * D);
      } else {
        s_out[i] = T(0);
        for (int d = 0; d < D; ++d) grad_out[i * D + d] = T(0);
      }
    }
  });
}

// One move's sphere trace from a along delta (`TraceAll`, `LeakAll`): the fraction s reached
// after `steps` advances of max(D − margin, 0)/|delta|, capped at 1 (early out at 1).
template <typename T, int D>
T TraceFraction(const Field<T, D>& field, const Role<T>& role, const T* a, const T* delta,
                T length, T margin, int64_t steps) {
  const T inverse = T(1) / Max(length, T(1e-30));
  T s = 0, p[D];
  for (int64_t k = 0; k < steps && s < T(1); ++k) {
    for (int d = 0; d < D; ++d) p[d] = a[d] + s * delta[d];
    const T distance = role.Distance(field.Sample(p, false, nullptr), D, nullptr);
    s = Min(T(1), s + Max(distance - margin, T(0)) * inverse);
  }
  return s;
}

// Sphere tracing from start toward end (`jpbf.physics.bodies.trace`): `steps` advances of the
// fraction s by max(D − margin, 0)/|end − start|, capped at 1; a point whose s reached 1
// stops early (its later advances add nothing). Then D and ∇D at the last point. With a
// `density` map (on the same grid, or null), its δ and ∇δ at end too, in the same pass
// (`jpbf.physics.bodies.contact_planes`): where the trace reached end itself, read at the
// location the trace's last read found.
template <typename T, int D>
void TraceAll(const Field<T, D>& field, const Field<T, D>* density, const Role<T>& role,
              const T* start, int64_t starts, const T* end, int64_t ends, T margin,
              int64_t steps, T* point_out, T* d_out, T* normal_out, T* delta_out = nullptr,
              T* delta_grad_out = nullptr) {
  const int64_t count = starts > ends ? starts : ends;  // one side may be unbatched
  jpbf::RunWorkers(jpbf::WorkerCount(count), count, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const T* a = start + (i % starts) * D;
      const T* b = end + (i % ends) * D;
      T delta[D], length_sq = 0;
      for (int d = 0; d < D; ++d) {
        delta[d] = b[d] - a[d];
        length_sq += delta[d] * delta[d];
      }
      const T s = TraceFraction(field, role, a, delta, std::sqrt(length_sq), margin, steps);
      T* q = point_out + i * D;
      bool at_end = true;
      for (int d = 0; d < D; ++d) {
        q[d] = a[d] + s * delta[d];
        at_end = at_end && q[d] == b[d];
      }
      const auto where = field.Locate(q);
      T* g = normal_out + i * D;
      d_out[i] = role.Distance(field.Interpolate(where, true, g), D, g);
      if (density == nullptr) continue;
      T* h = delta_grad_out + i * D;
      delta_out[i] = at_end ? density->Interpolate(where, true, h) : density->Sample(b, true, h);
    }
  });
}

// Lower bounds on D from where each point's trace last read the field (`jpbf.physics.bodies.Reach`):
// D(x) ≥ d − lipschitz·|x − point| − slack. With no reach given (`point` null), none.
template <typename T, int D>
struct Floors {
  const T* point = nullptr;
  const T* d = nullptr;
  int64_t count = 1;  // repeating when the moves are batched and the reach is not
  T lipschitz = 0, slack = 0;

  T At(int64_t i, const T* x) const {
    const T* p = point + (i % count) * D;
    T gap_sq = 0;
    for (int k = 0; k < D; ++k) gap_sq += (x[k] - p[k]) * (x[k] - p[k]);
    return d[i % count] - lipschitz * std::sqrt(gap_sq) - slack;
  }

  // Whether the floors at both ends of the move a → b leave it room to reach the surface
  // (as `LeakAll`'s own test, on the bounds): where not, no read could find a leak.
  bool LeakPossible(int64_t i, const T* a, const T* b, T tolerance) const {
    if (point == nullptr) return true;
    T length_sq = 0;
    for (int k = 0; k < D; ++k) length_sq += (b[k] - a[k]) * (b[k] - a[k]);
    const T low_after = At(i, b);
    return low_after < 0 || At(i, a) + low_after <= std::sqrt(length_sq) + tolerance;
  }
};

// The push out after the passes of a body that never moves (`jpbf.physics.bodies.project_out`
// with one body): `rounds` times, each dynamic point with D < margin moved along ∇D to the
// margin. The first round reads only where the floors leave a push possible (D ≥ floor ≥ margin
// pushes nothing), a later one only the points the round before pushed.
template <typename T, int D>
void PushAll(const Field<T, D>& field, const Role<T>& role, const T* x, int64_t count,
             const Active& dynamic, const Floors<T, D>& floors, T margin, int64_t rounds,
             T* out) {
  jpbf::RunWorkers(jpbf::WorkerCount(count), count, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      T* p = out + i * D;
      for (int d = 0; d < D; ++d) p[d] = x[i * D + d];
      bool read = dynamic(i) && (floors.point == nullptr || floors.At(i, p) < margin);
      for (int64_t r = 0; r < rounds && read; ++r) {
        T g[D];
        const T distance = role.Distance(field.Sample(p, true, g), D, g);
        const T push = Max(margin - distance, T(0));
        for (int d = 0; d < D; ++d) p[d] = p[d] + push * g[d];
        read = push > 0;
      }
    }
  });
}

// The leak count's test for one body (`jpbf.physics.bodies.leak_mask`), per move before →
// after: leaked where D(after) < 0, or where the move can reach the surface (D(before) +
// D(after) ≤ |after − before| + tolerance, D being 1-Lipschitz) and sphere tracing from
// before toward after (margin 0, `steps` advances) ends within `tolerance` of it. One call
// for what the reference does in two reads, a select and a trace.
template <typename T, int D>
void LeakAll(const Field<T, D>& field, const Role<T>& role, const T* before, const T* after,
             int64_t count, const Active& active, const Floors<T, D>& floors, T tolerance,
             int64_t steps, uint8_t* out) {
  jpbf::RunWorkers(jpbf::WorkerCount(count), count, [&](int, int64_t first, int64_t last) {
    for (int64_t i = first; i < last; ++i) {
      const T* a = before + i * D;
      const T* b = after + i * D;
      if (!active(i) || !floors.LeakPossible(i, a, b, tolerance)) {
        out[i] = 0;
        continue;
      }
      const T d_after = role.Distance(field.Sample(b, false, nullptr), D, nullptr);
      const T d_before = role.Distance(field.Sample(a, false, nullptr), D, nullptr);
      T delta[D], length_sq = 0;
      for (int d = 0; d < D; ++d) {
        delta[d] = b[d] - a[d];
        length_sq += delta[d] * delta[d];
      }
      const T length = std::sqrt(length_sq);
      bool through = false;
      if (d_before + d_after <= length + tolerance) {  // as TraceAll with margin 0
        const T s = TraceFraction(field, role, a, delta, length, T(0), steps);
        T p[D];
        for (int d = 0; d < D; ++d) p[d] = a[d] + s * delta[d];
        through = role.Distance(field.Sample(p, false, nullptr), D, nullptr) <= tolerance;
      }
      out[i] = (d_after < 0 || through) ? 1 : 0;
    }
  });
}

// The arguments both calls share, read and checked: the field's grid and flags.
struct FieldArguments {
  int64_t dim = 0, shape[3] = {0, 0, 0};
  const uint8_t* flags = nullptr;
};

ffi::Error ReadField(const ffi::AnyBuffer& values, const ffi::AnyBuffer& unsigned_cells,
                     const ffi::AnyBuffer& x, ffi::Span<const double> origin,
                     FieldArguments* out) {
  const int64_t dim = static_cast<int64_t>(origin.size());
  if (dim != 2 && dim != 3) return ffi::Error::InvalidArgument("a field is 2D or 3D");
  const auto x_dims = x.dimensions();
  if (x_dims.size() < 1 || x_dims.back() != dim)
    return ffi::Error::InvalidArgument("points must be [..., dim]");
  const auto v_dims = values.dimensions();
  if (static_cast<int64_t>(v_dims.size()) < dim)
    return ffi::Error::InvalidArgument("values must end in the grid's shape");
  int64_t nodes = 1, cells = 1;
  for (int64_t d = 0; d < dim; ++d) {
    out->shape[d] = v_dims[v_dims.size() - dim + d];
    if (out->shape[d] < 2) return ffi::Error::InvalidArgument("a field needs two nodes per axis");
    nodes *= out->shape[d];
    cells *= out->shape[d] - 1;
  }
  if (static_cast<int64_t>(values.element_count()) != nodes)
    return ffi::Error::InvalidArgument("one field for all points (not batched)");
  if (unsigned_cells.element_count() != 0) {
    if (unsigned_cells.element_type() != ffi::U8)
      return ffi::Error::InvalidArgument("unsigned_cells must be uint8");
    if (static_cast<int64_t>(unsigned_cells.element_count()) != cells)
      return ffi::Error::InvalidArgument("unsigned_cells must hold one byte per cell");
    out->flags = reinterpret_cast<const uint8_t*>(unsigned_cells.untyped_data());
  }
  if (values.element_type() != x.element_type())
    return ffi::Error::InvalidArgument("values must have the points' dtype");
  if (x.element_type() != ffi::F32 && x.element_type() != ffi::F64)
    return ffi::Error::InvalidArgument("points must be float32 or float64");
  out->dim = dim;
  return ffi::Error::Success();
}

// `active`: empty (every point), or uint8, one per point (or per point of one batch member).
ffi::Error ReadActive(const ffi::AnyBuffer& active, int64_t count, Active* out) {
  if (active.element_count() == 0) return ffi::Error::Success();
  const int64_t flags = static_cast<int64_t>(active.element_count());
  if (active.element_type() != ffi::U8 || count % flags != 0)
    return ffi::Error::InvalidArgument("active must be uint8, one per point");
  out->flags = reinterpret_cast<const uint8_t*>(active.untyped_data());
  out->count = flags;
  return ffi::Error::Success();
}

// `reach_point` [..., dim] and `reach_d` [...] (`Floors`), or both empty: one per point (or
// per point of one batch member), in the points' dtype.
ffi::Error ReadReach(const ffi::AnyBuffer& point, const ffi::AnyBuffer& d, const ffi::AnyBuffer& x,
                     int64_t count, int64_t dim) {
  const int64_t reached = static_cast<int64_t>(d.element_count());
  if (reached == 0) {
    if (point.element_count() == 0) return ffi::Error::Success();
    return ffi::Error::InvalidArgument("reach_point without reach_d");
  }
  if (d.element_type() != x.element_type() || point.element_type() != x.element_type() ||
      count % reached != 0 || static_cast<int64_t>(point.element_count()) != reached * dim)
    return ffi::Error::InvalidArgument("reach_point and reach_d must be one per point");
  return ffi::Error::Success();
}

template <typename T, int D>
Floors<T, D> FloorsOf(const ffi::AnyBuffer& point, const ffi::AnyBuffer& d, double lipschitz,
                      double slack) {
  Floors<T, D> floors;
  if (d.element_count() != 0) {
    floors.point = point.typed_data<T>();
    floors.d = d.typed_data<T>();
    floors.count = static_cast<int64_t>(d.element_count());
    floors.lipschitz = T(lipschitz);
    floors.slack = T(slack);
  }
  return floors;
}

ffi::Error SampleFieldImpl(ffi::AnyBuffer values, ffi::AnyBuffer unsigned_cells,
                           ffi::AnyBuffer x, ffi::AnyBuffer active_flags,
                           ffi::Span<const double> origin, double cell,
                           ffi::Result<ffi::AnyBuffer> s, ffi::Result<ffi::AnyBuffer> grad) {
  FieldArguments f;
  if (ffi::Error error = ReadField(values, unsigned_cells, x, origin, &f); error.failure())
    return error;
  const int64_t count = static_cast<int64_t>(x.element_count()) / f.dim;
  Active active;
  if (ffi::Error error = ReadActive(active_flags, count, &active); error.failure()) return error;
  auto run = [&](auto zero) {
    using T = decltype(zero);
    if (f.dim == 2)
      SampleAll(Field<T, 2>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell),
                x.typed_data<T>(), count, active, s->typed_data<T>(), grad->typed_data<T>());
    else
      SampleAll(Field<T, 3>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell),
                x.typed_data<T>(), count, active, s->typed_data<T>(), grad->typed_data<T>());
    return ffi::Error::Success();
  };
  return x.element_type() == ffi::F32 ? run(0.0f) : run(0.0);
}

ffi::Error TraceFieldImpl(ffi::AnyBuffer values, ffi::AnyBuffer unsigned_cells,
                          ffi::AnyBuffer start, ffi::AnyBuffer end,
                          ffi::Span<const double> origin, double cell, double margin,
                          int64_t steps, int64_t absolute, double middle, double half_thickness,
                          ffi::Result<ffi::AnyBuffer> point, ffi::Result<ffi::AnyBuffer> d,
                          ffi::Result<ffi::AnyBuffer> normal) {
  FieldArguments f;
  if (ffi::Error error = ReadField(values, unsigned_cells, start, origin, &f); error.failure())
    return error;
  const int64_t starts = static_cast<int64_t>(start.element_count()) / f.dim;
  const int64_t ends = static_cast<int64_t>(end.element_count()) / f.dim;
  // Under vmap one of the two may come unbatched (a leading 1): it is the same for all.
  if (end.element_type() != start.element_type() || starts == 0 || ends == 0 ||
      (starts > ends ? starts % ends : ends % starts) != 0)
    return ffi::Error::InvalidArgument("start and end must match");
  auto run = [&](auto zero) {
    using T = decltype(zero);
    const Role<T> role{absolute != 0, T(middle), T(half_thickness)};
    auto go = [&](const auto& field) {
      TraceAll(field, static_cast<decltype(&field)>(nullptr), role, start.typed_data<T>(),
               starts, end.typed_data<T>(), ends, T(margin), steps, point->typed_data<T>(),
               d->typed_data<T>(), normal->typed_data<T>());
    };
    if (f.dim == 2)
      go(Field<T, 2>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    else
      go(Field<T, 3>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    return ffi::Error::Success();
  };
  return start.element_type() == ffi::F32 ? run(0.0f) : run(0.0);
}

ffi::Error ContactFieldImpl(ffi::AnyBuffer values, ffi::AnyBuffer unsigned_cells,
                            ffi::AnyBuffer density_values, ffi::AnyBuffer density_cells,
                            ffi::AnyBuffer start, ffi::AnyBuffer end,
                            ffi::Span<const double> origin, double cell, double margin,
                            int64_t steps, int64_t absolute, double middle,
                            double half_thickness, ffi::Result<ffi::AnyBuffer> point,
                            ffi::Result<ffi::AnyBuffer> d, ffi::Result<ffi::AnyBuffer> normal,
                            ffi::Result<ffi::AnyBuffer> delta,
                            ffi::Result<ffi::AnyBuffer> delta_grad) {
  FieldArguments f, m;
  if (ffi::Error error = ReadField(values, unsigned_cells, start, origin, &f); error.failure())
    return error;
  if (ffi::Error error = ReadField(density_values, density_cells, start, origin, &m);
      error.failure())
    return error;
  for (int64_t k = 0; k < f.dim; ++k)
    if (m.shape[k] != f.shape[k])
      return ffi::Error::InvalidArgument("the density map must be on the distance's grid");
  const int64_t starts = static_cast<int64_t>(start.element_count()) / f.dim;
  const int64_t ends = static_cast<int64_t>(end.element_count()) / f.dim;
  if (end.element_type() != start.element_type() || starts == 0 || ends == 0 ||
      (starts > ends ? starts % ends : ends % starts) != 0)
    return ffi::Error::InvalidArgument("start and end must match");
  auto run = [&](auto zero) {
    using T = decltype(zero);
    const Role<T> role{absolute != 0, T(middle), T(half_thickness)};
    auto go = [&](const auto& field, const auto& map) {
      TraceAll(field, &map, role, start.typed_data<T>(), starts, end.typed_data<T>(), ends,
               T(margin), steps, point->typed_data<T>(), d->typed_data<T>(),
               normal->typed_data<T>(), delta->typed_data<T>(), delta_grad->typed_data<T>());
    };
    const T* v = values.typed_data<T>();
    const T* w = density_values.typed_data<T>();
    if (f.dim == 2)
      go(Field<T, 2>(v, f.flags, f.shape, origin.begin(), cell),
         Field<T, 2>(w, m.flags, m.shape, origin.begin(), cell));
    else
      go(Field<T, 3>(v, f.flags, f.shape, origin.begin(), cell),
         Field<T, 3>(w, m.flags, m.shape, origin.begin(), cell));
    return ffi::Error::Success();
  };
  return start.element_type() == ffi::F32 ? run(0.0f) : run(0.0);
}

ffi::Error PushFieldImpl(ffi::AnyBuffer values, ffi::AnyBuffer unsigned_cells, ffi::AnyBuffer x,
                         ffi::AnyBuffer dynamic_flags, ffi::AnyBuffer reach_point,
                         ffi::AnyBuffer reach_d, ffi::Span<const double> origin, double cell,
                         double margin, int64_t rounds, int64_t absolute, double middle,
                         double half_thickness, double lipschitz, double slack,
                         ffi::Result<ffi::AnyBuffer> pushed) {
  FieldArguments f;
  if (ffi::Error error = ReadField(values, unsigned_cells, x, origin, &f); error.failure())
    return error;
  const int64_t count = static_cast<int64_t>(x.element_count()) / f.dim;
  if (pushed->element_type() != x.element_type() || pushed->element_count() != x.element_count())
    return ffi::Error::InvalidArgument("pushed must be like x");
  Active dynamic;
  if (ffi::Error error = ReadActive(dynamic_flags, count, &dynamic); error.failure()) return error;
  if (ffi::Error error = ReadReach(reach_point, reach_d, x, count, f.dim); error.failure())
    return error;
  auto run = [&](auto zero) {
    using T = decltype(zero);
    const Role<T> role{absolute != 0, T(middle), T(half_thickness)};
    auto go = [&](const auto& field) {
      constexpr int D = std::remove_reference_t<decltype(field)>::kDim;
      const auto floors = FloorsOf<T, D>(reach_point, reach_d, lipschitz, slack);
      PushAll(field, role, x.typed_data<T>(), count, dynamic, floors, T(margin), rounds,
              pushed->typed_data<T>());
    };
    if (f.dim == 2)
      go(Field<T, 2>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    else
      go(Field<T, 3>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    return ffi::Error::Success();
  };
  return x.element_type() == ffi::F32 ? run(0.0f) : run(0.0);
}

ffi::Error LeakFieldImpl(ffi::AnyBuffer values, ffi::AnyBuffer unsigned_cells,
                         ffi::AnyBuffer before, ffi::AnyBuffer after, ffi::AnyBuffer active_flags,
                         ffi::AnyBuffer reach_point, ffi::AnyBuffer reach_d,
                         ffi::Span<const double> origin, double cell, double tolerance,
                         int64_t steps, int64_t absolute, double middle, double half_thickness,
                         double lipschitz, double slack, ffi::Result<ffi::AnyBuffer> leaked) {
  FieldArguments f;
  if (ffi::Error error = ReadField(values, unsigned_cells, before, origin, &f); error.failure())
    return error;
  const int64_t count = static_cast<int64_t>(before.element_count()) / f.dim;
  if (after.element_type() != before.element_type() ||
      static_cast<int64_t>(after.element_count()) != count * f.dim)
    return ffi::Error::InvalidArgument("before and after must match");
  if (leaked->element_type() != ffi::U8 ||
      static_cast<int64_t>(leaked->element_count()) != count)
    return ffi::Error::InvalidArgument("leaked must be uint8, one per point");
  Active active;
  if (ffi::Error error = ReadActive(active_flags, count, &active); error.failure()) return error;
  if (ffi::Error error = ReadReach(reach_point, reach_d, before, count, f.dim); error.failure())
    return error;
  uint8_t* out = reinterpret_cast<uint8_t*>(leaked->untyped_data());
  auto run = [&](auto zero) {
    using T = decltype(zero);
    const Role<T> role{absolute != 0, T(middle), T(half_thickness)};
    auto go = [&](const auto& field) {
      constexpr int D = std::remove_reference_t<decltype(field)>::kDim;
      const auto floors = FloorsOf<T, D>(reach_point, reach_d, lipschitz, slack);
      LeakAll(field, role, before.typed_data<T>(), after.typed_data<T>(), count, active, floors,
              T(tolerance), steps, out);
    };
    if (f.dim == 2)
      go(Field<T, 2>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    else
      go(Field<T, 3>(values.typed_data<T>(), f.flags, f.shape, origin.begin(), cell));
    return ffi::Error::Success();
  };
  return before.element_type() == ffi::F32 ? run(0.0f) : run(0.0);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfSampleField, SampleFieldImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Arg<ffi::AnyBuffer>()  // unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // x
                                  .Arg<ffi::AnyBuffer>()  // active (or empty)
                                  .Attr<ffi::Span<const double>>("origin")
                                  .Attr<double>("cell")
                                  .Ret<ffi::AnyBuffer>()   // s
                                  .Ret<ffi::AnyBuffer>());  // gradient

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfTraceField, TraceFieldImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Arg<ffi::AnyBuffer>()  // unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // start
                                  .Arg<ffi::AnyBuffer>()  // end
                                  .Attr<ffi::Span<const double>>("origin")
                                  .Attr<double>("cell")
                                  .Attr<double>("margin")
                                  .Attr<int64_t>("steps")
                                  .Attr<int64_t>("absolute")
                                  .Attr<double>("middle")
                                  .Attr<double>("half_thickness")
                                  .Ret<ffi::AnyBuffer>()   // point
                                  .Ret<ffi::AnyBuffer>()   // D
                                  .Ret<ffi::AnyBuffer>());  // ∇D

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfContactField, ContactFieldImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Arg<ffi::AnyBuffer>()  // unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // the density map's values
                                  .Arg<ffi::AnyBuffer>()  // its unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // start
                                  .Arg<ffi::AnyBuffer>()  // end
                                  .Attr<ffi::Span<const double>>("origin")
                                  .Attr<double>("cell")
                                  .Attr<double>("margin")
                                  .Attr<int64_t>("steps")
                                  .Attr<int64_t>("absolute")
                                  .Attr<double>("middle")
                                  .Attr<double>("half_thickness")
                                  .Ret<ffi::AnyBuffer>()   // point
                                  .Ret<ffi::AnyBuffer>()   // D
                                  .Ret<ffi::AnyBuffer>()   // ∇D
                                  .Ret<ffi::AnyBuffer>()   // δ at end
                                  .Ret<ffi::AnyBuffer>());  // ∇δ at end

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfPushField, PushFieldImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Arg<ffi::AnyBuffer>()  // unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // x
                                  .Arg<ffi::AnyBuffer>()  // dynamic, uint8 (or empty: all)
                                  .Arg<ffi::AnyBuffer>()  // reach_point (or empty)
                                  .Arg<ffi::AnyBuffer>()  // reach_d (or empty)
                                  .Attr<ffi::Span<const double>>("origin")
                                  .Attr<double>("cell")
                                  .Attr<double>("margin")
                                  .Attr<int64_t>("rounds")
                                  .Attr<int64_t>("absolute")
                                  .Attr<double>("middle")
                                  .Attr<double>("half_thickness")
                                  .Attr<double>("lipschitz")
                                  .Attr<double>("slack")
                                  .Ret<ffi::AnyBuffer>());  // the pushed points

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpbfLeakField, LeakFieldImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Arg<ffi::AnyBuffer>()  // unsigned_cells (or empty)
                                  .Arg<ffi::AnyBuffer>()  // before
                                  .Arg<ffi::AnyBuffer>()  // after
                                  .Arg<ffi::AnyBuffer>()  // active (or empty)
                                  .Arg<ffi::AnyBuffer>()  // reach_point (or empty)
                                  .Arg<ffi::AnyBuffer>()  // reach_d (or empty)
                                  .Attr<ffi::Span<const double>>("origin")
                                  .Attr<double>("cell")
                                  .Attr<double>("tolerance")
                                  .Attr<int64_t>("steps")
                                  .Attr<int64_t>("absolute")
                                  .Attr<double>("middle")
                                  .Attr<double>("half_thickness")
                                  .Attr<double>("lipschitz")
                                  .Attr<double>("slack")
                                  .Ret<ffi::AnyBuffer>());  // leaked, uint8
