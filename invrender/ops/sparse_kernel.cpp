// The fixed sparse operators of invrender.ops.texture_operators (the fit's texture
// lookups and pixel filters at fixed coordinates): their CSR construction from entries
// in row order, their transpose, and the product of a CSR matrix with a dense
// channels-last tensor, each row of the result summed over its entries in their stored
// order. Compiled with texture_kernel.cpp into one extension (texture_kernel.py builds
// and loads it).

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <vector>

// The transpose of a CSR matrix (crow [n_rows + 1], cols [E], values [E]) as CSR:
// (crow_t [n_cols + 1], its columns = the rows [E], values [E]), ordered by column and,
// within a column, by row (a counting sort, O(E)).
std::vector<torch::Tensor> csr_transpose(torch::Tensor crow, torch::Tensor cols,
                                         torch::Tensor values, int64_t n_cols) {
  TORCH_CHECK(crow.dtype() == torch::kInt64 && cols.dtype() == torch::kInt64,
              "csr_transpose: int64 crow and cols");
  const int64_t n_rows = crow.numel() - 1, E = cols.numel();
  auto crow_t = torch::zeros({n_cols + 1}, crow.options());
  auto out_rows = torch::empty({E}, crow.options());
  auto out_values = torch::empty({E}, values.options());
  const int64_t* cr = crow.data_ptr<int64_t>();
  const int64_t* c = cols.data_ptr<int64_t>();
  int64_t* ct = crow_t.data_ptr<int64_t>();
  int64_t* orow = out_rows.data_ptr<int64_t>();
  TORCH_CHECK(cr[n_rows] == E, "csr_transpose: crow does not end at the entry count");
  for (int64_t e = 0; e < E; ++e) {
    TORCH_CHECK(c[e] >= 0 && c[e] < n_cols, "csr_transpose: column out of range");
    ++ct[c[e] + 1];
  }
  for (int64_t j = 0; j < n_cols; ++j) ct[j + 1] += ct[j];
  std::vector<int64_t> next(ct, ct + n_cols);
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "csr_transpose", [&] {
    const scalar_t* v = values.data_ptr<scalar_t>();
    scalar_t* ov = out_values.data_ptr<scalar_t>();
    for (int64_t r = 0; r < n_rows; ++r)
      for (int64_t e = cr[r]; e < cr[r + 1]; ++e) {
        const int64_t pos = next[c[e]]++;
        orow[pos] = r;
        ov[pos] = v[e];
      }
  });
  return {crow_t, out_rows, out_values};
}

// Entries in row order (rows [E] nondecreasing in [0, n_rows), a row's entries in any
// order, repeats allowed) merged: each row's columns sorted and a repeated (row, col)
// summed, in the entries' order. Returns (crow [n_rows + 1], cols [E'], values [E']).
std::vector<torch::Tensor> csr_merge_rows(torch::Tensor rows, torch::Tensor cols,
                                          torch::Tensor values, int64_t n_rows) {
  TORCH_CHECK(rows.dtype() == torch::kInt64 && cols.dtype() == torch::kInt64,
              "csr_merge_rows: int64 rows and cols");
  const int64_t E = cols.numel();
  const int64_t* r = rows.data_ptr<int64_t>();
  const int64_t* c = cols.data_ptr<int64_t>();
  std::vector<int64_t> start(n_rows + 1, 0);
  for (int64_t e = 0; e < E; ++e) {
    TORCH_CHECK(r[e] >= 0 && r[e] < n_rows && (e == 0 || r[e] >= r[e - 1]),
                "csr_merge_rows: rows must be nondecreasing and in range");
    ++start[r[e] + 1];
  }
  for (int64_t i = 0; i < n_rows; ++i) start[i + 1] += start[i];
  auto tmp_cols = torch::empty({E}, cols.options());
  auto tmp_values = torch::empty({E}, values.options());
  std::vector<int64_t> kept(n_rows, 0);
  auto crow = torch::zeros({n_rows + 1}, rows.options());
  auto out_cols = torch::empty({0}, cols.options());
  auto out_values = torch::empty({0}, values.options());
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "csr_merge_rows", [&] {
    const scalar_t* v = values.data_ptr<scalar_t>();
    int64_t* tc = tmp_cols.data_ptr<int64_t>();
    scalar_t* tv = tmp_values.data_ptr<scalar_t>();
    at::parallel_for(0, n_rows, 1024, [&](int64_t i0, int64_t i1) {
      std::vector<int64_t> order;
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t s = start[i], n = start[i + 1] - s;
        order.resize(n);
        for (int64_t k = 0; k < n; ++k) order[k] = s + k;
        std::stable_sort(order.begin(), order.end(),
                         [&](int64_t a, int64_t b) { return c[a] < c[b]; });
        int64_t m = 0;
        for (int64_t k = 0; k < n; ++k) {
          const int64_t e = order[k];
          if (m > 0 && tc[s + m - 1] == c[e]) {
            tv[s + m - 1] += v[e];
          } else {
            tc[s + m] = c[e];
            tv[s + m] = v[e];
            ++m;
          }
        }
        kept[i] = m;
      }
    });
    int64_t* cr = crow.data_ptr<int64_t>();
    for (int64_t i = 0; i < n_rows; ++i) cr[i + 1] = cr[i] + kept[i];
    out_cols = torch::empty({cr[n_rows]}, cols.options());
    out_values = torch::empty({cr[n_rows]}, values.options());
    int64_t* oc = out_cols.data_ptr<int64_t>();
    scalar_t* ov = out_values.data_ptr<scalar_t>();
    at::parallel_for(0, n_rows, 1024, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i)
        for (int64_t k = 0; k < kept[i]; ++k) {
          oc[cr[i] + k] = tc[start[i] + k];
          ov[cr[i] + k] = tv[start[i] + k];
        }
    });
  });
  return {crow, out_cols, out_values};
}

