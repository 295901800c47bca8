// SAC's critic ensemble (bpp.networks.EnsembleMLP) forward and backward,
// one block of rows at a time.
//
// n members share a shape: layers l = 0..L-1 with weights W_l (n, d_l, d_l+1)
// and biases b_l (n, 1, d_l+1); h_0 = x, h_l+1 = act(h_l W_l + b_l) for the
// hidden layers and q = h_L-1 W_L-1 + b_L-1 (width 1) for the last. x is
// (B, d_0), shared by the members, or (n, B, d_0).
//
// Why a kernel: in eager torch the critics' forward writes activations that
// the backward reads back cold, and every layer adds passes for the bias,
// the activation, its derivative and the bias gradient. Here the forward and
// backward of one block of rows run back to back while the block is in
// cache, and those passes are fused into the loops below; the wide matrix
// products are ATen's (MKL), the thin first and the width-1 last layer are
// loops. The actor loss's backward through the critics runs each member only
// on the rows where it is the minimum, since the others get no gradient: B
// rows over all members instead of n B, read in place.
//
// ensemble_mlp_forward(x, weights, biases, act) -> q (n, B, 1), no gradient.
// ensemble_mlp_mse_grad_(x, y, weights, biases, grad_weights, grad_biases,
//     act, scale) -> (loss, q): loss = scale sum_i,b (q_ib - y_b)^2, with
//     d loss / d W_l and d loss / d b_l written into the given tensors.
// ensemble_mlp_min_input_grad(x, weights, biases, act, k) -> (m, g):
//     m_b = min_i q_ib and g_b = d m_b / d x_b[d_0 - k:], the gradient with
//     respect to the last k inputs (SAC: the action). Ties share the
//     gradient evenly, as torch.amin's backward does.

#include <ATen/Dispatch.h>
#include <ATen/core/grad_mode.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/bmm.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/scalar_tensor.h>
#include <ATen/ops/sum.h>
#include <torch/library.h>

#include <algorithm>
#include <string>
#include <string_view>
#include <tuple>
#include <vector>

namespace {

using at::Tensor;

enum class Activation { kRelu, kTanh };

Activation parse_activation(std::string_view name) {
  if (name == "relu") return Activation::kRelu;
  if (name == "tanh") return Activation::kTanh;
  TORCH_CHECK(false, "ensemble_mlp: activation must be 'relu' or 'tanh', got '", std::string(name),
              "'");
}

// Rows per block. Measured on the development VM (SAC update, 256x256, batch
// 256): 128 and 256 are equally fast, 64 is slower (the weight-gradient
// products get too thin), so 128 bounds the working set at no cost.
constexpr int64_t kBlockRows = 128;

struct Network {
  std::vector<Tensor> weights;  // (n, d_l, d_l+1), contiguous
  std::vector<Tensor> biases;   // (n, 1, d_l+1), contiguous
  Activation act;
  int64_t n, in_dim;
  bool shared_input;
};

Network check_network(const Tensor& x, at::TensorList weights, at::TensorList biases,
                      std::string_view activation) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(),
              "ensemble_mlp: need as many biases as weights (>= 1), got ", weights.size(), " and ",
              biases.size());
  Network net{{}, {}, parse_activation(activation), weights[0].size(0), weights[0].size(1),
              x.dim() == 2};
  TORCH_CHECK(x.dim() == 2 || (x.dim() == 3 && x.size(0) == net.n),
              "ensemble_mlp: x must be (B, in) or (n, B, in), got ", x.sizes());
  TORCH_CHECK(x.size(-1) == net.in_dim, "ensemble_mlp: x has ", x.size(-1), " inputs, the first ",
              "layer takes ", net.in_dim);
  int64_t width = net.in_dim;
  for (size_t l = 0; l < weights.size(); ++l) {
    const Tensor& w = weights[l];
    const Tensor& b = biases[l];
    TORCH_CHECK(w.dim() == 3 && w.size(0) == net.n && w.size(1) == width,
                "ensemble_mlp: weight ", l, " must be (", net.n, ", ", width, ", out), got ",
                w.sizes());
    TORCH_CHECK(b.dim() == 3 && b.size(0) == net.n && b.size(1) == 1 && b.size(2) == w.size(2),
                "ensemble_mlp: bias ", l, " must be (", net.n, ", 1, ", w.size(2), "), got ",
                b.sizes());
    TORCH_CHECK(w.scalar_type() == x.scalar_type() && b.scalar_type() == x.scalar_type(),
                "ensemble_mlp: x, weights and biases must share one dtype");
    net.weights.push_back(w.contiguous());
    net.biases.push_back(b.contiguous());
    width = w.size(2);
  }
  TORCH_CHECK(width == 1, "ensemble_mlp: the last layer must have width 1, got ", width);
  TORCH_CHECK(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
              "ensemble_mlp: float32 or float64 only, got ", x.scalar_type());
  return net;
}

