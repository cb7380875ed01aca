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

// Points i0 .. i0 + 3 of a camera in the lanes: X (3 planes), the observation (2) and the weight.
// The last, partial block's spare lanes hold a point at depth 1 with weight 0.
template <typename T>
inline void load_points(const T* X, const T* obs, const T* keep, int64_t N, int64_t i0, Lanes* Xl, Lanes& o0, Lanes& o1,
                        Lanes& w) {
  if (i0 + kLanes <= N) {  // built in registers: lane-by-lane stores would stall the loads
    const T *x = X + 3 * i0, *o = obs + 2 * i0, *k = keep + i0;
    for (int c = 0; c < 3; ++c) Xl[c] = Lanes{double(x[c]), double(x[3 + c]), double(x[6 + c]), double(x[9 + c])};
    o0 = Lanes{double(o[0]), double(o[2]), double(o[4]), double(o[6])};
    o1 = Lanes{double(o[1]), double(o[3]), double(o[5]), double(o[7])};
    w = Lanes{double(k[0]), double(k[1]), double(k[2]), double(k[3])};
    return;
  }
  Xl[0] = Xl[1] = Xl[2] = o0 = o1 = w = splat(0.0);
  for (int l = 0; l < kLanes; ++l) {
    const int64_t i = i0 + l;
    const bool in = i < N;
    Xl[0][l] = in ? double(X[3 * i]) : 0.0;
    Xl[1][l] = in ? double(X[3 * i + 1]) : 0.0;
    Xl[2][l] = in ? double(X[3 * i + 2]) : 1.0;
    o0[l] = in ? double(obs[2 * i]) : 0.0;
    o1[l] = in ? double(obs[2 * i + 1]) : 0.0;
    w[l] = in ? double(keep[i]) : 0.0;
  }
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
    load_points(X, obs, keep, N, i0, Xl, o0, o1, w);
    if (i0 + kLanes <= N) {
      if (mask) {
        const bool* m = mask + i0;
        counts = LaneMask{-int64_t(m[0]), -int64_t(m[1]), -int64_t(m[2]), -int64_t(m[3])};
      } else {
        counts = LaneMask{-1, -1, -1, -1};
      }
    } else {
      for (int l = 0; l < kLanes; ++l) counts[l] = i0 + l < N && (mask ? mask[i0 + l] : true) ? -1 : 0;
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

// --- the implicit backward's per-camera sums (torch_imgeom/refine/pose.py: _pose_hessian and
// _pose_pullback are the torch path of the same formulas, and the docstrings there derive them)

// The loss at s = w^2 |r|^2: rho, rho', rho'' and, for the scale's gradient, d rho / d a and
// d rho' / d a (Loss.rho, Loss.rho_second, _loss_derivatives_in_scale).
struct LaneLoss {
  Lanes rho, rho1, rho2, drho_da, drho1_da;
};
inline LaneLoss lane_loss(Lanes s, int loss, double a) {
  const Lanes zero = splat(0.0);
  if (loss == 1) {
    const Lanes root = lanes_sqrt(s);
    const LaneMask inner = s <= a * a;
    return {pick(inner, s, 2.0 * a * root - a * a), pick(inner, splat(1.0), a / root),
            pick(inner, zero, -0.5 * a / (s * root)), pick(inner, zero, 2.0 * root - 2.0 * a), pick(inner, zero, 1.0 / root)};
  }
  if (loss == 2) {
    const Lanes ratio = s * (1.0 / (a * a)), q = 1.0 + ratio, log_q = lanes_log1p(ratio);
    return {a * a * log_q, 1.0 / q, -1.0 / (a * a * q * q), 2.0 * a * log_q - 2.0 * (s / a) / q,
            (2.0 * s / (a * a * a)) / (q * q)};
  }
  return {s, splat(1.0), zero, zero, zero};
}

// One block of four points at the camera (R, t): Y = R X, P = Y + t, 1/z, the unweighted
// residual r, D = dpi/dP's rows D_0, D_1, D^T r, the loss. Dropped points (weight 0: masked or
// padding, maybe nan) are swapped for the point (0, 0, 1) observed at (0, 0) before anything is
// computed, so that every term is finite and their weight 0 removes them.
struct PosePoints {
  Lanes Y[3], P[3], iz, r[2], w, r2, s, D0[3], D1[3], Dr[3];
  LaneLoss L;
  LaneMask kept;
};
template <typename T>
inline PosePoints pose_points(const Lanes* R4, const Lanes* t4, const T* X, const T* obs, const T* keep, int64_t N,
                              int64_t i0, int loss, double a) {
  PosePoints p;
  Lanes Xl[3], o0, o1;
  load_points(X, obs, keep, N, i0, Xl, o0, o1, p.w);
  p.kept = p.w != 0.0;
  const Lanes zero = splat(0.0);
  Xl[0] = pick(p.kept, Xl[0], zero);
  Xl[1] = pick(p.kept, Xl[1], zero);
  Xl[2] = pick(p.kept, Xl[2], splat(1.0));
  o0 = pick(p.kept, o0, zero);
  o1 = pick(p.kept, o1, zero);
  for (int r = 0; r < 3; ++r) {
    p.Y[r] = R4[3 * r] * Xl[0] + R4[3 * r + 1] * Xl[1] + R4[3 * r + 2] * Xl[2];
    p.P[r] = p.Y[r] + t4[r];
  }
  p.iz = 1.0 / p.P[2];
  const Lanes iz2 = p.iz * p.iz;
  p.r[0] = p.P[0] * p.iz - o0;
  p.r[1] = p.P[1] * p.iz - o1;
  p.r2 = p.r[0] * p.r[0] + p.r[1] * p.r[1];
  p.s = p.w * p.w * p.r2;
  p.L = lane_loss(p.s, loss, a);
  p.D0[0] = p.iz, p.D0[1] = zero, p.D0[2] = -p.P[0] * iz2;
  p.D1[0] = zero, p.D1[1] = p.iz, p.D1[2] = -p.P[1] * iz2;
  for (int c = 0; c < 3; ++c) p.Dr[c] = p.D0[c] * p.r[0] + p.D1[c] * p.r[1];
  return p;
}

inline void lanes_cross(const Lanes* u, const Lanes* v, Lanes* out) {
  out[0] = u[1] * v[2] - u[2] * v[1];
  out[1] = u[2] * v[0] - u[0] * v[2];
  out[2] = u[0] * v[1] - u[1] * v[0];
}
// G^T v = [Y x v; v] for G = dP/d(a, b) = [-[Y]_x, I], the pose's left perturbation.
inline void lanes_Gt(const Lanes* Y, const Lanes* v, Lanes* out) {
  lanes_cross(Y, v, out);
  out[3] = v[0], out[4] = v[1], out[5] = v[2];
}

// The cost, gradient and full Hessian of one camera in [omega, t] (pose.py's _pose_hessian):
// in the left perturbation (a, b), per point with alpha = rho' w^2, beta = 2 rho'' w^4,
// J_k = G^T D_k, J_r = G^T D^T r, u = alpha r, tau = T's vector (T = e3 tau^T + tau e3^T):
// H += alpha (J_0 J_0^T + J_1 J_1^T) + beta J_r J_r^T + q p^T + p q^T (q = G^T e3, p = G^T tau),
// and per camera [(c Y^T + Y c^T) / 2 - (c . Y) I]_aa with c = alpha D^T r; then
// g = M^T g_ab, H = M^T H_ab M with M = diag(J_l, I). H is written in full (6 x 6, row major).
template <typename T>
__attribute__((flatten)) void hessian_lanes(const double* R, const double* Jl, const double* t, const T* X, const T* obs,
                                            const T* keep, int64_t N, int loss, double a, double& cost, double* g,
                                            double* H) {
  Lanes R4[9], t4[3];
  for (int j = 0; j < 9; ++j) R4[j] = splat(R[j]);
  for (int j = 0; j < 3; ++j) t4[j] = splat(t[j]);
  Lanes S_cost = splat(0.0), S_g[6] = {}, S_H[21] = {}, S_cY[9] = {};
  for (int64_t i0 = 0; i0 < N; i0 += kLanes) {
    const PosePoints p = pose_points(R4, t4, X, obs, keep, N, i0, loss, a);
    const Lanes w2 = p.w * p.w;
    const Lanes alpha = p.L.rho1 * w2, beta = 2.0 * p.L.rho2 * w2 * w2;
    S_cost += pick(p.kept, 0.5 * p.L.rho, splat(0.0));
    Lanes J0[6], J1[6], Jr[6], qv[6], pv[6];
    lanes_Gt(p.Y, p.D0, J0);
    lanes_Gt(p.Y, p.D1, J1);
    lanes_Gt(p.Y, p.Dr, Jr);
    const Lanes u0 = alpha * p.r[0], u1 = alpha * p.r[1], iz2 = p.iz * p.iz;
    const Lanes tau[3] = {-u0 * iz2, -u1 * iz2, (u0 * p.P[0] + u1 * p.P[1]) * iz2 * p.iz};
    const Lanes e3[3] = {splat(0.0), splat(0.0), splat(1.0)};
    lanes_Gt(p.Y, e3, qv);
    lanes_Gt(p.Y, tau, pv);
    Lanes aJ0[6], aJ1[6], bJr[6];
    for (int c = 0; c < 6; ++c) {
      S_g[c] += alpha * Jr[c];
      aJ0[c] = alpha * J0[c], aJ1[c] = alpha * J1[c], bJr[c] = beta * Jr[c];
    }
    for (int i = 0, e = 0; i < 6; ++i)
      for (int j = 0; j <= i; ++j, ++e)
        S_H[e] += aJ0[i] * J0[j] + aJ1[i] * J1[j] + bJr[i] * Jr[j] + qv[i] * pv[j] + pv[i] * qv[j];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) S_cY[3 * i + j] += alpha * p.Dr[i] * p.Y[j];
  }
  double gab[6], Hab[36], cY[9];
  for (int c = 0; c < 6; ++c) gab[c] = lane_sum(S_g[c]);
  for (int i = 0, e = 0; i < 6; ++i)
    for (int j = 0; j <= i; ++j, ++e) Hab[6 * i + j] = Hab[6 * j + i] = lane_sum(S_H[e]);
  for (int k = 0; k < 9; ++k) cY[k] = lane_sum(S_cY[k]);
  const double trace = cY[0] + cY[4] + cY[8];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) Hab[6 * i + j] += 0.5 * (cY[3 * i + j] + cY[3 * j + i]) - (i == j ? trace : 0.0);
  // M^T H_ab M, M = diag(J_l, I): HM = H_ab M first (columns of the rotation block times J_l)
  double HM[36];
  for (int i = 0; i < 6; ++i) {
    for (int c = 0; c < 3; ++c)
      HM[6 * i + c] = Hab[6 * i] * Jl[c] + Hab[6 * i + 1] * Jl[3 + c] + Hab[6 * i + 2] * Jl[6 + c];
    for (int c = 3; c < 6; ++c) HM[6 * i + c] = Hab[6 * i + c];
  }
  for (int i = 0; i < 6; ++i)
    for (int c = 0; c < 6; ++c)
      H[6 * i + c] = i < 3 ? Jl[i] * HM[c] + Jl[3 + i] * HM[6 + c] + Jl[6 + i] * HM[12 + c] : HM[6 * i + c];
  for (int c = 0; c < 3; ++c) g[c] = gab[0] * Jl[c] + gab[1] * Jl[3 + c] + gab[2] * Jl[6 + c];
  for (int c = 3; c < 6; ++c) g[c] = gab[c];
  cost = lane_sum(S_cost);
}

