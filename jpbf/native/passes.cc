// The density-constraint iterations (solver.solve_density) in one call: plain, with
// bodies' planes, and keeping what their VJP needs (pairs.h describes the passes).
#include "pairs.h"

namespace {

using namespace jpbf_pairs;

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
          if (planes) {  // φ_b(d) and φ_b'(d) n
            walls.AddPlanes(xi, planes + i * n_planes * (DIM + 1), n_planes, plane_roles,
                            &wall_phi, gw);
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
  return ByPrecision(type, run);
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
  return ByPrecision(type, run);
}

}  // namespace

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
