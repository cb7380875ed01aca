// The value, backward and Jacobian loops of an op whose math is written for lanes (kLanes in
// imgeom_math.h): W consecutive elements at a time, one per lane of a vector, through the
// op's own per-element functions instantiated on that vector type. Inputs are gathered lane by
// lane (an input shared by the batch is splat once), outputs scattered back; a last, partial
// block repeats its last element in the spare lanes and writes only its own elements.
//
// Included twice, with VecF / VecD the vector types of the copy: 16-byte vectors in the generic
// copy (imgeom_ops.h), 32-byte ones in the copy compiled for AVX2 (imgeom_lanes_avx2.h, `#pragma
// GCC target`). flatten: the shared math is inlined here and so compiled for this copy's target.

template <typename T>
using Vec = std::conditional_t<std::is_same_v<T, float>, VecF, VecD>;

// One vector of W scalars loaded from p, unaligned: through a vector type of the scalar's alignment,
// which GCC loads in one instruction (load_rows' rows of 4, below).
template <typename V, typename T>
inline V load_vector(const T* p) {
  typedef V Unaligned __attribute__((aligned(alignof(T)), may_alias));
  return *reinterpret_cast<const Unaligned*>(p);
}

// The vector of p[l * stride] over the lanes l (lanes past m - 1 repeat element m - 1), built in
// registers: lane-by-lane stores into a vector's memory would stall its load (store forwarding).
template <typename V, typename T, size_t... L>
inline V lanes_of(const T* p, int64_t stride, int64_t m, std::index_sequence<L...>) {
  if (m == int64_t(sizeof...(L))) return V{p[int64_t(L) * stride]...};
  return V{p[std::min<int64_t>(int64_t(L), m - 1) * stride]...};
}
template <typename V, typename T>
inline V lanes_of(const T* p, int64_t stride, int64_t m) {
  if (stride == 1 && m == kLanesOf<V>) {  // consecutive scalars (sinc): one vector load
    V v;
    std::memcpy(&v, p, sizeof(V));
    return v;
  }
  return lanes_of<V>(p, stride, m, std::make_index_sequence<kLanesOf<V>>{});
}

