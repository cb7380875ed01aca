// An op declared once (a struct of imgeom_math.h) becomes four dispatcher ops here:
//
//   name(*inputs) -> value
//   name_backward(grad, *inputs) -> one gradient per input, with the input's shape
//   name_jacobians(*inputs) -> (value, J_1, ..., J_k) over the broadcast batch
//   name_jacobians_out(*inputs, *, value, J_1, ..., J_k) -> () the same, into given tensors
//
// The templates below validate a call (with the words of torch_imgeom/_checks.py: raw ops
// are public, torch.ops.torch_imgeom.*), flatten the broadcast batch without copies
// (imgeom_loops.h) and run the op's per-element functions over it in parallel.
#pragma once

#include <atomic>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <map>
#include <sstream>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

#include <ATen/MemoryOverlap.h>

#include "imgeom_lane_inputs.h"
#include "imgeom_loops.h"
#include "imgeom_math.h"
#include "imgeom_shapes.h"

namespace imgeom {

// --- the lane loops (imgeom_lane_loops.h): a generic copy and one compiled for AVX2 -----------

namespace lanes_generic {
using VecF = F4;
using VecD = D2;
#include "imgeom_lane_loops.h"
}  // namespace lanes_generic
#ifdef IMGEOM_SLEEF
#include "imgeom_lanes_avx2.h"
#endif

// Whether kernels of kLanes ops run their lane loops: unless TORCH_IMGEOM_NO_LANES=1 at start
// or torch.ops.torch_imgeom._set_lanes(False) (one element at a time: for tests and benchmarks
// comparing the two).
inline std::atomic<bool>& lanes_flag() {
  static std::atomic<bool> on{[] {
    const char* off = std::getenv("TORCH_IMGEOM_NO_LANES");
    return !(off && std::strcmp(off, "1") == 0);
  }()};
  return on;
}
inline bool lanes_enabled() { return lanes_flag().load(std::memory_order_relaxed); }

// call (a function of imgeom_lane_loops.h with its arguments) in the copy the CPU runs.
#ifdef IMGEOM_SLEEF
#define IMGEOM_LANES(call) (::imgeom::avx2_enabled() ? ::imgeom::lanes_avx2::call : ::imgeom::lanes_generic::call)
#else
#define IMGEOM_LANES(call) ::imgeom::lanes_generic::call
#endif

// --- signatures ---------------------------------------------------------------------------

struct Dim {
  int64_t size = -1;   // a fixed size, or -1 for a symbol
  std::string symbol;  // e.g. "n"
};

struct ArgSpec {
  std::string name;
  std::vector<Dim> tail;
};

struct Signature {
  std::string fn;
  std::vector<ArgSpec> args;
  std::map<std::string, int64_t> min_sizes;
  std::vector<std::string> symbols;  // in the order they first appear
};

inline std::vector<std::string> split(const std::string& text, char sep) {
  std::vector<std::string> parts;
  std::string part;
  std::istringstream in(text);
  while (std::getline(in, part, sep)) parts.push_back(part);
  return parts;
}

// "omega:3;v:3", "A:m,n;t:m;v:n", "x:" and min sizes "n:2".
inline Signature parse_signature(const std::string& fn, const std::string& args, const std::string& mins) {
  Signature sig;
  sig.fn = fn;
  for (const std::string& item : split(args, ';')) {
    const size_t colon = item.find(':');
    ArgSpec arg;
    arg.name = item.substr(0, colon);
    const std::string dims = item.substr(colon + 1);
    if (!dims.empty()) {
      for (const std::string& d : split(dims, ',')) {
        Dim dim;
        if (!d.empty() && std::isdigit(static_cast<unsigned char>(d[0]))) {
          dim.size = std::stoll(d);
        } else {
          dim.symbol = d;
          if (std::find(sig.symbols.begin(), sig.symbols.end(), d) == sig.symbols.end()) sig.symbols.push_back(d);
        }
        arg.tail.push_back(dim);
      }
    }
    sig.args.push_back(arg);
  }
  for (const std::string& item : split(mins, ',')) {
    if (item.empty()) continue;
    const size_t colon = item.find(':');
    sig.min_sizes[item.substr(0, colon)] = std::stoll(item.substr(colon + 1));
  }
  return sig;
}

// --- messages: the same words as torch_imgeom/_checks.py ----------------------------------

inline std::string fmt_expected(const std::vector<std::string>& tail) {
  std::string out = "(*";
  for (const std::string& t : tail) out += ", " + t;
  return out + ")";
}

inline std::string dtype_name(at::ScalarType t) {
  switch (t) {
    case at::kFloat: return "torch.float32";
    case at::kDouble: return "torch.float64";
    case at::kHalf: return "torch.float16";
    case at::kBFloat16: return "torch.bfloat16";
    case at::kLong: return "torch.int64";
    case at::kInt: return "torch.int32";
    case at::kShort: return "torch.int16";
    case at::kChar: return "torch.int8";
    case at::kByte: return "torch.uint8";
    case at::kBool: return "torch.bool";
    case at::kComplexHalf: return "torch.complex32";
    case at::kComplexFloat: return "torch.complex64";
    case at::kComplexDouble: return "torch.complex128";
    default: return std::string("torch.") + c10::toString(t);
  }
}

inline bool is_real_floating(at::ScalarType t) {
  return t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16;
}

// The expected shape of an argument, symbols bound so far replaced by their sizes.
inline std::string expected_shape(const Signature& sig, const ArgSpec& arg, const std::map<std::string, int64_t>& sizes) {
  std::vector<std::string> shown;
  std::vector<std::string> minimums;
  bool all_known = true;
  for (const Dim& d : arg.tail) {
    if (d.size >= 0) {
      shown.push_back(std::to_string(d.size));
      continue;
    }
    auto it = sizes.find(d.symbol);
    shown.push_back(it != sizes.end() ? std::to_string(it->second) : d.symbol);
    all_known = all_known && it != sizes.end();
    auto m = sig.min_sizes.find(d.symbol);
    if (m != sig.min_sizes.end()) minimums.push_back(d.symbol + " >= " + std::to_string(m->second));
  }
  std::string text = fmt_expected(shown);
  if (!minimums.empty() && !all_known) {
    text += " with ";
    for (size_t i = 0; i < minimums.size(); ++i) text += (i ? ", " : "") + minimums[i];
  }
  return text;
}

struct Checked {
  std::vector<int64_t> batch;
  std::vector<int64_t> dims;  // the symbols' sizes, in Signature::symbols order
};

// Validate a raw-op call as torch_imgeom._checks.validate does, then what only C++ needs
// (CPU tensors of float32 or float64). TypeError for dtypes, ValueError for shapes/devices.
inline Checked check_call(const Signature& sig, const std::vector<at::Tensor>& xs, const std::string& fn) {
  for (size_t j = 0; j < xs.size(); ++j) {
    TORCH_CHECK_TYPE(is_real_floating(xs[j].scalar_type()), fn, ": argument '", sig.args[j].name,
                     "' must have a real floating dtype (float16, bfloat16, float32, float64), got ",
                     dtype_name(xs[j].scalar_type()));
  }
  std::map<std::string, int64_t> sizes;
  std::map<std::string, size_t> bound_by;
  for (size_t j = 0; j < xs.size(); ++j) {
    const ArgSpec& arg = sig.args[j];
    const at::Tensor& x = xs[j];
    const int64_t rank = static_cast<int64_t>(arg.tail.size());
    TORCH_CHECK_VALUE(x.dim() >= rank, fn, ": argument '", arg.name, "' must have shape ",
                      expected_shape(sig, arg, sizes), ", got ", fmt_shape(x.sizes()));
    for (int64_t d = 0; d < rank; ++d) {
      const Dim& dim = arg.tail[d];
      const int64_t size = x.size(x.dim() - rank + d);
      if (dim.size >= 0) {
        TORCH_CHECK_VALUE(size == dim.size, fn, ": argument '", arg.name, "' must have shape ",
                          expected_shape(sig, arg, sizes), ", got ", fmt_shape(x.sizes()));
      } else if (sizes.count(dim.symbol)) {
        if (size != sizes[dim.symbol]) {
          const size_t first = bound_by[dim.symbol];
          const at::Tensor& fx = xs[first];
          const int64_t frank = static_cast<int64_t>(sig.args[first].tail.size());
          std::vector<std::string> ftail;
          for (int64_t k = fx.dim() - frank; k < fx.dim(); ++k) ftail.push_back(std::to_string(fx.size(k)));
          TORCH_CHECK_VALUE(false, fn, ": argument '", arg.name, "' must have shape ", expected_shape(sig, arg, sizes),
                            " to match ", sig.args[first].name, " ", fmt_expected(ftail), ", got ",
                            fmt_shape(x.sizes()));
        }
      } else {
        auto m = sig.min_sizes.find(dim.symbol);
        const int64_t least = m == sig.min_sizes.end() ? 0 : m->second;
        if (size < least) {
          std::vector<std::string> tail;
          for (const Dim& t : arg.tail) tail.push_back(t.size >= 0 ? std::to_string(t.size) : t.symbol);
          TORCH_CHECK_VALUE(false, fn, ": argument '", arg.name, "' must have shape ", fmt_expected(tail), " with ",
                            dim.symbol, " >= ", least, ", got ", fmt_shape(x.sizes()));
        }
        sizes[dim.symbol] = size;
        bound_by[dim.symbol] = j;
      }
    }
  }
  for (size_t j = 1; j < xs.size(); ++j) {
    TORCH_CHECK_TYPE(xs[j].scalar_type() == xs[0].scalar_type(), fn, ": arguments must share one dtype, got '",
                     sig.args[0].name, "' ", dtype_name(xs[0].scalar_type()), " and '", sig.args[j].name, "' ",
                     dtype_name(xs[j].scalar_type()));
    TORCH_CHECK_VALUE(xs[j].device() == xs[0].device(), fn, ": arguments must be on one device, got '",
                      sig.args[0].name, "' on ", xs[0].device().str(), " and '", sig.args[j].name, "' on ",
                      xs[j].device().str());
  }
  Checked c;
  bool broadcast = true;
  for (size_t j = 0; j < xs.size() && broadcast; ++j) {
    auto batch_j = xs[j].sizes().slice(0, xs[j].dim() - sig.args[j].tail.size());
    const int64_t ndim = std::max<int64_t>(c.batch.size(), batch_j.size());
    std::vector<int64_t> out(ndim, 1);
    for (int64_t i = 0; i < ndim; ++i) {
      const int64_t a_i = i - (ndim - static_cast<int64_t>(c.batch.size()));
      const int64_t b_i = i - (ndim - static_cast<int64_t>(batch_j.size()));
      const int64_t a = a_i >= 0 ? c.batch[a_i] : 1, b = b_i >= 0 ? batch_j[b_i] : 1;
      if (a != b && a != 1 && b != 1) broadcast = false;
      out[i] = a == 1 ? b : a;
    }
    c.batch = out;
  }
  if (!broadcast) {
    std::string shown;
    for (size_t j = 0; j < xs.size(); ++j) {
      auto batch_j = xs[j].sizes().slice(0, xs[j].dim() - sig.args[j].tail.size());
      shown += (j ? ", '" : "'") + sig.args[j].name + "' " + fmt_shape(batch_j);
    }
    TORCH_CHECK_VALUE(false, fn, ": batch shapes do not broadcast: ", shown);
  }
  for (size_t j = 0; j < xs.size(); ++j) {
    TORCH_CHECK_VALUE(xs[j].device().is_cpu(), fn, ": the C++ kernel takes CPU tensors, got '", sig.args[j].name,
                      "' on ", xs[j].device().str());
    TORCH_CHECK_TYPE(xs[j].scalar_type() == at::kFloat || xs[j].scalar_type() == at::kDouble, fn,
                     ": the C++ kernel takes float32 or float64, got '", sig.args[j].name, "' ",
                     dtype_name(xs[j].scalar_type()));
  }
  for (const std::string& s : sig.symbols) c.dims.push_back(sizes[s]);
  return c;
}

// --- the results of a Jacobian kernel -----------------------------------------------------------

// Fresh tensors (name_jacobians), or the caller's (name_jacobians_out: an LM loop reuses its
// buffers, and a buffer written again costs no page faults). The caller's must be exactly what
// the kernel would allocate (shape, dtype, device, contiguous) and share no memory with the
// inputs or with one another; the results are not differentiable, so no input may require grad
// while grad mode is on.
class JacobianResults {
 public:
  // arg_names: the inputs'; result_names: value, J_<argument> per input (Kernels::result_names).
  JacobianResults(std::string fn, const std::vector<at::Tensor>& inputs, const std::vector<std::string>& arg_names,
                  std::vector<std::string> result_names, const at::Tensor* given)
      : fn_(std::move(fn)), inputs_(inputs), names_(std::move(result_names)), given_(given) {
    if (!given_) return;
    for (size_t j = 0; j < inputs_.size(); ++j)
      TORCH_CHECK(!(at::GradMode::is_enabled() && inputs_[j].requires_grad()), fn_,
                  ": out= results are not differentiable, but argument '", arg_names[j],
                  "' requires grad (call it under torch.no_grad(), or without out=)");
  }
  // The next result (value, then J_1 .. J_k), of shape batch + tail.
  at::Tensor take(const Batch& b, at::IntArrayRef tail) {
    const at::Tensor& like = inputs_[0];
    if (!given_) return taken(empty_rows(b, tail, like));
    const std::string& name = names_[taken_.size()];
    const at::Tensor& out = given_[taken_.size()];
    const std::vector<int64_t> expected = concat(b.shape, tail);
    TORCH_CHECK_VALUE(out.sizes().vec() == expected, fn_, ": argument '", name, "' must have shape ",
                      fmt_shape(expected), ", got ", fmt_shape(out.sizes()));
    TORCH_CHECK_TYPE(out.scalar_type() == like.scalar_type(), fn_, ": argument '", name, "' must have dtype ",
                     dtype_name(like.scalar_type()), " (the inputs'), got ", dtype_name(out.scalar_type()));
    TORCH_CHECK_VALUE(out.device() == like.device(), fn_, ": argument '", name, "' must be on ", like.device().str(),
                      " (the inputs' device), got ", out.device().str());
    TORCH_CHECK_VALUE(out.is_contiguous(), fn_, ": argument '", name, "' must be contiguous");
    TORCH_CHECK(!(at::GradMode::is_enabled() && out.requires_grad()), fn_, ": argument '", name,
                "' requires grad; out= results are not differentiable");
    // get_overlap_status says TooHard for any expanded tensor: only one of the same storage counts.
    auto overlaps = [&](const at::Tensor& other) {
      return out.storage().is_alias_of(other.storage()) && at::get_overlap_status(out, other) != at::MemOverlapStatus::No;
    };
    for (const at::Tensor& x : inputs_)
      TORCH_CHECK_VALUE(!overlaps(x), fn_, ": argument '", name, "' shares memory with an input");
    for (const at::Tensor& t : taken_)
      TORCH_CHECK_VALUE(!overlaps(t), fn_, ": argument '", name, "' shares memory with another result");
    // Written in place: its version counter moves, as for any in-place op, so that autograd
    // refuses a graph that saved it before (and an inference tensor outside inference mode raises).
    out.unsafeGetTensorImpl()->bump_version();
    return taken(out);
  }

