// How far below the op kernels' forwards a structure-of-arrays layout would go: each op's per-element
// math (csrc/imgeom_math.h, the AVX2 lanes of 8 floats) run on N = 2^20 float elements, 1 thread, as
//
//   rows     the extension's own lane loop (value_range, csrc/imgeom_lane_loops.h) on (N, k) rows,
//            the layout the ops take: rows moved into lanes by shuffles, results back the same way;
//   planes   the same math on structure-of-arrays planes (k, N): one vector load per input component
//            and block, one vector store per output component, nothing moved between lanes;
//
// against the memory-traffic bound (the bytes read and written over this run's copy bandwidth, as
// benchmarks/ops/bench_ops.py computes it). Matrix arguments (A, P, H) are shared by the batch, as in bench_ops.py.
// planes and rows give the same bits (checked here), so the comparison is of layouts only.
//
// The same for the backward (vjp_block: the inputs and the incoming gradient read, a gradient written
// per input; the ops whose inputs are all per element, whose gradients need no reduction) and for the
// explicit Jacobians (jacobians_range: the value and every input's Jacobian written; the ops whose
// Jacobian kernel runs in lanes, kLanesJacobians). The forward+backward table adds the two, as the
// targets of issue 9 count them.
//
// Built and run by `make bench` (the Makefile's benchmarks/ops/layout_floor target; it links torch's
// libtorch_cpu for SLEEF's sin and cos, as the extension does). Prints a markdown table.
//
// `make lane-ab OLD=<git revision>` builds it with that revision's csrc/imgeom_lane_loops.h as a second
// copy of the lane loops (IMGEOM_OLD_LANE_LOOPS; the other headers are this checkout's) and times the
// two in the same rounds: the in-process old-against-new comparison a change to the loops needs on a
// machine whose runs minutes apart differ by 30 %.

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "../../csrc/imgeom_lane_inputs.h"
#include "../../csrc/imgeom_math.h"