namespace {

// Rows [r0, r1) of y = M x, with NC channels fixed at compile time (0: nc at run time),
// so that a row's sums stay in registers. Returns false where a column is out of range.
template <typename T, int NC>
bool csr_rows(const int64_t* cr, const int64_t* c, const T* v, const T* x, T* y,
              int64_t r0, int64_t r1, int64_t nc, int64_t n_cols) {
  constexpr int kMax = NC > 0 ? NC : 1;
  constexpr int64_t kAhead = 16;
  bool ok = true;
  for (int64_t r = r0; r < r1; ++r) {
    T* out = y + r * nc;
    if constexpr (NC > 0) {
      T acc[kMax];
      for (int k = 0; k < NC; ++k) acc[k] = T(0);
      const int64_t end = cr[r + 1];
      for (int64_t e = cr[r]; e < end; ++e) {
        const int64_t j = c[e];
        if (j < 0 || j >= n_cols) { ok = false; continue; }
        if (e + kAhead < end) {  // the gathers' latency: a transpose's rows jump
          const int64_t ja = c[e + kAhead];
          if (ja >= 0 && ja < n_cols) __builtin_prefetch(x + ja * NC);
        }
        const T w = v[e];
        const T* xr = x + j * NC;
        for (int k = 0; k < NC; ++k) acc[k] += w * xr[k];
      }
      for (int k = 0; k < NC; ++k) out[k] = acc[k];
    } else {
      std::fill(out, out + nc, T(0));
      for (int64_t e = cr[r]; e < cr[r + 1]; ++e) {
        const int64_t j = c[e];
        if (j < 0 || j >= n_cols) { ok = false; continue; }
        const T w = v[e];
        const T* xr = x + j * nc;
        for (int64_t k = 0; k < nc; ++k) out[k] += w * xr[k];
      }
    }
  }
  return ok;
}

}  // namespace

// The product y = M x of a CSR matrix M (crow [R + 1], cols [E], values [E]) with a
// dense x [M_cols, C] (values' dtype, contiguous): y [R, C], each row r the sum over its
// entries e in stored order of values[e] * x[cols[e]] (rows in parallel; no atomics).
torch::Tensor csr_matmul(torch::Tensor crow, torch::Tensor cols, torch::Tensor values,
                         torch::Tensor x) {
  TORCH_CHECK(crow.dtype() == torch::kInt64 && cols.dtype() == torch::kInt64 &&
                  crow.is_contiguous() && cols.is_contiguous(),
              "csr_matmul: contiguous int64 crow and cols");
  TORCH_CHECK(x.dim() == 2 && x.is_contiguous() && values.is_contiguous() &&
                  x.scalar_type() == values.scalar_type() && x.device().is_cpu(),
              "csr_matmul: x must be a contiguous [cols, C] CPU tensor of values' dtype");
  const int64_t R = crow.numel() - 1, C = x.size(1), n_cols = x.size(0);
  const int64_t* cr = crow.data_ptr<int64_t>();
  const int64_t* c = cols.data_ptr<int64_t>();
  TORCH_CHECK(R >= 0 && cr[R] == cols.numel() && values.numel() == cols.numel(),
              "csr_matmul: crow does not end at the entry count");
  auto out = torch::empty({R, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "csr_matmul", [&] {
    const scalar_t* v = values.data_ptr<scalar_t>();
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    std::atomic<bool> in_range{true};
    at::parallel_for(0, R, 4096, [&](int64_t r0, int64_t r1) {
      bool ok;
      switch (C) {
        case 1: ok = csr_rows<scalar_t, 1>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 2: ok = csr_rows<scalar_t, 2>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 3: ok = csr_rows<scalar_t, 3>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 4: ok = csr_rows<scalar_t, 4>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 6: ok = csr_rows<scalar_t, 6>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 7: ok = csr_rows<scalar_t, 7>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        case 8: ok = csr_rows<scalar_t, 8>(cr, c, v, xp, o, r0, r1, C, n_cols); break;
        default: ok = csr_rows<scalar_t, 0>(cr, c, v, xp, o, r0, r1, C, n_cols);
      }
      if (!ok) in_range = false;
    });
    TORCH_CHECK(in_range.load(), "csr_matmul: column out of range");
  });
  return out;
}

// The rows index [R'] (int64, repeats allowed) of a CSR matrix (crow [R + 1], cols [E],
// values [E]), in that order: (crow' [R' + 1], cols' [E'], values' [E']), each row's
// entries as stored.
std::vector<torch::Tensor> csr_select_rows(torch::Tensor crow, torch::Tensor cols,
                                           torch::Tensor values, torch::Tensor index) {
  TORCH_CHECK(crow.dtype() == torch::kInt64 && cols.dtype() == torch::kInt64 &&
                  index.dtype() == torch::kInt64 && crow.is_contiguous() &&
                  cols.is_contiguous() && values.is_contiguous() && index.is_contiguous(),
              "csr_select_rows: contiguous int64 crow, cols and index");
  const int64_t R = crow.numel() - 1, n = index.numel();
  const int64_t* cr = crow.data_ptr<int64_t>();
  const int64_t* ix = index.data_ptr<int64_t>();
  auto new_crow = torch::empty({n + 1}, crow.options());
  int64_t* nc = new_crow.data_ptr<int64_t>();
  nc[0] = 0;
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(ix[i] >= 0 && ix[i] < R, "csr_select_rows: row ", ix[i], " out of range");
    nc[i + 1] = nc[i] + (cr[ix[i] + 1] - cr[ix[i]]);
  }
  auto out_cols = torch::empty({nc[n]}, cols.options());
  auto out_values = torch::empty({nc[n]}, values.options());
  const int64_t* c = cols.data_ptr<int64_t>();
  int64_t* oc = out_cols.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "csr_select_rows", [&] {
    const scalar_t* v = values.data_ptr<scalar_t>();
    scalar_t* ov = out_values.data_ptr<scalar_t>();
    at::parallel_for(0, n, 4096, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t s = cr[ix[i]], len = cr[ix[i] + 1] - s;
        std::copy(c + s, c + s + len, oc + nc[i]);
        std::copy(v + s, v + s + len, ov + nc[i]);
      }
    });
  });
  return {new_crow, out_cols, out_values};
}