 private:
  at::Tensor taken(at::Tensor t) {
    taken_.push_back(t);
    return t;
  }
  std::string fn_;
  const std::vector<at::Tensor>& inputs_;
  const std::vector<std::string> names_;
  const at::Tensor* given_;
  std::vector<at::Tensor> taken_;
};

// --- the kernels of an op -------------------------------------------------------------------

template <size_t>
using TensorRef = const at::Tensor&;
template <size_t>
using TensorOut = at::Tensor;

// body(i, k) per element, k the Rodrigues coefficients of omega (element i at omega + i *
// stride) when the op needs them; one computation when omega is shared by the batch.
template <class Op, typename T, typename F>
inline void for_each_with_rodrigues(int64_t n, const T* omega, int64_t stride, bool derivatives, const F& body) {
  if constexpr (Op::kRodrigues) {
    if (stride == 0 && n > 0) {
      const Rodrigues<T> k = rodrigues(omega, derivatives);
      for_each_element(n, [&](int64_t i) { body(i, k); });
    } else {
      for_each_rodrigues(n, omega, stride, derivatives, body);
    }
  } else {
    const Rodrigues<T> none{};
    for_each_element(n, [&](int64_t i) { body(i, none); });
  }
}

template <class Op, class Seq = std::make_index_sequence<Op::kArity>>
struct Kernels;

template <class Op, size_t... I>
struct Kernels<Op, std::index_sequence<I...>> {
  static constexpr size_t N = sizeof...(I);
  using GradTuple = std::conditional_t<N == 1, at::Tensor, std::tuple<TensorOut<I>...>>;
  using JacTuple = std::tuple<at::Tensor, TensorOut<I>...>;

