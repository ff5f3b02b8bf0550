// The constraint solve of one step (thesis 3.2.2.7: projected Gauss-Seidel on the lo-hi
// LCP, eqs. 3.81-3.84) as one XLA FFI custom call on the CPU, for a batch of worlds:
// the set-up of the rows (M^-1 J^T, the inverse diagonal of A^s = J M^-1 J^T + S of
// eq. 3.75, the warm start), the accelerated sweeps and the LCP residual. The same
// arithmetic, row by row and in the same order, as the pure-JAX reference
// `physcap_jax.sim.solver._solve_jax` with its compact sweeps (`_sweeps_compact`).
//
// Arrays are batch-first, W worlds (each world's data contiguous); R rows, nb bodies:
//   jx, jy (W, R, 6)   the row Jacobians on the row's two bodies
//   scal   (W, R, 9)   rhs, cfm, lo, hi, mu, prhs, plo, phi (solver._SCALARS), lam0
//   v      (W, nb, 6)  velocities before the constraint impulses [linear, angular]
//   minv   (W, nb), iinv (W, nb, 3, 3)  inverse masses and world inverse inertias
//   omega, momentum (W)
//   static, per entry e of the sweep order (colour by colour, column by column, the
//   blocks of a column): erow (the flat row), ebx, eby (its bodies; nb = the static
//   world), enorm (for a friction row the entry of its normal row, else -1), esplit
//   (1: the split-impulse pseudo row is updated too).
// Results: v (W, nb, 6), p (W, nb, 6) pseudo velocities, lam (W, R), residual max and
// rms (W).
//
// Each sweep starts from x_k + beta (x_k - x_{k-1}) (heavy-ball momentum; none before
// the first and the last sweep), x = (v, lam) and, with split impulse, (p, plam).
//
// Worlds are solved in tiles of kTile: the tile's rows are packed once into a buffer
// that stays in cache for all sweeps, and every operation is on vectors of the tile's
// worlds (GCC/Clang vector extensions). Floating-point contraction is off in the build,
// so a world gives the same bits whatever its position in the batch.

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// the arithmetic compiled per vector width, chosen at load time by the CPU (a build may
// define PHYSCAP_CLONES itself: empty for one width, as scripts/bench_isa_cap.py does)
#if !defined(PHYSCAP_CLONES) && defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define PHYSCAP_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef PHYSCAP_CLONES
#define PHYSCAP_CLONES
#endif

namespace {

constexpr int kTile = 8;
// a tile's worlds as one vector
typedef float vf __attribute__((vector_size(kTile * sizeof(float))));

// zeroed storage of n vectors, aligned to a cache line (std::vector does not keep the
// alignment of a vector type)
class VBuf {
 public:
  VBuf() = default;
  VBuf(const VBuf&) = delete;
  VBuf& operator=(const VBuf&) = delete;
  ~VBuf() { std::free(p_); }
  void resize(size_t n) {
    std::free(p_);
    n_ = n;
    const size_t bytes = ((n * sizeof(vf) + 63) / 64 + 1) * 64;
    p_ = static_cast<vf*>(std::aligned_alloc(64, bytes));
    zero();
  }
  void zero() { std::memset(static_cast<void*>(p_), 0, n_ * sizeof(vf)); }
  void copy_from(const VBuf& o) {
    std::memcpy(static_cast<void*>(p_), static_cast<const void*>(o.p_), n_ * sizeof(vf));
  }
  vf* data() { return p_; }
  const vf* data() const { return p_; }
  vf& operator[](size_t i) { return p_[i]; }
  const vf& operator[](size_t i) const { return p_[i]; }

