// Batch plumbing shared by every kernel: broadcasting the inputs without copying them,
// the parallel loop over the flattened batch, and reductions of gradients of inputs
// that were broadcast (a camera shared by a million points).
#pragma once

#include <ATen/Parallel.h>

#include "imgeom_parallel.h"
#include <torch/library.h>
#include <ATen/ATen.h>
#include <ATen/ExpandUtils.h>
#include <ATen/AccumulateType.h>

#include "imgeom_math.h"
#include "imgeom_sleef.h"

#include <algorithm>
#include <array>
#include <vector>

namespace imgeom {

// Elements per task: the per-element work is tens to hundreds of flops.
constexpr int64_t kGrain = 4096;

// --- the Rodrigues coefficients a block at a time ---------------------------------------

// The Rodrigues coefficients of up to kTrigBlock consecutive elements, their sines and
// cosines vectorized; the per-element math is rodrigues_from (imgeom_math.h).
template <typename T>
struct RodriguesBlock {
  const T* omega = nullptr;
  int64_t stride = 0;
  bool derivatives = false;
  Rodrigues<T> k[kTrigBlock];

  RodriguesBlock(const T* w, int64_t s, bool d) : omega(w), stride(s), derivatives(d) {}

  void fill(int64_t b0, int64_t m) {
    alignas(32) T s[kTrigBlock], x[kTrigBlock], h[kTrigBlock], sx[kTrigBlock], cx[kTrigBlock], sh[kTrigBlock];
    for (int64_t e = 0; e < kTrigBlock; ++e) {
      if (e < m) {
        const T* w = omega + (b0 + e) * stride;
        s[e] = dot3(w, w);
        x[e] = rodrigues_on_series(s[e]) ? T(1) : std::sqrt(s[e]);
      } else {
        s[e] = T(0);
        x[e] = T(1);
      }
      h[e] = static_cast<T>(0.5) * x[e];
    }
    trig_block(x, h, sx, cx, sh, derivatives);
    for (int64_t e = 0; e < m; ++e)
      k[e] = rodrigues_from(s[e], x[e], sx[e], derivatives ? cx[e] : T(1), sh[e], derivatives);
  }
};

// body(i, k) for every element, k its Rodrigues coefficients, in parallel chunks.
template <typename T, typename F>
inline void for_each_rodrigues(int64_t n, const T* omega, int64_t stride, bool derivatives, const F& body) {
  ::imgeom::parallel_for(0, n, kGrain, [&](int64_t begin, int64_t end) {
    RodriguesBlock<T> blk(omega, stride, derivatives);
    for (int64_t b0 = begin; b0 < end; b0 += kTrigBlock) {
      const int64_t m = std::min(kTrigBlock, end - b0);
      blk.fill(b0, m);
      for (int64_t e = 0; e < m; ++e) body(b0 + e, blk.k[e]);
    }
  });
}

// One input seen as rows of `row` scalars over the flattened broadcast batch:
// element i starts at data + i * stride; stride is 0 for an input shared by the batch.
struct FlatInput {
  at::Tensor storage;  // keeps a copy alive when one was needed
  int64_t stride = 0;
  int64_t row = 0;
  std::vector<int64_t> shape;  // the input's own shape, for reducing its gradient
  std::vector<int64_t> tail;   // its non-batch dims
  int64_t batch_numel = 0;     // product of its own batch dims: 1 means broadcast over the batch
  int64_t inner = 1;           // element i reads row i / inner (only with flatten_batch's allow_inner)
};

struct Batch {
  std::vector<int64_t> shape;
  int64_t numel = 0;
  std::vector<FlatInput> inputs;

