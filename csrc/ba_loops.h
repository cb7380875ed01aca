// The hot loops of ba_kernels.cpp. This file is included twice: once as is, once under
// `#pragma GCC target("avx2,fma")` (namespace avx2), and the kernels pick the version the
// CPU runs at run time, so the build stays portable (no -march) and AVX2 machines use it.
//
// Every camera quantity is accumulated per chunk of points (or observations) in the chunk's
// own buffer, and the buffers are summed in chunk order: parallel, deterministic for a given
// number of threads.

// Inverse of a symmetric positive definite 3x3 matrix by its Cholesky factor; false if not SPD.
template <typename T>
bool spd_inverse3(const T* A, T* inv) {
  const T l00 = std::sqrt(A[0]);
  if (!(l00 > 0)) return false;
  const T l10 = A[3] / l00, l20 = A[6] / l00;
  const T d1 = A[4] - l10 * l10;
  if (!(d1 > 0)) return false;
  const T l11 = std::sqrt(d1);
  const T l21 = (A[7] - l20 * l10) / l11;
  const T d2 = A[8] - l20 * l20 - l21 * l21;
  if (!(d2 > 0)) return false;
  const T l22 = std::sqrt(d2);
  // M = L^-1 (lower triangular), inv = M^T M
  const T m00 = 1 / l00, m11 = 1 / l11, m22 = 1 / l22;
  const T m10 = -l10 * m00 / l11;
  const T m21 = -l21 * m11 / l22;
  const T m20 = -(l20 * m00 + l21 * m10) / l22;
  inv[0] = m00 * m00 + m10 * m10 + m20 * m20;
  inv[1] = inv[3] = m10 * m11 + m20 * m21;
  inv[2] = inv[6] = m20 * m22;
  inv[4] = m11 * m11 + m21 * m21;
  inv[5] = inv[7] = m21 * m22;
  inv[8] = m22 * m22;
  return true;
}

using ::imgeom::Chunks;

