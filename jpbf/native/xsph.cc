// XSPH viscosity (solver.xsph_viscosity) and its VJP.
#include "pairs.h"

namespace {

using namespace jpbf_pairs;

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
  return ByPrecision(type, run);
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
  return ByPrecision(type, run);
}

}  // namespace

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
