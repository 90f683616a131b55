// The density iterations' VJP (SolveVjpOne), from what the forward call kept.
#include "pairs.h"

namespace {

using namespace jpbf_pairs;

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
  return ByPrecision(type, run);
}

}  // namespace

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