// Rows [start, start + rows) of x as (n, rows, d_0); the shared case is a
// stride-0 view over members.
Tensor input_block(const Network& net, const Tensor& x, int64_t start, int64_t rows) {
  if (net.shared_input) return x.narrow(0, start, rows).unsqueeze(0).expand({net.n, rows, -1});
  return x.narrow(1, start, rows);
}

// One row of d numbers: z <- act(z).
template <typename T>
void activate_row(T* z, int64_t d, Activation act) {
  if (act == Activation::kRelu) {
    for (int64_t j = 0; j < d; ++j) z[j] = std::max(z[j], T(0));
  } else {
    for (int64_t j = 0; j < d; ++j) z[j] = std::tanh(z[j]);
  }
}

// One row of d numbers: g <- g * act'(h), where h = act(z) is the layer's
// output (relu: [h > 0], the derivative torch takes at 0 too; tanh: 1 - h^2).
template <typename T>
void activation_derivative_row(T* g, const T* h, int64_t d, Activation act) {
  if (act == Activation::kRelu) {
    for (int64_t j = 0; j < d; ++j) g[j] = h[j] > T(0) ? g[j] : T(0);
  } else {
    for (int64_t j = 0; j < d; ++j) g[j] *= T(1) - h[j] * h[j];
  }
}

// z <- act(z + b) in place; z (n, rows, d), b (n, 1, d).
template <typename T>
void add_bias_activate(Tensor& z, const Tensor& b, Activation act) {
  const int64_t n = z.size(0), rows = z.size(1), d = z.size(2);
  T* zp = z.data_ptr<T>();
  const T* bp = b.data_ptr<T>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t r = 0; r < rows; ++r) {
      T* zr = zp + (i * rows + r) * d;
      const T* bi = bp + i * d;
      for (int64_t j = 0; j < d; ++j) zr[j] += bi[j];
      activate_row(zr, d, act);
    }
}

// The first layer of an input at most this wide (SAC's critics see [s, a], a
// few numbers) and the width-1 last layer are loops rather than matrix
// products: ATen's products of such degenerate shapes cost more than their
// arithmetic, and a loop takes the bias and the activation in the same pass.
// Measured on the development VM (two critics, 256x256, batch 256): the
// forward op 2-3% faster than with products for these two layers.
constexpr int64_t kThinInput = 16;

// sum_j a_j b_j over n numbers. The compiler keeps a sum in program order
// (no -ffast-math), so a plain loop is one serial chain of adds; 64 partial
// sums let it use vector registers, several of them in flight.
template <typename T>
T dot(const T* a, const T* b, int64_t n) {
  constexpr int64_t kLanes = 64;
  T part[kLanes] = {};
  int64_t j = 0;
  for (; j + kLanes <= n; j += kLanes)
    for (int64_t u = 0; u < kLanes; ++u) part[u] += a[j + u] * b[j + u];
  T acc = T(0);
  for (int64_t u = 0; u < kLanes; ++u) acc += part[u];
  for (; j < n; ++j) acc += a[j] * b[j];
  return acc;
}

