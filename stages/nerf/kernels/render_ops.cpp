// The grid field's whole render in one pass per ray, and its backward: march at a fixed step through
// the box, skip unoccupied cells (jumping whole 8^3 blocks of them, and reading no cell flag inside a
// block that is all occupied), read the density, composite front to back, read and shade the colour
// only where the weight is worth it, and stop once nothing behind can be seen. The torch path
// (stages/nerf/field.py, render_grid) does the same in ~60 tensor ops that each materialise an
// (R, K) or (M, ...) intermediate; it stays the reference (tests/test_kernels.py).
//
// Quadrature as in stages/nerf/render.py: tau_i = sigma_i * step, alpha_i = 1 - exp(-tau_i),
// T_i = prod_{j<i} (1 - alpha_j) = exp(-sum_{j<i} tau_j), w_i = T_i alpha_i, C = sum_live w_i c_i,
// O = sum_i w_i. The backward
// uses the closed forms
//     dC/dtau_i = T_{i+1} c_i [i live] - (C - C_{<=i}),   dO/dtau_i = T_{i+1} - (O - O_{<=i})
// with the partial sums in double, so no (R, K) cumsum is ever built. Any loss L = sum_i g_i w_i with
// g_i fixed has this form, dL/dtau_k = g_k T_{k+1} - sum_{i>k} g_i w_i; the distortion loss
// (render.distortion_loss, D = sum_ij w_i w_j |t_i - t_j| + step/3 sum_i w_i^2) is not linear in w,
// but its gradient is, at g_i = dD/dw_i = 2 sum_j w_j |t_i - t_j| + 2/3 step w_i, so it takes the
// same two passes over a ray.
//
// The gradient scatter is split by grid rows, not by rays: each thread walks every sample and writes
// only the rows of its own slice, so there are no atomics and a row's sum is taken in sample order
// whatever the thread count (the same bits on 1 or 16 cores).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "grid_common.h"

using grid_common::Cell;
using grid_common::corner_offsets;
using grid_common::corner_weights;
using grid_common::locate;

namespace {

constexpr float PF_DIST = 3.f;
constexpr int64_t BW_PF = 8;
constexpr float SH_C0 = 0.28209479177387814f;
constexpr float SH_C1 = 0.4886025119029199f;
constexpr float SH_C2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f,
                            -1.0925484305920792f, 0.5462742152960396f};

// as stages/nerf/sh.py
inline void sh_basis(const float* d, int degree, float* out) {
  const float x = d[0], y = d[1], z = d[2];
  out[0] = SH_C0;
  if (degree >= 1) {
    out[1] = -SH_C1 * y;
    out[2] = SH_C1 * z;
    out[3] = -SH_C1 * x;
  }
  if (degree >= 2) {
    out[4] = SH_C2[0] * x * y;
    out[5] = SH_C2[1] * y * z;
    out[6] = SH_C2[2] * (2 * z * z - x * x - y * y);
    out[7] = SH_C2[3] * x * z;
    out[8] = SH_C2[4] * (x * x - y * y);
  }
}

// torch's softplus (beta 1, threshold 20) and its derivative
inline float softplus(float x) { return x > 20.f ? x : std::log1p(std::exp(x)); }
inline float softplus_grad(float x) {
  if (x > 20.f) return 1.f;
  const float z = std::exp(x);
  return z / (z + 1.f);
}

struct Setup {
  float lo[3], hi[3], ext[3], to_grid[3], to_cell[3];
  int64_t res[3], cells[3];
  int64_t N;
  float shift, voxel, step, colour_thr, t_term;
  bool terminate;
  int64_t max_samples;
  int degree, K;
  const bool* occ;
  bool half_voxel_step;  // step = voxel / 2 (the default): opacity_of's fast path
  const uint8_t* blocks;  // per BLOCK^3 cells: none (0), some (1) or all (2) of them occupied
  int64_t nblocks[3];
};

// cells per block edge of the coarse occupancy the march jumps across
constexpr int64_t BLOCK = 8;

// entry and exit of one ray through the box, as render.ray_aabb then clipped to [near, far]
inline bool ray_box(const Setup& s, const float* o, const float* d, float near, float far, float& t0, float& t1) {
  const float inf = std::numeric_limits<float>::infinity();
  float tn = -inf, tf = inf;
  for (int a = 0; a < 3; ++a) {
    float lo, hi;
    if (d[a] == 0.f) {
      const bool inside = o[a] >= s.lo[a] && o[a] <= s.hi[a];
      lo = inside ? -inf : inf;
      hi = inside ? inf : -inf;
    } else {
      const float ta = (s.lo[a] - o[a]) / d[a], tb = (s.hi[a] - o[a]) / d[a];
      lo = std::min(ta, tb);
      hi = std::max(ta, tb);
    }
    tn = std::max(tn, lo);
    tf = std::min(tf, hi);
  }
  tn = std::max(tn, 0.f);
  if (!(tf > tn)) return false;
  t0 = std::max(tn, near);
  t1 = std::min(tf, far);
  return t1 > t0;
}

