// Coverage and depth test of invrender.ops.raster's hard rasterizer (which documents the
// rules): the screen-space primitives' edge functions, set up there per primitive, are
// evaluated at every candidate pixel centre of every row the primitive spans, in the
// same float64 expressions as the PyTorch path (built with -ffp-contract=off, so no
// fused multiply-add changes a rounding), and the covered pixels are depth-tested into
// the buffers: the smallest NDC z wins, the lowest face id among equal z. Serial: the
// result does not depend on the order of the primitives. Compiled with
// texture_kernel.cpp into one extension (texture_kernel.py builds and loads it).

#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <ATen/Parallel.h>
#include <limits>
#include <vector>

namespace {

inline void check(const torch::Tensor& t, const char* name, torch::ScalarType dtype, int64_t n) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == dtype && t.is_contiguous(),
              name, " must be a contiguous CPU tensor of ", dtype);
  TORCH_CHECK(t.numel() == n, name, " has ", t.numel(), " entries, expected ", n);
}

}  // namespace

// Per primitive p: box [P, 4] its rows y_lo, y_hi and columns x_lo, x_hi (pixel
// indices, clamped to the image); depth [P, 3] gx, gy, z_at0 (NDC z = z_at0 + gy*y +
// gx*x at screen point (x, y)); edges [P, 3, 5] per edge sdx, sdy, ox, oy and own (1
// where the edge owns the pixel centres exactly on it); ids [P, 2] the pixel offset of
// its view in the buffers (b*H*W) and its face id. zbuf / tbuf [B*H*W]: updated in place.
void raster_coverage(torch::Tensor box, torch::Tensor depth, torch::Tensor edges,
                     torch::Tensor ids, int64_t width, torch::Tensor zbuf,
                     torch::Tensor tbuf) {
  const int64_t P = box.size(0);
  check(box, "box", torch::kFloat64, P * 4);
  check(depth, "depth", torch::kFloat64, P * 3);
  check(edges, "edges", torch::kFloat64, P * 15);
  check(ids, "ids", torch::kInt64, P * 2);
  TORCH_CHECK(zbuf.is_contiguous() && zbuf.scalar_type() == torch::kFloat64 &&
              tbuf.is_contiguous() && tbuf.scalar_type() == torch::kInt64 &&
              zbuf.numel() == tbuf.numel(), "zbuf/tbuf must be matching contiguous buffers");
  const double* bx = box.data_ptr<double>();
  const double* dz = depth.data_ptr<double>();
  const double* ed = edges.data_ptr<double>();
  const int64_t* id = ids.data_ptr<int64_t>();
  double* zb = zbuf.data_ptr<double>();
  int64_t* tb = tbuf.data_ptr<int64_t>();
  const int64_t n_pix = zbuf.numel();
  const double inf = std::numeric_limits<double>::infinity();
  const double width_f = static_cast<double>(width);
  for (int64_t p = 0; p < P; ++p) {
    const double* b = bx + 4 * p;
    const double* e = ed + 15 * p;
    const double gx = dz[3 * p], gy = dz[3 * p + 1], z0 = dz[3 * p + 2];
    const int64_t base = id[2 * p], face = id[2 * p + 1];
    const int64_t x_lo = static_cast<int64_t>(b[2]), x_hi = static_cast<int64_t>(b[3]);
    for (int64_t y = static_cast<int64_t>(b[0]); y <= static_cast<int64_t>(b[1]); ++y) {
      const double py = b[0] + static_cast<double>(y - static_cast<int64_t>(b[0])) + 0.5;
      double a_row[3];
      double lo = -inf, hi = inf;
      for (int k = 0; k < 3; ++k) {
        const double* ek = e + 5 * k;  // sdx, sdy, ox, oy, own
        a_row[k] = ek[0] * (py - ek[3]);
        if (ek[1] != 0.0) {  // the zero crossing bounds the span (one pixel of slack)
          const double bound = (a_row[k] + ek[1] * ek[2]) * (1.0 / ek[1]);
          if (ek[1] < 0.0) lo = std::max(lo, bound); else hi = std::min(hi, bound);
        }
      }
      const double lo_c = std::min(std::max(std::floor(lo - 0.5), -1.0), width_f);
      const double hi_c = std::min(std::max(std::ceil(hi - 0.5), -1.0), width_f);
      const int64_t j0 = std::max(static_cast<int64_t>(lo_c) - 1, x_lo);
      const int64_t j1 = std::min(static_cast<int64_t>(hi_c) + 1, x_hi);
      const double zr = z0 + gy * py;
      const int64_t row = base + y * width;
      for (int64_t j = j0; j <= j1; ++j) {
        const double px = static_cast<double>(j) + 0.5;
        bool in = true;
        for (int k = 0; k < 3 && in; ++k) {
          const double* ek = e + 5 * k;
          const double v = a_row[k] - ek[1] * (px - ek[2]);
          in = v > 0.0 || (v == 0.0 && ek[4] > 0.0);
        }
        if (!in) continue;
        const double z = zr + gx * px;
        if (!(z >= -1.0 && z <= 1.0)) continue;
        const int64_t pid = row + j;
        TORCH_CHECK(pid >= 0 && pid < n_pix, "pixel outside the buffers");
        if (z < zb[pid]) {
          zb[pid] = z;
          tb[pid] = face;
        } else if (z == zb[pid] && face < tb[pid]) {
          tb[pid] = face;
        }
      }
    }
  }
}