// z = act(x W + b) (or x W + b for the last layer) for a thin x (n, rows, d_0)
// whose last dimension is contiguous; W (n, d_0, d), b (n, 1, d).
template <typename T>
Tensor thin_layer(const Tensor& x, const Tensor& w, const Tensor& b, bool activate,
                  Activation act) {
  const int64_t n = x.size(0), rows = x.size(1), d0 = x.size(2), d = w.size(2);
  Tensor z = at::empty({n, rows, d}, w.options());
  const T* xp = x.data_ptr<T>();
  const T* wp = w.data_ptr<T>();
  const T* bp = b.data_ptr<T>();
  T* zp = z.data_ptr<T>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t r = 0; r < rows; ++r) {
      const T* xr = xp + i * x.stride(0) + r * x.stride(1);
      T* zr = zp + (i * rows + r) * d;
      std::copy(bp + i * d, bp + (i + 1) * d, zr);
      for (int64_t k = 0; k < d0; ++k) {
        const T xk = xr[k];
        const T* wk = wp + (i * d0 + k) * d;
        for (int64_t j = 0; j < d; ++j) zr[j] += xk * wk[j];
      }
      if (activate) activate_row(zr, d, act);
    }
  return z;
}

// q = h w + b for the width-1 last layer: one dot product per row; h (n,
// rows, d) with a contiguous last dimension (an input block is a view).
template <typename T>
Tensor width_one_layer(const Tensor& h, const Tensor& w, const Tensor& b) {
  const int64_t n = h.size(0), rows = h.size(1), d = h.size(2);
  Tensor q = at::empty({n, rows, 1}, h.options());
  const T* hp = h.data_ptr<T>();
  const T* wp = w.data_ptr<T>();
  const T* bp = b.data_ptr<T>();
  T* qp = q.data_ptr<T>();
  for (int64_t i = 0; i < n; ++i)
    for (int64_t r = 0; r < rows; ++r) {
      const T* hr = hp + i * h.stride(0) + r * h.stride(1);
      qp[i * rows + r] = dot(hr, wp + i * d, d) + bp[i];
    }
  return q;
}

bool thin_input(const Network& net) { return net.in_dim <= kThinInput; }

// Activations of one block: h[0] is the input, h[l + 1] the output of layer l.
std::vector<Tensor> forward_block(const Network& net, Tensor input) {
  std::vector<Tensor> h{std::move(input)};
  const size_t layers = net.weights.size();
  for (size_t l = 0; l < layers; ++l) {
    const bool hidden = l + 1 < layers;
    Tensor z;
    AT_DISPATCH_FLOATING_TYPES(h.back().scalar_type(), "ensemble_mlp_forward", [&] {
      if (l == 0 && thin_input(net)) {
        z = thin_layer<scalar_t>(h[0], net.weights[0], net.biases[0], hidden, net.act);
      } else if (!hidden) {
        z = width_one_layer<scalar_t>(h.back(), net.weights[l], net.biases[l]);
      } else {
        z = at::bmm(h.back(), net.weights[l]);
        add_bias_activate<scalar_t>(z, net.biases[l], net.act);
      }
    });
    h.push_back(std::move(z));
  }
  return h;
}