 private:
  vf* p_ = nullptr;
  size_t n_ = 0;
};

// scalar fields of scal, the order of solver._SCALARS; the warm-start impulse follows
enum { kRhs = 0, kCfm, kLo, kHi, kMu, kPrhs, kPlo, kPhi, kLam0, kNScal };
// packed fields of an entry: the gathered jx, jy and scal, and M^-1 J^T and dinv of the set-up
enum { kJx = 0, kJy = 6, kMx = 12, kMy = 18, kDinv = 24, kSc = 25, kFields = kSc + kNScal };

struct Index {
  int64_t ne;
  const int32_t *row, *bx, *by, *norm, *split;
  bool any_split;
};

inline vf Min(vf a, vf b) { return a < b ? a : b; }
inline vf Max(vf a, vf b) { return a > b ? a : b; }
inline vf Clip(vf x, vf lo, vf hi) { return Min(Max(x, lo), hi); }
inline vf Splat(float x) { return vf{} + x; }

// J v of an entry: the six products of each body summed in order, then the two sums added
inline vf Dot(const vf* r, const vf* vx, const vf* vy) {
  vf a = r[kJx] * vx[0];
  for (int k = 1; k < 6; ++k) a += r[kJx + k] * vx[k];
  vf b = r[kJy] * vy[0];
  for (int k = 1; k < 6; ++k) b += r[kJy + k] * vy[k];
  return a + b;
}

inline void Apply(const vf* r, vf* vx, vf* vy, vf d) {
  for (int k = 0; k < 6; ++k) vx[k] += r[kMx + k] * d;
  for (int k = 0; k < 6; ++k) vy[k] += r[kMy + k] * d;
}

// lane t of dst[i * dst_stride + k] = src[map[i] * stride + k] (map null: i), k < stride,
// for the n items of `stride` floats of one world's contiguous data
inline void Gather(vf* dst, const float* src, int64_t n, int stride, const int32_t* map,
                   int t, int64_t dst_stride) {
  for (int64_t i = 0; i < n; ++i) {
    const float* s = src + (map ? map[i] : i) * stride;
    vf* d = dst + i * dst_stride;
    for (int k = 0; k < stride; ++k) d[k][t] = s[k];
  }
}

// the inverse of Gather without a map: dst[i] = lane t of src[i], i < n
inline void Scatter(float* dst, const vf* src, int64_t n, int t) {
  for (int64_t i = 0; i < n; ++i) dst[i] = src[i][t];
}

// the bounds of an entry's impulse: [lo, hi], or +-mu lambda_n of its normal row's
// current impulse for a friction row (3.4.4)
inline void Bounds(const Index& I, int64_t e, const vf* r, const vf* lam, vf* lo, vf* hi) {
  if (I.norm[e] >= 0) {
    *hi = r[kSc + kMu] * lam[I.norm[e]];
    *lo = -*hi;
  } else {
    *lo = r[kSc + kLo];
    *hi = r[kSc + kHi];
  }
}

struct Tile {
  VBuf rows, v, vprev, p, pprev, lam, lprev, plam, plprev, minv, iinv;
};

// The set-up of solver._colour_setup / _set_up_colours for one tile, on the gathered
// rows: M^-1 J^T and the inverse diagonal, the warm-start impulses clipped to their
// bounds and applied.
PHYSCAP_CLONES void SetUp(const Index& I, int64_t nb, Tile& t) {
  const vf zero = vf{};
  for (int64_t e = 0; e < I.ne; ++e) {
    vf* r = t.rows.data() + e * kFields;
    const int32_t bodies[2] = {I.bx[e], I.by[e]};
    vf diag = zero;
    for (int s = 0; s < 2; ++s) {
      const int32_t b = bodies[s];
      const vf* jj = r + (s ? kJy : kJx);
      vf* m = r + (s ? kMy : kMx);
      if (b >= nb) {  // the static world: M^-1 = 0
        for (int k = 0; k < 6; ++k) m[k] = zero;
      } else {
        const vf mi = t.minv[b];
        const vf* ii = t.iinv.data() + b * 9;
        for (int k = 0; k < 3; ++k) m[k] = mi * jj[k];
        for (int a = 0; a < 3; ++a) {
          vf acc = ii[a * 3] * jj[3];
          acc += ii[a * 3 + 1] * jj[4];
          acc += ii[a * 3 + 2] * jj[5];
          m[3 + a] = acc;
        }
      }
      vf dd = jj[0] * m[0];
      for (int k = 1; k < 6; ++k) dd += jj[k] * m[k];
      diag = s ? diag + dd : dd;
    }
    diag += r[kSc + kCfm];
    const vf tiny = Splat(1e-12f);
    const vf safe = diag > tiny ? diag : Splat(1.f);
    r[kDinv] = diag > tiny ? Splat(1.f) / safe : zero;
    const vf l0 = Clip(r[kSc + kLam0], r[kSc + kLo], r[kSc + kHi]);
    t.lam[e] = l0;
    vf* vx = t.v.data() + static_cast<int64_t>(I.bx[e]) * 6;
    vf* vy = t.v.data() + static_cast<int64_t>(I.by[e]) * 6;
    Apply(r, vx, vy, l0);
  }
  for (int k = 0; k < 6; ++k) t.v[nb * 6 + k] = zero;  // the world stays at rest
}

// One sweep (solver._sweep_compact): per entry the split-impulse pseudo row, then the
// real row, its impulse projected onto [lo, hi] or onto +-mu lambda_n (3.4.4).
PHYSCAP_CLONES void Sweep(const Index& I, const vf* rows, const vf& om, vf* v, vf* p,
                          vf* lam, vf* plam) {
  for (int64_t e = 0; e < I.ne; ++e) {
    const vf* r = rows + e * kFields;
    const vf dinv = r[kDinv];
    const vf cfm = r[kSc + kCfm];
    const int64_t bx = static_cast<int64_t>(I.bx[e]) * 6;
    const int64_t by = static_cast<int64_t>(I.by[e]) * 6;
    if (I.split[e]) {
      const vf pl = plam[e];
      const vf pv = Dot(r, p + bx, p + by);
      const vf pn = Clip(pl + om * (r[kSc + kPrhs] - pv - cfm * pl) * dinv, r[kSc + kPlo],
                         r[kSc + kPhi]);
      plam[e] = pn;
      Apply(r, p + bx, p + by, pn - pl);
    }
    const vf l = lam[e];
    const vf jv = Dot(r, v + bx, v + by);
    const vf dl = (r[kSc + kRhs] - jv - cfm * l) * dinv;
    vf lo, hi;
    Bounds(I, e, r, lam, &lo, &hi);
    const vf ln = Clip(l + om * dl, lo, hi);
    lam[e] = ln;
    Apply(r, v + bx, v + by, ln - l);
  }
}

// x = x + b (x - prev), prev = the old x
PHYSCAP_CLONES void Extrapolate(vf* x, vf* prev, int64_t n, const vf& b) {
  for (int64_t j = 0; j < n; ++j) {
    const vf xo = x[j];
    x[j] = xo + b * (xo - prev[j]);
    prev[j] = xo;
  }
}

// The LCP residual of solver._residual: per row J v + cfm lambda - rhs, projected on the
// active bounds; returns (max |.|, sum of squares) over the entries.
PHYSCAP_CLONES void Residual(const Index& I, const vf* rows, const vf* v, const vf* lam,
                             vf* mx, vf* sq) {
  const vf tol = Splat(1e-7f), zero = vf{};
  vf m = zero, s = zero;
  for (int64_t e = 0; e < I.ne; ++e) {
    const vf* r = rows + e * kFields;
    const vf l = lam[e];
    const vf jv = Dot(r, v + static_cast<int64_t>(I.bx[e]) * 6,
                      v + static_cast<int64_t>(I.by[e]) * 6);
    const vf res = jv + r[kSc + kCfm] * l - r[kSc + kRhs];
    vf lo, hi;
    Bounds(I, e, r, lam, &lo, &hi);
    const auto at_lo = l <= lo + tol;
    const auto at_hi = l >= hi - tol;
    vf viol = at_hi ? Max(res, zero) : res;
    viol = at_lo ? Min(res, zero) : viol;
    viol = (at_lo & at_hi) ? zero : viol;
    const vf a = viol < zero ? -viol : viol;
    m = Max(m, a);
    s += viol * viol;
  }
  *mx = m;
  *sq = s;
}

ffi::Error SolveImpl(ffi::Buffer<ffi::F32> jx, ffi::Buffer<ffi::F32> jy,
                     ffi::Buffer<ffi::F32> scal, ffi::Buffer<ffi::F32> v0,
                     ffi::Buffer<ffi::F32> minv, ffi::Buffer<ffi::F32> iinv,
                     ffi::Buffer<ffi::F32> omega, ffi::Buffer<ffi::F32> momentum,
                     ffi::Buffer<ffi::S32> erow, ffi::Buffer<ffi::S32> ebx,
                     ffi::Buffer<ffi::S32> eby, ffi::Buffer<ffi::S32> enorm,
                     ffi::Buffer<ffi::S32> esplit, ffi::ResultBuffer<ffi::F32> v_out,
                     ffi::ResultBuffer<ffi::F32> p_out, ffi::ResultBuffer<ffi::F32> lam_out,
                     ffi::ResultBuffer<ffi::F32> rmax_out,
                     ffi::ResultBuffer<ffi::F32> rrms_out, int64_t nsweeps) {
  const auto dj = jx.dimensions();
  const auto dv = v0.dimensions();
  if (dj.size() != 3 || dj[2] != 6 || scal.dimensions()[2] != kNScal || dv.size() != 3)
    return ffi::Error::InvalidArgument("physcap pgs: jx (W, R, 6), scal (W, R, 9)");
  const int64_t W = dj[0], R = dj[1], nb = dv[1];
  Index I;
  I.ne = static_cast<int64_t>(erow.element_count());
  I.row = erow.typed_data();
  I.bx = ebx.typed_data();
  I.by = eby.typed_data();
  I.norm = enorm.typed_data();
  I.split = esplit.typed_data();
  I.any_split = false;
  for (int64_t e = 0; e < I.ne; ++e) I.any_split = I.any_split || I.split[e];
  const int64_t nv = (nb + 1) * 6;
  Tile t;
  t.rows.resize(I.ne * kFields);
  for (auto* x : {&t.v, &t.vprev, &t.p, &t.pprev}) x->resize(nv);
  for (auto* x : {&t.lam, &t.lprev, &t.plam, &t.plprev}) x->resize(I.ne);
  t.minv.resize(nb);
  t.iinv.resize(nb * 9);
  VBuf lam_rows, om, mo;
  lam_rows.resize(R);
  om.resize(1);
  mo.resize(1);
  const float rows_n = static_cast<float>(R > 0 ? R : 1);
  for (int64_t w0 = 0; w0 < W; w0 += kTile) {
    const int nt = static_cast<int>(W - w0 < kTile ? W - w0 : kTile);
    if (nt < kTile) {  // a partial tile: the unused lanes are zero
      for (auto* x : {&t.rows, &t.v, &t.minv, &t.iinv, &om, &mo}) x->zero();
    }
    for (int l = 0; l < nt; ++l) {
      const int64_t w = w0 + l;
      vf* rows = t.rows.data();
      Gather(rows + kJx, jx.typed_data() + w * R * 6, I.ne, 6, I.row, l, kFields);
      Gather(rows + kJy, jy.typed_data() + w * R * 6, I.ne, 6, I.row, l, kFields);
      Gather(rows + kSc, scal.typed_data() + w * R * kNScal, I.ne, kNScal, I.row, l, kFields);
      Gather(t.v.data(), v0.typed_data() + w * nb * 6, nb, 6, nullptr, l, 6);
      Gather(t.minv.data(), minv.typed_data() + w * nb, nb, 1, nullptr, l, 1);
      Gather(t.iinv.data(), iinv.typed_data() + w * nb * 9, nb, 9, nullptr, l, 9);
      om[0][l] = omega.typed_data()[w];
      mo[0][l] = momentum.typed_data()[w];
    }
    SetUp(I, nb, t);
    t.p.zero();
    t.plam.zero();
    t.vprev.copy_from(t.v);
    t.lprev.copy_from(t.lam);
    t.pprev.copy_from(t.p);
    t.plprev.copy_from(t.plam);
    const vf zero = vf{};
    for (int64_t k = 0; k < nsweeps; ++k) {
      const vf& b = (k > 0 && k < nsweeps - 1) ? mo[0] : zero;
      Extrapolate(t.v.data(), t.vprev.data(), nv, b);
      Extrapolate(t.lam.data(), t.lprev.data(), I.ne, b);
      if (I.any_split) {
        Extrapolate(t.p.data(), t.pprev.data(), nv, b);
        Extrapolate(t.plam.data(), t.plprev.data(), I.ne, b);
      }
      Sweep(I, t.rows.data(), om[0], t.v.data(), t.p.data(), t.lam.data(), t.plam.data());
    }
    vf mx, sq;
    Residual(I, t.rows.data(), t.v.data(), t.lam.data(), &mx, &sq);
    for (int64_t e = 0; e < I.ne; ++e) lam_rows[I.row[e]] = t.lam[e];
    for (int l = 0; l < nt; ++l) {
      const int64_t w = w0 + l;
      rmax_out->typed_data()[w] = mx[l];
      rrms_out->typed_data()[w] = std::sqrt(sq[l] / rows_n);
      Scatter(v_out->typed_data() + w * nb * 6, t.v.data(), nb * 6, l);
      Scatter(p_out->typed_data() + w * nb * 6, t.p.data(), nb * 6, l);
      Scatter(lam_out->typed_data() + w * R, lam_rows.data(), R, l);
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PhyscapPgsSolve, SolveImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // jx
                                  .Arg<ffi::Buffer<ffi::F32>>()  // jy
                                  .Arg<ffi::Buffer<ffi::F32>>()  // scal
                                  .Arg<ffi::Buffer<ffi::F32>>()  // v
                                  .Arg<ffi::Buffer<ffi::F32>>()  // minv
                                  .Arg<ffi::Buffer<ffi::F32>>()  // iinv
                                  .Arg<ffi::Buffer<ffi::F32>>()  // omega
                                  .Arg<ffi::Buffer<ffi::F32>>()  // momentum
                                  .Arg<ffi::Buffer<ffi::S32>>()  // erow
                                  .Arg<ffi::Buffer<ffi::S32>>()  // ebx
                                  .Arg<ffi::Buffer<ffi::S32>>()  // eby
                                  .Arg<ffi::Buffer<ffi::S32>>()  // enorm
                                  .Arg<ffi::Buffer<ffi::S32>>()  // esplit
                                  .Ret<ffi::Buffer<ffi::F32>>()  // v
                                  .Ret<ffi::Buffer<ffi::F32>>()  // p
                                  .Ret<ffi::Buffer<ffi::F32>>()  // lam
                                  .Ret<ffi::Buffer<ffi::F32>>()  // residual max
                                  .Ret<ffi::Buffer<ffi::F32>>()  // residual rms
                                  .Attr<int64_t>("nsweeps"));
