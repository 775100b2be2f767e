// Fused CPU kernels for the grid field: trilinear reads of a flat (N, C) vertex grid with their
// backward, and the row-sparse Adam step. The pure-torch versions in stages/nerf/grid.py are the
// reference these are tested against (tests/test_kernels.py); they are used where this does not build.
//
// Why fused: the torch path gathers (M, 8, C) corner values, multiplies, reduces, and in the backward
// builds (M*8, C) contributions before one index_add_; here each sample reads its 8 corners once and
// nothing of size M*8*C is ever materialised.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "grid_common.h"

using grid_common::Cell;
using grid_common::corner_offsets;
using grid_common::corner_weights;
using grid_common::locate;

namespace {

void check(const torch::Tensor& grid, const torch::Tensor& xyz, int64_t rx, int64_t ry, int64_t rz) {
  TORCH_CHECK(grid_common::resolution_ok(rx, ry, rz), "grid_ops: at least 2 vertices on every axis");
  TORCH_CHECK(grid.device().is_cpu() && xyz.device().is_cpu(), "grid_ops: CPU tensors only");
  TORCH_CHECK(grid.scalar_type() == torch::kFloat32 && xyz.scalar_type() == torch::kFloat32,
              "grid_ops: float32 only");
  TORCH_CHECK(grid.dim() == 2 && xyz.dim() == 2 && xyz.size(1) == 3, "grid_ops: grid (N,C), xyz (M,3)");
}

}  // namespace

// out (M, C) and the corner indices (M, 8) the read touched
std::vector<torch::Tensor> trilinear_forward(torch::Tensor grid, torch::Tensor xyz, int64_t rx, int64_t ry,
                                             int64_t rz) {
  check(grid, xyz, rx, ry, rz);
  grid = grid.contiguous();
  xyz = xyz.contiguous();
  const int64_t M = xyz.size(0), C = grid.size(1);
  TORCH_CHECK(grid.size(0) == rx * ry * rz, "grid_ops: grid rows do not match the resolution");
  auto out = torch::empty({M, C}, grid.options());
  auto idx = torch::empty({M, 8}, grid.options().dtype(torch::kInt64));
  const float* g = grid.data_ptr<float>();
  const float* x = xyz.data_ptr<float>();
  float* o = out.data_ptr<float>();
  int64_t* id = idx.data_ptr<int64_t>();
  int64_t off[8];
  corner_offsets(ry, rz, off);
  at::parallel_for(0, M, 2048, [&](int64_t begin, int64_t end) {
    float w[8];
    for (int64_t m = begin; m < end; ++m) {
      const Cell cell = locate(x + 3 * m, rx, ry, rz);
      corner_weights(cell, w);
      float* om = o + m * C;
      for (int64_t c = 0; c < C; ++c) om[c] = 0.f;
      for (int k = 0; k < 8; ++k) {
        const int64_t row = cell.base + off[k];
        id[m * 8 + k] = row;
        const float* gr = g + row * C;
        for (int64_t c = 0; c < C; ++c) om[c] += w[k] * gr[c];
      }
    }
  });
  return {out, idx};
}

// d loss / d grid (N, C) from d loss / d out (M, C). Serial: scattered writes from two threads would
// need atomics, and one thread already streams the samples faster than the torch path's index_add_.
void trilinear_backward_grid_into(torch::Tensor grad, torch::Tensor grad_out, torch::Tensor xyz, int64_t rx,
                                  int64_t ry, int64_t rz) {
  check(grad_out, xyz, rx, ry, rz);
  TORCH_CHECK(grad.is_contiguous() && grad.size(0) == rx * ry * rz && grad.size(1) == grad_out.size(1),
              "grid_ops: the gradient buffer does not match the grid");
  TORCH_CHECK(grad_out.size(0) == xyz.size(0), "grid_ops: one output gradient row per point");
  grad_out = grad_out.contiguous();
  xyz = xyz.contiguous();
  const int64_t M = xyz.size(0), C = grad_out.size(1);
  const float* go = grad_out.data_ptr<float>();
  const float* x = xyz.data_ptr<float>();
  float* gg = grad.data_ptr<float>();
  int64_t off[8];
  corner_offsets(ry, rz, off);
  float w[8];
  for (int64_t m = 0; m < M; ++m) {
    const Cell cell = locate(x + 3 * m, rx, ry, rz);
    corner_weights(cell, w);
    const float* gm = go + m * C;
    for (int k = 0; k < 8; ++k) {
      float* gr = gg + (cell.base + off[k]) * C;
      for (int64_t c = 0; c < C; ++c) gr[c] += w[k] * gm[c];
    }
  }
}