// A full block of W consecutive AoS rows of R <= 4 scalars (W * R scalars, that is R vectors)
// and its R component vectors (lane l: element l), one into the other by R (R - 1) two-source
// shuffles with constant masks, instead of W * R lane-by-lane inserts or extracts: in the AoS
// order, scalar f sits in vector f / W, lane f % W, and is component f % R of element f / R.
template <int W, int R, bool kToLanes>
struct Transpose {
  static constexpr int flat(int t, int j) { return kToLanes ? j * R + t : t * W + j; }
  // the source vector and lane of target vector t's lane j
  static constexpr int source(int t, int j) { return kToLanes ? flat(t, j) / W : flat(t, j) % R; }
  static constexpr int lane(int t, int j) { return kToLanes ? flat(t, j) % W : flat(t, j) / R; }
  static constexpr bool draws(int t, int s) {
    for (int j = 0; j < W; ++j)
      if (source(t, j) == s) return true;
    return false;
  }
};
template <int R, bool kToLanes, int t, int s, typename V, size_t... J>
inline V shuffle_in(V acc, V src, std::index_sequence<J...>) {
  using Tr = Transpose<kLanesOf<V>, R, kToLanes>;
  using Mask = std::conditional_t<sizeof(ScalarOf<V>) == 4, int32_t, int64_t>;
  typedef Mask MaskV __attribute__((vector_size(sizeof(V))));
  if constexpr (!Tr::draws(t, s)) {
    return acc;
  } else if constexpr (s == 0) {
    return __builtin_shuffle(src, MaskV{Mask(Tr::source(t, J) == 0 ? Tr::lane(t, J) : 0)...});
  } else {
    constexpr Mask W = kLanesOf<V>;
    return __builtin_shuffle(acc, src, MaskV{Mask(Tr::source(t, J) == s ? W + Tr::lane(t, J) : Mask(J))...});
  }
}
template <int R, bool kToLanes, typename V, int... t, int... s>
inline void transpose(const V* src, V* dst, std::integer_sequence<int, t...>, std::integer_sequence<int, s...>) {
  const auto lanes = std::make_index_sequence<kLanesOf<V>>{};
  auto one = [&](auto target) {
    constexpr int T = decltype(target)::value;
    V acc{};
    ((acc = shuffle_in<R, kToLanes, T, s>(acc, src[s], lanes)), ...);
    return acc;
  };
  ((dst[t] = one(std::integral_constant<int, t>{})), ...);
}
template <int R, bool kToLanes, typename V>
inline void transpose(const V* src, V* dst) {
  transpose<R, kToLanes>(src, dst, std::make_integer_sequence<int, R>{}, std::make_integer_sequence<int, R>{});
}
// f(std::integral_constant<int, R>{}) for rows of R = 2, 3 or 4 scalars, and true; false (f
// not called) for other rows, which go lane by lane.
template <typename F>
inline bool with_small_rows(int64_t row, const F& f) {
  switch (row) {
    case 2: f(std::integral_constant<int, 2>{}); return true;
    case 3: f(std::integral_constant<int, 3>{}); return true;
    case 4: f(std::integral_constant<int, 4>{}); return true;
    default: return false;
  }
}
// The component vectors of W consecutive rows of 2-4 scalars at p (contiguous).
template <typename V, typename T>
inline bool load_rows(const T* p, int64_t row, V* out) {
  return with_small_rows(row, [&](auto rows) {
    constexpr int R = decltype(rows)::value;
    V flat[R];
    for (int k = 0; k < R; ++k) {  // one load each
      // Rows of 4: GCC 12 merges the four adjacent memcpys into one copy that it moves 16 bytes at a
      // time, and each vector load of two 16-byte halves just stored stalls on store forwarding
      // (40 % of project_points' forward). load_vector: 2.3x faster there, parameterize_homogeneous
      // 1.34x; for rows of 2 and 3 the memcpys are single moves, and load_vector measured 0.89-1.0x
      // (old loops against new in one process: make lane-ab).
      if constexpr (R == 4) {
        flat[k] = load_vector<V>(p + k * kLanesOf<V>);
      } else {
        std::memcpy(&flat[k], p + k * kLanesOf<V>, sizeof(V));
      }
    }
    transpose<R, true>(flat, out);
  });
}
// *to = v by a non-temporal store (to aligned to the vector's size).
template <typename V>
inline void stream_store(V* to, V v) {
#if defined(__x86_64__) || defined(__i386__)
  constexpr bool f32 = sizeof(ScalarOf<V>) == 4;
  if constexpr (sizeof(V) == 32 && f32) {
    _mm256_stream_ps(reinterpret_cast<float*>(to), reinterpret_cast<__m256>(v));
  } else if constexpr (sizeof(V) == 32) {
    _mm256_stream_pd(reinterpret_cast<double*>(to), reinterpret_cast<__m256d>(v));
  } else if constexpr (sizeof(V) == 16 && f32) {
    _mm_stream_ps(reinterpret_cast<float*>(to), reinterpret_cast<__m128>(v));
  } else if constexpr (sizeof(V) == 16) {
    _mm_stream_pd(reinterpret_cast<double*>(to), reinterpret_cast<__m128d>(v));
  } else {
    *to = v;
  }
#else
  *to = v;
#endif
}

