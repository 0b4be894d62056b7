// The fused CPU kernel of invrender.ops.texture.sample (see texture_kernel.py, which
// compiles this file on first use with torch.utils.cpp_extension and documents what it
// computes): level of detail, level choice, the taps of every filter on one or two mip
// levels, wrap modes and the blend in one pass per lookup, forward and backward.

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

constexpr int NEAREST = 0, LINEAR = 1, CUBIC = 2;
constexpr int MIP_NEAREST = 1, MIP_LINEAR = 2;
constexpr int REPEAT = 0, MIRROR = 1, CLAMP = 2;
constexpr int LOD_NONE = 0, LOD_GL = 1, LOD_AREA = 2, LOD_GIVEN = 3;

__attribute__((always_inline)) inline int64_t wrap_index(int64_t i, int64_t n,
                                                        int wrap) {
  if (wrap == CLAMP) return std::min(std::max(i, int64_t(0)), n - 1);
  if (i >= 0 && i < n) return i;  // inside: every mode reads texel i
  if (wrap == REPEAT) { int64_t m = i % n; return m < 0 ? m + n : m; }
  if (wrap == MIRROR) {
    int64_t p = 2 * n, m = i % p;
    if (m < 0) m += p;
    return m < n ? m : p - 1 - m;
  }
  return (i < 0 || i >= n) ? -1 : i;  // border: -1 reads the border colour
}

template <typename T>
inline int64_t to_index(T x) {
  // an integral coordinate as an integer; non-finite or huge values read texel 0
  return (x > T(-4e18) && x < T(4e18)) ? static_cast<int64_t>(x) : 0;
}

template <typename T>
inline T floor_(T x) {  // std::floor, inlined (|x| < 2^62; else as is)
  if (!(x > T(-4e18) && x < T(4e18))) return x;
  T t = static_cast<T>(static_cast<int64_t>(x));
  return t - static_cast<T>(t > x);
}

// Taps of one axis: wrapped indices, weights and d(weight)/d(coordinate in uv units).
template <typename T>
__attribute__((always_inline)) inline int axis_taps(T c, int64_t n, int filter, int wrap,
                                                   int64_t* idx, T* w, T* dw) {
  T x = c * static_cast<T>(n);
  if (filter == NEAREST) {
    idx[0] = wrap_index(to_index(floor_(x)), n, wrap);
    w[0] = T(1);
    dw[0] = T(0);
    return 1;
  }
  x = x - T(0.5);
  T x0 = floor_(x);
  T t = x - x0;
  int64_t i0 = to_index(x0);
  T nf = static_cast<T>(n);
  if (filter == LINEAR) {
    idx[0] = wrap_index(i0, n, wrap);
    idx[1] = wrap_index(i0 + 1, n, wrap);
    w[0] = T(1) - t;
    w[1] = t;
    dw[0] = -nf;
    dw[1] = nf;
    return 2;
  }
  T t2 = t * t, t3 = t2 * t;
  if (filter == CUBIC) {  // Catmull-Rom
    w[0] = T(0.5) * (-t3 + 2 * t2 - t);
    w[1] = T(0.5) * (3 * t3 - 5 * t2 + 2);
    w[2] = T(0.5) * (-3 * t3 + 4 * t2 + t);
    w[3] = T(0.5) * (t3 - t2);
    dw[0] = T(0.5) * (-3 * t2 + 4 * t - 1) * nf;
    dw[1] = T(0.5) * (9 * t2 - 10 * t) * nf;
    dw[2] = T(0.5) * (-9 * t2 + 8 * t + 1) * nf;
    dw[3] = T(0.5) * (3 * t2 - 2 * t) * nf;
  } else {  // cubic B-spline
    T s = T(1) - t;
    w[0] = s * s * s / 6;
    w[1] = (3 * t3 - 6 * t2 + 4) / 6;
    w[2] = (-3 * t3 + 3 * t2 + 3 * t + 1) / 6;
    w[3] = t3 / 6;
    dw[0] = T(-0.5) * s * s * nf;
    dw[1] = T(0.5) * (3 * t2 - 4 * t) * nf;
    dw[2] = T(0.5) * (-3 * t2 + 2 * t + 1) * nf;
    dw[3] = T(0.5) * t2 * nf;
  }
  for (int k = 0; k < 4; ++k) idx[k] = wrap_index(i0 - 1 + k, n, wrap);
  return 4;
}