// g <- g * act'(h) in place (activation_derivative_row), g and h (n, rows,
// d). If bias_grad is given, also bias_grad (+)= sum over rows of the new g.
template <typename T>
void activation_backward(Tensor& g, const Tensor& h, Activation act, Tensor* bias_grad,
                         bool accumulate) {
  const int64_t n = g.size(0), rows = g.size(1), d = g.size(2);
  T* gp = g.data_ptr<T>();
  const T* hp = h.data_ptr<T>();
  T* bp = bias_grad ? bias_grad->data_ptr<T>() : nullptr;
  for (int64_t i = 0; i < n; ++i) {
    T* bi = bp ? bp + i * d : nullptr;
    if (bi && !accumulate) std::fill(bi, bi + d, T(0));
    for (int64_t r = 0; r < rows; ++r) {
      T* gr = gp + (i * rows + r) * d;
      const T* hr = hp + (i * rows + r) * d;
      activation_derivative_row(gr, hr, d, act);
      if (bi)
        for (int64_t j = 0; j < d; ++j) bi[j] += gr[j];
    }
  }
}

Tensor ensemble_mlp_forward(const Tensor& x_in, at::TensorList weights, at::TensorList biases,
                            c10::string_view activation) {
  const at::NoGradGuard no_grad;  // the ATen calls below must not build autograd graphs
  const Tensor x = x_in.contiguous();
  const Network net = check_network(x, weights, biases, activation);
  const int64_t batch = x.size(-2);
  Tensor q = at::empty({net.n, batch, 1}, x.options());
  for (int64_t start = 0; start < batch; start += kBlockRows) {
    const int64_t rows = std::min(kBlockRows, batch - start);
    q.narrow(1, start, rows).copy_(forward_block(net, input_block(net, x, start, rows)).back());
  }
  return q;
}

std::tuple<Tensor, Tensor> ensemble_mlp_mse_grad_(const Tensor& x_in, const Tensor& y_in,
                                                  at::TensorList weights, at::TensorList biases,
                                                  at::TensorList grad_weights,
                                                  at::TensorList grad_biases,
                                                  c10::string_view activation, double scale) {
  const at::NoGradGuard no_grad;
  const Tensor x = x_in.contiguous();
  const Tensor y = y_in.contiguous();
  const Network net = check_network(x, weights, biases, activation);
  const int64_t batch = x.size(-2);
  const size_t layers = net.weights.size();
  TORCH_CHECK(y.dim() == 1 && y.size(0) == batch && y.scalar_type() == x.scalar_type(),
              "ensemble_mlp_mse_grad_: target must be (", batch, ",) of x's dtype, got ",
              y.sizes());
  TORCH_CHECK(grad_weights.size() == layers && grad_biases.size() == layers,
              "ensemble_mlp_mse_grad_: need one gradient tensor per weight and per bias");
  for (size_t l = 0; l < layers; ++l) {
    TORCH_CHECK(grad_weights[l].sizes() == net.weights[l].sizes() &&
                    grad_weights[l].is_contiguous() &&
                    grad_weights[l].scalar_type() == x.scalar_type(),
                "ensemble_mlp_mse_grad_: gradient of weight ", l,
                " must be a contiguous tensor like the weight");
    TORCH_CHECK(grad_biases[l].sizes() == net.biases[l].sizes() &&
                    grad_biases[l].is_contiguous() &&
                    grad_biases[l].scalar_type() == x.scalar_type(),
                "ensemble_mlp_mse_grad_: gradient of bias ", l,
                " must be a contiguous tensor like the bias");
  }
  Tensor q = at::empty({net.n, batch}, x.options());
  double loss = 0.0;
  for (int64_t start = 0; start < batch; start += kBlockRows) {
    const int64_t rows = std::min(kBlockRows, batch - start);
    const bool accumulate = start > 0;
    std::vector<Tensor> h = forward_block(net, input_block(net, x, start, rows));
    // d loss / d q_ib = 2 scale (q_ib - y_b); g is (n, rows, 1).
    Tensor g = at::empty({net.n, rows, 1}, x.options());
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ensemble_mlp_mse_grad_", [&] {
      const scalar_t* qp = h.back().data_ptr<scalar_t>();
      const scalar_t* yp = y.data_ptr<scalar_t>() + start;
      scalar_t* gp = g.data_ptr<scalar_t>();
      scalar_t* qout = q.data_ptr<scalar_t>();
      for (int64_t i = 0; i < net.n; ++i)
        for (int64_t r = 0; r < rows; ++r) {
          const scalar_t v = qp[i * rows + r];
          const double e = double(v) - double(yp[r]);
          loss += scale * e * e;
          gp[i * rows + r] = static_cast<scalar_t>(2.0 * scale * e);
          qout[i * batch + start + r] = v;
        }
    });
    for (size_t l = layers; l-- > 0;) {
      // dW_l (+)= h_l^T g, then g <- (g W_l^T) * act'(h_l) with db_l-1 (+)= sum_rows g.
      Tensor gw = grad_weights[l];
      gw.baddbmm_(h[l].transpose(1, 2), g, accumulate ? 1.0 : 0.0, 1.0);
      if (l + 1 == layers) {
        Tensor gb = grad_biases[l];
        Tensor gsum = g.sum(1, true);
        if (accumulate)
          gb.add_(gsum);
        else
          gb.copy_(gsum);
      }
      if (l == 0) break;
      g = at::bmm(g, net.weights[l].transpose(1, 2));
      Tensor gb = grad_biases[l - 1];
      AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ensemble_mlp_mse_grad_", [&] {
        activation_backward<scalar_t>(g, h[l], net.act, &gb, accumulate);
      });
    }
  }
  return {at::scalar_tensor(loss, x.options()), q};
}