  static const Signature& signature() {
    static const Signature sig = parse_signature(Op::kName, Op::kArgs, Op::kMinSizes);
    return sig;
  }
  static std::vector<int64_t> tail_dims() { return {static_cast<int64_t>(signature().args[I].tail.size())...}; }
  static std::vector<int64_t> in_tail(const at::Tensor& x, size_t j) {
    const int64_t rank = static_cast<int64_t>(signature().args[j].tail.size());
    return x.sizes().slice(x.dim() - rank).vec();
  }

  // The inputs' base pointers and strides, read once per call (const_data_ptr checks the
  // dtype on every call: per element, that was most of the time of the cheap ops).
  template <typename T>
  struct Rows {
    std::array<const T*, N> base;
    std::array<int64_t, N> stride;
    const int64_t* dims;
    Rows(const Batch& b, const Checked& c)
        : base{b.template ptr<T>(I)...}, stride{b.inputs[I].stride...}, dims(c.dims.data()) {}
    Elem<T, N> operator()(int64_t i, const Rodrigues<T>& k) const {
      return Elem<T, N>{{(base[I] + i * stride[I])...}, dims, k};
    }
  };

  // The inputs for the lane loops, and whether every row fits a lane block.
  template <typename T>
  static LaneInputs<T, N> lane_inputs(const Batch& b, const Checked& c) {
    return LaneInputs<T, N>{{b.template ptr<T>(I)...}, {b.inputs[I].stride...}, {b.inputs[I].row...}, c.dims.data()};
  }
  static bool use_lanes(const Batch& b, std::initializer_list<int64_t> out_rows) {
    if (!Op::kLanes || !lanes_enabled()) return false;
    for (size_t j = 0; j < N; ++j)
      if (b.inputs[j].row > kMaxLaneRow || b.inputs[j].inner != 1) return false;
    for (int64_t r : out_rows)
      if (r > kMaxLaneRow) return false;
    return true;
  }