inline void cell_of(const Setup& s, const float* p, int64_t* c) {
  for (int a = 0; a < 3; ++a) {
    const float v = std::floor((p[a] - s.lo[a]) * s.to_cell[a]);
    int64_t i = std::isfinite(v) ? static_cast<int64_t>(v) : 0;
    i = std::max<int64_t>(i, 0);
    c[a] = std::min<int64_t>(i, s.cells[a] - 1);
  }
}

inline float sample_t(const Setup& s, float t0, float u, int64_t k) {
  return t0 + (static_cast<float>(k) + u) * s.step;
}

inline int64_t block_index(const Setup& s, const int64_t* c) {
  return ((c[0] / BLOCK) * s.nblocks[1] + c[1] / BLOCK) * s.nblocks[2] + c[2] / BLOCK;
}

// Whether sample k (at p) lies in an occupied cell. When its whole block is empty, k also moves on to
// the last sample still inside that block, so that the march's ++k lands on the first one past it.
// The jump is exact, not a bound: each axis's cell index is a monotone function of k (every float
// operation on the way is), so when sample j is in the same block as k, all samples between are too;
// j is checked with the same arithmetic before it is taken.
inline bool occupied_or_jump(const Setup& s, const float* o, const float* d, float t0, float u, int64_t& k,
                             const float* p) {
  int64_t c[3];
  cell_of(s, p, c);
  const int64_t b = block_index(s, c);
  const uint8_t state = s.blocks[b];
  if (state == 2) return true;
  if (state == 1) return s.occ[(c[0] * s.cells[1] + c[1]) * s.cells[2] + c[2]];
  // where the ray leaves the block: beyond an outer block's far side every position clamps into it
  double t_exit = std::numeric_limits<double>::infinity();
  for (int a = 0; a < 3; ++a) {
    const int64_t ba = c[a] / BLOCK;
    double bound;
    if (d[a] > 0.f && (ba + 1) * BLOCK < s.cells[a]) bound = static_cast<double>((ba + 1) * BLOCK);
    else if (d[a] < 0.f && ba > 0) bound = static_cast<double>(ba * BLOCK);
    else continue;
    const double x = static_cast<double>(s.lo[a]) + bound / static_cast<double>(s.to_cell[a]);
    t_exit = std::min(t_exit, (x - static_cast<double>(o[a])) / static_cast<double>(d[a]));
  }
  double kk = std::ceil((t_exit - static_cast<double>(t0)) / static_cast<double>(s.step) - u) - 1.0;
  kk = std::min(kk, static_cast<double>(s.max_samples - 1));  // no further than the march may go
  for (int tries = 0; tries < 2 && kk > static_cast<double>(k); ++tries, kk -= 1.0) {
    const int64_t j = static_cast<int64_t>(kk);
    const float tj = sample_t(s, t0, u, j);
    const float pj[3] = {o[0] + tj * d[0], o[1] + tj * d[1], o[2] + tj * d[2]};
    int64_t cj[3];
    cell_of(s, pj, cj);
    if (block_index(s, cj) == b) {
      k = j;
      return false;
    }
  }
  return false;
}

inline void grid_coords(const Setup& s, const float* p, float* g) {
  for (int a = 0; a < 3; ++a) g[a] = (p[a] - s.lo[a]) * s.to_grid[a];
}

Setup make_setup(const torch::Tensor& density, const torch::Tensor& colour, const torch::Tensor& occupancy,
                 const std::vector<double>& aabb, const std::vector<int64_t>& res, double shift, double voxel,
                 double step, int64_t degree, double colour_thr, double t_term, bool terminate,
                 int64_t max_samples) {
  TORCH_CHECK(aabb.size() == 6 && res.size() == 3, "render_ops: aabb has 6 values, res 3");
  TORCH_CHECK(grid_common::resolution_ok(res[0], res[1], res[2]), "render_ops: at least 2 vertices on every axis");
  TORCH_CHECK(density.scalar_type() == torch::kFloat32 && colour.scalar_type() == torch::kFloat32,
              "render_ops: float32 grids only");
  TORCH_CHECK(occupancy.scalar_type() == torch::kBool && occupancy.is_contiguous() && occupancy.dim() == 3,
              "render_ops: a contiguous bool occupancy grid");
  Setup s;
  s.N = res[0] * res[1] * res[2];
  TORCH_CHECK(density.size(0) == s.N && density.size(1) == 1 && colour.size(0) == s.N,
              "render_ops: grid rows do not match the resolution");
  for (int a = 0; a < 3; ++a) {
    s.lo[a] = static_cast<float>(aabb[a]);
    s.hi[a] = static_cast<float>(aabb[3 + a]);
    s.ext[a] = s.hi[a] - s.lo[a];
    s.res[a] = res[a];
    s.cells[a] = occupancy.size(a);
    s.to_grid[a] = static_cast<float>(res[a] - 1) / s.ext[a];
    s.to_cell[a] = static_cast<float>(s.cells[a]) / s.ext[a];
  }
  s.shift = static_cast<float>(shift);
  s.voxel = static_cast<float>(voxel);
  s.step = static_cast<float>(step);
  s.half_voxel_step = s.step == 0.5f * s.voxel;
  s.colour_thr = static_cast<float>(colour_thr);
  s.t_term = static_cast<float>(t_term);
  s.terminate = terminate;
  s.max_samples = max_samples;
  TORCH_CHECK(degree >= 0 && degree <= 2, "render_ops: SH degree 0 to 2 (the per-sample buffers hold 27 "
              "coefficients); got ", degree);
  s.degree = static_cast<int>(degree);
  s.K = (s.degree + 1) * (s.degree + 1);
  TORCH_CHECK(colour.size(1) == 3 * s.K, "render_ops: colour grid has 3 (degree + 1)^2 channels");
  s.occ = occupancy.data_ptr<bool>();
  return s;
}