// The same into a fresh zero (N, C) tensor.
torch::Tensor trilinear_backward_grid(torch::Tensor grad_out, torch::Tensor xyz, int64_t rx, int64_t ry,
                                      int64_t rz) {
  auto grad = torch::zeros({rx * ry * rz, grad_out.size(1)}, grad_out.options());
  trilinear_backward_grid_into(grad, grad_out, xyz, rx, ry, rz);
  return grad;
}

// d loss / d xyz (M, 3): the derivative of the trilinear weights, clamping ignored (as in grid.py)
torch::Tensor trilinear_backward_xyz(torch::Tensor grid, torch::Tensor grad_out, torch::Tensor xyz, int64_t rx,
                                     int64_t ry, int64_t rz) {
  check(grid, xyz, rx, ry, rz);
  grid = grid.contiguous();
  grad_out = grad_out.contiguous();
  xyz = xyz.contiguous();
  const int64_t M = xyz.size(0), C = grid.size(1);
  auto gx = torch::empty({M, 3}, xyz.options());
  const float* g = grid.data_ptr<float>();
  const float* go = grad_out.data_ptr<float>();
  const float* x = xyz.data_ptr<float>();
  float* o = gx.data_ptr<float>();
  int64_t off[8];
  corner_offsets(ry, rz, off);
  at::parallel_for(0, M, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      const Cell cell = locate(x + 3 * m, rx, ry, rz);
      float acc[3] = {0.f, 0.f, 0.f};
      for (int k = 0; k < 8; ++k) {
        const int b[3] = {(k >> 2) & 1, (k >> 1) & 1, k & 1};
        const float* gr = g + (cell.base + off[k]) * C;
        float val = 0.f;
        for (int64_t c = 0; c < C; ++c) val += gr[c] * go[m * C + c];
        for (int d = 0; d < 3; ++d) {
          float dw = b[d] ? 1.f : -1.f;
          for (int e = 0; e < 3; ++e) {
            if (e == d) continue;
            dw *= b[e] ? cell.f[e] : 1.f - cell.f[e];
          }
          acc[d] += dw * val;
        }
      }
      for (int d = 0; d < 3; ++d) o[3 * m + d] = acc[d];
    }
  });
  return gx;
}

// Rows read this step (a mask over N) and whether all their gradients are finite. Each entry of
// ``indices`` is either row indices (any shape) or an (N,) bool mask of rows (as the render kernel sets).
std::vector<torch::Tensor> touched_rows(torch::Tensor grad, std::vector<torch::Tensor> indices) {
  TORCH_CHECK(grad.device().is_cpu() && grad.scalar_type() == torch::kFloat32 && grad.dim() == 2,
              "grid_ops: float32 (N,C) CPU gradient only");
  grad = grad.contiguous();
  const int64_t N = grad.size(0), C = grad.size(1);
  // the render kernel's own mask alone (the usual training step) is the answer: no copy
  const bool one_mask = indices.size() == 1 && indices[0].scalar_type() == torch::kBool &&
                        indices[0].is_contiguous() && indices[0].numel() == N;
  auto mark = one_mask ? indices[0] : torch::zeros({N}, grad.options().dtype(torch::kBool));
  bool* mk = mark.data_ptr<bool>();
  for (auto& t : indices) {
    if (one_mask) break;
    if (t.scalar_type() == torch::kBool) {
      TORCH_CHECK(t.numel() == N, "grid_ops: a row mask must have one entry per grid row");
      auto tm = t.contiguous();
      const bool* p = tm.data_ptr<bool>();
      for (int64_t i = 0; i < N; ++i) mk[i] |= p[i];
      continue;
    }
    auto ti = t.contiguous().to(torch::kInt64);
    const int64_t* p = ti.data_ptr<int64_t>();
    const int64_t n = ti.numel();
    for (int64_t i = 0; i < n; ++i) {
      TORCH_CHECK(p[i] >= 0 && p[i] < N, "grid_ops: a touched row is outside the grid");
      mk[p[i]] = true;
    }
  }
  const float* g = grad.data_ptr<float>();
  const bool finite = at::parallel_reduce(
      0, N, 1 << 16, true,
      [&](int64_t begin, int64_t end, bool ok) {
        for (int64_t r = begin; r < end && ok; ++r) {
          if (!mk[r]) continue;
          for (int64_t c = 0; c < C; ++c) ok = ok && std::isfinite(g[r * C + c]);
        }
        return ok;
      },
      [](bool a, bool b) { return a && b; });
  return {mark, torch::tensor(finite)};
}