template <typename T>
inline void atomic_add(T* dst, T v) {
  T old, want;
  __atomic_load(dst, &old, __ATOMIC_RELAXED);
  do {
    want = old + v;
  } while (!__atomic_compare_exchange(dst, &old, &want, true, __ATOMIC_RELAXED,
                                      __ATOMIC_RELAXED));
}

struct Levels {
  std::vector<const void*> data;
  std::vector<void*> grad;
  std::vector<int64_t> h, w;
  int64_t q = 0;  // last level
};

struct Args {
  int filter, mip, wrap, lod;
  int64_t C, per_batch, gs0 = 0, gs1 = 0;  // gs: strides of the output gradient
  double W2, H2, WH, bias;
};

// λ of probe p and, for the backward, dλ/d(uv_grad) (4 values).
template <typename T>
inline T lod_of(const Args& a, const T* g, const T* lam_in, const T* bias_t, int64_t p,
                T* dl) {
  T lam;
  const T tiny = std::numeric_limits<T>::min();
  const T inv_ln2 = T(1.4426950408889634);
  if (a.lod == LOD_GIVEN) {
    lam = lam_in[p];
  } else {
    const T* gp = g + 4 * p;
    if (a.lod == LOD_GL) {
      T px2 = gp[0] * gp[0] * T(a.W2) + gp[1] * gp[1] * T(a.H2);
      T py2 = gp[2] * gp[2] * T(a.W2) + gp[3] * gp[3] * T(a.H2);
      T m = px2 > py2 ? px2 : py2;
      lam = std::log2(m < tiny ? tiny : m) * T(0.5);
      if (dl) {
        T s = m >= tiny ? T(0.5) * inv_ln2 / m : T(0);
        T sx = px2 > py2 ? s : (px2 == py2 ? T(0.5) * s : T(0));
        T sy = py2 > px2 ? s : (px2 == py2 ? T(0.5) * s : T(0));
        dl[0] = sx * 2 * gp[0] * T(a.W2);
        dl[1] = sx * 2 * gp[1] * T(a.H2);
        dl[2] = sy * 2 * gp[2] * T(a.W2);
        dl[3] = sy * 2 * gp[3] * T(a.H2);
      }
    } else {
      T dd = gp[0] * gp[3] - gp[1] * gp[2];
      T det = std::abs(dd) * T(a.WH);
      lam = T(0.5) * std::log2(det < tiny ? tiny : det);
      if (dl) {
        T sg = dd > 0 ? T(1) : (dd < 0 ? T(-1) : T(0));
        T s = det >= tiny ? T(0.5) * inv_ln2 / det * sg * T(a.WH) : T(0);
        dl[0] = s * gp[3];
        dl[1] = -s * gp[2];
        dl[2] = -s * gp[1];
        dl[3] = s * gp[0];
      }
    }
    if (bias_t) lam = lam + bias_t[p];
    else if (a.bias != 0.0) lam = lam + T(a.bias);
  }
  return lam;
}

// Levels and blend weight of λ: returns the number of lookups (1 or 2).
template <typename T>
inline int choose_levels(const Args& a, int64_t q, T lam, int64_t* d, T* f, bool* dlam_ok) {
  *dlam_ok = false;
  *f = T(0);
  if (a.lod == LOD_NONE || a.mip == 0 || q == 0) { d[0] = 0; return 1; }
  if (std::isnan(lam)) lam = -std::numeric_limits<T>::infinity();
  if (a.mip == MIP_NEAREST) {
    T dn = lam > T(0.5) ? -floor_(-(lam + T(0.5))) - 1 : T(0);
    d[0] = dn > T(q) ? q : static_cast<int64_t>(dn);
    return 1;
  }
  T lc = lam < T(0) ? T(0) : lam;
  T fl = floor_(lc);
  if (fl > T(q)) fl = T(q);
  d[0] = static_cast<int64_t>(fl);
  d[1] = d[0] + 1 > q ? q : d[0] + 1;
  *f = lc - fl;
  *dlam_ok = lam >= T(0) && std::isfinite(lam);
  return d[1] == d[0] ? 1 : 2;
}

template <typename T>
inline T lerp(T a, T b, T w) {  // torch.lerp's formula
  return w < T(0.5) ? a + w * (b - a) : b - (b - a) * (T(1) - w);
}

constexpr int MAX_TAPS = 16;