// One step's opacity from the shifted raw density x (sigma = softplus(x) / voxel, tau = sigma step):
// alpha = 1 - exp(-tau), keep = exp(-tau), dsigma = d softplus / dx (0 where tau was clamped).
struct Opacity {
  float alpha, keep, dsigma;
};

inline float step_tau(const Setup& s, float x) {
  float tau = softplus(x) / s.voxel * s.step;
  if (std::isnan(tau)) tau = 0.f;
  if (std::isinf(tau)) tau = 1e10f;
  return tau;
}

inline Opacity opacity_of(const Setup& s, float x) {
  Opacity op;
  if (s.half_voxel_step && x <= 20.f) {  // (false for a NaN x)
    // at half a voxel, exp(-tau) = (1 + e^x)^(-1/2): one exponential and a square root instead of
    // log1p, expm1 and exp; alpha = z / (r (r + 1)) loses nothing to cancellation where z is small
    const float z = std::exp(x);
    const float r = std::sqrt(1.f + z);
    op.alpha = z / (r * (r + 1.f));
    op.keep = 1.f / r;
    op.dsigma = z / (z + 1.f);
    return op;
  }
  const float tau = step_tau(s, x);
  op.alpha = -std::expm1(-tau);
  op.keep = std::exp(-tau);
  op.dsigma = tau >= 1e10f ? 0.f : softplus_grad(x);  // no gradient through the clamp
  return op;
}

// The coarse occupancy, per BLOCK^3 cells: 0 where none of them is occupied, 2 where all are (the march
// then needs no cell lookup: the cells' flags are a grid several times larger than a core's cache), 1 else.
void fill_blocks(const bool* occ, const int64_t* cells, const int64_t* nblocks, uint8_t* bl) {
  const int64_t nb1 = nblocks[1], nb2 = nblocks[2];
  const int64_t c0 = cells[0], c1 = cells[1], c2 = cells[2];
  // one block slab per task: no two tasks write the same flag
  at::parallel_for(0, nblocks[0], 1, [&](int64_t b, int64_t e) {
    std::vector<int32_t> count(nb1 * nb2);
    for (int64_t bx = b; bx < e; ++bx) {
      std::fill(count.begin(), count.end(), 0);
      const int64_t i1 = std::min((bx + 1) * BLOCK, c0);
      for (int64_t i = bx * BLOCK; i < i1; ++i)
        for (int64_t j = 0; j < c1; ++j) {
          const bool* row = occ + (i * c1 + j) * c2;
          int32_t* crow = count.data() + (j / BLOCK) * nb2;
          for (int64_t l = 0; l < c2; ++l) crow[l / BLOCK] += row[l];
        }
      for (int64_t by = 0; by < nb1; ++by)
        for (int64_t bz = 0; bz < nb2; ++bz) {
          const int64_t n_cells = (i1 - bx * BLOCK) * (std::min((by + 1) * BLOCK, c1) - by * BLOCK) *
                                  (std::min((bz + 1) * BLOCK, c2) - bz * BLOCK);
          const int32_t n = count[by * nb2 + bz];
          bl[(bx * nb1 + by) * nb2 + bz] = n == 0 ? 0 : (n == n_cells ? 2 : 1);
        }
    }
  });
}

// s.blocks from a tensor the caller built with occupancy_blocks for this occupancy (it changes only when
// the occupancy does, so the trainer builds it once per update, not once per step), or built here
void use_blocks(Setup& s, const torch::Tensor& given, std::vector<uint8_t>& own) {
  for (int a = 0; a < 3; ++a) s.nblocks[a] = (s.cells[a] + BLOCK - 1) / BLOCK;
  if (given.numel() > 0) {
    TORCH_CHECK(given.scalar_type() == torch::kUInt8 && given.is_contiguous() && given.dim() == 3 &&
                    given.size(0) == s.nblocks[0] && given.size(1) == s.nblocks[1] && given.size(2) == s.nblocks[2],
                "render_ops: the coarse occupancy does not match the occupancy grid (build it with occupancy_blocks)");
    s.blocks = given.data_ptr<uint8_t>();
    return;
  }
  own.assign(s.nblocks[0] * s.nblocks[1] * s.nblocks[2], 0);
  fill_blocks(s.occ, s.cells, s.nblocks, own.data());
  s.blocks = own.data();
}

// The samples one ray marches through in occupied cells (an upper bound on what it evaluates).
int64_t count_samples(const Setup& s, const float* o, const float* d, float near, float far, float u) {
  float t0, t1;
  if (!ray_box(s, o, d, near, far, t0, t1)) return 0;
  int64_t n = 0;
  for (int64_t k = 0; k < s.max_samples; ++k) {
    const float t = sample_t(s, t0, u, k);
    if (!(t < t1)) break;
    const float p[3] = {o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]};
    n += occupied_or_jump(s, o, d, t0, u, k, p);
  }
  return n;
}

