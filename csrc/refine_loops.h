// One evaluation of refine_pose's camera (refine_kernels.cpp): cost, J^T J and J^T r over its
// points, four points at a time in the lanes of a vector of doubles (GCC vector extensions:
// AVX2 registers in the copy compiled under `#pragma GCC target("avx2,fma")`, pairs of SSE2
// registers in the generic one). This file is included twice, like ba_loops.h, and the kernel
// picks the copy the CPU runs at run time.
//
// The per-point math is normalized_jacobians_before_Jl (imgeom_math.h) itself, instantiated on
// lanes: the projection, Q = rows (u x D_r)^T and J_t = D (eq. 24); J_omega = Q J_l, applied to
// the sums. Each lane accumulates its own points' sums (point i in lane i % 4), and the lanes are
// added in order at the end: deterministic, and within rounding of one pass in point order.

typedef double Lanes __attribute__((vector_size(32)));
typedef int64_t LaneMask __attribute__((vector_size(32)));
constexpr int kLanes = 4;

inline Lanes splat(double v) { return Lanes{v, v, v, v}; }
inline Lanes pick(LaneMask m, Lanes a, Lanes b) { return m ? a : b; }
inline double lane_sum(Lanes v) { return ((v[0] + v[1]) + v[2]) + v[3]; }

// log1p of x >= 0 (inf and nan pass through), within an ulp: fdlibm's log1p (e_log.c's
// polynomial, Sun Microsystems 1993) on lanes. u = 1 + x = 2^k m, m in [sqrt(2)/2, sqrt(2));
// log1p(x) = k ln 2 + log(m) + c, with c = (x - (u - 1)) / u the rounding error of 1 + x.
// Inline arithmetic, the same in both copies, instead of a call to SLEEF's log1p: a call spills
// every live vector (the whole solve 1.08x faster inline). Against torch.log1p (SLEEF's, also
// within an ulp): at most 1.93 ulp apart on 2e5 points of [1e-40, 1e300] (tests/test_refine.py).
inline Lanes lanes_log1p(Lanes x) {
  const Lanes u = 1.0 + x;
  const LaneMask big = u >= 2.0;
  const Lanes c = pick(big, 1.0 - (u - x), x - (u - 1.0)) / u;
  const LaneMask bits = (LaneMask)u;
  const LaneMask mantissa = bits & int64_t(0x000fffffffffffff);
  // m = 1.mantissa in [1, 2), halved above sqrt(2) (its exponent one less, k one more)
  const LaneMask above = mantissa > int64_t(0x6a09e667f3bcd);  // sqrt(2) = 0x1.6a09e667f3bcdp0
  const Lanes m = (Lanes)(mantissa | (int64_t(0x3ff0000000000000) - (above & int64_t(1) << 52)));
  // k = exponent - 1023 (+ 1 above sqrt(2)) >= 0, as a double: k in the low bits of 2^52
  const LaneMask k_bits = (bits >> 52) - 1023 - above;
  const Lanes k = (Lanes)(k_bits | int64_t(0x4330000000000000)) - 4503599627370496.0;
  const Lanes f = m - 1.0;
  const Lanes hfsq = 0.5 * f * f;
  const Lanes s = f / (2.0 + f), z = s * s, w = z * z;
  const Lanes t1 = w * (3.999999999940941908e-01 + w * (2.222219843214978396e-01 + w * 1.531383769920937332e-01));
  const Lanes t2 =
      z * (6.666666666666735130e-01 + w * (2.857142874366239149e-01 + w * (1.818357216161805012e-01 + w * 1.479819860511658591e-01)));
  const Lanes R = t2 + t1;
  const Lanes y = k * 6.93147180369123816490e-01 - ((hfsq - (s * (hfsq + R) + (k * 1.90821492927058770002e-10 + c))) - f);
  return pick(x == x && x != splat(__builtin_inf()), y, x);  // inf and nan as they came
}

inline Lanes lanes_sqrt(Lanes v) {
#if defined(IMGEOM_REFINE_AVX2)
  return (Lanes)_mm256_sqrt_pd((__m256d)v);  // correctly rounded, as std::sqrt
#else
  return Lanes{std::sqrt(v[0]), std::sqrt(v[1]), std::sqrt(v[2]), std::sqrt(v[3])};
#endif
}