  template <typename T>
  const T* ptr(size_t j) const {
    return inputs[j].storage.template const_data_ptr<T>();
  }
};

inline int64_t product(at::IntArrayRef s) {
  int64_t p = 1;
  for (auto v : s) p *= v;
  return p;
}

inline std::vector<int64_t> concat(at::IntArrayRef a, at::IntArrayRef b) {
  std::vector<int64_t> out(a.begin(), a.end());
  out.insert(out.end(), b.begin(), b.end());
  return out;
}

// Flatten each input to (N, row) over the broadcast batch. An input whose batch dims
// are all broadcast (size 1 or stride 0) is read once with stride 0; an input with the
// full batch is used in place when contiguous; only a partially broadcast input
// (e.g. (3, 1) against (1, 4)) is materialized.
//
// With allow_inner, a partially broadcast input that is constant along the innermost batch
// dims only (a camera (B, 1, 3) against points (B, N, 3)) is not materialized either: its
// outer rows are stored once and element i reads row i / inner (FlatInput::inner), so the
// kernel must index it that way (IMGEOM_IN does not).
inline bool inner_broadcast(const at::Tensor& x, int64_t batch_rank, at::IntArrayRef shape, FlatInput& f) {
  const int64_t R = static_cast<int64_t>(shape.size());
  const int64_t pad = R - batch_rank;
  auto broadcast = [&](int64_t d) { return d < pad || x.size(d - pad) == 1 || x.stride(d - pad) == 0; };
  int64_t p = R;
  while (p > 0 && broadcast(p - 1)) --p;
  if (p <= pad) return false;  // shared by the whole batch
  for (int64_t d = 0; d < p; ++d)
    if ((d < pad ? int64_t(1) : x.size(d - pad)) != shape[d]) return false;
  const int64_t inner = product(shape.slice(p));
  if (inner <= 1) return false;
  at::Tensor outer = x;
  for (int64_t d = batch_rank - 1; d >= p - pad; --d) outer = outer.select(d, 0);
  f.storage = outer.contiguous().reshape({product(shape.slice(0, p)), f.row});
  f.stride = f.row;
  f.inner = inner;
  return true;
}

inline Batch flatten_batch(const std::vector<at::Tensor>& xs, const std::vector<int64_t>& tail_dims,
                           bool allow_inner = false) {
  Batch b;
  std::vector<int64_t> shape;
  for (size_t j = 0; j < xs.size(); ++j) {
    auto batch_j = xs[j].sizes().slice(0, xs[j].dim() - tail_dims[j]);
    shape = at::infer_size(shape, batch_j);
  }
  b.shape = shape;
  b.numel = product(shape);
  for (size_t j = 0; j < xs.size(); ++j) {
    const at::Tensor& x = xs[j];
    const int64_t batch_rank = x.dim() - tail_dims[j];
    auto tail = x.sizes().slice(batch_rank);
    FlatInput f;
    f.row = product(tail);
    f.shape = x.sizes().vec();
    f.tail = tail.vec();
    f.batch_numel = product(x.sizes().slice(0, batch_rank));
    bool shared = true;  // every batch dim has size 1 or stride 0
    for (int64_t d = 0; d < batch_rank; ++d) shared = shared && (x.size(d) == 1 || x.stride(d) == 0);
    if (shared && x.numel() > 0) {
      at::Tensor first = x;
      for (int64_t d = 0; d < batch_rank; ++d) first = first.select(0, 0);
      f.storage = first.contiguous().reshape({1, f.row});
      f.stride = 0;
    } else if (product(x.sizes().slice(0, batch_rank)) == b.numel) {
      f.storage = x.contiguous().reshape({b.numel, f.row});
      f.stride = f.row;
    } else if (allow_inner && b.numel > 0 && x.numel() > 0 && inner_broadcast(x, batch_rank, shape, f)) {
      // outer rows only, element i at row i / f.inner
    } else {
      f.storage = x.expand(concat(shape, tail)).contiguous().reshape({b.numel, f.row});
      f.stride = f.row;
    }
    b.inputs.push_back(f);
  }
  return b;
}

inline at::Tensor empty_rows(const Batch& b, at::IntArrayRef tail, const at::Tensor& like) {
  return ::imgeom::empty_output(concat(b.shape, tail), like.options());
}

// Run body(i) for every element, in parallel chunks.
template <typename F>
inline void for_each_element(int64_t n, const F& body) {
  ::imgeom::parallel_for(0, n, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) body(i);
  });
}

// Gradients of the inputs of one backward call: written in place over the batch, or,
// for an input broadcast over the batch (no batch elements of its own, N > 1), summed
// per chunk in acc_t and then over chunks, deterministically for a given thread count.
// (An input read with stride 0 because it was expanded still has one gradient per element.)
template <typename T, size_t K>
struct GradientSink {
  using acc_t = at::acc_type<T, /*is_cuda=*/false>;
  const Batch& batch;
  std::array<at::Tensor, K> out;  // (N, row) or (1, row) when reduced
  std::array<bool, K> reduced{};
  std::array<int64_t, K> offset{};  // into the per-chunk scratch/accumulators
  int64_t reduced_size = 0;

  GradientSink(const Batch& b, const at::Tensor& like) : batch(b) {
    for (size_t j = 0; j < K; ++j) {
      const FlatInput& f = b.inputs[j];
      reduced[j] = f.batch_numel == 1 && b.numel > 1;
      offset[j] = reduced_size;
      if (reduced[j]) reduced_size += f.row;
      out[j] = ::imgeom::empty_output({reduced[j] ? int64_t(1) : b.numel, f.row}, like.options());
    }
  }

  // body(i, grads) writes the gradient of element i into grads[j] (row scalars each).
  template <typename F>
  void run(const F& body) {
    run_rodrigues(static_cast<const T*>(nullptr), 0, false,
                  [&](int64_t i, const std::array<T*, K>& g, const Rodrigues<T>&) { body(i, g); });
  }