// What the march reads, and where it writes (per ray; per sample slot with SAVE).
struct MarchIn {
  const float *O, *D, *NR, *FR, *J;  // J: per-ray jitter, or null for the pixel's centre
  const float *dens, *col;
  const int64_t* fs;  // first slot per ray (R + 1)
};
struct MarchOut {
  int64_t* pb;
  float *pf, *pds, *pT, *pw, *pc, *pt;
  bool* pl;
  int64_t* pr;
  float *out_rgb, *out_op, *out_de, *out_dm, *out_dist;
  int64_t* cnt;
};

// Rays [b, e) marched and composited. K (SH coefficients per channel) and SAVE are template arguments
// so that the colour loops unroll and the unused stores go; the setup and the pointers are this
// function's own copies, which the byte stores (which may alias anything) cannot make it reload.
template <int K, bool SAVE>
void march_rays(const Setup s, const MarchIn in, const MarchOut out, const int64_t* off8, int64_t b, int64_t e,
                int64_t& n_samples, int64_t& n_colour) {
  constexpr int C3 = 3 * K;
  constexpr int DEGREE = K == 1 ? 0 : (K == 4 ? 1 : 2);
  const float* __restrict__ O = in.O;
  const float* __restrict__ D = in.D;
  const float* __restrict__ NR = in.NR;
  const float* __restrict__ FR = in.FR;
  const float* __restrict__ J = in.J;
  const float* __restrict__ dens = in.dens;
  const float* __restrict__ col = in.col;
  const int64_t* __restrict__ fs = in.fs;
  int64_t* __restrict__ pb = out.pb;
  float* __restrict__ pf = out.pf;
  float* __restrict__ pds = out.pds;
  float* __restrict__ pT = out.pT;
  float* __restrict__ pw = out.pw;
  float* __restrict__ pc = out.pc;
  float* __restrict__ pt = out.pt;
  bool* __restrict__ pl = out.pl;
  int64_t* __restrict__ pr = out.pr;
  float* __restrict__ out_rgb = out.out_rgb;
  float* __restrict__ out_op = out.out_op;
  float* __restrict__ out_de = out.out_de;
  float* __restrict__ out_dm = out.out_dm;
  float* __restrict__ out_dist = out.out_dist;
  int64_t* __restrict__ cnt = out.cnt;
  int64_t off[8];
  for (int c = 0; c < 8; ++c) off[c] = off8[c];
  float w8[8], basis[9], coef[27];
  for (int64_t r = b; r < e; ++r) {
    const float* o = O + 3 * r;
    const float* d = D + 3 * r;
    float t0, t1;
    if (!ray_box(s, o, d, NR[r], FR[r], t0, t1)) continue;
    const float u = J ? J[r] : 0.5f;
    sh_basis(d, DEGREE, basis);
    double T_run = 1.0;  // the product of (1 - alpha) so far, in double: many steps lose no precision
    float T = 1.f;
    float acc_rgb[3] = {0.f, 0.f, 0.f}, acc_w = 0.f, acc_wt = 0.f, t_median = 0.f;
    bool crossed = false;
    double dist = 0.0, w_before = 0.0, wt_before = 0.0;  // the distortion and its exclusive sums (SAVE)
    int64_t slot = SAVE ? fs[r] : 0, n = 0, ncol = 0;
    for (int64_t k = 0; k < s.max_samples; ++k) {
      const float t = sample_t(s, t0, u, k);
      if (!(t < t1)) break;
      const float p[3] = {o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]};
      if (!occupied_or_jump(s, o, d, t0, u, k, p)) continue;
      // count_samples walked the same samples; this keeps a disagreement from writing past the ray's
      // slots (the neighbour's, or past the buffer for the last ray)
      if (SAVE && slot >= fs[r + 1]) break;
      float g[3];
      grid_coords(s, p, g);
      const Cell cell = locate(g, s.res[0], s.res[1], s.res[2]);
      {
        // the reads are memory-bound (the grids are far larger than the caches): ask for the corners
        // PF_DIST steps ahead now, so that they arrive while this sample's exponentials are computed
        const float tn = t + PF_DIST * s.step;
        const float pn[3] = {o[0] + tn * d[0], o[1] + tn * d[1], o[2] + tn * d[2]};
        float gn[3];
        grid_coords(s, pn, gn);
        const int64_t bn = locate(gn, s.res[0], s.res[1], s.res[2]).base;
        for (int c = 0; c < 8; c += 2) {
          __builtin_prefetch(dens + bn + off[c]);
          __builtin_prefetch(col + (bn + off[c]) * C3);
        }
      }
      corner_weights(cell, w8);
      float raw = 0.f;
      for (int c = 0; c < 8; ++c) raw += w8[c] * dens[cell.base + off[c]];
      const float x = raw + s.shift;
      const Opacity op = opacity_of(s, x);
      const float w = T * op.alpha;
      acc_w += w;
      acc_wt += w * t;
      if (!crossed && acc_w >= 0.5f) {
        // render.median_depth: inside this interval the weight so far is 1 - T exp(-sigma s)
        crossed = true;
        const float frac = std::log(std::max(T / 0.5f, 1.f)) / std::max(step_tau(s, x), 1e-12f);
        t_median = (t - 0.5f * s.step) + s.step * std::min(std::max(frac, 0.f), 1.f);
      }
      const bool is_live = w > s.colour_thr && T > s.t_term;
      float c3[3] = {0.f, 0.f, 0.f};
      if (is_live) {
        for (int j = 0; j < C3; ++j) coef[j] = 0.f;
        for (int c = 0; c < 8; ++c) {
          const float* gr = col + (cell.base + off[c]) * C3;
          for (int j = 0; j < C3; ++j) coef[j] += w8[c] * gr[j];
        }
        for (int ch = 0; ch < 3; ++ch) {
          float logit = 0.f;
          for (int j = 0; j < K; ++j) logit += coef[ch * K + j] * basis[j];
          c3[ch] = 1.f / (1.f + std::exp(-logit));
          acc_rgb[ch] += w * c3[ch];
        }
        ++ncol;
      }
      if (SAVE) {
        dist += 2.0 * w * (t * w_before - wt_before) + static_cast<double>(w) * w * s.step / 3.0;
        w_before += w;
        wt_before += static_cast<double>(w) * t;
        pt[slot] = t;
        pb[slot] = cell.base;
        for (int a = 0; a < 3; ++a) pf[3 * slot + a] = cell.f[a];
        pds[slot] = op.dsigma;
        pT[slot] = T;
        pw[slot] = w;
        for (int ch = 0; ch < 3; ++ch) pc[3 * slot + ch] = c3[ch];
        pl[slot] = is_live;
        pr[slot] = r;
        ++slot;
      }
      ++n;
      // behind this, T < t_term: no sample could be live, and the opacity they add is below t_term
      T_run *= op.keep;
      T = static_cast<float>(T_run);
      if (s.terminate && T < s.t_term) break;
    }
    for (int ch = 0; ch < 3; ++ch) out_rgb[3 * r + ch] = acc_rgb[ch];
    out_op[r] = acc_w;
    out_de[r] = acc_w > 1e-10f ? acc_wt / acc_w : 0.f;
    out_dm[r] = t_median;
    if (SAVE) out_dist[r] = static_cast<float>(dist);
    cnt[r] = n;
    n_samples += n;
    n_colour += ncol;
  }
}

}  // namespace