// How the lane loops put a vector of results at p: an ordinary store, or a non-temporal one
// (p aligned to the vector's size; scatter_streamed).
struct OrdinaryStore {
  template <typename V, typename T>
  void operator()(T* p, const V& v) const {
    std::memcpy(p, &v, sizeof(V));
  }
};
struct StreamingStore {
  template <typename V, typename T>
  void operator()(T* p, const V& v) const {
    stream_store(reinterpret_cast<V*>(p), v);
  }
};
// The component vectors of W consecutive rows of R scalars, as R vectors at o (one put each).
template <int R, typename V, typename T, typename Put>
inline void store_flat(const V* in, T* o, const Put& put) {
  V flat[R];
  transpose<R, false>(in, flat);
  for (int k = 0; k < R; ++k) put(o + k * kLanesOf<V>, flat[k]);
}
// The inverse: component vectors stored as W consecutive rows of 2-4 scalars at o.
template <typename V, typename T, typename Put = OrdinaryStore>
inline bool store_rows(const V* in, int64_t row, T* o, const Put& put = {}) {
  return with_small_rows(row, [&](auto rows) { store_flat<decltype(rows)::value>(in, o, put); });
}
// The W x W transpose of W vectors, in place: for d = 1, 2, .. W / 2, swap the off-diagonal
// d x d blocks of every 2d x 2d block (each level swaps bit d of the row index with bit d of the
// lane; the levels commute). Two-source shuffles with constant masks, 2 W log2(W) in all.
template <int d, typename V, size_t... L>
inline void swap_blocks(V* v, std::index_sequence<L...>) {
  using Mask = std::conditional_t<sizeof(ScalarOf<V>) == 4, int32_t, int64_t>;
  typedef Mask MaskV __attribute__((vector_size(sizeof(V))));
  constexpr Mask W = kLanesOf<V>;
  for (int i = 0; i < W; ++i) {
    if (i & d) continue;
    const V a = v[i], b = v[i + d];
    v[i] = __builtin_shuffle(a, b, MaskV{Mask((L & d) == 0 ? Mask(L) : W + Mask(L) - d)...});
    v[i + d] = __builtin_shuffle(a, b, MaskV{Mask((L & d) == 0 ? Mask(L) + d : W + Mask(L))...});
  }
}
template <typename V>
inline void transpose_square(V* v) {
  constexpr int W = kLanesOf<V>;
  const auto lanes = std::make_index_sequence<W>{};
  swap_blocks<1>(v, lanes);
  if constexpr (W > 2) swap_blocks<2>(v, lanes);
  if constexpr (W > 4) swap_blocks<4>(v, lanes);
  static_assert(W <= 8, "transpose_square: up to 8 lanes");
}
// Rows of at least W results leave the lanes in pieces of W: piece k of element l is its scalars
// kW .. kW + W - 1, contiguous whatever the rows' stride, so component vectors kW .. kW + W - 1
// are one W x W transpose away from W of them (one store per element and piece, instead of W
// lane-by-lane extracts). Returns the W (row / W) components it stored.
template <typename V, typename T, typename Put = OrdinaryStore>
inline int64_t store_pieces(const V* in, int64_t row, T* o, int64_t step, int64_t m, const Put& put = {}) {
  constexpr int W = kLanesOf<V>;
  const int64_t pieces = row / W;
  for (int64_t k = 0; k < pieces; ++k) {
    V t[W];
    for (int c = 0; c < W; ++c) t[c] = in[k * W + c];
    transpose_square(t);
    for (int64_t l = 0; l < m; ++l) put(o + l * step + k * W, t[l]);
  }
  return pieces * W;
}

// The row component vectors of elements i .. i + m - 1 (m <= W), element i's row at p + i * stride:
// by shuffles for a full block of contiguous rows of 2-4 scalars, else lane by lane. (Rows of W or
// more scalars loaded in pieces, as store_pieces stores them, measured mixed: 0.92x for BAL's camera
// rows of 9 with memcpy; with load_vector 1.07-1.11x there but 0.86-0.90x for project_points in
// double, whose loop compiled differently: benchmarks/ops/profile.md.)
template <typename V, typename T>
inline void load_block(const T* p, int64_t stride, int64_t row, int64_t m, V* out) {
  if (m == kLanesOf<V> && stride == row && load_rows(p, row, out)) return;
  for (int64_t c = 0; c < row; ++c) out[c] = lanes_of<V>(p + c, stride, m);
}

template <typename T, size_t N>
struct LaneBlock {
  using V = Vec<T>;
  static constexpr int W = kLanesOf<V>;
  V in[N][kMaxLaneRow];
  Elem<V, N> e;

  // The shared inputs, once.
  explicit LaneBlock(const LaneInputs<T, N>& x) {
    for (size_t j = 0; j < N; ++j) {
      e.in[j] = in[j];
      if (x.stride[j] == 0)
        for (int64_t c = 0; c < x.row[j]; ++c) in[j][c] = lit<V>(x.base[j][c]);
    }
    e.dims = x.dims;
    e.k = Rodrigues<V>{};
  }
  // Elements i0 .. i0 + m - 1 (m <= W) of the inputs with a stride.
  void gather(const LaneInputs<T, N>& x, int64_t i0, int64_t m) {
    for (size_t j = 0; j < N; ++j) {
      if (x.stride[j] == 0) continue;
      load_block(x.base[j] + i0 * x.stride[j], x.stride[j], x.row[j], m, in[j]);
    }
  }
};

// Lanes l < m of out (row entries) to o + l * step, lane by lane from registers.
template <typename V, typename T, size_t... L>
inline void scatter(const V* out, int64_t row, T* o, int64_t step, int64_t m, std::index_sequence<L...>) {
  constexpr int64_t W = sizeof...(L);
  if (row == 1 && step == 1 && m == W) {
    std::memcpy(o, &out[0], sizeof(V));
    return;
  }
  if (step == row && m == W && store_rows(out, row, o)) return;  // rows of 2-4 scalars: shuffled
  const int64_t moved = store_pieces(out, row, o, step, m);  // rows of W or more: in pieces
  for (int64_t c = moved; c < row; ++c) {
    const V v = out[c];
    if (m == int64_t(sizeof...(L))) {
      ((o[int64_t(L) * step + c] = v[L]), ...);
    } else {
      ((int64_t(L) < m ? void(o[int64_t(L) * step + c] = v[L]) : void()), ...);
    }
  }
}
template <typename V, typename T>
inline void scatter(const V* out, int64_t row, T* o, int64_t step, int64_t m) {
  scatter(out, row, o, step, m, std::make_index_sequence<kLanesOf<V>>{});
}