  static at::Tensor forward(TensorRef<I>... xs) {
    const std::vector<at::Tensor> in{xs...};
    const Checked c = check_call(signature(), in, Op::kName);
    const Batch b = flatten_batch(in, tail_dims());
    const std::vector<int64_t> out_tail = Op::out_tail(c.dims.data());
    const int64_t row = product(out_tail);
    at::Tensor out = empty_rows(b, out_tail, in[0]);
    AT_DISPATCH_FLOATING_TYPES(in[0].scalar_type(), "torch_imgeom", [&] {
      scalar_t* o = out.mutable_data_ptr<scalar_t>();
      if constexpr (Op::kLanes) {
        if (use_lanes(b, {row})) {
          const LaneInputs<scalar_t, N> x = lane_inputs<scalar_t>(b, c);
          const bool stream = stream_outputs(out.nbytes(), sizeof(scalar_t));
          ::imgeom::parallel_for(0, b.numel, kGrain, [&](int64_t begin, int64_t end) {
            IMGEOM_LANES(value_range<Op>(x, o, row, begin, end, stream));
          });
          return;
        }
      }
      const Rows<scalar_t> element(b, c);
      for_each_with_rodrigues<Op>(b.numel, b.template ptr<scalar_t>(0), b.inputs[0].stride, false,
                                  [&](int64_t i, const Rodrigues<scalar_t>& k) {
                                    Op::value(element(i, k), o + i * row);
                                  });
    });
    return out;
  }