// The taps of one lookup (level l, batch item b): texel pointers, weights and, for the
// backward, the gradient pointers and the weights' derivatives along u and v. Border taps
// point at the border colour (and its gradient accumulator). Prefetches every tap, so
// that the cache misses of a block of probes overlap.
template <typename T, int FI, int WR, bool BWD>
inline int make_taps(const Args& a, const Levels& L, int64_t l, int64_t b, T u, T v,
                     const T* border, T* g_border, bool need_tex, const T** src, T** dst,
                     T* wt, T* wu, T* wv) {
  const int64_t C = a.C, h = L.h[l], w = L.w[l];
  const T* base = static_cast<const T*>(L.data[l]) + b * h * w * C;
  T* gbase = BWD && need_tex && L.grad[l] ? static_cast<T*>(L.grad[l]) + b * h * w * C
                                          : nullptr;
  int64_t iy[4], ix[4];
  T wy[4], wx[4], dwy[4], dwx[4];
  int ny = axis_taps(v, h, FI, WR, iy, wy, dwy);
  int nx = axis_taps(u, w, FI, WR, ix, wx, dwx);
  int k = 0;
  for (int r = 0; r < ny; ++r) {
    for (int c = 0; c < nx; ++c, ++k) {
      bool bd = WR == 3 && (iy[r] < 0 || ix[c] < 0);
      int64_t o = bd ? 0 : (iy[r] * w + ix[c]) * C;
      src[k] = bd ? border : base + o;
      wt[k] = wy[r] * wx[c];
      // one prefetch per cache line of a row: the first tap, then any tap on a new line
      bool first = c == 0 || (reinterpret_cast<uintptr_t>(src[k]) >> 6) !=
                                 (reinterpret_cast<uintptr_t>(src[k - 1]) >> 6);
      if (!bd && first) __builtin_prefetch(src[k], 0, 3);
      if (BWD) {
        dst[k] = bd ? g_border : (gbase ? gbase + o : nullptr);
        wu[k] = wy[r] * dwx[c];
        wv[k] = dwy[r] * wx[c];
        if (!bd && gbase && first) __builtin_prefetch(dst[k], 1, 3);
      }
    }
  }
  return k;
}

// Per probe: levels, blend weight, dλ/d(uv_grad) and its taps (one or two lookups).
template <typename T, bool BWD>
struct Probe {
  int n, k[2];
  T f, dl[4];
  bool ok;
  const T* src[2][MAX_TAPS];
  T* dst[2][BWD ? MAX_TAPS : 1];
  T wt[2][MAX_TAPS], wu[2][BWD ? MAX_TAPS : 1], wv[2][BWD ? MAX_TAPS : 1];
};

template <typename T, int FI, int WR, bool BWD>
inline void make_probe(const Args& a, const Levels& L, const T* uv, const T* g,
                       const T* lam_in, const T* bias_t, const int64_t* batch,
                       const T* border, T* g_border, bool need_tex, bool want_dl, int64_t p,
                       Probe<T, BWD>* pr) {
  int64_t b = batch ? batch[p] : (a.per_batch > 0 ? p / a.per_batch : 0);
  T u = uv[2 * p], v = uv[2 * p + 1];
  for (int k = 0; k < 4; ++k) pr->dl[k] = T(0);
  T lam = (a.lod == LOD_NONE || a.mip == 0 || L.q == 0)
              ? T(0) : lod_of<T>(a, g, lam_in, bias_t, p, want_dl ? pr->dl : nullptr);
  int64_t d[2];
  pr->n = choose_levels<T>(a, L.q, lam, d, &pr->f, &pr->ok);
  // the forward skips the second level where its weight is 0 (magnified samples)
  if (!BWD && pr->n == 2 && pr->f == T(0)) pr->n = 1;
  for (int j = 0; j < pr->n; ++j) {
    pr->k[j] = make_taps<T, FI, WR, BWD>(a, L, d[j], b, u, v, border, g_border, need_tex,
                                         pr->src[j], pr->dst[j], pr->wt[j], pr->wu[j],
                                         pr->wv[j]);
  }
}

constexpr int64_t BLOCK = 16;

