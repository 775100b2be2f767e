// Cell lookup shared by the grid kernels: which 8 vertices a point in vertex coordinates reads, and
// with what trilinear weights, with the same clamping and corner order as stages/nerf/grid.py.
#pragma once

#include <cmath>
#include <cstdint>

namespace grid_common {

struct Cell {
  int64_t base;     // flat index of corner (0, 0, 0)
  float f[3];       // fractions inside the cell
};

// a cell has a far corner on every axis: fewer than 2 vertices would read past the grid's rows
inline bool resolution_ok(int64_t rx, int64_t ry, int64_t rz) { return rx >= 2 && ry >= 2 && rz >= 2; }

inline Cell locate(const float* x, int64_t rx, int64_t ry, int64_t rz) {
  const int64_t r[3] = {rx, ry, rz};
  const int64_t stride[3] = {ry * rz, rz, 1};
  Cell c;
  c.base = 0;
  for (int d = 0; d < 3; ++d) {
    const float hi = static_cast<float>(r[d] - 1);
    float v = x[d];
    v = v < 0.f ? 0.f : v;  // NaN stays NaN here and lands on corner 0 below, as in the torch path
    v = v > hi ? hi : v;
    float b = std::floor(v);
    const float bmax = r[d] >= 2 ? static_cast<float>(r[d] - 2) : 0.f;
    b = b > bmax ? bmax : b;
    if (!(b >= 0.f)) b = 0.f;
    c.f[d] = v - b;
    c.base += static_cast<int64_t>(b) * stride[d];
  }
  return c;
}

// corner k = 4 i + 2 j + l at offset (i, j, l), as grid.py orders them
inline void corner_weights(const Cell& c, float w[8]) {
  for (int k = 0; k < 8; ++k) {
    const int i = (k >> 2) & 1, j = (k >> 1) & 1, l = k & 1;
    const float wx = i ? c.f[0] : 1.f - c.f[0];
    const float wy = j ? c.f[1] : 1.f - c.f[1];
    const float wz = l ? c.f[2] : 1.f - c.f[2];
    w[k] = wx * wy * wz;
  }
}

inline void corner_offsets(int64_t ry, int64_t rz, int64_t off[8]) {
  for (int k = 0; k < 8; ++k) {
    const int i = (k >> 2) & 1, j = (k >> 1) & 1, l = k & 1;
    off[k] = i * ry * rz + j * rz + l;
  }
}

}  // namespace grid_common