  // Elements per call of the lane loops' vjp_block when the gradients are written in place.
  static constexpr int64_t kLaneBackwardBlock = 4096;

  static GradTuple backward(const at::Tensor& grad, TensorRef<I>... xs) {
    const std::string fn = std::string(Op::kName) + "_backward";
    const std::vector<at::Tensor> in{xs...};
    const Checked c = check_call(signature(), in, fn);
    std::vector<int64_t> expected = c.batch;
    for (int64_t d : Op::out_tail(c.dims.data())) expected.push_back(d);
    TORCH_CHECK_TYPE(grad.scalar_type() == in[0].scalar_type(), fn, ": arguments must share one dtype, got '",
                     signature().args[0].name, "' ", dtype_name(in[0].scalar_type()), " and 'grad' ",
                     dtype_name(grad.scalar_type()));
    TORCH_CHECK_VALUE(grad.device() == in[0].device(), fn, ": arguments must be on one device, got '",
                      signature().args[0].name, "' on ", in[0].device().str(), " and 'grad' on ", grad.device().str());
    TORCH_CHECK_VALUE(grad.sizes().vec() == expected, fn, ": argument 'grad' must have shape ", fmt_shape(expected),
                      " (the value's), got ", fmt_shape(grad.sizes()));
    std::vector<at::Tensor> all{xs..., grad};
    std::vector<int64_t> dims = tail_dims();
    dims.push_back(static_cast<int64_t>(Op::out_tail(c.dims.data()).size()));
    const Batch b = flatten_batch(all, dims);
    std::vector<at::Tensor> result;
    AT_DISPATCH_FLOATING_TYPES(in[0].scalar_type(), "torch_imgeom", [&] {
      const scalar_t* g = b.template ptr<scalar_t>(N);
      const int64_t gs = b.inputs[N].stride;
      GradientSink<scalar_t, N> sink(b, in[0]);
      const int64_t g_row = b.inputs[N].row;
      if constexpr (Op::kLanes) {
        if (use_lanes(b, {g_row})) {
          const LaneInputs<scalar_t, N> x = lane_inputs<scalar_t>(b, c);
          sink.run_blocks([&](int64_t b0, int64_t m, const std::array<scalar_t*, N>& start,
                              const std::array<int64_t, N>& step) {
            IMGEOM_LANES(vjp_block<Op>(x, g, gs, g_row, b0, m, start, step));
          }, kLaneBackwardBlock);
          result = sink.finish();
          return;
        }
      }
      const scalar_t* omega = Op::kRodrigues ? b.template ptr<scalar_t>(0) : nullptr;
      const Rows<scalar_t> element(b, c);
      sink.run_rodrigues(
          omega, b.inputs[0].stride, true,
          [&](int64_t i, const std::array<scalar_t*, N>& out, const Rodrigues<scalar_t>& k) {
            Op::vjp(element(i, k), g + i * gs, out.data());
          });
      result = sink.finish();
    });
    if constexpr (N == 1) {
      return result[0];
    } else {
      return GradTuple{result[I]...};
    }
  }