// Lane by lane sums of one camera's evaluation, with J = [Q | D] per point (Q = J_omega J_l^-1,
// D = J_t: normalized_jacobians_before_Jl): JtJ holds the lower triangle of J^T J, row by row.
struct LaneSums {
  Lanes cost, g[6], JtJ[21];
};

// Whether entry c of row r of [Q | D] is zero by construction: D = [[1/z, 0, .], [0, 1/z, .]].
constexpr bool structural_zero(int r, int c) { return (r == 0 && c == 4) || (r == 1 && c == 3); }
// Whether row r has entries in columns p and q (q < 0: column p only).
constexpr bool in_row(int r, int p, int q) { return !structural_zero(r, p) && (q < 0 || !structural_zero(r, q)); }
constexpr bool has_rows(int p, int q) { return in_row(0, p, q) || in_row(1, p, q); }
// term(0) + term(1) over the rows with entries in columns p and q: D's structural zeros skipped.
template <typename F>
inline Lanes sum_rows(int p, int q, const F& term) {
  if (!in_row(0, p, q)) return term(1);
  if (!in_row(1, p, q)) return term(0);
  return term(0) + term(1);
}

// R, J_l (3x3 each), t (3) of the camera; X (N, 3), obs (N, 2), keep (N,), mask (N,) or null;
// loss 0 trivial, 1 huber, 2 cauchy with scale a.
// The sums over the points are of [Q | D] (the 18 products of Q J_l per point saved, and D's
// structural zeros skipped); J_l goes onto the sums once at the end: J_omega^T J_omega =
// J_l^T (Q^T Q) J_l, J_t^T J_omega = (D^T Q) J_l, J_omega^T r = J_l^T (Q^T r).
// flatten: the shared math (normalized_jacobians_before_Jl and what it calls) is inlined here and
// so compiled for this copy's target; a call would reach one generic out-of-line instance.
template <typename T>
__attribute__((flatten)) void evaluate_lanes(const double* R, const double* Jl, const double* t, const T* X, const T* obs, const T* keep,
                    const bool* mask, int64_t N, int loss, double a, Sums& out) {
  LaneSums S{};
  const double a2 = a * a, inv_a2 = 1.0 / a2;
  Lanes R4[9], t4[3];  // the camera, the same in every lane
  for (int j = 0; j < 9; ++j) R4[j] = splat(R[j]);
  for (int j = 0; j < 3; ++j) t4[j] = splat(t[j]);
  LaneMask any_masked_behind{}, any_behind{};
  for (int64_t i0 = 0; i0 < N; i0 += kLanes) {
    Lanes Xl[3], o0, o1, w;
    LaneMask counts{};  // mask[i] (or every point without a mask)
    if (i0 + kLanes <= N) {  // built in registers: lane-by-lane stores would stall the loads
      const T *x = X + 3 * i0, *o = obs + 2 * i0, *k = keep + i0;
      for (int c = 0; c < 3; ++c) Xl[c] = Lanes{double(x[c]), double(x[3 + c]), double(x[6 + c]), double(x[9 + c])};
      o0 = Lanes{double(o[0]), double(o[2]), double(o[4]), double(o[6])};
      o1 = Lanes{double(o[1]), double(o[3]), double(o[5]), double(o[7])};
      w = Lanes{double(k[0]), double(k[1]), double(k[2]), double(k[3])};
      if (mask) {
        const bool* m = mask + i0;
        counts = LaneMask{-int64_t(m[0]), -int64_t(m[1]), -int64_t(m[2]), -int64_t(m[3])};
      } else {
        counts = LaneMask{-1, -1, -1, -1};
      }
    } else {  // the last, partial block: spare lanes hold a point at depth 1 with weight 0
      for (int l = 0; l < kLanes; ++l) {
        const int64_t i = i0 + l;
        const bool in = i < N;
        Xl[0][l] = in ? double(X[3 * i]) : 0.0;
        Xl[1][l] = in ? double(X[3 * i + 1]) : 0.0;
        Xl[2][l] = in ? double(X[3 * i + 2]) : 1.0;
        o0[l] = in ? double(obs[2 * i]) : 0.0;
        o1[l] = in ? double(obs[2 * i + 1]) : 0.0;
        w[l] = in ? double(keep[i]) : 0.0;
        counts[l] = in && (mask ? mask[i] : true) ? -1 : 0;
      }
    }
    Lanes proj[2], Q[6], D[6];
    ::imgeom::normalized_jacobians_before_Jl<Lanes>(R4, t4, Xl, proj, Q, D, nullptr);
    const LaneMask at_or_behind = D[0] <= 0.0;  // D[0, 0] = 1 / depth
    const LaneMask kept = w != 0.0;
    any_masked_behind |= at_or_behind & counts;
    any_behind |= at_or_behind & kept;
    const Lanes r0 = w * (proj[0] - o0), r1 = w * (proj[1] - o1);
    const Lanes s = r0 * r0 + r1 * r1;
    // IRLS: the rows of block i scaled by sqrt(rho'(s_i)) (Ceres's corrector for these losses)
    // put rho' itself on each product of two rows: no square root.
    Lanes drho = splat(1.0);
    if (loss == 2) {
      const Lanes ratio = s * inv_a2;
      S.cost += pick(kept, 0.5 * (a2 * lanes_log1p(ratio)), splat(0.0));
      drho = 1.0 / (1.0 + ratio);
    } else if (loss == 1) {
      const Lanes sqrt_s = lanes_sqrt(s);
      const LaneMask inner = s <= a2;
      const Lanes rho = pick(inner, s, 2.0 * a * sqrt_s - a2);
      S.cost += pick(kept, 0.5 * rho, splat(0.0));
      drho = pick(inner, splat(1.0), a / sqrt_s);
    } else {
      S.cost += pick(kept, 0.5 * s, splat(0.0));
    }
    // A dropped point's rho' is nan when its padding is (w * nan): 0 * nan would reach Jd.
    drho = pick(kept, drho, splat(1.0));
    const Lanes rr[2] = {pick(kept, r0, splat(0.0)), pick(kept, r1, splat(0.0))};
    // J rows [Q | D] times w (Jw) and times w rho' (Jd); zero in the lanes of dropped points (they may be nan)
    Lanes Jw[2][6], Jd[2][6];
    for (int r = 0; r < 2; ++r)
      for (int c = 0; c < 3; ++c) {
        Jw[r][c] = pick(kept, w * Q[3 * r + c], splat(0.0));
        Jw[r][3 + c] = pick(kept, w * D[3 * r + c], splat(0.0));
      }
    for (int r = 0; r < 2; ++r)
      for (int c = 0; c < 6; ++c) Jd[r][c] = loss == 0 ? Jw[r][c] : drho * Jw[r][c];
    int e = 0;
    for (int p = 0; p < 6; ++p) {
      S.g[p] += sum_rows(p, -1, [&](int r) { return Jd[r][p] * rr[r]; });
      for (int q = 0; q <= p; ++q, ++e)
        if (has_rows(p, q)) S.JtJ[e] += sum_rows(p, q, [&](int r) { return Jd[r][p] * Jw[r][q]; });
    }
  }
  // Back from [Q | D] to [J_omega | J_t] = [Q J_l | D], on the sums.
  double g[6], M[36];
  for (int p = 0; p < 6; ++p) g[p] = lane_sum(S.g[p]);
  for (int p = 0, e = 0; p < 6; ++p)
    for (int q = 0; q <= p; ++q, ++e) M[p * 6 + q] = M[q * 6 + p] = lane_sum(S.JtJ[e]);
  double MJ[36];  // M times diag(J_l, I), rows (omega, t)
  for (int p = 0; p < 6; ++p) {
    for (int c = 0; c < 3; ++c) MJ[p * 6 + c] = M[p * 6] * Jl[c] + M[p * 6 + 1] * Jl[3 + c] + M[p * 6 + 2] * Jl[6 + c];
    for (int c = 3; c < 6; ++c) MJ[p * 6 + c] = M[p * 6 + c];
  }
  for (int c = 0; c < 3; ++c) out.g[c] = g[0] * Jl[c] + g[1] * Jl[3 + c] + g[2] * Jl[6 + c];
  for (int c = 3; c < 6; ++c) out.g[c] = g[c];
  for (int p = 0, e = 0; p < 6; ++p)
    for (int q = 0; q <= p; ++q, ++e)
      out.JtJ[e] = p < 3 ? Jl[p] * MJ[q] + Jl[3 + p] * MJ[6 + q] + Jl[6 + p] * MJ[12 + q] : MJ[p * 6 + q];
  out.cost = lane_sum(S.cost);
  out.masked_behind = out.behind = false;
  for (int l = 0; l < kLanes; ++l) {
    out.masked_behind = out.masked_behind || any_masked_behind[l];
    out.behind = out.behind || any_behind[l];
  }
}