template <typename T, int CC, int FI, int WR>
void forward_impl(const Args& a, const Levels& L, const T* uv, const T* g, const T* lam_in,
                  const T* bias_t, const int64_t* batch, const T* border, T* out, int64_t P) {
  at::parallel_for(0, P, 2048, [&](int64_t p0, int64_t p1) {
    const int64_t C = CC > 0 ? CC : a.C;
    T v1[64], v2[64];
    Probe<T, false> info[BLOCK];
    for (int64_t q0 = p0; q0 < p1; q0 += BLOCK) {
      int64_t q1 = q0 + BLOCK < p1 ? q0 + BLOCK : p1;
      for (int64_t p = q0; p < q1; ++p) {
        make_probe<T, FI, WR, false>(a, L, uv, g, lam_in, bias_t, batch, border, nullptr,
                                     false, false, p, &info[p - q0]);
      }
      for (int64_t p = q0; p < q1; ++p) {
        const Probe<T, false>& pr = info[p - q0];
        T* o = out + p * C;
        for (int64_t c = 0; c < C; ++c) v1[c] = 0;
        for (int k = 0; k < pr.k[0]; ++k) {
          const T* px = pr.src[0][k];
          T wk = pr.wt[0][k];
          for (int64_t c = 0; c < C; ++c) v1[c] += wk * px[c];
        }
        if (pr.n == 2) {
          for (int64_t c = 0; c < C; ++c) v2[c] = 0;
          for (int k = 0; k < pr.k[1]; ++k) {
            const T* px = pr.src[1][k];
            T wk = pr.wt[1][k];
            for (int64_t c = 0; c < C; ++c) v2[c] += wk * px[c];
          }
          for (int64_t c = 0; c < C; ++c) o[c] = lerp(v1[c], v2[c], pr.f);
        } else {
          for (int64_t c = 0; c < C; ++c) o[c] = v1[c];
        }
      }
    }
  });
}

template <typename T, int CC, bool ATOMIC, int FI, int WR>
void backward_impl(const Args& a, const Levels& L, const T* uv, const T* g, const T* lam_in,
                   const T* bias_t, const int64_t* batch, const T* border, const T* gout,
                   T* g_uv, T* g_lod, T* g_lam, T* g_border, bool need_tex, int64_t P) {
  at::parallel_for(0, P, 2048, [&](int64_t p0, int64_t p1) {
    const int64_t C = CC > 0 ? CC : a.C;
    T gb_local[64];
    for (int64_t c = 0; c < C; ++c) gb_local[c] = 0;
    T* gb = g_border ? gb_local : nullptr;
    bool want_dl = (g_lod || g_lam) && a.mip == MIP_LINEAR;
    Probe<T, true> info[BLOCK];
    for (int64_t q0 = p0; q0 < p1; q0 += BLOCK) {
      int64_t q1 = q0 + BLOCK < p1 ? q0 + BLOCK : p1;
      for (int64_t p = q0; p < q1; ++p) {
        make_probe<T, FI, WR, true>(a, L, uv, g, lam_in, bias_t, batch, border, gb,
                                    need_tex, want_dl, p, &info[p - q0]);
      }
      for (int64_t p = q0; p < q1; ++p) {
        const Probe<T, true>& pr = info[p - q0];
        T go[64];  // the probe's output gradient (any strides: e.g. expanded by a sum)
        for (int64_t c = 0; c < C; ++c) go[c] = gout[p * a.gs0 + c * a.gs1];
        T gu = 0, gv = 0, val[2] = {0, 0};
        for (int j = 0; j < pr.n; ++j) {
          T s = pr.n == 1 ? T(1) : (j == 0 ? T(1) - pr.f : pr.f);
          T du = 0, dv = 0, vj = 0;
          for (int k = 0; k < pr.k[j]; ++k) {
            const T* px = pr.src[j][k];
            T dot = 0;
            for (int64_t c = 0; c < C; ++c) dot += go[c] * px[c];
            vj += pr.wt[j][k] * dot;
            du += pr.wu[j][k] * dot;
            dv += pr.wv[j][k] * dot;
            T* dst = pr.dst[j][k];
            if (dst) {
              T wk = s * pr.wt[j][k];
              for (int64_t c = 0; c < C; ++c) {
                if (ATOMIC && dst != gb) atomic_add(dst + c, wk * go[c]);
                else dst[c] += wk * go[c];
              }
            }
          }
          gu += s * du;
          gv += s * dv;
          val[j] = vj;
        }
        T dlam = (pr.n == 2 && pr.ok) ? val[1] - val[0] : T(0);
        if (g_uv) { g_uv[2 * p] = gu; g_uv[2 * p + 1] = gv; }
        if (g_lam) g_lam[p] = dlam;
        if (g_lod) for (int k = 0; k < 4; ++k) g_lod[4 * p + k] = dlam * pr.dl[k];
      }
    }
    if (g_border) {
      for (int64_t c = 0; c < C; ++c) {
        if (ATOMIC) atomic_add(g_border + c, gb_local[c]);
        else g_border[c] += gb_local[c];
      }
    }
  });
}