// g (1, picked, d) <- g * act'(h) in place on the picked rows of one
// member's block of activations hm (rows, d).
template <typename T>
void activation_backward_rows(Tensor& g, const T* hm, const std::vector<int64_t>& picked,
                              Activation act) {
  const int64_t d = g.size(2);
  T* gp = g.data_ptr<T>();
  for (size_t j = 0; j < picked.size(); ++j) {
    T* gr = gp + int64_t(j) * d;
    activation_derivative_row(gr, hm + picked[j] * d, d, act);
  }
}

// Member i's part of d min_i q_i / d x[d_0 - k:] on one block: its picked
// rows, each weighted by its share, back through the member's layers into
// grad (rows, k) (+=). h are the block's activations (forward_block).
template <typename T>
void min_input_grad_member(const Network& net, const std::vector<Tensor>& h, int64_t i,
                           const std::vector<int64_t>& picked, const std::vector<double>& share,
                           int64_t k, T* grad) {
  const size_t layers = net.weights.size();
  const int64_t rows = h[0].size(1), d0 = net.in_dim, d1 = net.weights[0].size(2);
  const T* w0 = net.weights[0].data_ptr<T>() + i * d0 * d1;  // member i's (d_0, d_1)
  if (layers == 1) {  // q = x W_0 + b: d q / d x_c = W_0[c, 0]
    for (const int64_t r : picked)
      for (int64_t c = 0; c < k; ++c) grad[r * k + c] += T(share[r]) * w0[d0 - k + c];
    return;
  }
  // Through the width-1 last layer: g = share * w_L-1^T, times act'(h_L-1).
  const int64_t d = h[layers - 1].size(2);
  const T* w_last = net.weights[layers - 1].data_ptr<T>() + i * d;
  Tensor g = at::empty({1, static_cast<int64_t>(picked.size()), d}, h[0].options());
  T* gp = g.data_ptr<T>();
  for (size_t j = 0; j < picked.size(); ++j) {
    const T s = T(share[picked[j]]);
    for (int64_t c = 0; c < d; ++c) gp[int64_t(j) * d + c] = s * w_last[c];
  }
  activation_backward_rows<T>(g, h[layers - 1].data_ptr<T>() + i * rows * d, picked, net.act);
  // The middle layers, each a product with W_l^T on the picked rows only.
  for (size_t l = layers - 1; l-- > 1;) {
    g = at::bmm(g, net.weights[l].narrow(0, i, 1).transpose(1, 2));
    const int64_t dl = h[l].size(2);
    activation_backward_rows<T>(g, h[l].data_ptr<T>() + i * rows * dl, picked, net.act);
  }
  // Into the last k inputs: grad[r, c] += g_r . W_0[d_0 - k + c, :]. Summed
  // over members: every member sees the same action.
  gp = g.data_ptr<T>();
  for (size_t j = 0; j < picked.size(); ++j) {
    const T* gr = gp + int64_t(j) * d1;
    for (int64_t c = 0; c < k; ++c) {
      grad[picked[j] * k + c] += dot(gr, w0 + (d0 - k + c) * d1, d1);
    }
  }
}