// The perspective-correct barycentrics of raster.py's _bary_chunk, forward only (the
// PyTorch path keeps the gradient to the clip coordinates), written into the buffers
// b [B*H*W, 2], depth [B*H*W] and grad [B*H*W, 4] at the covered pixels covered [N]
// (of primitives inv [N]) from the per-primitive columns cx, cy, cz, wt [3, U]: the same
// expressions in the same order, so the values are the PyTorch path's to the last bit.
void raster_barycentrics(torch::Tensor covered, torch::Tensor inv, torch::Tensor cx,
                         torch::Tensor cy, torch::Tensor cz, torch::Tensor wt,
                         int64_t height, int64_t width, torch::Tensor b,
                         torch::Tensor depth, torch::Tensor grad) {
  const int64_t N = covered.numel(), U = cx.size(1), n = depth.numel();
  check(covered, "covered", torch::kInt64, N);
  check(inv, "inv", torch::kInt64, N);
  for (const auto* t : {&cx, &cy, &cz, &wt}) check(*t, "coefficients", cx.scalar_type(), 3 * U);
  check(b, "b", cx.scalar_type(), 2 * n);
  check(depth, "depth", cx.scalar_type(), n);
  check(grad, "grad", cx.scalar_type(), 4 * n);
  const int64_t hw = height * width;
  AT_DISPATCH_FLOATING_TYPES(cx.scalar_type(), "raster_barycentrics", [&] {
    using T = scalar_t;
    const int64_t* pc = covered.data_ptr<int64_t>();
    const int64_t* pv = inv.data_ptr<int64_t>();
    const T *CX = cx.data_ptr<T>(), *CY = cy.data_ptr<T>(), *CZ = cz.data_ptr<T>(),
            *WT = wt.data_ptr<T>();
    T *B = b.data_ptr<T>(), *D = depth.data_ptr<T>(), *G = grad.data_ptr<T>();
    const T sx = T(2.0 / static_cast<double>(width)), sy = T(-2.0 / static_cast<double>(height));
    const T ax = T(2.0 / static_cast<double>(width)), ay = T(2.0 / static_cast<double>(height));
    at::parallel_for(0, N, 4096, [&](int64_t lo, int64_t hi) {
      for (int64_t i = lo; i < hi; ++i) {
        const int64_t o = pc[i], p = o % hw, u = pv[i];
        TORCH_CHECK(o >= 0 && o < n && u >= 0 && u < U, "pixel or primitive out of range");
        const T nx = (T(p % width) + T(0.5)) * ax - T(1.0);
        const T ny = T(1.0) - (T(p / width) + T(0.5)) * ay;
        T cxs[3], cys[3], q[3], bk[3];
        for (int k = 0; k < 3; ++k) {
          cxs[k] = CX[k * U + u];
          cys[k] = CY[k * U + u];
          q[k] = cxs[k] * nx + cys[k] * ny + CZ[k * U + u];
        }
        const T rq = T(1.0) / (q[0] + q[1] + q[2]);
        for (int k = 0; k < 3; ++k) bk[k] = q[k] * rq;
        D[o] = bk[0] * WT[u] + bk[1] * WT[U + u] + bk[2] * WT[2 * U + u];
        const T tx = (cxs[0] + cxs[1] + cxs[2]) * sx, ty = (cys[0] + cys[1] + cys[2]) * sy;
        B[2 * o] = bk[0];
        B[2 * o + 1] = bk[1];
        G[4 * o] = (cxs[0] * sx - bk[0] * tx) * rq;
        G[4 * o + 1] = (cxs[1] * sx - bk[1] * tx) * rq;
        G[4 * o + 2] = (cys[0] * sy - bk[0] * ty) * rq;
        G[4 * o + 3] = (cys[1] * sy - bk[1] * ty) * rq;
      }
    });
  });
}