// The coarse occupancy render_forward jumps across: (ceil(cx/8), ceil(cy/8), ceil(cz/8)) uint8, per 8^3
// cells 0 (none occupied), 1 (some) or 2 (all).
torch::Tensor occupancy_blocks(torch::Tensor occupancy) {
  TORCH_CHECK(occupancy.scalar_type() == torch::kBool && occupancy.is_contiguous() && occupancy.dim() == 3,
              "render_ops: a contiguous bool occupancy grid");
  int64_t cells[3], nb[3];
  for (int a = 0; a < 3; ++a) {
    cells[a] = occupancy.size(a);
    nb[a] = (cells[a] + BLOCK - 1) / BLOCK;
  }
  auto out = torch::zeros({nb[0], nb[1], nb[2]}, occupancy.options().dtype(torch::kUInt8));
  fill_blocks(occupancy.data_ptr<bool>(), cells, nb, out.data_ptr<uint8_t>());
  return out;
}

// rgb (R,3) without background, opacity (R,), stats [samples, colour samples], the expected and median
// depth (R,) (0 where the ray gathered no weight / never reached half), the distortion loss (R,; with
// save, else 0), and, with save, what the backward needs: per ray its first sample slot (R+1) and sample
// count (R); per slot the cell, the softplus slope at its raw density, T, the colour (where live), the
// ray and the distance t.
std::vector<torch::Tensor> render_forward(torch::Tensor density, torch::Tensor colour, torch::Tensor occupancy,
                                          torch::Tensor blocks, torch::Tensor rays_o, torch::Tensor rays_d, torch::Tensor near,
                                          torch::Tensor far, torch::Tensor jitter, std::vector<double> aabb,
                                          std::vector<int64_t> res, double shift, double voxel, double step,
                                          int64_t degree, double colour_thr, double t_term, bool terminate,
                                          int64_t max_samples, bool save) {
  density = density.contiguous();
  colour = colour.contiguous();
  rays_o = rays_o.contiguous();
  rays_d = rays_d.contiguous();
  near = near.contiguous();
  far = far.contiguous();
  Setup s = make_setup(density, colour, occupancy, aabb, res, shift, voxel, step, degree, colour_thr, t_term,
                       terminate, max_samples);
  std::vector<uint8_t> own_blocks;
  use_blocks(s, blocks, own_blocks);
  const int64_t R = rays_o.size(0);
  TORCH_CHECK(rays_o.dim() == 2 && rays_o.size(1) == 3 && rays_d.sizes() == rays_o.sizes() && near.numel() == R &&
                  far.numel() == R, "render_ops: rays_o, rays_d (R,3) and near, far (R,)");
  const float* O = rays_o.data_ptr<float>();
  const float* D = rays_d.data_ptr<float>();
  const float* NR = near.data_ptr<float>();
  const float* FR = far.data_ptr<float>();
  const bool has_jitter = jitter.numel() == R;
  if (has_jitter) jitter = jitter.contiguous();
  const float* J = has_jitter ? jitter.data_ptr<float>() : nullptr;
  const float* dens = density.data_ptr<float>();
  const float* col = colour.data_ptr<float>();
  const int64_t C3 = 3 * s.K;

  auto f32 = rays_o.options();
  auto i64 = f32.dtype(torch::kInt64);
  auto rgb = torch::zeros({R, 3}, f32);
  auto opacity = torch::zeros({R}, f32);
  auto depth_expected = torch::zeros({R}, f32);
  auto depth_median = torch::zeros({R}, f32);
  auto distortion = torch::zeros({R}, f32);
  auto first = torch::zeros({R + 1}, i64);
  auto count = torch::zeros({R}, i64);
  int64_t* fs = first.data_ptr<int64_t>();
  if (save) {
    at::parallel_for(0, R, 256, [&](int64_t b, int64_t e) {
      for (int64_t r = b; r < e; ++r)
        fs[r + 1] = count_samples(s, O + 3 * r, D + 3 * r, NR[r], FR[r], has_jitter ? J[r] : 0.5f);
    });
    for (int64_t r = 0; r < R; ++r) fs[r + 1] += fs[r];
  }
  const int64_t M = save ? fs[R] : 0;
  auto base = torch::full({M}, -1, i64);  // -1: a slot a terminated ray left unused (the scatter skips it)
  auto frac = torch::empty({M, 3}, f32);
  auto dsigmas = torch::empty({M}, f32);
  auto Ts = torch::empty({M}, f32);
  auto ws = torch::empty({M}, f32);
  auto crgb = torch::empty({M, 3}, f32);
  auto live = torch::empty({M}, f32.dtype(torch::kBool));
  auto ray = torch::empty({M}, i64);
  auto ts = torch::empty({M}, f32);
  int64_t* pb = base.data_ptr<int64_t>();
  float* pf = frac.data_ptr<float>();
  float* pds = dsigmas.data_ptr<float>();
  float* pT = Ts.data_ptr<float>();
  float* pw = ws.data_ptr<float>();
  float* pc = crgb.data_ptr<float>();
  bool* pl = live.data_ptr<bool>();
  int64_t* pr = ray.data_ptr<int64_t>();
  float* pt = ts.data_ptr<float>();
  float* out_rgb = rgb.data_ptr<float>();
  float* out_op = opacity.data_ptr<float>();
  float* out_de = depth_expected.data_ptr<float>();
  float* out_dm = depth_median.data_ptr<float>();
  int64_t* cnt = count.data_ptr<int64_t>();

  int64_t off[8];
  corner_offsets(s.res[1], s.res[2], off);
  const int nthreads = at::get_num_threads();
  std::vector<int64_t> n_samples(nthreads + 1, 0), n_colour(nthreads + 1, 0);
  const MarchIn in{O, D, NR, FR, J, dens, col, fs};
  const MarchOut out{pb,     pf,     pds,    pT,     pw,     pc, pt, pl, pr, out_rgb, out_op, out_de, out_dm,
                     distortion.data_ptr<float>(), cnt};
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    const int tid = at::get_thread_num();
    int64_t ns = 0, nc = 0;
    if (s.degree == 0) (save ? march_rays<1, true> : march_rays<1, false>)(s, in, out, off, b, e, ns, nc);
    else if (s.degree == 1) (save ? march_rays<4, true> : march_rays<4, false>)(s, in, out, off, b, e, ns, nc);
    else (save ? march_rays<9, true> : march_rays<9, false>)(s, in, out, off, b, e, ns, nc);
    n_samples[tid] += ns;
    n_colour[tid] += nc;
  });
  int64_t total = 0, total_c = 0;
  for (int i = 0; i < nthreads; ++i) {
    total += n_samples[i];
    total_c += n_colour[i];
  }
  auto stats = torch::tensor({total, total_c}, i64);
  return {rgb, opacity, stats, depth_expected, depth_median, distortion, first, count, base, frac, dsigmas, Ts, ws,
          crgb, live, ray, ts};
}