namespace imgeom {
#include "../../csrc/imgeom_lanes_avx2.h"  // the lane loops' AVX2 copy, as the extension compiles it
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#ifdef IMGEOM_OLD_LANE_LOOPS
namespace lanes_old {  // the same copy of another revision's loops
using VecF = F8;
using VecD = D4;
#include IMGEOM_OLD_LANE_LOOPS
}  // namespace lanes_old
#endif
namespace lanes_avx2 {

// The block's inputs from the planes of x, elements i .. i + W - 1 (the shared ones are in b already).
template <size_t N>
inline void load_planes(LaneBlock<float, N>& b, const LaneInputs<float, N>& x, int64_t n, int64_t i) {
  for (size_t j = 0; j < N; ++j) {
    if (x.stride[j] == 0) continue;
    for (int64_t c = 0; c < x.row[j]; ++c) b.in[j][c] = load_vector<F8>(x.base[j] + c * n + i);
  }
}
// Vectors v[0 .. k) into the planes at o (k of them), elements i .. i + W - 1.
inline void store_planes(const F8* v, int64_t k, float* o, int64_t n, int64_t i) {
  for (int64_t c = 0; c < k; ++c) std::memcpy(o + c * n + i, &v[c], sizeof(F8));
}

// Op's value of elements [0, n) from the planes of x (component c of element i at x.base[j][c * n + i];
// a shared input, stride 0, its row at x.base[j]) into planes o. The block's vectors are the lane
// loops' own (LaneBlock: shared inputs splat once); only the loads and stores differ.
template <class Op, size_t N>
__attribute__((flatten, noinline)) void planes_value(const LaneInputs<float, N>& x, int64_t n, float* o,
                                                     int64_t out_row) {
  LaneBlock<float, N> b(x);
  const int64_t W = b.W;
  if constexpr (Op::kRodrigues) {
    if (x.stride[0] == 0) b.e.k = rodrigues(b.e.in[0], false);
  }
  F8 out[kMaxLaneRow] = {};
  for (int64_t i = 0; i < n; i += W) {
    load_planes(b, x, n, i);
    if constexpr (Op::kRodrigues) {
      if (x.stride[0] != 0) b.e.k = rodrigues(b.e.in[0], false);
    }
    Op::value(b.e, out);
    store_planes(out, out_row, o, n, i);
  }
}

// Op's gradients of elements [0, n): the incoming gradient's planes at g (g_row of them), input j's
// gradient into the planes at grads[j]. Per-element inputs only.
template <class Op, size_t N>
__attribute__((flatten, noinline)) void planes_vjp(const LaneInputs<float, N>& x, int64_t n, const float* g,
                                                   int64_t g_row, const std::array<float*, N>& grads) {
  LaneBlock<float, N> b(x);
  F8 grad[kMaxLaneRow], outs[N][kMaxLaneRow] = {};
  F8* out_ptrs[N];
  for (size_t j = 0; j < N; ++j) out_ptrs[j] = outs[j];
  for (int64_t i = 0; i < n; i += b.W) {
    load_planes(b, x, n, i);
    if constexpr (Op::kRodrigues) b.e.k = rodrigues(b.e.in[0], true);
    for (int64_t c = 0; c < g_row; ++c) grad[c] = load_vector<F8>(g + c * n + i);
    Op::vjp(b.e, grad, out_ptrs);
    for (size_t j = 0; j < N; ++j) store_planes(outs[j], x.row[j], grads[j], n, i);
  }
}

// Op's value and Jacobians of elements [0, n) into planes: the value's at o, Jacobian j's (jac_row[j]
// entries) at jac[j].
template <class Op, size_t N>
__attribute__((flatten, noinline)) void planes_jacobians(const LaneInputs<float, N>& x, int64_t n, float* o,
                                                         int64_t out_row, const std::array<float*, N>& jac,
                                                         const std::array<int64_t, N>& jac_row) {
  LaneBlock<float, N> b(x);
  if constexpr (Op::kRodrigues) {
    if (x.stride[0] == 0) b.e.k = rodrigues(b.e.in[0], true);
  }
  F8 out[kMaxLaneRow] = {}, jacs[N][kMaxLaneRow] = {};
  F8* jac_ptrs[N];
  for (size_t j = 0; j < N; ++j) jac_ptrs[j] = jacs[j];
  for (int64_t i = 0; i < n; i += b.W) {
    load_planes(b, x, n, i);
    if constexpr (Op::kRodrigues) {
      if (x.stride[0] != 0) b.e.k = rodrigues(b.e.in[0], true);
    }
    Op::jacobians(b.e, out, jac_ptrs);
    store_planes(out, out_row, o, n, i);
    for (size_t j = 0; j < N; ++j) store_planes(jacs[j], jac_row[j], jac[j], n, i);
  }
}

}  // namespace lanes_avx2
#pragma GCC pop_options
}  // namespace imgeom

namespace {

using imgeom::lanes_avx2::planes_value;
using imgeom::lanes_avx2::value_range;

constexpr int64_t kN = int64_t(1) << 20;
constexpr int kRounds = 31;

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}
double median(std::vector<double> t) {
  std::sort(t.begin(), t.end());
  return t[t.size() / 2];
}

// Copy bandwidth (bytes read + written per second) of a 64 MB memcpy into a mapped buffer.
double copy_bandwidth() {
  const size_t bytes = size_t(64) << 20;
  std::vector<char> a(bytes, 1), b(bytes, 2);
  std::vector<double> t;
  for (int r = 0; r < 11; ++r) {
    const double t0 = now_ms();
    std::memcpy(b.data(), a.data(), bytes);
    t.push_back(now_ms() - t0);
    a[r] = b[bytes - 1 - r];
  }
  return 2.0 * double(bytes) / (median(t) * 1e-3);
}

struct Times {
  double rows = -1, planes = -1, bound = -1;  // -1: not measured
};

struct Row {
  std::string op;
  double rows = 0, planes = 0, bound = 0;
  double old_rows = 0, old_over_new = 0;  // with IMGEOM_OLD_LANE_LOOPS: the old loop, paired ratio
  bool old_same_bits = true;
  Times backward, jacobians;
};