std::tuple<Tensor, Tensor> ensemble_mlp_min_input_grad(const Tensor& x_in, at::TensorList weights,
                                                       at::TensorList biases,
                                                       c10::string_view activation, int64_t k) {
  const at::NoGradGuard no_grad;
  const Tensor x = x_in.contiguous();
  const Network net = check_network(x, weights, biases, activation);
  const int64_t batch = x.size(-2);
  const size_t layers = net.weights.size();
  TORCH_CHECK(k >= 1 && k <= net.in_dim, "ensemble_mlp_min_input_grad: k must be in [1, ",
              net.in_dim, "], got ", k);
  Tensor qmin = at::empty({batch}, x.options());
  Tensor grad = at::empty({batch, k}, x.options());
  for (int64_t start = 0; start < batch; start += kBlockRows) {
    const int64_t rows = std::min(kBlockRows, batch - start);
    std::vector<Tensor> h = forward_block(net, input_block(net, x, start, rows));
    // Member i carries gradient only on the rows where it attains the
    // minimum, so its backward runs on those rows alone: about B rows over
    // all members instead of n B. The row lists are built with the weights
    // (1 / number of tied members).
    std::vector<std::vector<int64_t>> selected(net.n);
    std::vector<double> share(rows);
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ensemble_mlp_min_input_grad", [&] {
      const scalar_t* qp = h.back().data_ptr<scalar_t>();
      scalar_t* mp = qmin.data_ptr<scalar_t>() + start;
      for (int64_t r = 0; r < rows; ++r) {
        scalar_t m = qp[r];
        for (int64_t i = 1; i < net.n; ++i) m = std::min(m, qp[i * rows + r]);
        int64_t ties = 0;
        for (int64_t i = 0; i < net.n; ++i)
          if (qp[i * rows + r] == m) {
            selected[i].push_back(r);
            ++ties;
          }
        share[r] = 1.0 / double(ties);
        mp[r] = m;
      }
    });
    Tensor grad_block = grad.narrow(0, start, rows);  // (rows, k), contiguous
    grad_block.zero_();
    for (int64_t i = 0; i < net.n; ++i) {
      if (selected[i].empty()) continue;
      AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ensemble_mlp_min_input_grad", [&] {
        min_input_grad_member<scalar_t>(net, h, i, selected[i], share, k,
                                        grad_block.data_ptr<scalar_t>());
      });
    }
  }
  return {qmin, grad};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(bpp, m) {
  m.def("ensemble_mlp_forward(Tensor x, Tensor[] weights, Tensor[] biases, str activation) -> Tensor",
        &ensemble_mlp_forward);
  m.def(
      "ensemble_mlp_mse_grad_(Tensor x, Tensor target, Tensor[] weights, Tensor[] biases, "
      "Tensor(a!)[] grad_weights, Tensor(b!)[] grad_biases, str activation, float scale) -> "
      "(Tensor, Tensor)",
      &ensemble_mlp_mse_grad_);
  m.def(
      "ensemble_mlp_min_input_grad(Tensor x, Tensor[] weights, Tensor[] biases, str activation, "
      "int k) -> (Tensor, Tensor)",
      &ensemble_mlp_min_input_grad);
}