namespace {

// What the backward's scatter reads per sample, and the buffers it writes.
struct ScatterIn {
  const int64_t* base;
  const float* frac;
  const bool* live;
  const int64_t* ray;
  const float* dirs;
  const float* g_raw;
  const float* g_logit;
  int64_t M;
};
struct ScatterOut {
  float* grad_density;
  float* grad_colour;
  bool* mark_density;
  bool* mark_colour;
};

// Every sample's gradient into the grid rows [lo, hi), in sample order. K (SH coefficients per channel)
// is a template argument so that the per-corner loops unroll; the pointers are this function's own
// values, which the mark stores (bytes, which may alias anything) cannot make the compiler reload.
template <int K>
void scatter_rows(const ScatterIn in, const ScatterOut out, const int64_t* off8, int64_t lo, int64_t hi, bool& bad_d_out,
                  bool& bad_c_out) {
  constexpr int64_t C3 = 3 * K;
  const int64_t* __restrict__ pb = in.base;
  const float* __restrict__ pf = in.frac;
  const bool* __restrict__ pl = in.live;
  const int64_t* __restrict__ pr = in.ray;
  const float* __restrict__ g_raw = in.g_raw;
  const float* __restrict__ g_logit = in.g_logit;
  float* __restrict__ gd = out.grad_density;
  float* __restrict__ gcol = out.grad_colour;
  bool* __restrict__ md = out.mark_density;
  bool* __restrict__ mc = out.mark_colour;
  const int64_t M = in.M;
  int64_t off[8];
  for (int c = 0; c < 8; ++c) off[c] = off8[c];
  const int64_t span = off[7];
  bool bad_d = false, bad_c = false;
  float w8[8], basis[9];
  for (int64_t i = 0; i < M; ++i) {
    if (i + BW_PF < M) {
      // the gradient rows are read-modify-written at random: ask for a later sample's rows now
      const int64_t bp = pb[i + BW_PF];
      if (bp >= 0 && bp + span >= lo && bp < hi) {
        const bool lv = pl[i + BW_PF];
        for (int c = 0; c < 8; c += 2) {
          __builtin_prefetch(gd + bp + off[c], 1);
          if (lv) __builtin_prefetch(gcol + (bp + off[c]) * C3, 1);
        }
      }
    }
    const int64_t b0 = pb[i];
    if (b0 < 0 || b0 + span < lo || b0 >= hi) continue;
    Cell cell;
    cell.base = b0;
    for (int a = 0; a < 3; ++a) cell.f[a] = pf[3 * i + a];
    corner_weights(cell, w8);
    const bool is_live = pl[i];
    if (is_live) sh_basis(in.dirs + 3 * pr[i], K == 1 ? 0 : (K == 4 ? 1 : 2), basis);
    const float gr_i = g_raw[i];
    const float gl3[3] = {g_logit[3 * i], g_logit[3 * i + 1], g_logit[3 * i + 2]};
    for (int c = 0; c < 8; ++c) {
      const int64_t row = b0 + off[c];
      if (row < lo || row >= hi) continue;
      const float v = gd[row] + w8[c] * gr_i;
      gd[row] = v;
      bad_d |= !std::isfinite(v);
      md[row] = true;
      if (!is_live) continue;
      mc[row] = true;
      float* gr = gcol + row * C3;
      for (int ch = 0; ch < 3; ++ch) {
        const float gl = w8[c] * gl3[ch];
        for (int j = 0; j < K; ++j) {
          const float u = gr[ch * K + j] + gl * basis[j];
          gr[ch * K + j] = u;
          bad_c |= !std::isfinite(u);
        }
      }
    }
  }
  bad_d_out = bad_d;
  bad_c_out = bad_c;
}

}  // namespace

