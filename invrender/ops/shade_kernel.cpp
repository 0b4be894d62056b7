// The fused CPU shading kernel of invrender.render.native (which documents what it
// computes): per point, the mapped normal, then for every light sample Lambert + GGX
// (lambert_ggx) times the sample's weight and cosine, summed per frame; forward and an
// analytic backward to the texels (albedo, roughness, tangent-space normal). Compiled
// with texture_kernel.cpp into one extension (texture_kernel.py builds and loads it).
//
// The guards are those of invrender/shading/brdf.py, term for term, so that values and
// gradients equal the PyTorch kernel's to rounding: safe_normalize's 1e-12 under the
// square root, cosines clamped to COS_EPS where they divide, alpha = max(r^2,
// ALPHA_MIN), the 1 - c^2 form of GGX's denominator, zero outside n.l > 0 and n.v > 0.

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <cstdint>

namespace {

constexpr double COS_EPS = 1e-6;
constexpr double ALPHA_MIN = 1e-4;
constexpr double NORM_EPS = 1e-12;
constexpr double INV_PI = 0.31830988618379067154;

template <typename T>
inline T dot3(const T* a, const T* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

// What every light sample of a point shares.
template <typename T>
struct Point {
  T nt[3], s1, w[3], s2, n[3];  // tangent-space normal, its norm's inverse, world w, n
  T v[3], cv, cvc;              // view direction, n.v, max(n.v, COS_EPS)
  T r, alpha, a2;               // roughness, alpha, alpha^2
  T g1v, dg1v_dc, dg1v_da2;     // G1(v) and its partials
};

// Smith G1 for GGX at cosine c (> 0): G and its partials in c (through the clamp) and a2.
template <typename T>
inline void smith_g1(T c, T a2, T& g, T& dg_dc, T& dg_da2) {
  const T cc = c > T(COS_EPS) ? c : T(COS_EPS);
  const T s = std::sqrt(a2 + (T(1) - a2) * cc * cc);
  const T den = cc + s;
  g = T(2) * cc / den;
  const T inv2 = T(1) / (den * den);
  const T ds_dc = (T(1) - a2) * cc / s;
  dg_dc = c >= T(COS_EPS) ? T(2) * (s - cc * ds_dc) * inv2 : T(0);
  dg_da2 = -T(2) * cc * inv2 * (T(1) - cc * cc) / (T(2) * s);
}

template <typename T>
inline void load_point(const T* tex, const T* tan, const T* bit, const T* nrm, const T* view,
                       bool spec, Point<T>& p) {
  for (int c = 0; c < 3; ++c) p.nt[c] = tex[4 + c];
  p.s1 = T(1) / std::sqrt(dot3(p.nt, p.nt) + T(NORM_EPS));
  const T u0 = p.nt[0] * p.s1, u1 = p.nt[1] * p.s1, u2 = p.nt[2] * p.s1;
  for (int c = 0; c < 3; ++c) p.w[c] = u0 * tan[c] + u1 * bit[c] + u2 * nrm[c];
  p.s2 = T(1) / std::sqrt(dot3(p.w, p.w) + T(NORM_EPS));
  for (int c = 0; c < 3; ++c) {
    p.n[c] = p.w[c] * p.s2;
    p.v[c] = view[c];
  }
  p.cv = dot3(p.n, p.v);
  p.cvc = p.cv > T(COS_EPS) ? p.cv : T(COS_EPS);
  p.r = tex[3];
  const T r2 = p.r * p.r;
  p.alpha = r2 > T(ALPHA_MIN) ? r2 : T(ALPHA_MIN);
  p.a2 = p.alpha * p.alpha;
  p.g1v = p.dg1v_dc = p.dg1v_da2 = T(0);
  if (spec && p.cv > T(0)) smith_g1(p.cv, p.a2, p.g1v, p.dg1v_dc, p.dg1v_da2);
}

// One light sample's specular term D G1(l) G1(v) / (4 cl cv) (cl > 0, cv > 0), with what
// the backward needs.
template <typename T>
struct Lobe {
  T h[3], ch, den, d, g1l, dg1l_dc, dg1l_da2, clc, value;  // den: GGX D's denominator
};

template <typename T>
inline void lobe(const Point<T>& p, const T* l, T cl, Lobe<T>& o) {
  T hr[3] = {l[0] + p.v[0], l[1] + p.v[1], l[2] + p.v[2]};
  const T sh = T(1) / std::sqrt(dot3(hr, hr) + T(NORM_EPS));
  for (int c = 0; c < 3; ++c) o.h[c] = hr[c] * sh;
  o.ch = dot3(p.n, o.h);
  const T c2 = o.ch * o.ch;
  const T rest = T(1) - c2;
  o.den = (rest > T(0) ? rest : T(0)) + p.a2 * c2;
  o.d = o.ch > T(0) ? p.a2 / (T(M_PI) * o.den * o.den) : T(0);
  smith_g1(cl, p.a2, o.g1l, o.dg1l_dc, o.dg1l_da2);
  o.clc = cl > T(COS_EPS) ? cl : T(COS_EPS);
  o.value = o.d * o.g1l * p.g1v / (T(4) * o.clc * p.cvc);
}

// Calls visit(i, p) for every point i with its terms p loaded, the points split over
// the threads.
template <typename T, typename Visit>
void each_point(const T* tex, const T* tan, const T* bit, const T* nrm, const T* view,
                int64_t N, int64_t C, bool spec, Visit&& visit) {
  at::parallel_for(0, N, 256, [&](int64_t i0, int64_t i1) {
    Point<T> p;
    for (int64_t i = i0; i < i1; ++i) {
      load_point(tex + i * C, tan + 3 * i, bit + 3 * i, nrm + 3 * i, view + 3 * i, spec, p);
      visit(i, p);
    }
  });
}

// Calls visit(j, l, e, cl, o) for every light sample j of point i (of L) that lights it
// (a non-zero weight and n.l > 0; the caller checks n.v > 0), with its specular terms
// in o where spec.
template <typename T, typename Visit>
inline void each_lit_sample(const Point<T>& p, const T* ldir, const T* lw, int64_t i,
                            int64_t L, bool spec, Visit&& visit) {
  Lobe<T> o;
  for (int64_t j = 0; j < L; ++j) {
    const T* l = ldir + (i * L + j) * 3;
    const T* e = lw + (i * L + j) * 3;
    if (e[0] == T(0) && e[1] == T(0) && e[2] == T(0)) continue;
    const T cl = dot3(p.n, l);
    if (!(cl > T(0))) continue;
    if (spec) lobe(p, l, cl, o);
    visit(j, l, e, cl, o);
  }
}

template <typename T>
void forward_impl(const T* tex, const T* tan, const T* bit, const T* nrm, const T* view,
                  const T* ldir, const T* lw, T* out, int64_t N, int64_t C, int64_t F,
                  int64_t K, T ks) {
  const bool spec = ks != T(0);
  const T fd = (T(1) - ks) * T(INV_PI);
  each_point(tex, tan, bit, nrm, view, N, C, spec, [&](int64_t i, const Point<T>& p) {
    const T* t = tex + i * C;
    T* y = out + i * F * 3;
    for (int64_t q = 0; q < F * 3; ++q) y[q] = T(0);
    if (!(p.cv > T(0))) return;
    each_lit_sample(p, ldir, lw, i, F * K, spec,
                    [&](int64_t j, const T*, const T* e, T cl, const Lobe<T>& o) {
      const T s = spec ? ks * o.value : T(0);
      T* yf = y + (j / K) * 3;
      for (int c = 0; c < 3; ++c) yf[c] += (t[c] * fd + s) * e[c] * cl;
    });
  });
}

template <typename T>
void backward_impl(const T* tex, const T* tan, const T* bit, const T* nrm, const T* view,
                   const T* ldir, const T* lw, const T* gout, T* gtex, int64_t N, int64_t C,
                   int64_t F, int64_t K, T ks) {
  const bool spec = ks != T(0);
  const T fd = (T(1) - ks) * T(INV_PI);
  each_point(tex, tan, bit, nrm, view, N, C, spec, [&](int64_t i, const Point<T>& p) {
    const T* t = tex + i * C;
    T* gt = gtex + i * C;
    for (int64_t q = 0; q < C; ++q) gt[q] = T(0);
    if (!(p.cv > T(0))) return;
    const T* g = gout + i * F * 3;
    T ga[3] = {0, 0, 0}, gn[3] = {0, 0, 0};
    T ga2 = 0, gcv = 0, gg1v = 0;
    each_lit_sample(p, ldir, lw, i, F * K, spec,
                    [&](int64_t j, const T* l, const T* e, T cl, const Lobe<T>& o) {
      const T* gf = g + (j / K) * 3;
      const T s = spec ? ks * o.value : T(0);
      T gcl = T(0), gspec = T(0);
      for (int c = 0; c < 3; ++c) {
        const T ge = gf[c] * e[c];
        ga[c] += ge * cl * fd;
        gcl += ge * (t[c] * fd + s);  // the cosine factor
        gspec += ge * cl * ks;
      }
      if (spec && gspec != T(0)) {
        const T inv4 = T(1) / (T(4) * o.clc * p.cvc);
        const T value = o.value;
        if (cl >= T(COS_EPS)) gcl -= gspec * value / o.clc;
        if (p.cv >= T(COS_EPS)) gcv -= gspec * value / p.cvc;
        const T gd = gspec * o.g1l * p.g1v * inv4;
        const T gg1l = gspec * o.d * p.g1v * inv4;
        gg1v += gspec * o.d * o.g1l * inv4;
        gcl += gg1l * o.dg1l_dc;
        ga2 += gg1l * o.dg1l_da2;
        if (o.ch > T(0) && gd != T(0)) {
          const T c2 = o.ch * o.ch;
          const T inv3 = T(1) / (T(M_PI) * o.den * o.den * o.den);
          ga2 += gd * (o.den - T(2) * p.a2 * c2) * inv3;
          const T dden_dc2 = (T(1) - c2 >= T(0) ? -T(1) : T(0)) + p.a2;
          const T gch = gd * (-T(2) * p.a2 * inv3) * dden_dc2 * T(2) * o.ch;
          for (int c = 0; c < 3; ++c) gn[c] += gch * o.h[c];
        }
      }
      for (int c = 0; c < 3; ++c) gn[c] += gcl * l[c];
    });
    if (spec) {
      gcv += gg1v * p.dg1v_dc;
      ga2 += gg1v * p.dg1v_da2;
    }
    for (int c = 0; c < 3; ++c) gn[c] += gcv * p.v[c];
    for (int c = 0; c < 3; ++c) gt[c] = ga[c];
    // a2 = alpha^2, alpha = max(r^2, ALPHA_MIN)
    if (spec && p.r * p.r >= T(ALPHA_MIN)) gt[3] = ga2 * T(2) * p.alpha * T(2) * p.r;
    // n = w s2 (safe_normalize), w = u0 T + u1 B + u2 N, u = nt s1 (safe_normalize)
    const T wg = dot3(p.w, gn);
    T gw[3];
    for (int c = 0; c < 3; ++c) gw[c] = p.s2 * gn[c] - p.w[c] * p.s2 * p.s2 * p.s2 * wg;
    T gu[3] = {dot3(gw, tan + 3 * i), dot3(gw, bit + 3 * i), dot3(gw, nrm + 3 * i)};
    const T ug = dot3(p.nt, gu);
    for (int c = 0; c < 3; ++c) gt[4 + c] = p.s1 * gu[c] - p.nt[c] * p.s1 * p.s1 * p.s1 * ug;
  });
}

void check(const torch::Tensor& texels, const torch::Tensor& ldir, int64_t F, int64_t K) {
  TORCH_CHECK(texels.dim() == 2 && texels.size(1) == 7,
              "shade kernel: texels must be [N, 7] (albedo, roughness, normal)");
  TORCH_CHECK(ldir.dim() == 3 && ldir.size(1) == F * K && ldir.size(2) == 3,
              "shade kernel: light directions must be [N, F*K, 3]");
}

}  // namespace

torch::Tensor shade_forward(torch::Tensor texels, torch::Tensor tangent, torch::Tensor bitangent,
                            torch::Tensor normal, torch::Tensor view, torch::Tensor ldir,
                            torch::Tensor lw, int64_t F, int64_t K, double ks) {
  check(texels, ldir, F, K);
  const int64_t N = texels.size(0);
  auto out = torch::empty({N, F * 3}, texels.options());
  AT_DISPATCH_FLOATING_TYPES(texels.scalar_type(), "shade_forward", [&] {
    forward_impl<scalar_t>(texels.data_ptr<scalar_t>(), tangent.data_ptr<scalar_t>(),
                           bitangent.data_ptr<scalar_t>(), normal.data_ptr<scalar_t>(),
                           view.data_ptr<scalar_t>(), ldir.data_ptr<scalar_t>(),
                           lw.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), N,
                           texels.size(1), F, K, static_cast<scalar_t>(ks));
  });
  return out;
}

torch::Tensor shade_backward(torch::Tensor texels, torch::Tensor tangent,
                             torch::Tensor bitangent, torch::Tensor normal, torch::Tensor view,
                             torch::Tensor ldir, torch::Tensor lw, torch::Tensor grad_out,
                             int64_t F, int64_t K, double ks) {
  check(texels, ldir, F, K);
  const int64_t N = texels.size(0);
  auto grad = torch::empty_like(texels);
  AT_DISPATCH_FLOATING_TYPES(texels.scalar_type(), "shade_backward", [&] {
    backward_impl<scalar_t>(texels.data_ptr<scalar_t>(), tangent.data_ptr<scalar_t>(),
                            bitangent.data_ptr<scalar_t>(), normal.data_ptr<scalar_t>(),
                            view.data_ptr<scalar_t>(), ldir.data_ptr<scalar_t>(),
                            lw.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
                            grad.data_ptr<scalar_t>(), N, texels.size(1), F, K,
                            static_cast<scalar_t>(ks));
  });
  return grad;
}