// Attribute interpolation of raster.py's interpolate, forward only: per pixel n of B
// views (n = b*HW + i), out[n] = b0*a0 + b1*a1 + (1 - b0 - b1)*a2 over the corners of
// face tri_id[n] (attr [B, V, C]), zero where tri_id < 0; with with_grad also the screen
// derivatives grad[n] = (g0*(a0 - a2) + g1*(a1 - a2), g2*(a0 - a2) + g3*(a1 - a2)) from
// bary_grad [N, 4]. Returns out [N, C] and grad [N, 2C] (empty without with_grad).
std::vector<torch::Tensor> raster_interpolate(torch::Tensor attr, torch::Tensor faces,
                                              torch::Tensor tri_id, torch::Tensor bary,
                                              torch::Tensor bary_grad, int64_t per_view) {
  const int64_t B = attr.size(0), V = attr.size(1), C = attr.size(2), N = tri_id.numel();
  const int64_t F = faces.size(0);
  TORCH_CHECK(attr.dim() == 3 && attr.is_contiguous() && attr.device().is_cpu(),
              "attr must be a contiguous CPU [B, V, C] tensor");
  check(faces, "faces", torch::kInt64, F * 3);
  check(tri_id, "tri_id", torch::kInt64, N);
  check(bary, "bary", attr.scalar_type(), N * 2);
  const bool with_grad = bary_grad.numel() > 0;
  if (with_grad) check(bary_grad, "bary_grad", attr.scalar_type(), N * 4);
  TORCH_CHECK(per_view > 0 && N == B * per_view, "tri_id must hold B * per_view pixels");
  auto out = torch::zeros({N, C}, attr.options());
  auto grad = torch::zeros({with_grad ? N : 0, 2 * C}, attr.options());
  AT_DISPATCH_FLOATING_TYPES(attr.scalar_type(), "raster_interpolate", [&] {
    using T = scalar_t;
    const T* A = attr.data_ptr<T>();
    const T* BA = bary.data_ptr<T>();
    const T* BG = with_grad ? bary_grad.data_ptr<T>() : nullptr;
    const int64_t* FC = faces.data_ptr<int64_t>();
    const int64_t* TI = tri_id.data_ptr<int64_t>();
    T* O = out.data_ptr<T>();
    T* G = with_grad ? grad.data_ptr<T>() : nullptr;
    at::parallel_for(0, N, 2048, [&](int64_t lo, int64_t hi) {
      for (int64_t n = lo; n < hi; ++n) {
        const int64_t f = TI[n];
        if (f < 0) continue;
        TORCH_CHECK(f < F, "tri_id out of range");
        const int64_t b = n / per_view;
        const T* a[3];
        for (int k = 0; k < 3; ++k) {
          const int64_t v = FC[3 * f + k];
          TORCH_CHECK(v >= 0 && v < V, "face vertex out of range");
          a[k] = A + (b * V + v) * C;
        }
        const T b0 = BA[2 * n], b1 = BA[2 * n + 1], b2 = T(1) - b0 - b1;
        for (int64_t c = 0; c < C; ++c) O[n * C + c] = a[0][c] * b0 + a[1][c] * b1 + a[2][c] * b2;
        if (!G) continue;
        const T* g = BG + 4 * n;
        for (int64_t c = 0; c < C; ++c) {
          const T d0 = a[0][c] - a[2][c], d1 = a[1][c] - a[2][c];
          G[n * 2 * C + c] = g[0] * d0 + g[1] * d1;
          G[n * 2 * C + C + c] = g[2] * d0 + g[3] * d1;
        }
      }
    });
  });
  return {out, grad};
}