// Gradients of a loss on (rgb, opacity, distortion; grad_distortion empty where it has none) into the density (N,1) and colour (N,3K) gradient buffers
// (accumulated), and the rows the forward read set in the two (N,) masks. Returns whether every row it
// wrote is finite in each buffer (checked as it writes: a non-finite sum stays non-finite), so that the
// optimiser need not scan the rows again.
std::vector<bool> render_backward(torch::Tensor grad_rgb, torch::Tensor grad_opacity, torch::Tensor grad_distortion,
                     torch::Tensor rays_d, torch::Tensor first, torch::Tensor count,
                     torch::Tensor base, torch::Tensor frac, torch::Tensor dsigmas, torch::Tensor Ts,
                     torch::Tensor ws, torch::Tensor crgb, torch::Tensor live, torch::Tensor ray, torch::Tensor ts,
                     std::vector<int64_t> res,
                     double voxel, double step, int64_t degree, torch::Tensor grad_density, torch::Tensor grad_colour,
                     torch::Tensor mark_density, torch::Tensor mark_colour) {
  grad_rgb = grad_rgb.contiguous();
  grad_opacity = grad_opacity.contiguous();
  rays_d = rays_d.contiguous();
  TORCH_CHECK(grad_density.is_contiguous() && grad_colour.is_contiguous() && mark_density.is_contiguous() &&
                  mark_colour.is_contiguous(),
              "render_ops: contiguous gradient buffers");
  const int64_t R = count.size(0), M = base.size(0);
  const bool has_dist = grad_distortion.numel() > 0;
  if (has_dist) grad_distortion = grad_distortion.contiguous();
  TORCH_CHECK(!has_dist || grad_distortion.numel() == R, "render_ops: grad_distortion (R,) or empty");
  TORCH_CHECK(ts.numel() == M && ws.numel() == M && Ts.numel() == M, "render_ops: saved samples do not match");
  const int K = static_cast<int>((degree + 1) * (degree + 1));
  const int64_t C3 = 3 * K, N = res[0] * res[1] * res[2];
  TORCH_CHECK(grad_density.size(0) == N && grad_colour.size(0) == N && grad_colour.size(1) == C3,
              "render_ops: gradient buffers do not match the grid");
  const float* gC = grad_rgb.data_ptr<float>();
  const float* gO = grad_opacity.data_ptr<float>();
  const float* D = rays_d.data_ptr<float>();
  const int64_t* fs = first.data_ptr<int64_t>();
  const int64_t* cnt = count.data_ptr<int64_t>();
  const int64_t* pb = base.data_ptr<int64_t>();
  const float* pf = frac.data_ptr<float>();
  const float* pds = dsigmas.data_ptr<float>();
  const float* pT = Ts.data_ptr<float>();
  const float* pw = ws.data_ptr<float>();
  const float* pc = crgb.data_ptr<float>();
  const bool* pl = live.data_ptr<bool>();
  const int64_t* pr = ray.data_ptr<int64_t>();
  const float* ptt = ts.data_ptr<float>();
  const float* gDist = has_dist ? grad_distortion.data_ptr<float>() : nullptr;
  const float fstep = static_cast<float>(step), fvoxel = static_cast<float>(voxel);

  // per slot: d loss / d raw density, and d loss / d colour logit (3)
  std::vector<float> g_raw(M, 0.f), g_logit(3 * M, 0.f);
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    std::vector<double> g_w;  // this ray's dD/dw_i (distortion)
    for (int64_t r = b; r < e; ++r) {
      const int64_t s0 = fs[r], n = cnt[r];
      if (n == 0) continue;
      double C[3] = {0, 0, 0}, Otot = 0, WTtot = 0;
      for (int64_t i = s0; i < s0 + n; ++i) {
        const double w = pw[i];
        Otot += w;
        WTtot += w * ptt[i];
        if (pl[i])
          for (int ch = 0; ch < 3; ++ch) C[ch] += w * pc[3 * i + ch];
      }
      const double gd_r = gDist ? gDist[r] : 0.0;
      double G = 0;  // sum_i g_i w_i
      if (gd_r != 0.0) {
        // sum_j w_j |t_i - t_j| = t_i W_<i - S_<i + (S_>i - t_i W_>i), S the sums of w t
        g_w.resize(n);
        double Wb = 0, Sb = 0;
        for (int64_t i = s0; i < s0 + n; ++i) {
          const double w = pw[i], t = ptt[i];
          const double Wa = Otot - Wb - w, Sa = WTtot - Sb - w * t;
          const double g = 2.0 * (t * Wb - Sb + Sa - t * Wa) + 2.0 / 3.0 * step * w;
          g_w[i - s0] = g;
          G += g * w;
          Wb += w;
          Sb += w * t;
        }
      }
      const float gc[3] = {gC[3 * r], gC[3 * r + 1], gC[3 * r + 2]};
      const float go = gO[r];
      double Cle[3] = {0, 0, 0}, Ole = 0, Gle = 0;
      for (int64_t i = s0; i < s0 + n; ++i) {
        const float w = pw[i];
        const double T_next = std::max(0.0, static_cast<double>(pT[i]) - w);  // T_i (1 - alpha_i)
        Ole += w;
        double g_tau = go * (T_next - (Otot - Ole));
        if (gd_r != 0.0) {
          const double g = g_w[i - s0];
          Gle += g * w;
          g_tau += gd_r * (T_next * g - (G - Gle));
        }
        if (pl[i]) {
          for (int ch = 0; ch < 3; ++ch) {
            const double c = pc[3 * i + ch];
            Cle[ch] += w * c;
            g_tau += gc[ch] * (T_next * c - (C[ch] - Cle[ch]));
            g_logit[3 * i + ch] = gc[ch] * w * static_cast<float>(c * (1.0 - c));
          }
        } else {
          for (int ch = 0; ch < 3; ++ch) g_tau -= gc[ch] * (C[ch] - Cle[ch]);
        }
        g_raw[i] = static_cast<float>(g_tau) * fstep * pds[i] / fvoxel;
      }
    }
  });

  float* gd = grad_density.data_ptr<float>();
  float* gcol = grad_colour.data_ptr<float>();
  bool* md = mark_density.data_ptr<bool>();
  bool* mc = mark_colour.data_ptr<bool>();
  int64_t off[8];
  corner_offsets(res[1], res[2], off);
  const int parts = std::max(1, at::get_num_threads());
  std::vector<char> bad_density(parts, 0), bad_colour(parts, 0);
  const ScatterIn in{pb, pf, pl, pr, D, g_raw.data(), g_logit.data(), M};
  const ScatterOut out{gd, gcol, md, mc};
  at::parallel_for(0, parts, 1, [&](int64_t b, int64_t e) {
    for (int64_t part = b; part < e; ++part) {
      const int64_t lo = N * part / parts, hi = N * (part + 1) / parts;
      bool bad_d = false, bad_c = false;
      if (degree == 0) scatter_rows<1>(in, out, off, lo, hi, bad_d, bad_c);
      else if (degree == 1) scatter_rows<4>(in, out, off, lo, hi, bad_d, bad_c);
      else scatter_rows<9>(in, out, off, lo, hi, bad_d, bad_c);
      bad_density[part] = bad_d;
      bad_colour[part] = bad_c;
    }
  });
  bool finite_density = true, finite_colour = true;
  for (int i = 0; i < parts; ++i) {
    finite_density = finite_density && !bad_density[i];
    finite_colour = finite_colour && !bad_colour[i];
  }
  return {finite_density, finite_colour};
}