namespace {
inline uint32_t bits_of(float x) {
  uint32_t u;
  std::memcpy(&u, &x, 4);
  return u;
}
inline float float_of(uint32_t u) {
  float x;
  std::memcpy(&x, &u, 4);
  return x;
}

// n contiguous elements; everything by value and restrict, so that the loop vectorises
void adam_run(float* __restrict__ p, const float* __restrict__ g, float* __restrict__ m, float* __restrict__ v,
              int64_t n, float b1, float b2, float a1, float a2, float c1, float c2, float lr, float eps, float lo,
              float hi) {
  for (int64_t i = 0; i < n; ++i) {
    const float gi = g[i];
    const float mi = m[i] * b1 + a1 * gi;
    const float vi = v[i] * b2 + a2 * gi * gi;
    m[i] = mi;
    v[i] = vi;
    p[i] = std::min(std::max(p[i] - lr * (mi / c1) / (std::sqrt(vi / c2) + eps), lo), hi);
  }
}

// n contiguous elements, each updated where its mark is set and left as it was where not: a select by
// bits, not a branch, so that the loop vectorises (IEEE sqrt and division: the same bits as adam_run's).
// A mark is a byte (0 or 1) or a word (0 or all ones).
inline uint32_t select_word(uint8_t on) { return 0u - static_cast<uint32_t>(on); }
inline uint32_t select_word(uint32_t on) { return on; }

template <bool ZERO_GRAD, typename Mark>
void adam_masked(float* __restrict__ p, float* __restrict__ g, float* __restrict__ m, float* __restrict__ v,
                 const Mark* __restrict__ on, int64_t n, float b1, float b2, float a1, float a2, float c1,
                 float c2, float lr, float eps, float lo, float hi) {
  for (int64_t i = 0; i < n; ++i) {
    const uint32_t k = select_word(on[i]);
    const float gi = g[i];
    const float mi = m[i] * b1 + a1 * gi;
    const float vi = v[i] * b2 + a2 * gi * gi;
    const float pi = std::min(std::max(p[i] - lr * (mi / c1) / (std::sqrt(vi / c2) + eps), lo), hi);
    m[i] = float_of((bits_of(mi) & k) | (bits_of(m[i]) & ~k));
    v[i] = float_of((bits_of(vi) & k) | (bits_of(v[i]) & ~k));
    p[i] = float_of((bits_of(pi) & k) | (bits_of(p[i]) & ~k));
    if (ZERO_GRAD) g[i] = float_of(bits_of(gi) & ~k);
  }
}

constexpr int64_t ADAM_TILE = 64;  // rows per tile: one cache line of the row mask
}  // namespace