  static JacTuple jacobians(TensorRef<I>... xs) { return jacobians_into({xs...}, nullptr); }
  // name_jacobians_out: the same results, written into value and js (JacobianResults).
  static void jacobians_out(TensorRef<I>... xs, const at::Tensor& value, TensorRef<I>... js) {
    const std::array<at::Tensor, N + 1> given{value, js...};
    jacobians_into({xs...}, given.data());
  }
  // The names of the results: value, J_<argument> per input.
  static std::vector<std::string> result_names() { return {"value", "J_" + signature().args[I].name...}; }
  static std::vector<std::string> arg_names() { return {signature().args[I].name...}; }

  static JacTuple jacobians_into(const std::vector<at::Tensor>& in, const at::Tensor* given) {
    const Checked c = check_call(signature(), in, std::string(Op::kName) + "_jacobians");
    const Batch b = flatten_batch(in, tail_dims());
    const std::vector<int64_t> out_tail = Op::out_tail(c.dims.data());
    const int64_t row = product(out_tail);
    JacobianResults results(std::string(Op::kName) + "_jacobians_out", in, arg_names(), result_names(), given);
    at::Tensor value = results.take(b, out_tail);
    std::array<at::Tensor, N> jacs;
    std::array<int64_t, N> jac_row{};
    for (size_t j = 0; j < N; ++j) {
      const std::vector<int64_t> tail = in_tail(in[j], j);
      jac_row[j] = row * product(tail);
      jacs[j] = results.take(b, Op::kElementwise ? at::IntArrayRef(tail) : at::IntArrayRef({row, product(tail)}));
    }
    AT_DISPATCH_FLOATING_TYPES(in[0].scalar_type(), "torch_imgeom", [&] {
      scalar_t* o = value.mutable_data_ptr<scalar_t>();
      std::array<scalar_t*, N> base{jacs[I].template mutable_data_ptr<scalar_t>()...};
      if constexpr (Op::kLanes && Op::kLanesJacobians) {
        if (use_lanes(b, {row, jac_row[I]...})) {
          const LaneInputs<scalar_t, N> x = lane_inputs<scalar_t>(b, c);
          int64_t bytes = value.nbytes();
          for (const at::Tensor& J : jacs) bytes += J.nbytes();
          const bool stream = stream_outputs(bytes, sizeof(scalar_t));
          ::imgeom::parallel_for(0, b.numel, kGrain, [&](int64_t begin, int64_t end) {
            IMGEOM_LANES(jacobians_range<Op>(x, o, row, base, jac_row, begin, end, stream));
          });
          return;
        }
      }
      const Rows<scalar_t> element(b, c);
      for_each_with_rodrigues<Op>(b.numel, b.template ptr<scalar_t>(0), b.inputs[0].stride, true,
                                  [&](int64_t i, const Rodrigues<scalar_t>& k) {
                                    std::array<scalar_t*, N> out{(base[I] + i * jac_row[I])...};
                                    Op::jacobians(element(i, k), o + i * row, out.data());
                                  });
    });
    return JacTuple{value, jacs[I]...};
  }