template <typename T, int NC>
void eliminate(const T* __restrict Jc, const T* __restrict Jp, const T* __restrict r, const int64_t* __restrict cam,
               const int64_t* __restrict order, const int64_t* __restrict offsets, const T* __restrict Dc2,
               const T* __restrict Dp2, int64_t O, int64_t Cf, int64_t Nf, int nc_runtime, bool dense,
               T* __restrict S, T* __restrict rhs, T* __restrict blocks, T* __restrict ftf, T* __restrict inv_out,
               T* __restrict etr_out, const int64_t* __restrict pair_offsets, const int64_t* __restrict pair_columns,
               int64_t num_pairs, bool* missing_pair) {
  // S: dense (Cf nc)^2 row-major; with pair_offsets, the lower blocks of the camera pairs listed
  // there (row ki's partners kj <= ki, sorted, the diagonal among them), num_pairs x nc x nc.
  const bool sparse = pair_offsets != nullptr;
  const int nc = NC > 0 ? NC : nc_runtime;
  const int64_t dim = Cf * nc;
  const int64_t jrow = 2 * nc;
  // F^T F + D^2 and F^T r per camera, over every observation of a free camera.
  {
    Chunks ch(O);
    std::vector<T> part_ftf(ch.count * Cf * nc * nc, T(0)), part_ftr(ch.count * dim, T(0));
    ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        T* __restrict F = part_ftf.data() + c * Cf * nc * nc;
        T* __restrict b = part_ftr.data() + c * dim;
        for (int64_t o = ch.begin(c); o < ch.end(c); ++o) {
          const int64_t k = cam[o];
          if (k < 0) continue;
          const T* __restrict J = Jc + o * jrow;
          T* __restrict Fk = F + k * nc * nc;
          const T r0 = r[2 * o], r1 = r[2 * o + 1];
          for (int a = 0; a < nc; ++a) {
            const T ja = J[a], jb = J[nc + a];
            b[k * nc + a] += ja * r0 + jb * r1;
            for (int q = 0; q < nc; ++q) Fk[a * nc + q] += ja * J[q] + jb * J[nc + q];
          }
        }
      }
    });
    std::fill(ftf, ftf + Cf * nc * nc, T(0));
    std::fill(rhs, rhs + dim, T(0));
    for (int64_t c = 0; c < ch.count; ++c) {
      for (int64_t i = 0; i < Cf * nc * nc; ++i) ftf[i] += part_ftf[c * Cf * nc * nc + i];
      for (int64_t i = 0; i < dim; ++i) rhs[i] += part_ftr[c * dim + i];
    }
    for (int64_t k = 0; k < Cf; ++k)
      for (int a = 0; a < nc; ++a) ftf[k * nc * nc + a * nc + a] += Dc2[k * nc + a];
  }
  // The points, one by one, in chunks of equal work: a point of k observations updates k (k + 1) / 2
  // camera pairs of S (3 nc^2 flops each; only the k diagonal ones without S) and does about
  // 18 nc + 18 flops per observation.
  const Chunks ch = Chunks::balanced(Nf, 64, [&](int64_t p) {
    const int64_t k = offsets[p + 1] - offsets[p];
    return (dense || sparse ? k * (k + 1) / 2 : k) * 3 * nc * nc + k * (18 * nc + 18);
  });
  const int64_t s_size = dense ? dim * dim : (sparse ? num_pairs * nc * nc : 0);
  auto slot = [&](int64_t ki, int64_t kj) -> int64_t {  // the pair's block, -1 if not listed
    const int64_t* first = pair_columns + pair_offsets[ki];
    const int64_t* last = pair_columns + pair_offsets[ki + 1];
    const int64_t* at = std::lower_bound(first, last, kj);
    return (at != last && *at == kj) ? at - pair_columns : -1;
  };
  std::vector<T> part_rhs(ch.count * dim, T(0)), part_blocks(ch.count * Cf * nc * nc, T(0));
  std::vector<T> part_S(ch.count > 1 ? (ch.count - 1) * s_size : 0, T(0));
  if (dense || sparse) std::fill(S, S + s_size, T(0));
  ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
    // per observation of the point: Wt = (Jc^T Jp)^T (3 x nc, rows contiguous), Tm = W V^-1 (nc x 3)
    std::vector<T> Wt, Tm;
    std::vector<int64_t> cams;
    for (int64_t c = c0; c < c1; ++c) {
      T* b = part_rhs.data() + c * dim;
      T* B = part_blocks.data() + c * Cf * nc * nc;
      T* Sc = !(dense || sparse) ? nullptr : (c == 0 ? S : part_S.data() + (c - 1) * s_size);
      for (int64_t p = ch.begin(c); p < ch.end(c); ++p) {
        const int64_t first = offsets[p], last = offsets[p + 1];
        T V[9] = {Dp2[3 * p], 0, 0, 0, Dp2[3 * p + 1], 0, 0, 0, Dp2[3 * p + 2]};
        T e[3] = {0, 0, 0};
        for (int64_t i = first; i < last; ++i) {
          const int64_t o = order[i];
          const T* E = Jp + o * 6;
          for (int a = 0; a < 3; ++a) {
            e[a] += E[a] * r[2 * o] + E[3 + a] * r[2 * o + 1];
            for (int q = 0; q < 3; ++q) V[a * 3 + q] += E[a] * E[q] + E[3 + a] * E[3 + q];
          }
        }
        T inv[9];
        if (!spd_inverse3(V, inv)) std::fill(inv, inv + 9, std::numeric_limits<T>::quiet_NaN());
        std::copy(inv, inv + 9, inv_out + 9 * p);
        std::copy(e, e + 3, etr_out + 3 * p);
        const int64_t k_obs = last - first;
        Wt.resize(k_obs * 3 * nc);
        Tm.resize(k_obs * nc * 3);
        cams.resize(k_obs);
        for (int64_t i = 0; i < k_obs; ++i) {
          const int64_t o = order[first + i];
          cams[i] = cam[o];
          if (cams[i] < 0) continue;
          const T* J = Jc + o * jrow;
          const T* E = Jp + o * 6;
          T* wt = Wt.data() + i * 3 * nc;
          T* t = Tm.data() + i * nc * 3;
          for (int q = 0; q < 3; ++q)
            for (int a = 0; a < nc; ++a) wt[q * nc + a] = J[a] * E[q] + J[nc + a] * E[3 + q];
          for (int a = 0; a < nc; ++a)
            for (int q = 0; q < 3; ++q) t[a * 3 + q] = wt[a] * inv[q] + wt[nc + a] * inv[3 + q] + wt[2 * nc + a] * inv[6 + q];
          const int64_t k = cams[i];
          for (int a = 0; a < nc; ++a) b[k * nc + a] -= t[a * 3] * e[0] + t[a * 3 + 1] * e[1] + t[a * 3 + 2] * e[2];
        }
        for (int64_t i = 0; i < k_obs; ++i) {
          const int64_t ki = cams[i];
          if (ki < 0) continue;
          const T* t = Tm.data() + i * nc * 3;
          for (int64_t j = 0; j < k_obs; ++j) {
            const int64_t kj = cams[j];
            if (kj < 0 || kj > ki || (!dense && !sparse && kj != ki)) continue;
            const T* w0 = Wt.data() + j * 3 * nc;
            const T* w1 = w0 + nc;
            const T* w2 = w1 + nc;
            // S[ki, kj] -= T_i W_j^T: rows a of the block, nc contiguous entries each
            T* block;
            if (dense) {
              block = Sc + ki * nc * dim + kj * nc;
            } else if (sparse) {
              const int64_t at = slot(ki, kj);
              if (at < 0) {
                *missing_pair = true;  // a structure that does not list the pair: reported, not written
                continue;
              }
              block = Sc + at * nc * nc;
            } else {
              block = B + ki * nc * nc;
            }
            const int64_t stride = dense ? dim : nc;
            for (int a = 0; a < nc; ++a) {
              const T t0 = t[a * 3], t1 = t[a * 3 + 1], t2 = t[a * 3 + 2];
              T* row = block + a * stride;
              for (int q = 0; q < nc; ++q) row[q] -= t0 * w0[q] + t1 * w1[q] + t2 * w2[q];
            }
          }
        }
      }
    }
  });
  if (dense || sparse) {  // the Schur-Jacobi blocks are the diagonal blocks of S
    for (int64_t c = 1; c < ch.count; ++c)
      for (int64_t i = 0; i < s_size; ++i) S[i] += part_S[(c - 1) * s_size + i];
    for (int64_t k = 0; k < Cf; ++k) {
      const int64_t at = sparse ? slot(k, k) : -1;
      if (sparse && at < 0) {
        *missing_pair = true;
        continue;
      }
      for (int a = 0; a < nc; ++a)
        for (int q = 0; q < nc; ++q)
          part_blocks[k * nc * nc + a * nc + q] =
              sparse ? S[at * nc * nc + a * nc + q] : S[(k * nc + a) * dim + k * nc + q];
    }
    std::fill(part_blocks.begin() + Cf * nc * nc, part_blocks.end(), T(0));
  }
  std::copy(ftf, ftf + Cf * nc * nc, blocks);
  for (int64_t c = 0; c < ch.count; ++c) {
    for (int64_t i = 0; i < dim; ++i) rhs[i] += part_rhs[c * dim + i];
    for (int64_t i = 0; i < Cf * nc * nc; ++i) blocks[i] += part_blocks[c * Cf * nc * nc + i];
  }
  if (dense)
    for (int64_t k = 0; k < Cf; ++k)
      for (int a = 0; a < nc; ++a)
        for (int q = 0; q < nc; ++q) S[(k * nc + a) * dim + k * nc + q] += ftf[k * nc * nc + a * nc + q];
  if (sparse)
    for (int64_t k = 0; k < Cf; ++k) {
      const int64_t at = slot(k, k);
      if (at < 0) continue;  // reported above
      for (int64_t i = 0; i < nc * nc; ++i) S[at * nc * nc + i] += ftf[k * nc * nc + i];
    }
}