// Rows (element i's k entries at rows[i * k + c]) and planes (at planes[c * n + i]) hold the same bits.
void check_same_bits(const char* op, const char* what, const std::vector<float>& rows, const std::vector<float>& planes,
                     int64_t k) {
  const int64_t n = int64_t(rows.size()) / k;
  for (int64_t i = 0; i < n; ++i)
    for (int64_t c = 0; c < k; ++c) {
      const float a = rows[i * k + c], b = planes[c * n + i];
      if (std::memcmp(&a, &b, sizeof a) != 0 && !(a != a && b != b)) {
        std::fprintf(stderr, "%s %s: planes and rows differ at element %lld, component %lld: %.9g vs %.9g\n", op,
                     what, (long long)i, (long long)c, double(b), double(a));
        std::exit(1);
      }
    }
}

// Medians of kRounds interleaved calls of rows() and planes().
template <typename A, typename B>
std::pair<double, double> interleaved(const A& rows, const B& planes) {
  std::vector<double> t_rows, t_planes;
  for (int r = 0; r < kRounds; ++r) {
    double t0 = now_ms();
    rows();
    t_rows.push_back(now_ms() - t0);
    t0 = now_ms();
    planes();
    t_planes.push_back(now_ms() - t0);
  }
  return {median(t_rows), median(t_planes)};
}