// scatter for a block of m contiguous rows (step == row), by non-temporal stores where it is a
// full, vector-aligned block (stream_outputs in imgeom_parallel.h says when). The block leaves
// the lanes as whole vectors in memory order, from registers: rows of W k scalars by W x W
// transposes (store_pieces' pieces), rows of 2, 3, 4 or 6 by transpose<R>; other rows, and
// partial or unaligned blocks, by ordinary stores. (Through a buffer in L1 instead, the vector
// reloads of rows stored as pieces and scalars stall on store forwarding.) The caller fences.
template <typename V, typename T>
inline void scatter_streamed(const V* out, int64_t row, T* o, int64_t m) {
  constexpr int W = kLanesOf<V>;
  if (m != W || reinterpret_cast<uintptr_t>(o) % sizeof(V) != 0) return scatter(out, row, o, row, m);
  const StreamingStore put;
  if (row == 1) return put(o, out[0]);
  if (row % W == 0) {
    store_pieces(out, row, o, row, m, put);
  } else if (row == 6) {
    store_flat<6>(out, o, put);
  } else if (!store_rows(out, row, o, put)) {
    scatter(out, row, o, row, m);
  }
}
template <typename V, typename T>
inline void scatter_rows(const V* out, int64_t row, T* o, int64_t m, bool stream) {
  if (stream) return scatter_streamed(out, row, o, m);
  scatter(out, row, o, row, m);
}

// body(e, i0, m) for the blocks of elements [begin, end): e the elements i0 .. i0 + m - 1 in
// lanes, with the Rodrigues coefficients of input 0 per block, or once when it is shared.
template <class Op, typename T, size_t N, typename F>
inline void for_each_lane_block(const LaneInputs<T, N>& x, int64_t begin, int64_t end, bool derivatives,
                                const F& body) {
  LaneBlock<T, N> b(x);
  const bool shared = x.stride[0] == 0;
  for (int64_t i0 = begin; i0 < end; i0 += b.W) {
    const int64_t m = std::min<int64_t>(b.W, end - i0);
    b.gather(x, i0, m);
    if constexpr (Op::kRodrigues) {
      if (!shared || i0 == begin) b.e.k = rodrigues(b.e.in[0], derivatives);
    }
    body(b.e, i0, m);
  }
}

// The value of elements [begin, end) into o (out_row scalars each).
template <class Op, typename T, size_t N>
__attribute__((flatten)) void value_range(const LaneInputs<T, N>& x, T* o, int64_t out_row, int64_t begin,
                                          int64_t end, bool stream = false) {
  using V = Vec<T>;
  V out[kMaxLaneRow] = {};  // zero: the rows an op leaves alone are still defined when scattered
  for_each_lane_block<Op>(x, begin, end, false, [&](const Elem<V, N>& e, int64_t i0, int64_t m) {
    Op::value(e, out);
    scatter_rows(out, out_row, o + i0 * out_row, m, stream);
  });
  if (stream) stream_fence();
}

// The gradients of elements b0 .. b0 + m - 1 (a block of GradientSink): the grad of element i
// at g + i * g_stride (g_row scalars), input j's gradient of element b0 + e at
// start[j] + e * step[j].
template <class Op, typename T, size_t N>
__attribute__((flatten)) void vjp_block(const LaneInputs<T, N>& x, const T* g, int64_t g_stride, int64_t g_row,
                                        int64_t b0, int64_t m, const std::array<T*, N>& start,
                                        const std::array<int64_t, N>& step) {
  using V = Vec<T>;
  V grad[kMaxLaneRow], outs[N][kMaxLaneRow];
  V* out_ptrs[N];
  for (size_t j = 0; j < N; ++j) {
    out_ptrs[j] = outs[j];
    for (int64_t c = 0; c < x.row[j]; ++c) outs[j][c] = V{};  // the rows scattered: defined if an op leaves one alone
  }
  for_each_lane_block<Op>(x, b0, b0 + m, true, [&](const Elem<V, N>& e, int64_t i0, int64_t w) {
    load_block(g + i0 * g_stride, g_stride, g_row, w, grad);
    Op::vjp(e, grad, out_ptrs);
    for (size_t j = 0; j < N; ++j) scatter(outs[j], x.row[j], start[j] + (i0 - b0) * step[j], step[j], w);
  });
}