// Adam on the marked rows, in place; the same arithmetic, in the same order, as grid.RowAdam, each
// updated value then clamped to [lo, hi] (the rows a step did not move need no clamp). With
// zero_grad_rows the gradient is a persistent buffer (see grid.RowAdam): its rows are cleared
// once used, so that the next step's backward accumulates into zeros without touching all N rows.
void row_adam_update(torch::Tensor param, torch::Tensor grad, torch::Tensor m, torch::Tensor v, torch::Tensor mark,
                     double lr, double beta1, double beta2, double c1, double c2, double eps, bool zero_grad_rows,
                     double lo, double hi) {
  TORCH_CHECK(param.is_contiguous() && m.is_contiguous() && v.is_contiguous() && grad.is_contiguous(),
              "grid_ops: contiguous state");
  TORCH_CHECK(param.dim() == 2 && grad.sizes() == param.sizes() && m.sizes() == param.sizes() &&
                  v.sizes() == param.sizes() && mark.numel() == param.size(0) && mark.is_contiguous(),
              "grid_ops: Adam state, gradient and row mask must match the parameter");
  const int64_t N = param.size(0), C = param.size(1);
  float* p = param.data_ptr<float>();
  float* g = grad.data_ptr<float>();
  float* mm = m.data_ptr<float>();
  float* vv = v.data_ptr<float>();
  const bool* mk = mark.data_ptr<bool>();
  const float b1 = static_cast<float>(beta1), b2 = static_cast<float>(beta2);
  const float a1 = static_cast<float>(1.0 - beta1), a2 = static_cast<float>(1.0 - beta2);
  const float fc1 = static_cast<float>(c1), fc2 = static_cast<float>(c2);
  const float flr = static_cast<float>(lr), feps = static_cast<float>(eps);
  const float flo = static_cast<float>(lo), fhi = static_cast<float>(hi);
  const uint8_t* marks = reinterpret_cast<const uint8_t*>(mk);
  at::parallel_for(0, N, 4096, [&](int64_t begin, int64_t end) {
    if (C == 1 || C == 3) {
      // one channel (the density) or three (colour without view dependence): a run is a row or two, too
      // short for a vector loop, so the marked tiles are updated whole, the unmarked elements masked out
      // (one channel: 5.7 -> 3.1 ms at a fifth of 1.97 M rows; three: 12.3 -> ~9 ms). Three channels
      // spread each row's mark over its elements as a word, which the loop reads without a conversion.
      alignas(64) uint32_t words[ADAM_TILE * 3];
      for (int64_t r0 = begin; r0 < end; r0 += ADAM_TILE) {
        const int64_t r1 = std::min(r0 + ADAM_TILE, end), n = r1 - r0;
        uint8_t any = 0;
        for (int64_t r = r0; r < r1; ++r) any |= marks[r];
        if (!any) continue;
        float *pt = p + r0 * C, *gt = g + r0 * C, *mt = mm + r0 * C, *vt = vv + r0 * C;
        if (C == 1) {
          (zero_grad_rows ? adam_masked<true, uint8_t> : adam_masked<false, uint8_t>)(
              pt, gt, mt, vt, marks + r0, n, b1, b2, a1, a2, fc1, fc2, flr, feps, flo, fhi);
          continue;
        }
        for (int64_t r = 0; r < n; ++r) words[3 * r] = words[3 * r + 1] = words[3 * r + 2] = select_word(marks[r0 + r]);
        (zero_grad_rows ? adam_masked<true, uint32_t> : adam_masked<false, uint32_t>)(
            pt, gt, mt, vt, words, 3 * n, b1, b2, a1, a2, fc1, fc2, flr, feps, flo, fhi);
      }
      return;
    }
    int64_t r = begin;
    while (r < end) {
      if (!mk[r]) {
        ++r;
        continue;
      }
      // a run of marked rows is one contiguous stretch of elements: a loop without branches, which the
      // compiler vectorises (IEEE sqrt and division: the same bits as one element at a time)
      int64_t r1 = r + 1;
      while (r1 < end && mk[r1]) ++r1;
      adam_run(p + r * C, g + r * C, mm + r * C, vv + r * C, (r1 - r) * C, b1, b2, a1, a2, fc1, fc2, flr, feps, flo, fhi);
      if (zero_grad_rows) std::fill(g + r * C, g + r1 * C, 0.f);
      r = r1;
    }
  });
}

namespace {
// tv_add_rows on the rows [i0, i1) of the first axis, C channels (a template argument where it is one of
// the grid's usual widths, so that the channel loops unroll); neighbours in the order +x -x +y -y +z -z
template <int64_t CT>
void tv_slab(const float* __restrict__ g, float* __restrict__ out, const bool* __restrict__ mk, int64_t C_rt,
             const int64_t* res, float scale, int64_t i0, int64_t i1) {
  const int64_t C = CT > 0 ? CT : C_rt;
  const int64_t R0 = res[0], R1 = res[1], R2 = res[2];
  const int64_t sx = R1 * R2 * C, sy = R2 * C;
  float acc[32];
  std::vector<float> wide(CT > 0 ? 0 : C);
  float* a = CT > 0 ? acc : wide.data();
  for (int64_t i = i0; i < i1; ++i)
    for (int64_t j = 0; j < R1; ++j) {
      const int64_t row0 = (i * R1 + j) * R2;
      for (int64_t l = 0; l < R2; ++l) {
        if (!mk[row0 + l]) continue;
        const float* gv = g + (row0 + l) * C;
        for (int64_t c = 0; c < C; ++c) a[c] = 0.f;
        const bool has[6] = {i + 1 < R0, i > 0, j + 1 < R1, j > 0, l + 1 < R2, l > 0};
        const int64_t step[6] = {sx, -sx, sy, -sy, C, -C};
        for (int n = 0; n < 6; ++n) {
          if (!has[n]) continue;
          const float* gn = gv + step[n];
          for (int64_t c = 0; c < C; ++c) a[c] += gv[c] - gn[c];
        }
        float* o = out + (row0 + l) * C;
        for (int64_t c = 0; c < C; ++c) o[c] += scale * a[c];
      }
    }
}
}  // namespace