  // As run, with body(i, grads, k): k the Rodrigues coefficients of omega (element i at
  // omega + i * stride), computed a block at a time; omega == nullptr: k is not computed.
  template <typename F>
  void run_rodrigues(const T* omega, int64_t omega_stride, bool derivatives, const F& body) {
    const Rodrigues<T> none{};
    run_blocks([&](int64_t b0, int64_t m, const std::array<T*, K>& start, const std::array<int64_t, K>& step) {
      RodriguesBlock<T> blk(omega, omega_stride, derivatives);
      if (omega) blk.fill(b0, m);
      std::array<T*, K> g;
      for (int64_t e = 0; e < m; ++e) {
        for (size_t j = 0; j < K; ++j) g[j] = start[j] + e * step[j];
        body(b0 + e, g, omega ? blk.k[e] : none);
      }
    });
  }

  // block(b0, m, start, step) for consecutive blocks of m elements from b0: the gradient of
  // element b0 + e for input j goes to start[j] + e * step[j].
  //
  // Without reduced gradients this is a plain parallel loop writing in place, in blocks of at most
  // in_place_block elements (the lane loops take 4096: their set-up per call, in blocks of
  // kTrigBlock, cost 1.01x-1.09x of the backwards' time). With them, in blocks of kTrigBlock,
  // each chunk writes a block of per-element gradients into its own scratch and adds them,
  // element by element in order, into its own accumulators (thread-local memory: chunks
  // never write to a shared cache line in the loop), stored into acc at the chunk's end.
  template <typename F>
  void run_blocks(const F& block, int64_t in_place_block = kTrigBlock) {
    const int64_t n = batch.numel;
    if (n == 0) {
      for (size_t j = 0; j < K; ++j) out[j].zero_();
      return;
    }
    std::array<T*, K> base;
    std::array<int64_t, K> row;
    for (size_t j = 0; j < K; ++j) {
      base[j] = out[j].template mutable_data_ptr<T>();
      row[j] = batch.inputs[j].row;
    }
    if (reduced_size == 0) {
      ::imgeom::parallel_for(0, n, kGrain, [&](int64_t begin, int64_t end) {
        std::array<T*, K> start;
        for (int64_t b0 = begin; b0 < end; b0 += in_place_block) {
          const int64_t m = std::min(in_place_block, end - b0);
          for (size_t j = 0; j < K; ++j) start[j] = base[j] + b0 * row[j];
          block(b0, m, start, row);
        }
      });
      return;
    }
    const int64_t rs = reduced_size;
    const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(::imgeom::kernel_threads(), (n + kGrain - 1) / kGrain));
    std::vector<acc_t> acc(chunks * rs, acc_t(0));
    constexpr int64_t kBlock = kTrigBlock;  // elements per scratch block
    ::imgeom::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
      std::vector<T> scratch_buf(kBlock * rs);
      std::vector<acc_t> local_buf(rs);
      T* __restrict scratch = scratch_buf.data();
      acc_t* __restrict local = local_buf.data();
      std::array<T*, K> start;
      std::array<int64_t, K> step;
      for (size_t j = 0; j < K; ++j) step[j] = reduced[j] ? rs : row[j];
      for (int64_t c = c0; c < c1; ++c) {
        std::fill(local, local + rs, acc_t(0));
        const int64_t begin = n * c / chunks, end = n * (c + 1) / chunks;
        for (int64_t b0 = begin; b0 < end; b0 += kBlock) {
          const int64_t m = std::min(kBlock, end - b0);
          for (size_t j = 0; j < K; ++j) start[j] = reduced[j] ? scratch + offset[j] : base[j] + b0 * row[j];
          block(b0, m, start, step);
          for (int64_t e = 0; e < m; ++e) {
            const T* __restrict s = scratch + e * rs;
            for (int64_t t = 0; t < rs; ++t) local[t] += static_cast<acc_t>(s[t]);
          }
        }
        std::copy(local, local + rs, acc.data() + c * rs);
      }
    });
    for (size_t j = 0; j < K; ++j) {
      if (!reduced[j]) continue;
      T* o = base[j];
      for (int64_t t = 0; t < row[j]; ++t) {
        acc_t s = 0;
        for (int64_t c = 0; c < chunks; ++c) s += acc[c * rs + offset[j] + t];
        o[t] = static_cast<T>(s);
      }
    }
  }

  // Each gradient with its input's shape.
  std::vector<at::Tensor> finish() const {
    std::vector<at::Tensor> grads;
    for (size_t j = 0; j < K; ++j) {
      const FlatInput& f = batch.inputs[j];
      at::Tensor g = out[j];
      if (reduced[j] || g.numel() == product(f.shape)) {
        grads.push_back(g.reshape(f.shape));
      } else {  // partially broadcast: reduce the full-batch gradient to the input's shape
        grads.push_back(at::sum_to(g.reshape(concat(batch.shape, f.tail)), f.shape));
      }
    }
    return grads;
  }
};

}  // namespace imgeom