Levels make_levels(const std::vector<torch::Tensor>& levels, bool with_grad,
                   std::vector<torch::Tensor>* grads) {
  Levels L;
  for (const auto& t : levels) {
    TORCH_CHECK(t.is_contiguous() && t.dim() == 4, "levels must be contiguous [B, h, w, C]");
    L.data.push_back(t.data_ptr());
    L.h.push_back(t.size(1));
    L.w.push_back(t.size(2));
    if (with_grad) {
      grads->push_back(torch::zeros_like(t));
      L.grad.push_back(grads->back().data_ptr());
    } else {
      L.grad.push_back(nullptr);
    }
  }
  L.q = static_cast<int64_t>(levels.size()) - 1;
  return L;
}

Args make_args(const std::vector<torch::Tensor>& levels, int64_t filter, int64_t mip,
               int64_t wrap, int64_t lod, int64_t per_batch, double bias) {
  Args a;
  a.filter = static_cast<int>(filter);
  a.mip = static_cast<int>(mip);
  a.wrap = static_cast<int>(wrap);
  a.lod = static_cast<int>(lod);
  a.C = levels[0].size(3);
  a.per_batch = per_batch;
  double H = static_cast<double>(levels[0].size(1)), W = static_cast<double>(levels[0].size(2));
  a.W2 = W * W;
  a.H2 = H * H;
  a.WH = W * H;
  a.bias = bias;
  TORCH_CHECK(a.C <= 64, "at most 64 channels");
  return a;
}

template <int V>
using IC = std::integral_constant<int, V>;

// Calls fn(channels, filter, wrap) with compile-time values (channels 0: any count).
template <typename Fn>
void dispatch(const Args& a, Fn&& fn) {
  auto with_wrap = [&](auto cc, auto fi) {
    switch (a.wrap) {
      case REPEAT: fn(cc, fi, IC<REPEAT>()); break;
      case MIRROR: fn(cc, fi, IC<MIRROR>()); break;
      case CLAMP: fn(cc, fi, IC<CLAMP>()); break;
      default: fn(cc, fi, IC<3>()); break;
    }
  };
  auto with_filter = [&](auto cc) {
    switch (a.filter) {
      case NEAREST: with_wrap(cc, IC<NEAREST>()); break;
      case LINEAR: with_wrap(cc, IC<LINEAR>()); break;
      case CUBIC: with_wrap(cc, IC<CUBIC>()); break;
      default: with_wrap(cc, IC<3>()); break;
    }
  };
  if (a.C == 4) with_filter(IC<4>());
  else with_filter(IC<0>());
}

template <typename T>
const T* ptr_or_null(const torch::Tensor& t) {
  return t.numel() > 0 ? t.data_ptr<T>() : nullptr;
}

}  // namespace

torch::Tensor box2x2(torch::Tensor x) {
  // [B, 2m, 2n, C] (contiguous) -> [B, m, n, C]: ((x00 + x10) + x01 + x11) * 0.25, the
  // order of the PyTorch version
  TORCH_CHECK(x.is_contiguous() && x.dim() == 4, "box2x2 takes contiguous [B, H, W, C]");
  int64_t B = x.size(0), H = x.size(1), W = x.size(2), C = x.size(3);
  int64_t m = H / 2, n = W / 2;
  auto out = torch::empty({B, m, n, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "box2x2", [&] {
    const scalar_t* src = x.data_ptr<scalar_t>();
    scalar_t* dst = out.data_ptr<scalar_t>();
    at::parallel_for(0, B * m, 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        int64_t b = r / m, i = r % m;
        const scalar_t* a0 = src + ((b * H + 2 * i) * W) * C;
        const scalar_t* a1 = a0 + W * C;
        scalar_t* o = dst + r * n * C;
        for (int64_t j = 0; j < n; ++j) {
          for (int64_t c = 0; c < C; ++c) {
            scalar_t s = a0[2 * j * C + c] + a1[2 * j * C + c];
            s = s + a0[(2 * j + 1) * C + c];
            o[j * C + c] = (s + a1[(2 * j + 1) * C + c]) * scalar_t(0.25);
          }
        }
      }
    });
  });
  return out;
}