template <class Op, size_t N>
Row measure(const std::array<int64_t, N>& row, const std::array<bool, N>& shared, int64_t out_row,
            std::vector<int64_t> dims, double bandwidth) {
  uint32_t state = 12345;
  auto uniform = [&state] {  // in [-2, 2)
    state = state * 1103515245u + 12345u;
    return float((state >> 8) & 0xffff) / 65536.0f * 4.0f - 2.0f;
  };
  std::vector<std::vector<float>> aos(N), soa(N);
  std::array<const float*, N> rows_base{}, planes_base{};
  std::array<int64_t, N> stride{}, plane_stride{};
  double bytes = 4.0 * double(kN * out_row);
  for (size_t j = 0; j < N; ++j) {
    const int64_t count = shared[j] ? 1 : kN;
    aos[j].resize(count * row[j]);
    soa[j].resize(count * row[j]);
    for (int64_t i = 0; i < count; ++i)
      for (int64_t c = 0; c < row[j]; ++c) {
        const float v = uniform();
        aos[j][i * row[j] + c] = v;
        soa[j][shared[j] ? c : c * kN + i] = v;
      }
    rows_base[j] = aos[j].data();
    planes_base[j] = soa[j].data();
    stride[j] = shared[j] ? 0 : row[j];
    plane_stride[j] = shared[j] ? 0 : 1;
    if (!shared[j]) bytes += 4.0 * double(kN * row[j]);
  }
  const imgeom::LaneInputs<float, N> x{rows_base, stride, row, dims.data()};
  const imgeom::LaneInputs<float, N> planes{planes_base, plane_stride, row, dims.data()};
  std::vector<float> o_rows(kN * out_row), o_planes(kN * out_row);
  std::vector<double> t_rows, t_planes, t_old, paired;
  std::vector<float> o_old(kN * out_row);
  for (int r = 0; r < kRounds; ++r) {  // interleaved
    double t0 = now_ms();
    value_range<Op, float, N>(x, o_rows.data(), out_row, 0, kN);
    t_rows.push_back(now_ms() - t0);
    t0 = now_ms();
    planes_value<Op, N>(planes, kN, o_planes.data(), out_row);
    t_planes.push_back(now_ms() - t0);
#ifdef IMGEOM_OLD_LANE_LOOPS
    t0 = now_ms();
    imgeom::lanes_old::value_range<Op, float, N>(x, o_old.data(), out_row, 0, kN);
    t_old.push_back(now_ms() - t0);
    paired.push_back(t_old.back() / t_rows.back());
#endif
  }
  check_same_bits(Op::kName, "value", o_rows, o_planes, out_row);
  Row result;
  result.op = Op::kName;
  result.rows = median(t_rows);
  result.planes = median(t_planes);
  result.bound = bytes / bandwidth * 1e3;

  int64_t in_scalars = 0;  // per element
  for (size_t j = 0; j < N; ++j) in_scalars += shared[j] ? 0 : row[j];
  if (std::none_of(shared.begin(), shared.end(), [](bool b) { return b; })) {
    std::vector<float> g_rows(kN * out_row), g_planes(kN * out_row);
    for (int64_t i = 0; i < kN; ++i)
      for (int64_t c = 0; c < out_row; ++c) g_planes[c * kN + i] = g_rows[i * out_row + c] = uniform();
    std::vector<std::vector<float>> d_rows(N), d_planes(N);
    std::array<float*, N> start{}, d_planes_base{};
    std::array<int64_t, N> step{};
    for (size_t j = 0; j < N; ++j) {
      d_rows[j].assign(kN * row[j], 0.0f);
      d_planes[j].assign(kN * row[j], 0.0f);
      start[j] = d_rows[j].data();
      d_planes_base[j] = d_planes[j].data();
      step[j] = row[j];
    }
    const auto [t_r, t_p] = interleaved(
        [&] { imgeom::lanes_avx2::vjp_block<Op, float, N>(x, g_rows.data(), out_row, out_row, 0, kN, start, step); },
        [&] { imgeom::lanes_avx2::planes_vjp<Op, N>(planes, kN, g_planes.data(), out_row, d_planes_base); });
    for (size_t j = 0; j < N; ++j) check_same_bits(Op::kName, "gradient", d_rows[j], d_planes[j], row[j]);
    result.backward = {t_r, t_p, 4.0 * double(kN * (2 * in_scalars + out_row)) / bandwidth * 1e3};
  }
  if constexpr (Op::kLanesJacobians) {
    std::array<int64_t, N> jac_row{};
    std::vector<std::vector<float>> j_rows(N), j_planes(N);
    std::array<float*, N> j_rows_base{}, j_planes_base{};
    int64_t jac_scalars = 0;
    for (size_t j = 0; j < N; ++j) {
      jac_row[j] = out_row * row[j];
      jac_scalars += jac_row[j];
      j_rows[j].assign(kN * jac_row[j], 0.0f);
      j_planes[j].assign(kN * jac_row[j], 0.0f);
      j_rows_base[j] = j_rows[j].data();
      j_planes_base[j] = j_planes[j].data();
    }
    const auto [t_r, t_p] = interleaved(
        [&] {
          imgeom::lanes_avx2::jacobians_range<Op, float, N>(x, o_rows.data(), out_row, j_rows_base, jac_row, 0, kN);
        },
        [&] {
          imgeom::lanes_avx2::planes_jacobians<Op, N>(planes, kN, o_planes.data(), out_row, j_planes_base, jac_row);
        });
    check_same_bits(Op::kName, "value with the Jacobians", o_rows, o_planes, out_row);
    for (size_t j = 0; j < N; ++j) check_same_bits(Op::kName, "Jacobian", j_rows[j], j_planes[j], jac_row[j]);
    result.jacobians = {t_r, t_p, 4.0 * double(kN * (in_scalars + out_row + jac_scalars)) / bandwidth * 1e3};
  }
  if (!t_old.empty()) {
    result.old_rows = median(t_old);
    result.old_over_new = median(paired);
    result.old_same_bits = std::memcmp(o_old.data(), o_rows.data(), o_rows.size() * sizeof(float)) == 0;
  }
  return result;
}

}  // namespace