// The value and the Jacobians of elements [begin, end): jacobian j of element i at
// jac[j] + i * jac_row[j].
template <class Op, typename T, size_t N>
__attribute__((flatten)) void jacobians_range(const LaneInputs<T, N>& x, T* o, int64_t out_row,
                                              const std::array<T*, N>& jac, const std::array<int64_t, N>& jac_row,
                                              int64_t begin, int64_t end, bool stream = false) {
  using V = Vec<T>;
  V out[kMaxLaneRow] = {}, jacs[N][kMaxLaneRow] = {};
  V* jac_ptrs[N];
  for (size_t j = 0; j < N; ++j) jac_ptrs[j] = jacs[j];
  for_each_lane_block<Op>(x, begin, end, true, [&](const Elem<V, N>& e, int64_t i0, int64_t m) {
    Op::jacobians(e, out, jac_ptrs);
    scatter_rows(out, out_row, o + i0 * out_row, m, stream);
    for (size_t j = 0; j < N; ++j) scatter_rows(jacs[j], jac_row[j], jac[j] + i0 * jac_row[j], m, stream);
  });
  if (stream) stream_fence();
}

// The vector of p[index(l)] over the lanes l < m (lanes past m - 1 repeat m - 1), in registers.
template <typename V, typename T, typename F, size_t... L>
inline V lanes_at(const T* p, const F& index, int64_t m, std::index_sequence<L...>) {
  return V{p[index(std::min<int64_t>(int64_t(L), m - 1))]...};
}

// J of the normalized projection with omega constant over runs of n points (camera c's points
// c n .. (c + 1) n - 1), for the cameras [c_begin, c_end): the Rodrigues coefficients, R and J_l
// of W cameras at a time, then each camera's points W at a time through
// normalized_jacobians_with_Jl with its R and J_l in every lane. The same lane code as the
// per-element loop (ProjectPointsNormalizedOp::jacobians), so both give the same bits.
// t of point i at t + (i / t_inner) * t_stride, X likewise.
template <typename T>
__attribute__((flatten)) void normalized_jacobians_per_camera_range(const T* omega, int64_t omega_stride, int64_t n,
                                                                    const T* t, int64_t t_stride, int64_t t_inner,
                                                                    const T* X, int64_t X_stride, int64_t X_inner,
                                                                    T* o, T* jw, T* jt, T* jx, int64_t c_begin,
                                                                    int64_t c_end) {
  using V = Vec<T>;
  constexpr int W = kLanesOf<V>;
  const auto lanes = std::make_index_sequence<W>{};
  for (int64_t c0 = c_begin; c0 < c_end; c0 += W) {
    const int64_t cams = std::min<int64_t>(W, c_end - c0);
    V w[3], R[9], Jl[9];
    for (int c = 0; c < 3; ++c) w[c] = lanes_of<V>(omega + c0 * omega_stride + c, omega_stride, cams);
    const Rodrigues<V> k = rodrigues(w, false);
    rotation_matrix_with(k, w, R);
    left_jacobian_with(k, w, Jl);
    for (int64_t e = 0; e < cams; ++e) {
      V Re[9], Jle[9];
      for (int j = 0; j < 9; ++j) {
        Re[j] = lit<V>(R[j][e]);
        Jle[j] = lit<V>(Jl[j][e]);
      }
      const int64_t first = (c0 + e) * n, last = first + n;
      for (int64_t i0 = first; i0 < last; i0 += W) {
        const int64_t m = std::min<int64_t>(W, last - i0);
        V tl[3], Xl[3], out[2], Jw[6], Jt[6], Jx[6];
        for (int c = 0; c < 3; ++c) {
          tl[c] = lanes_at<V>(t + c, [&](int64_t l) { return ((i0 + l) / t_inner) * t_stride; }, m, lanes);
          Xl[c] = lanes_at<V>(X + c, [&](int64_t l) { return ((i0 + l) / X_inner) * X_stride; }, m, lanes);
        }
        normalized_jacobians_with_Jl(Re, Jle, tl, Xl, out, Jw, Jt, Jx);
        scatter(out, 2, o + 2 * i0, 2, m);
        scatter(Jw, 6, jw + 6 * i0, 6, m);
        scatter(Jt, 6, jt + 6 * i0, 6, m);
        scatter(Jx, 6, jx + 6 * i0, 6, m);
      }
    }
  }
}