// Total variation on the marked rows (the ones the step's render read): each gets
// weight / M * sum over its 6 grid neighbours of (g_v - g_n), M the number of marked rows: the
// gradient of weight / (2M) * sum_v sum_n |g_v - g_n|^2 with the neighbours held, so that a step
// costs what the render touched (the dense autograd version reached every row). Per row, so the
// same bits on any number of threads. Returns M.
int64_t tv_add_rows(torch::Tensor grid, torch::Tensor grad, torch::Tensor mark, std::vector<int64_t> res,
                    double weight) {
  TORCH_CHECK(grid.is_contiguous() && grad.is_contiguous() && mark.is_contiguous(), "grid_ops: contiguous tv");
  TORCH_CHECK(res.size() == 3 && grid.size(0) == res[0] * res[1] * res[2] && mark.numel() == grid.size(0) &&
                  grad.sizes() == grid.sizes(), "grid_ops: tv shapes");
  const int64_t N = grid.size(0), C = grid.size(1);
  const float* g = grid.data_ptr<float>();
  float* out = grad.data_ptr<float>();
  const bool* mk = mark.data_ptr<bool>();
  const uint8_t* mb = reinterpret_cast<const uint8_t*>(mk);
  const int64_t M = at::parallel_reduce(
      0, N, 1 << 16, int64_t(0),
      [&](int64_t b, int64_t e, int64_t n) {
        for (int64_t r = b; r < e; ++r) n += mb[r];
        return n;
      },
      [](int64_t x, int64_t y) { return x + y; });
  if (M == 0 || weight == 0.0) return M;
  const float scale = static_cast<float>(weight / static_cast<double>(M));
  const int64_t rs[3] = {res[0], res[1], res[2]};
  // by slabs of the first axis: each row's sum is its own, in a fixed order, so the same bits on any
  // number of threads
  at::parallel_for(0, res[0], 1, [&](int64_t i0, int64_t i1) {
    switch (C) {
      case 1: tv_slab<1>(g, out, mk, C, rs, scale, i0, i1); break;
      case 3: tv_slab<3>(g, out, mk, C, rs, scale, i0, i1); break;
      case 12: tv_slab<12>(g, out, mk, C, rs, scale, i0, i1); break;
      case 27: tv_slab<27>(g, out, mk, C, rs, scale, i0, i1); break;
      default: tv_slab<0>(g, out, mk, C, rs, scale, i0, i1);
    }
  });
  return M;
}

// render_ops.cpp
torch::Tensor occupancy_blocks(torch::Tensor occupancy);
std::vector<torch::Tensor> render_forward(torch::Tensor density, torch::Tensor colour, torch::Tensor occupancy,
                                          torch::Tensor blocks, torch::Tensor rays_o, torch::Tensor rays_d, torch::Tensor near,
                                          torch::Tensor far, torch::Tensor jitter, std::vector<double> aabb,
                                          std::vector<int64_t> res, double shift, double voxel, double step,
                                          int64_t degree, double colour_thr, double t_term, bool terminate,
                                          int64_t max_samples, bool save);
std::vector<bool> render_backward(torch::Tensor grad_rgb, torch::Tensor grad_opacity, torch::Tensor grad_distortion,
                     torch::Tensor rays_d, torch::Tensor first, torch::Tensor count,
                     torch::Tensor base, torch::Tensor frac, torch::Tensor dsigmas, torch::Tensor Ts,
                     torch::Tensor ws, torch::Tensor crgb, torch::Tensor live, torch::Tensor ray, torch::Tensor ts,
                     std::vector<int64_t> res,
                     double voxel, double step, int64_t degree, torch::Tensor grad_density, torch::Tensor grad_colour,
                     torch::Tensor mark_density, torch::Tensor mark_colour);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("trilinear_forward", &trilinear_forward);
  mod.def("trilinear_backward_grid", &trilinear_backward_grid);
  mod.def("trilinear_backward_grid_into", &trilinear_backward_grid_into);
  mod.def("trilinear_backward_xyz", &trilinear_backward_xyz);
  mod.def("touched_rows", &touched_rows);
  mod.def("row_adam_update", &row_adam_update);
  mod.def("tv_add_rows", &tv_add_rows);
  mod.def("occupancy_blocks", &occupancy_blocks);
  mod.def("render_forward", &render_forward);
  mod.def("render_backward", &render_backward);
}