// The non-zero taps of lookups at fixed coordinates as entries in row order: per probe
// p (prow [P] its row, nondecreasing), lookup after lookup (idx[i], wgt[i] [P, K_i]),
// tap after tap, the entries (prow[p], idx[i][p, k], wgt[i][p, k]) whose weight is not
// zero. Returns (rows [E], cols [E], values [E]), the input of csr_merge_rows.
std::vector<torch::Tensor> taps_entries(torch::Tensor prow, std::vector<torch::Tensor> idx,
                                        std::vector<torch::Tensor> wgt) {
  TORCH_CHECK(prow.dtype() == torch::kInt64 && prow.is_contiguous() &&
                  idx.size() == wgt.size() && !wgt.empty(),
              "taps_entries: int64 prow and as many index as weight tensors");
  const int64_t P = prow.numel();
  const auto dtype = wgt[0].scalar_type();
  for (size_t i = 0; i < idx.size(); ++i)
    TORCH_CHECK(idx[i].dtype() == torch::kInt64 && idx[i].is_contiguous() &&
                    wgt[i].is_contiguous() && wgt[i].scalar_type() == dtype &&
                    idx[i].dim() == 2 && idx[i].size(0) == P &&
                    wgt[i].sizes() == idx[i].sizes(),
                "taps_entries: contiguous [P, K] int64 indices and weights of one dtype");
  auto rows = torch::empty({0}, prow.options());
  auto cols = torch::empty({0}, prow.options());
  auto values = torch::empty({0}, wgt[0].options());
  AT_DISPATCH_FLOATING_TYPES(dtype, "taps_entries", [&] {
    int64_t E = 0;
    for (size_t i = 0; i < wgt.size(); ++i) {
      const scalar_t* w = wgt[i].data_ptr<scalar_t>();
      for (int64_t e = 0; e < wgt[i].numel(); ++e) E += w[e] != scalar_t(0);
    }
    rows = torch::empty({E}, prow.options());
    cols = torch::empty({E}, prow.options());
    values = torch::empty({E}, wgt[0].options());
    int64_t* r = rows.data_ptr<int64_t>();
    int64_t* c = cols.data_ptr<int64_t>();
    scalar_t* v = values.data_ptr<scalar_t>();
    const int64_t* pr = prow.data_ptr<int64_t>();
    int64_t n = 0;
    for (int64_t p = 0; p < P; ++p)
      for (size_t i = 0; i < wgt.size(); ++i) {
        const int64_t K = wgt[i].size(1);
        const scalar_t* w = wgt[i].data_ptr<scalar_t>() + p * K;
        const int64_t* x = idx[i].data_ptr<int64_t>() + p * K;
        for (int64_t k = 0; k < K; ++k)
          if (w[k] != scalar_t(0)) { r[n] = pr[p]; c[n] = x[k]; v[n] = w[k]; ++n; }
      }
  });
  return {rows, cols, values};
}
