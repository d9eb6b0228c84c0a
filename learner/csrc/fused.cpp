// Fused CPU kernels for the learner's small-tensor hot path (issue 29), as libtorch autograd
// functions behind a C ABI the Rust side calls through tch's raw tensor pointers.
//
// `rms_silu(x, g, eps)`: `silu(x · rsqrt(mean(x²) + eps) · g)` over the last axis of a float32 CPU
// tensor — the RMSNorm + SiLU that ends every dense and convolutional layer of DreamerV3. Eager
// libtorch runs it as 7 kernels forward and ~7 autograd nodes backward; here it is one pass plus
// ATen's vectorised SiLU forward, and one node backward: ATen's sigmoid, one pass over the rows
// and ATen's column sum for the gain. The passes treat rows independently, so how rows are split
// over threads changes none of their results.
//
// Every entry point catches C++ exceptions: on failure it returns null and leaves the message
// for `tandem_last_error`.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cmath>
#include <string>

namespace {

thread_local std::string last_error;

using torch::autograd::AutogradContext;
using torch::autograd::tensor_list;

// Rows of at least this many elements in all go to one thread (ATen's own grain).
int64_t grain_rows(int64_t n) { return std::max<int64_t>(1, at::internal::GRAIN_SIZE / std::max<int64_t>(n, 1)); }

// Σ_j f(j) over 0 ≤ j < n in 8 interleaved partial sums (a loop the compiler vectorises).
template <typename F>
__attribute__((always_inline)) inline float lane_sum(int64_t n, F f) {
  float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t j = 0;
  for (; j + 8 <= n; j += 8)
    for (int k = 0; k < 8; ++k) acc[k] += f(j + k);
  for (; j < n; ++j) acc[0] += f(j);
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

// Hot loops are compiled for AVX-512, AVX2 + FMA and the baseline, picked at load time (GCC
// function multiversioning), so the binary runs on any x86-64 and vectorises where it can.
#define TANDEM_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))

// u = x · r · g and r = rsqrt(mean(x²) + eps) for rows [begin, end) of x [m, n].
TANDEM_CLONES
void norm_rows(const float* __restrict x, const float* __restrict g, float eps, int64_t begin, int64_t end, int64_t n, float* __restrict u,
               float* __restrict r) {
  for (int64_t i = begin; i < end; ++i) {
    const float* xi = x + i * n;
    float ri = 1.0f / std::sqrt(lane_sum(n, [&](int64_t j) { return xi[j] * xi[j]; }) / float(n) + eps);
    r[i] = ri;
    float* ui = u + i * n;
    for (int64_t j = 0; j < n; ++j) ui[j] = (xi[j] * ri) * g[j];
  }
}

// The backward of rows [begin, end): du = dy · silu'(u), silu'(u) = s (1 + u (1 − s)) with
// s = σ(u); with xhat = x r: the gain's per-row gradient du · xhat, and dxhat = du · g,
// dx = r (dxhat − xhat · mean(dxhat · xhat)).
TANDEM_CLONES
void backward_rows(const float* __restrict x, const float* __restrict g, const float* __restrict u, const float* __restrict r,
                   const float* __restrict s, const float* __restrict dy, int64_t begin, int64_t end, int64_t n, float* __restrict dx,
                   float* __restrict dg_rows) {
  for (int64_t i = begin; i < end; ++i) {
    const int64_t o = i * n;
    const float ri = r[i];
    for (int64_t j = 0; j < n; ++j) {
      const float sj = s[o + j];
      const float du = dy[o + j] * (sj * (1.0f + u[o + j] * (1.0f - sj)));
      dg_rows[o + j] = du * (x[o + j] * ri);
      dx[o + j] = du * g[j];
    }
    const float mean = lane_sum(n, [&](int64_t j) { return dx[o + j] * (x[o + j] * ri); }) / float(n);
    for (int64_t j = 0; j < n; ++j) dx[o + j] = ri * (dx[o + j] - x[o + j] * ri * mean);
  }
}

class RmsSilu : public torch::autograd::Function<RmsSilu> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x_in, const at::Tensor& g, double eps) {
    at::Tensor x = x_in.contiguous();
    int64_t n = x.size(-1);
    int64_t m = x.numel() / std::max<int64_t>(n, 1);
    at::Tensor u = at::empty_like(x);
    at::Tensor r = at::empty({m}, x.options());
    at::Tensor gc = g.contiguous();
    const float *px = x.data_ptr<float>(), *pg = gc.data_ptr<float>();
    float *pu = u.data_ptr<float>(), *pr = r.data_ptr<float>();
    at::parallel_for(0, m, grain_rows(n), [&](int64_t begin, int64_t end) { norm_rows(px, pg, float(eps), begin, end, n, pu, pr); });
    ctx->save_for_backward({x, gc, u, r});
    return at::silu(u);
  }

  static tensor_list backward(AutogradContext* ctx, tensor_list grads) {
    auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &g = saved[1], &u = saved[2], &r = saved[3];
    at::Tensor dy = grads[0].contiguous();
    at::Tensor s = at::sigmoid(u);
    int64_t n = x.size(-1);
    int64_t m = x.numel() / std::max<int64_t>(n, 1);
    at::Tensor dx = at::empty_like(x);
    at::Tensor dg_rows = at::empty_like(x);
    const float *px = x.data_ptr<float>(), *pg = g.data_ptr<float>(), *pu = u.data_ptr<float>(), *pr = r.data_ptr<float>();
    const float *ps = s.data_ptr<float>(), *pdy = dy.data_ptr<float>();
    float *pdx = dx.data_ptr<float>(), *pdg = dg_rows.data_ptr<float>();
    at::parallel_for(0, m, grain_rows(n), [&](int64_t begin, int64_t end) { backward_rows(px, pg, pu, pr, ps, pdy, begin, end, n, pdx, pdg); });
    at::Tensor dg = dg_rows.view({m, n}).sum(0);
    return {dx.view(grads[0].sizes()), dg, at::Tensor()};
  }
};

template <typename F>
at::Tensor* guarded(F f) {
  try {
    return new at::Tensor(f());
  } catch (const std::exception& e) {
    last_error = e.what();
  } catch (...) {
    last_error = "unknown C++ exception";
  }
  return nullptr;
}

}  // namespace

extern "C" {

// `silu(rms_norm(x) · g)` over the last axis; x and g float32 on the CPU, g of x's last size.
at::Tensor* tandem_rms_silu(const at::Tensor* x, const at::Tensor* g, double eps) {
  return guarded([&] {
    TORCH_CHECK(x->device().is_cpu() && g->device().is_cpu(), "rms_silu: CPU tensors only");
    TORCH_CHECK(x->scalar_type() == at::kFloat && g->scalar_type() == at::kFloat, "rms_silu: float32 only");
    TORCH_CHECK(x->dim() >= 1 && g->dim() == 1 && g->size(0) == x->size(-1), "rms_silu: x [.., n] and g [n], got ", x->sizes(), " and ", g->sizes());
    return RmsSilu::apply(*x, *g, eps);
  });
}

// The message of the last failed call on this thread.
const char* tandem_last_error() { return last_error.c_str(); }
}