// One camera's share of the backward (pose.py's _pose_pullback): the data's gradient of
// -lam . g + c_bar F at the pose, with mu = (J_l lam_omega, lam_t) the multipliers in the left
// perturbation. Per point, q = mu_a x Y + mu_b, a = D q, e = a . r: the gradients in the
// observation, the weight and X (R^T times that of P), written per point (zero where dropped);
// the loss scale's is returned, summed over the points.
template <typename T>
__attribute__((flatten)) double pullback_lanes(const double* R, const double* t, const double* mu, double c_bar, const T* X,
                                               const T* obs, const T* keep, int64_t N, int loss, double a, T* X_bar,
                                               T* obs_bar, T* keep_bar) {
  Lanes R4[9], t4[3], mu_a[3], mu_b[3];
  for (int j = 0; j < 9; ++j) R4[j] = splat(R[j]);
  for (int j = 0; j < 3; ++j) t4[j] = splat(t[j]), mu_a[j] = splat(mu[j]), mu_b[j] = splat(mu[3 + j]);
  const Lanes cb = splat(c_bar), zero = splat(0.0);
  Lanes S_scale = zero;
  for (int64_t i0 = 0; i0 < N; i0 += kLanes) {
    const PosePoints p = pose_points(R4, t4, X, obs, keep, N, i0, loss, a);
    const Lanes w2 = p.w * p.w, iz2 = p.iz * p.iz;
    Lanes q[3];
    lanes_cross(mu_a, p.Y, q);
    for (int c = 0; c < 3; ++c) q[c] += mu_b[c];
    const Lanes a0 = p.iz * q[0] - p.P[0] * iz2 * q[2], a1 = p.iz * q[1] - p.P[1] * iz2 * q[2];
    const Lanes e = a0 * p.r[0] + a1 * p.r[1];
    const Lanes alpha = p.L.rho1 * w2, beta = 2.0 * p.L.rho2 * w2 * w2 * e;
    const Lanes ob[2] = {(beta - cb * alpha) * p.r[0] + alpha * a0, (beta - cb * alpha) * p.r[1] + alpha * a1};
    const Lanes wb = cb * p.L.rho1 * p.w * p.r2 - 2.0 * p.w * e * (p.L.rho2 * w2 * p.r2 + p.L.rho1);
    // (d(D q)/dP)^T r, D a, (D^T r) x mu_a
    const Lanes dDq[3] = {-p.r[0] * q[2] * iz2, -p.r[1] * q[2] * iz2,
                          p.r[0] * (-q[0] * iz2 + 2.0 * p.P[0] * q[2] * iz2 * p.iz) +
                              p.r[1] * (-q[1] * iz2 + 2.0 * p.P[1] * q[2] * iz2 * p.iz)};
    const Lanes Da[3] = {p.iz * a0, p.iz * a1, -(p.P[0] * a0 + p.P[1] * a1) * iz2};
    Lanes Drmu[3];
    lanes_cross(p.Dr, mu_a, Drmu);
    Lanes Pb[3];
    for (int c = 0; c < 3; ++c) Pb[c] = (cb * alpha - beta) * p.Dr[c] - alpha * (dDq[c] + Drmu[c] + Da[c]);
    Lanes Xb[3];
    for (int c = 0; c < 3; ++c) Xb[c] = pick(p.kept, R4[c] * Pb[0] + R4[3 + c] * Pb[1] + R4[6 + c] * Pb[2], zero);
    const Lanes o0 = pick(p.kept, ob[0], zero), o1 = pick(p.kept, ob[1], zero), wk = pick(p.kept, wb, zero);
    S_scale += pick(p.kept, cb * 0.5 * p.L.drho_da - p.L.drho1_da * w2 * e, zero);
    const int64_t n = std::min<int64_t>(kLanes, N - i0);
    for (int l = 0; l < n; ++l) {
      const int64_t i = i0 + l;
      for (int c = 0; c < 3; ++c) X_bar[3 * i + c] = T(Xb[c][l]);
      obs_bar[2 * i] = T(o0[l]);
      obs_bar[2 * i + 1] = T(o1[l]);
      keep_bar[i] = T(wk[l]);
    }
  }
  return lane_sum(S_scale);
}