  // "name(Tensor omega, Tensor v) -> Tensor" and the other two schemas.
  static std::string schema(const std::string& suffix) {
    std::string args;
    for (const ArgSpec& a : signature().args) args += (args.empty() ? "Tensor " : ", Tensor ") + a.name;
    std::string name = std::string(Op::kName) + suffix;
    auto tensors = [](size_t k) {
      std::string out = "(";
      for (size_t j = 0; j < k; ++j) out += j ? ", Tensor" : "Tensor";
      return out + ")";
    };
    if (suffix.empty()) return name + "(" + args + ") -> Tensor";
    if (suffix == "_backward") return name + "(Tensor grad, " + args + ") -> " + (N == 1 ? "Tensor" : tensors(N));
    if (suffix == "_jacobians_out") {  // keyword-only results, each written in place: Tensor(a!) value, ...
      std::string outs;
      const std::vector<std::string> names = result_names();
      for (size_t j = 0; j < names.size(); ++j) outs += ", Tensor(" + std::string(1, char('a' + j)) + "!) " + names[j];
      return name + "(" + args + ", *" + outs + ") -> ()";
    }
    return name + "(" + args + ") -> " + tensors(N + 1);
  }
};

// The Jacobian kernel of an op; imgeom_kernels.cpp specializes it where an op has a faster
// loop than the generic one (same schema, same results).
template <class Op>
struct JacobiansKernel {
  static constexpr auto value = &Kernels<Op>::jacobians;
  static constexpr auto out = &Kernels<Op>::jacobians_out;
};

}  // namespace imgeom

// One line per op in imgeom_kernels.cpp: declares its three schemas and registers its kernels.
#define IMGEOM_DEFINE(Op)                                            \
  m.def(::imgeom::Kernels<Op>::schema("").c_str());                  \
  m.def(::imgeom::Kernels<Op>::schema("_backward").c_str());         \
  m.def(::imgeom::Kernels<Op>::schema("_jacobians").c_str());        \
  m.def(::imgeom::Kernels<Op>::schema("_jacobians_out").c_str());
// clang-format off
// The Rodrigues ops, compiled in imgeom_rotation_kernels.cpp (the rest: imgeom_kernels.cpp).
#define IMGEOM_ROTATION_OPS(X)             \
  X(::imgeom::RotateAngleAxisOp)           \
  X(::imgeom::AngleAxisToRotationMatrixOp) \
  X(::imgeom::ProjectPointsNormalizedOp)   \
  X(::imgeom::ProjectPointsBalOp)
// clang-format on
#define IMGEOM_IMPL(Op)                                                                  \
  m.impl(Op::kName, &::imgeom::Kernels<Op>::forward);                                    \
  m.impl((std::string(Op::kName) + "_backward").c_str(), &::imgeom::Kernels<Op>::backward); \
  m.impl((std::string(Op::kName) + "_jacobians").c_str(), ::imgeom::JacobiansKernel<Op>::value); \
  m.impl((std::string(Op::kName) + "_jacobians_out").c_str(), ::imgeom::JacobiansKernel<Op>::out);