torch::Tensor sample_forward(std::vector<torch::Tensor> levels, torch::Tensor uv,
                             torch::Tensor lod_in, torch::Tensor bias_t, torch::Tensor batch,
                             torch::Tensor border, int64_t filter, int64_t mip, int64_t wrap,
                             int64_t lod, int64_t per_batch, double bias) {
  Args a = make_args(levels, filter, mip, wrap, lod, per_batch, bias);
  Levels L = make_levels(levels, false, nullptr);
  int64_t P = uv.size(0);
  auto out = torch::empty({P, a.C}, levels[0].options());
  AT_DISPATCH_FLOATING_TYPES(levels[0].scalar_type(), "sample_forward", [&] {
    const scalar_t* g = lod == LOD_GIVEN ? nullptr : ptr_or_null<scalar_t>(lod_in);
    const scalar_t* lam = lod == LOD_GIVEN ? ptr_or_null<scalar_t>(lod_in) : nullptr;
    auto run = [&](auto cc, auto fi, auto wr) {
      forward_impl<scalar_t, decltype(cc)::value, decltype(fi)::value, decltype(wr)::value>(
          a, L, uv.data_ptr<scalar_t>(), g, lam, ptr_or_null<scalar_t>(bias_t),
          ptr_or_null<int64_t>(batch), border.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
          P);
    };
    dispatch(a, [&](auto cc, auto fi, auto wr) { run(cc, fi, wr); });
  });
  return out;
}

std::vector<torch::Tensor> sample_backward(
    std::vector<torch::Tensor> levels, torch::Tensor uv, torch::Tensor lod_in,
    torch::Tensor bias_t, torch::Tensor batch, torch::Tensor border, torch::Tensor grad_out,
    int64_t filter, int64_t mip, int64_t wrap, int64_t lod, int64_t per_batch, double bias,
    bool need_tex, bool need_uv, bool need_lod, bool need_border) {
  Args a = make_args(levels, filter, mip, wrap, lod, per_batch, bias);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(1) == a.C, "grad_out must be [P, C]");
  a.gs0 = grad_out.stride(0);
  a.gs1 = grad_out.stride(1);
  std::vector<torch::Tensor> grads;
  Levels L = make_levels(levels, need_tex, &grads);
  int64_t P = uv.size(0);
  auto opt = levels[0].options();
  torch::Tensor g_uv = need_uv ? torch::empty({P, 2}, opt) : torch::Tensor();
  bool given = lod == LOD_GIVEN;
  bool has_lod = lod != LOD_NONE && lod_in.numel() > 0;
  torch::Tensor g_lod = (need_lod && has_lod && !given) ? torch::empty({P, 4}, opt)
                                                        : torch::Tensor();
  bool want_lam = need_lod && (given || bias_t.numel() > 0);
  torch::Tensor g_lam = want_lam ? torch::empty({P}, opt) : torch::Tensor();
  torch::Tensor g_border = need_border ? torch::zeros({a.C}, opt) : torch::Tensor();
  bool atomic = at::get_num_threads() > 1 && P > 2048;
  AT_DISPATCH_FLOATING_TYPES(levels[0].scalar_type(), "sample_backward", [&] {
    const scalar_t* g = given ? nullptr : ptr_or_null<scalar_t>(lod_in);
    const scalar_t* lam = given ? ptr_or_null<scalar_t>(lod_in) : nullptr;
    auto pt = [](torch::Tensor& t) { return t.defined() ? t.data_ptr<scalar_t>() : nullptr; };
    auto run = [&](auto cc, auto at, auto fi, auto wr) {
      backward_impl<scalar_t, decltype(cc)::value, decltype(at)::value, decltype(fi)::value,
                    decltype(wr)::value>(
          a, L, uv.data_ptr<scalar_t>(), g, lam, ptr_or_null<scalar_t>(bias_t),
          ptr_or_null<int64_t>(batch), border.data_ptr<scalar_t>(),
          grad_out.data_ptr<scalar_t>(), pt(g_uv), pt(g_lod), pt(g_lam), pt(g_border),
          need_tex, P);
    };
    auto with_c = [&](auto at) {
      dispatch(a, [&](auto cc, auto fi, auto wr) { run(cc, at, fi, wr); });
    };
    if (atomic) with_c(std::true_type());
    else with_c(std::false_type());
  });
  std::vector<torch::Tensor> res = {g_uv, g_lod, g_lam, g_border};
  for (auto& t : grads) res.push_back(t);
  return res;
}