int main() {
  using namespace imgeom;
  const double bw = copy_bandwidth();
  std::vector<Row> rows;
  rows.push_back(measure<SincOp, 1>({1}, {false}, 1, {0}, bw));
  rows.push_back(measure<VectorNormOp, 1>({3}, {false}, 1, {3}, bw));
  rows.push_back(measure<ParameterizeHomogeneousOp, 1>({4}, {false}, 3, {4}, bw));
  rows.push_back(measure<DeparameterizeHomogeneousOp, 1>({3}, {false}, 4, {3}, bw));
  rows.push_back(measure<NormalizeHomogeneousParameterOp, 1>({3}, {false}, 3, {3}, bw));
  rows.push_back(measure<AffineTransformOp, 3>({9, 3, 3}, {true, false, false}, 3, {3, 3}, bw));
  rows.push_back(measure<ProjectPointsOp, 2>({12, 4}, {true, false}, 2, {0}, bw));
  rows.push_back(measure<ApplyHomographyOp, 2>({9, 3}, {true, false}, 2, {0}, bw));
  rows.push_back(measure<RotateAngleAxisOp, 2>({3, 3}, {false, false}, 3, {0}, bw));
  rows.push_back(measure<AngleAxisToRotationMatrixOp, 1>({3}, {false}, 9, {0}, bw));
  rows.push_back(measure<ProjectPointsNormalizedOp, 3>({3, 3, 3}, {false, false, false}, 2, {0}, bw));
  rows.push_back(measure<ProjectPointsBalOp, 2>({9, 3}, {false, false}, 2, {0}, bw));
  std::printf("float32, N = 2^20, 1 thread, AVX2 lanes; medians of %d interleaved rounds in ms; copy bandwidth %.2f "
              "GB/s (read + write). rows: the extension's lane loop on (N, k) rows; planes: the same math on (k, N) "
              "planes (the same bits, checked). bound: the bytes read and written over the copy bandwidth.\n\n",
              kRounds, bw * 1e-9);
  std::printf("| op | rows | planes | bound | rows / bound | planes / bound | rows / planes |\n");
  std::printf("|---|---|---|---|---|---|---|\n");
  for (const Row& r : rows)
    std::printf("| %s | %.2f | %.2f | %.2f | %.1fx | %.1fx | %.2fx |\n", r.op.c_str(), r.rows, r.planes, r.bound,
                r.rows / r.bound, r.planes / r.bound, r.rows / r.planes);
  auto table = [&rows](const char* title, auto pick) {
    std::printf("\n%s\n\n| op | rows | planes | bound | rows / bound | planes / bound | rows / planes |\n"
                "|---|---|---|---|---|---|---|\n",
                title);
    for (const Row& r : rows) {
      const Times t = pick(r);
      if (t.rows < 0) continue;
      std::printf("| %s | %.2f | %.2f | %.2f | %.1fx | %.1fx | %.2fx |\n", r.op.c_str(), t.rows, t.planes, t.bound,
                  t.rows / t.bound, t.planes / t.bound, t.rows / t.planes);
    }
  };
  table("Backward (vjp_block; the ops whose inputs are all per element): the inputs and the incoming gradient "
        "read, one gradient per input written.",
        [](const Row& r) { return r.backward; });
  table("Forward + backward (the sums of the two tables above), as the forward+backward targets count it.",
        [](const Row& r) {
          if (r.backward.rows < 0) return Times{};
          return Times{r.rows + r.backward.rows, r.planes + r.backward.planes, r.bound + r.backward.bound};
        });
  table("Explicit Jacobians (jacobians_range; the ops whose Jacobian kernel runs in lanes): the inputs read, the "
        "value and every input's Jacobian written, into buffers already mapped.",
        [](const Row& r) { return r.jacobians; });
#ifdef IMGEOM_OLD_LANE_LOOPS
  std::printf("\nThe old lane loops (%s) against these, in the same rounds:\n\n", IMGEOM_OLD_LANE_LOOPS);
  std::printf("| op | old rows | rows | old / new (median of the rounds' ratios) | same bits |\n|---|---|---|---|---|\n");
  for (const Row& r : rows)
    std::printf("| %s | %.2f | %.2f | %.3fx | %s |\n", r.op.c_str(), r.old_rows, r.rows, r.old_over_new,
                r.old_same_bits ? "yes" : "NO");
#endif
  return 0;
}
