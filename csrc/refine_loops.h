// One evaluation of refine_pose's camera (refine_kernels.cpp): cost, J^T J and J^T r over its
// points, four points at a time in the lanes of a vector of doubles (GCC vector extensions:
// AVX2 registers in the copy compiled under `#pragma GCC target("avx2,fma")`, pairs of SSE2
// registers in the generic one). This file is included twice, like ba_loops.h, and the kernel
// picks the copy the CPU runs at run time.
//
// The per-point math is normalized_jacobians_with_Jl (imgeom_math.h) itself, instantiated on
// lanes: the projection, J_omega = rows (u x D_r)^T J_l and J_t = D (eq. 24). Each lane accumulates its own points' sums (point i in lane i % 4), and the lanes are
// added in order at the end: deterministic, and within rounding of one pass in point order.

typedef double Lanes __attribute__((vector_size(32)));
typedef int64_t LaneMask __attribute__((vector_size(32)));
constexpr int kLanes = 4;

inline Lanes splat(double v) { return Lanes{v, v, v, v}; }
inline Lanes pick(LaneMask m, Lanes a, Lanes b) { return m ? a : b; }
inline double lane_sum(Lanes v) { return ((v[0] + v[1]) + v[2]) + v[3]; }

inline Lanes lanes_log1p(Lanes u) {
#if defined(IMGEOM_REFINE_AVX2) && defined(IMGEOM_SLEEF)
  if (::imgeom::vector_log1p_available()) return (Lanes)Sleef_log1pd4_u10((__m256d)u);
#endif
  return Lanes{std::log1p(u[0]), std::log1p(u[1]), std::log1p(u[2]), std::log1p(u[3])};
}

// Lane by lane sums of one camera's evaluation; JtJ holds the lower triangle, row by row.
struct LaneSums {
  Lanes cost, g[6], JtJ[21];
};

// R, J_l (3x3 each), t (3) of the camera; X (N, 3), obs (N, 2), keep (N,), mask (N,) or null;
// loss 0 trivial, 1 huber, 2 cauchy with scale a.
// flatten: the shared math (normalized_jacobians_with_Jl and what it calls) is inlined here and
// so compiled for this copy's target; a call would reach one generic out-of-line instance.
template <typename T>
__attribute__((flatten)) void evaluate_lanes(const double* R, const double* Jl, const double* t, const T* X, const T* obs, const T* keep,
                    const bool* mask, int64_t N, int loss, double a, Sums& out) {
  LaneSums S{};
  const double a2 = a * a;
  Lanes R4[9], Jl4[9], t4[3];  // the camera, the same in every lane
  for (int j = 0; j < 9; ++j) {
    R4[j] = splat(R[j]);
    Jl4[j] = splat(Jl[j]);
  }
  for (int j = 0; j < 3; ++j) t4[j] = splat(t[j]);
  LaneMask any_masked_behind{}, any_behind{};
  for (int64_t i0 = 0; i0 < N; i0 += kLanes) {
    Lanes Xl[3], o0, o1, w;
    LaneMask counts{};  // mask[i] (or every point without a mask)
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
    Lanes proj[2], Jw[6], Jt[6];
    ::imgeom::normalized_jacobians_with_Jl<Lanes>(R4, Jl4, t4, Xl, proj, Jw, Jt, nullptr);
    const LaneMask at_or_behind = Jt[0] <= 0.0;  // J_t[0, 0] = 1 / depth
    const LaneMask kept = w != 0.0;
    any_masked_behind |= at_or_behind & counts;
    any_behind |= at_or_behind & kept;
    const Lanes r0 = w * (proj[0] - o0), r1 = w * (proj[1] - o1);
    const Lanes s = r0 * r0 + r1 * r1;
    Lanes rho, root;
    if (loss == 2) {
      const Lanes ratio = s / a2;
      rho = a2 * lanes_log1p(ratio);
      const Lanes drho = 1.0 / (1.0 + ratio);
      root = Lanes{std::sqrt(drho[0]), std::sqrt(drho[1]), std::sqrt(drho[2]), std::sqrt(drho[3])};
    } else if (loss == 1) {
      const Lanes sqrt_s = Lanes{std::sqrt(s[0]), std::sqrt(s[1]), std::sqrt(s[2]), std::sqrt(s[3])};
      const LaneMask inner = s <= a2;
      rho = pick(inner, s, 2.0 * a * sqrt_s - a2);
      const Lanes drho = pick(inner, splat(1.0), a / sqrt_s);
      root = Lanes{std::sqrt(drho[0]), std::sqrt(drho[1]), std::sqrt(drho[2]), std::sqrt(drho[3])};
    } else {
      rho = s;
      root = splat(1.0);
    }
    S.cost += pick(kept, 0.5 * rho, splat(0.0));
    const Lanes rw = pick(kept, w * root, splat(0.0));
    const Lanes rr0 = pick(kept, r0 * root, splat(0.0)), rr1 = pick(kept, r1 * root, splat(0.0));
    // J rows: [J_omega | J_t] times rw; zero in the lanes of dropped points (they may be nan)
    Lanes J0[6], J1[6];
    for (int c = 0; c < 3; ++c) {
      J0[c] = pick(kept, rw * Jw[c], splat(0.0));
      J1[c] = pick(kept, rw * Jw[3 + c], splat(0.0));
      J0[3 + c] = pick(kept, rw * Jt[c], splat(0.0));
      J1[3 + c] = pick(kept, rw * Jt[3 + c], splat(0.0));
    }
    int e = 0;
    for (int p = 0; p < 6; ++p) {
      S.g[p] += J0[p] * rr0 + J1[p] * rr1;
      for (int q = 0; q <= p; ++q) S.JtJ[e++] += J0[p] * J0[q] + J1[p] * J1[q];
    }
  }
  out.cost = lane_sum(S.cost);
  for (int p = 0; p < 6; ++p) out.g[p] = lane_sum(S.g[p]);
  for (int e = 0; e < 21; ++e) out.JtJ[e] = lane_sum(S.JtJ[e]);
  out.masked_behind = out.behind = false;
  for (int l = 0; l < kLanes; ++l) {
    out.masked_behind = out.masked_behind || any_masked_behind[l];
    out.behind = out.behind || any_behind[l];
  }
}