// The taps of the lookups at fixed coordinates (texture_operators._lookup_entries, which
// documents them): per probe p and one mip lookup, the flat indices [P, K] of its
// filter's taps into the concatenated pyramid and their weights [P, K] (the filter's
// separable weights times the probe weight, times the lookup's blend weight, times 0
// for border taps, which carry the clamped texel's index), in the PyTorch path's order
// of operations (texture_torch._taps), so the values are its own to the last bit.
// level [P] int64 (empty: level 0); h, w, base [L] int64: each level's size and first
// table index; probe_weight [P] (every probe's) and blend [P] (empty: none).
std::vector<torch::Tensor> lookup_taps(torch::Tensor uv, torch::Tensor level, torch::Tensor h,
                                       torch::Tensor w, torch::Tensor base, int64_t filter,
                                       int64_t wrap, torch::Tensor probe_weight,
                                       torch::Tensor blend) {
  TORCH_CHECK(uv.device().is_cpu() && uv.dim() == 2 && uv.size(1) == 2 && uv.is_contiguous(),
              "uv must be a contiguous CPU [P, 2] tensor");
  const int64_t P = uv.size(0), L = h.numel();
  const int64_t K1 = filter == NEAREST ? 1 : (filter == LINEAR ? 2 : 4), K = K1 * K1;
  for (const auto* t : {&h, &w, &base})
    TORCH_CHECK(t->scalar_type() == torch::kInt64 && t->is_contiguous() && t->numel() == L,
                "the level tables must be contiguous int64 [L]");
  TORCH_CHECK(level.numel() == 0 || (level.scalar_type() == torch::kInt64 &&
              level.is_contiguous() && level.numel() == P), "level must be int64 [P] or empty");
  TORCH_CHECK(probe_weight.scalar_type() == uv.scalar_type() && probe_weight.is_contiguous() &&
              probe_weight.numel() == P, "probe_weight must be [P] of uv's dtype");
  TORCH_CHECK(blend.numel() == 0 || (blend.scalar_type() == uv.scalar_type() &&
              blend.is_contiguous() && blend.numel() == P), "blend must be [P] or empty");
  auto idx = torch::empty({P, K}, uv.options().dtype(torch::kInt64));
  auto wgt = torch::empty({P, K}, uv.options());
  const bool border = wrap != REPEAT && wrap != MIRROR && wrap != CLAMP;
  const int fi = static_cast<int>(filter), wr = static_cast<int>(wrap);
  AT_DISPATCH_FLOATING_TYPES(uv.scalar_type(), "lookup_taps", [&] {
    using T = scalar_t;
    const T* UV = uv.data_ptr<T>();
    const int64_t* LV = level.numel() ? level.data_ptr<int64_t>() : nullptr;
    const int64_t *H = h.data_ptr<int64_t>(), *W = w.data_ptr<int64_t>(),
                  *BASE = base.data_ptr<int64_t>();
    const T* PW = probe_weight.data_ptr<T>();
    const T* BL = blend.numel() ? blend.data_ptr<T>() : nullptr;
    int64_t* I = idx.data_ptr<int64_t>();
    T* G = wgt.data_ptr<T>();
    at::parallel_for(0, P, 2048, [&](int64_t lo, int64_t hi) {
      int64_t iy[4], ix[4], by[4], bx[4];
      T wy[4], wx[4], dw[4];
      for (int64_t p = lo; p < hi; ++p) {
        const int64_t l = LV ? LV[p] : 0;
        TORCH_CHECK(l >= 0 && l < L, "level out of range");
        const int64_t nh = H[l], nw = W[l];
        // border: the clamped texels' indices, and which taps fall outside (-1)
        axis_taps(UV[2 * p + 1], nh, fi, border ? CLAMP : wr, iy, wy, dw);
        axis_taps(UV[2 * p], nw, fi, border ? CLAMP : wr, ix, wx, dw);
        if (border) {
          axis_taps(UV[2 * p + 1], nh, fi, wr, by, wy, dw);
          axis_taps(UV[2 * p], nw, fi, wr, bx, wx, dw);
        }
        for (int64_t a = 0; a < K1; ++a)
          for (int64_t b = 0; b < K1; ++b) {
            const int64_t k = p * K + a * K1 + b;
            T v = wy[a] * wx[b] * PW[p];
            if (BL) v = v * BL[p];
            if (border) v = v * T(by[a] >= 0 && bx[b] >= 0 ? 1 : 0);
            I[k] = iy[a] * nw + ix[b] + BASE[l];
            G[k] = v;
          }
      }
    });
  });
  return {idx, wgt};
}

// The sparse products and CSR construction of sparse_kernel.cpp.
std::vector<torch::Tensor> csr_transpose(torch::Tensor crow, torch::Tensor cols,
                                         torch::Tensor values, int64_t n_cols);
std::vector<torch::Tensor> csr_merge_rows(torch::Tensor rows, torch::Tensor cols,
                                          torch::Tensor values, int64_t n_rows);
torch::Tensor csr_matmul(torch::Tensor crow, torch::Tensor cols, torch::Tensor values,
                         torch::Tensor x);
std::vector<torch::Tensor> csr_select_rows(torch::Tensor crow, torch::Tensor cols,
                                           torch::Tensor values, torch::Tensor index);
std::vector<torch::Tensor> taps_entries(torch::Tensor prow, std::vector<torch::Tensor> idx,
                                        std::vector<torch::Tensor> wgt);
// The shading kernel of shade_kernel.cpp, built into the same extension.
torch::Tensor shade_forward(torch::Tensor texels, torch::Tensor tangent, torch::Tensor bitangent,
                            torch::Tensor normal, torch::Tensor view, torch::Tensor ldir,
                            torch::Tensor lw, int64_t F, int64_t K, double ks);
torch::Tensor shade_backward(torch::Tensor texels, torch::Tensor tangent,
                             torch::Tensor bitangent, torch::Tensor normal, torch::Tensor view,
                             torch::Tensor ldir, torch::Tensor lw, torch::Tensor grad_out,
                             int64_t F, int64_t K, double ks);
// The rasterizer's coverage, depth test, barycentrics and interpolation of
// raster_kernel.cpp.
void raster_coverage(torch::Tensor box, torch::Tensor depth, torch::Tensor edges,
                     torch::Tensor ids, int64_t width, torch::Tensor zbuf,
                     torch::Tensor tbuf);
void raster_barycentrics(torch::Tensor covered, torch::Tensor inv, torch::Tensor cx,
                         torch::Tensor cy, torch::Tensor cz, torch::Tensor wt,
                         int64_t height, int64_t width, torch::Tensor b,
                         torch::Tensor depth, torch::Tensor grad);
std::vector<torch::Tensor> raster_interpolate(torch::Tensor attr, torch::Tensor faces,
                                              torch::Tensor tri_id, torch::Tensor bary,
                                              torch::Tensor bary_grad, int64_t per_view);

// Every function runs without the interpreter lock (none touches Python objects), so a
// thread of the same process (an import, a data loader) runs beside it.
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("shade_forward", torch::wrap_pybind_function_no_gil(shade_forward), "shade_forward");
  m.def("shade_backward", torch::wrap_pybind_function_no_gil(shade_backward), "shade_backward");
  m.def("sample_forward", torch::wrap_pybind_function_no_gil(sample_forward), "sample_forward");
  m.def("sample_backward", torch::wrap_pybind_function_no_gil(sample_backward), "sample_backward");
  m.def("box2x2", torch::wrap_pybind_function_no_gil(box2x2), "box2x2");
  m.def("csr_transpose", torch::wrap_pybind_function_no_gil(csr_transpose), "csr_transpose");
  m.def("csr_merge_rows", torch::wrap_pybind_function_no_gil(csr_merge_rows), "csr_merge_rows");
  m.def("csr_matmul", torch::wrap_pybind_function_no_gil(csr_matmul), "csr_matmul");
  m.def("csr_select_rows", torch::wrap_pybind_function_no_gil(csr_select_rows),
        "csr_select_rows");
  m.def("taps_entries", torch::wrap_pybind_function_no_gil(taps_entries), "taps_entries");
  m.def("lookup_taps", torch::wrap_pybind_function_no_gil(lookup_taps), "lookup_taps");
  m.def("raster_coverage", torch::wrap_pybind_function_no_gil(raster_coverage), "raster_coverage");
  m.def("raster_barycentrics", torch::wrap_pybind_function_no_gil(raster_barycentrics),
        "raster_barycentrics");
  m.def("raster_interpolate", torch::wrap_pybind_function_no_gil(raster_interpolate),
        "raster_interpolate");
}
