// The constraint solve of one step (thesis 3.2.2.7: projected Gauss-Seidel on the lo-hi
// LCP, eqs. 3.81-3.84) as one XLA FFI custom call on the CPU, for a batch of worlds:
// the set-up of the rows (M^-1 J^T, the inverse diagonal of A^s = J M^-1 J^T + S of
// eq. 3.75, the warm start), the accelerated sweeps and the LCP residual. The same
// arithmetic, row by row and in the same order, as the pure-JAX reference
// `physcap_jax.sim.solver._solve_jax` with its compact sweeps (`_sweeps_compact`).
//
// Arrays are batch-first, W worlds (each world's data contiguous), or with the attribute
// batch_last = 1 batch-last (the world the last axis: (R, 6, W) and so on, the layout of
// `step_batch`, whose tiles are then one vector load per component); R rows, nb bodies:
//   jx, jy (W, R, 6)   the row Jacobians on the row's two bodies
//   scal   (W, R, 9)   rhs, cfm, lo, hi, mu, prhs, plo, phi (solver._SCALARS), lam0
//   v      (W, nb, 6)  velocities before the constraint impulses [linear, angular]
//   minv   (W, nb), iinv (W, nb, 3, 3)  inverse masses and world inverse inertias
//   omega, momentum (W)
//   static, per entry e of the sweep order (colour by colour, column by column, the
//   blocks of a column): erow (the flat row), ebx, eby (its bodies; nb = the static
//   world), enorm (for a friction row the entry of its normal row, else -1), esplit
//   (1: the split-impulse pseudo row is updated too).
// Results (in the layout of the arguments): v (W, nb, 6), p (W, nb, 6) pseudo
// velocities, lam (W, R), residual max and rms (W).
//
// Each sweep starts from x_k + beta (x_k - x_{k-1}) (heavy-ball momentum; none before
// the first and the last sweep), x = (v, lam) and, with split impulse, (p, plam).
//
// Worlds are solved in tiles of 8: the tile's rows are packed once into a buffer that
// stays in cache for all sweeps, and every operation is on vectors of the tile's worlds
// (GCC/Clang vector extensions). One or two worlds left over (a batch of one, or the one world left
// over) is solved alone in a tile of one float, with an eighth of the memory; more are
// padded into a tile of 8. The sweeps skip the structural zeros of the rows (`Sparse`). Floating-point
// contraction is off in the build, so a world gives the same bits whatever its position
// in the batch and whatever the width of its tile.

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
#define PHYSCAP_INLINE inline __attribute__((always_inline))

namespace {

// the two tile widths: a tile's worlds as one vector (float and the mask of a compare)
struct Wide {
  static constexpr int n = 8;
  typedef float vf __attribute__((vector_size(n * sizeof(float))));
  typedef int32_t vi __attribute__((vector_size(n * sizeof(int32_t))));
};
struct Single {  // plain scalars (GCC's one-lane vectors compile to slower code)
  static constexpr int n = 1;
  typedef float vf;
  typedef int32_t vi;
};

// lane l of a tile's vector (a scalar is its own lane 0)
template <class V>
PHYSCAP_INLINE auto& Lane(V& x, int l) { return x[l]; }
PHYSCAP_INLINE float& Lane(float& x, int) { return x; }
PHYSCAP_INLINE int32_t& Lane(int32_t& x, int) { return x; }
template <class V>
PHYSCAP_INLINE float Lane(const V& x, int l) { return x[l]; }
PHYSCAP_INLINE float Lane(const float& x, int) { return x; }

// per lane: `bit` where x != 0, else 0 (a vector compare's lanes are all ones or zero; a
// scalar compare's bool is 1)
template <class V>
PHYSCAP_INLINE auto NonzeroBit(const V& x, int32_t bit) { return (x != V{}) & bit; }
PHYSCAP_INLINE int32_t NonzeroBit(float x, int32_t bit) { return x != 0.f ? bit : 0; }
// whether every lane of a compare's mask is set
template <class M>
PHYSCAP_INLINE bool AllSet(const M& m) {
  bool all = true;
  for (size_t l = 0; l < sizeof(M) / sizeof(int32_t); ++l) all = all && m[l] != 0;
  return all;
}
PHYSCAP_INLINE bool AllSet(bool m) { return m; }
PHYSCAP_INLINE bool AllSet(int m) { return m != 0; }
constexpr int kTile = Wide::n;
constexpr int kAlone = 1;  // leftover worlds up to this many are solved in tiles of one

// storage of n vectors, aligned to a cache line (std::vector does not keep the alignment
// of a vector type); kept between calls (thread-local tiles), grown when too small
template <class T>
class VBuf {
  typedef typename T::vf vf;

 public:
  VBuf() = default;
  VBuf(const VBuf&) = delete;
  VBuf& operator=(const VBuf&) = delete;
  ~VBuf() { std::free(p_); }
  void reserve(size_t n) {
    n_ = n;
    if (n <= cap_) return;
    std::free(p_);
    cap_ = n;
    const size_t bytes = ((n * sizeof(vf) + 63) / 64 + 1) * 64;
    p_ = static_cast<vf*>(std::aligned_alloc(64, bytes));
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
  size_t n_ = 0, cap_ = 0;
};

// scalar fields of scal, the order of solver._SCALARS; the warm-start impulse follows
enum { kRhs = 0, kCfm, kLo, kHi, kMu, kPrhs, kPlo, kPhi, kLam0, kNScal };
// packed fields of an entry: the gathered jx, jy and scal, and M^-1 J^T and dinv of the
// set-up (jy follows jx and M^-1 J^T of body y that of body x: `Sparse` indexes 0..11)
enum { kJx = 0, kJy = 6, kMx = 12, kMy = 18, kDinv = 24, kSc = 25, kFields = kSc + kNScal };

// The structural zeros of an entry in a tile: the components of J (jx then jy, 0..11)
// and of M^-1 J^T that are nonzero in some world of the tile, in ascending order. The
// sweeps skip the others: a product with an exact zero adds an exact zero, so for finite
// velocities the sums are the bits of the dense sums of the reference (up to the sign of
// a zero). A standing humanoid's rows have 3.3 nonzero Jacobian components of 12 on
// average: a contact row touches one body, and its normal is an axis.
struct Sparse {
  uint8_t nj, nj_x;  // the first nj_x of j[:nj] are components of jx (< 6)
  uint8_t nm, nm_x;
  uint8_t j[12], m[12];
};

struct Index {
  int64_t ne;
  const int32_t *row, *bx, *by, *norm, *split;
  bool any_split;
};

template <class V>
PHYSCAP_INLINE V Min(V a, V b) { return a < b ? a : b; }
template <class V>
PHYSCAP_INLINE V Max(V a, V b) { return a > b ? a : b; }
template <class V>
PHYSCAP_INLINE V Clip(V x, V lo, V hi) { return Min(Max(x, lo), hi); }
template <class V>
PHYSCAP_INLINE V Splat(float x) { return V{} + x; }

// J v of an entry: the products of each body summed in order (the six of the reference
// less those with a structural zero), then the two sums added
template <class V>
PHYSCAP_INLINE V Dot(const V* r, const V* vx, const V* vy, const Sparse& z) {
  V a = V{}, b = V{};
  int i = 0;
  for (; i < z.nj_x; ++i) a += r[kJx + z.j[i]] * vx[z.j[i]];
  for (; i < z.nj; ++i) b += r[kJx + z.j[i]] * vy[z.j[i] - 6];
  return a + b;
}

// v += M^-1 J^T d on the entry's two bodies (the structurally nonzero components)
template <class V>
PHYSCAP_INLINE void Apply(const V* r, V* vx, V* vy, V d, const Sparse& z) {
  int i = 0;
  for (; i < z.nm_x; ++i) vx[z.m[i]] += r[kMx + z.m[i]] * d;
  for (; i < z.nm; ++i) vy[z.m[i] - 6] += r[kMx + z.m[i]] * d;
}

// Where an array's element (world w, item i, component k) is: base + w sw + i si + k sk.
// Batch-first (W, n, c): sw = n c, si = c, sk = 1; batch-last (n, c, W): sw = 1,
// si = c W, sk = W.
struct Layout {
  int64_t sw, si, sk;
};
inline Layout Strides(bool last, int64_t W, int64_t n, int64_t c) {
  return last ? Layout{1, c * W, W} : Layout{n * c, c, 1};
}

// lane l of dst[i * dst_stride + k] = element (w0 + l, map[i] (map null: i), k) of src,
// k < c, l < nt: one vector load per (i, k) when the worlds are contiguous and the tile
// is full
template <class V>
void Gather(V* dst, const float* src, Layout L, int64_t w0, int nt, int64_t n, int c,
            const int32_t* map, int64_t dst_stride) {
  const bool vec = L.sw == 1 && nt == static_cast<int>(sizeof(V) / sizeof(float));
  for (int64_t i = 0; i < n; ++i) {
    const float* s = src + w0 * L.sw + (map ? map[i] : i) * L.si;
    V* d = dst + i * dst_stride;
    for (int k = 0; k < c; ++k, s += L.sk) {
      if (vec) {
        std::memcpy(static_cast<void*>(d + k), s, sizeof(V));
      } else {
        for (int l = 0; l < nt; ++l) Lane(d[k], l) = s[l * L.sw];
      }
    }
  }
}

// the inverse of Gather: element (w0 + l, map[i] (map null: i), k) of dst = lane l of
// src[i * c + k]
template <class V>
void Scatter(float* dst, const V* src, Layout L, int64_t w0, int nt, int64_t n, int c,
             const int32_t* map) {
  const bool vec = L.sw == 1 && nt == static_cast<int>(sizeof(V) / sizeof(float));
  for (int64_t i = 0; i < n; ++i) {
    float* d = dst + w0 * L.sw + (map ? map[i] : i) * L.si;
    const V* s = src + i * c;
    for (int k = 0; k < c; ++k, d += L.sk) {
      if (vec) {
        std::memcpy(d, static_cast<const void*>(s + k), sizeof(V));
      } else {
        for (int l = 0; l < nt; ++l) d[l * L.sw] = Lane(s[k], l);
      }
    }
  }
}

// the bounds of an entry's impulse: [lo, hi], or +-mu lambda_n of its normal row's
// current impulse for a friction row (3.4.4)
template <class V>
PHYSCAP_INLINE void Bounds(const Index& I, int64_t e, const V* r, const V* lam, V* lo,
                           V* hi) {
  if (I.norm[e] >= 0) {
    *hi = r[kSc + kMu] * lam[I.norm[e]];
    *lo = -*hi;
  } else {
    *lo = r[kSc + kLo];
    *hi = r[kSc + kHi];
  }
}

template <class T>
struct Tile {
  VBuf<T> rows, v, vprev, p, pprev, lam, lprev, plam, plprev, minv, iinv, om, mo;
  Sparse* zs = nullptr;
  int32_t* act = nullptr;  // the entries the sweeps update (`SetUp`), in order
  int64_t nzs = 0, nact = 0;
  ~Tile() {
    std::free(zs);
    std::free(act);
  }
  void reserve(int64_t ne, int64_t nb) {
    const int64_t nv = (nb + 1) * 6;
    rows.reserve(ne * kFields);
    for (auto* x : {&v, &vprev, &p, &pprev}) x->reserve(nv);
    for (auto* x : {&lam, &lprev, &plam, &plprev}) x->reserve(ne);
    minv.reserve(nb);
    iinv.reserve(nb * 9);
    om.reserve(1);
    mo.reserve(1);
    if (ne > nzs) {
      std::free(zs);
      std::free(act);
      nzs = ne;
      zs = static_cast<Sparse*>(std::malloc(sizeof(Sparse) * ne));
      act = static_cast<int32_t*>(std::malloc(sizeof(int32_t) * ne));
    }
  }
};

// The set-up of solver._colour_setup / _set_up_colours for one tile, on the gathered
// rows: M^-1 J^T and the inverse diagonal, the structural zeros, the warm-start impulses
// clipped to their bounds and applied, and the list of the entries the sweeps update.
// An entry pinned to zero in every world of the tile is left out of it: its bounds are
// [0, 0] (a friction row: mu = 0), so is its split-impulse pseudo row's if it has one,
// and its warm start is 0, so every update of the reference projects its impulse back
// to 0 and adds zeros to the velocities (the far contacts of SolverOptions.contact_skip
// are such rows). Skipping it gives the same bits (up to the sign of a zero); so does
// leaving it out of the residual, where a row at both bounds counts 0.
template <class T>
PHYSCAP_INLINE void SetUp(const Index& I, int64_t nb, Tile<T>& t) {
  typedef typename T::vf vf;
  typedef typename T::vi vi;
  const vf zero = vf{};
  t.nact = 0;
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
    // the nonzero components in some world: bit k for J, bit 12 + k for M^-1 J^T
    vi bits = vi{};
    for (int k = 0; k < 12; ++k) {
      bits |= NonzeroBit(r[kJx + k], 1 << k);
      bits |= NonzeroBit(r[kMx + k], 1 << (12 + k));
    }
    int32_t any = 0;
    for (int l = 0; l < T::n; ++l) any |= Lane(bits, l);
    Sparse& z = t.zs[e];
    int nj = 0, nm = 0;
    for (int k = 0; k < 12; ++k) {  // compacted without branches (written, then kept or not)
      z.j[nj] = z.m[nm] = static_cast<uint8_t>(k);
      nj += (any >> k) & 1;
      nm += (any >> (12 + k)) & 1;
      if (k == 5) {
        z.nj_x = static_cast<uint8_t>(nj);
        z.nm_x = static_cast<uint8_t>(nm);
      }
    }
    z.nj = static_cast<uint8_t>(nj);
    z.nm = static_cast<uint8_t>(nm);
    diag += r[kSc + kCfm];
    const vf tiny = Splat<vf>(1e-12f);
    const vf safe = diag > tiny ? diag : Splat<vf>(1.f);
    r[kDinv] = diag > tiny ? Splat<vf>(1.f) / safe : zero;
    const vf l0 = Clip(r[kSc + kLam0], r[kSc + kLo], r[kSc + kHi]);
    t.lam[e] = l0;
    vf* vx = t.v.data() + static_cast<int64_t>(I.bx[e]) * 6;
    vf* vy = t.v.data() + static_cast<int64_t>(I.by[e]) * 6;
    Apply(r, vx, vy, l0, z);
    auto pinned = I.norm[e] >= 0 ? (r[kSc + kMu] == zero)
                                 : ((r[kSc + kLo] == zero) & (r[kSc + kHi] == zero));
    pinned = pinned & (l0 == zero);
    if (I.split[e]) pinned = pinned & (r[kSc + kPlo] == zero) & (r[kSc + kPhi] == zero);
    t.act[t.nact] = static_cast<int32_t>(e);
    t.nact += !AllSet(pinned);  // written, then kept or not
  }
  for (int k = 0; k < 6; ++k) t.v[nb * 6 + k] = zero;  // the world stays at rest
}

// One sweep (solver._sweep_compact): per entry the split-impulse pseudo row, then the
// real row, its impulse projected onto [lo, hi] or onto +-mu lambda_n (3.4.4).
template <class V>
PHYSCAP_INLINE void Sweep(const Index& I, const int32_t* act, int64_t nact, const V* rows,
                          const Sparse* zs, const V& om, V* v, V* p, V* lam, V* plam) {
  for (int64_t q = 0; q < nact; ++q) {
    const int64_t e = act[q];
    const V* r = rows + e * kFields;
    const Sparse& z = zs[e];
    const V dinv = r[kDinv];
    const V cfm = r[kSc + kCfm];
    const int64_t bx = static_cast<int64_t>(I.bx[e]) * 6;
    const int64_t by = static_cast<int64_t>(I.by[e]) * 6;
    if (I.split[e]) {
      const V pl = plam[e];
      const V pv = Dot(r, p + bx, p + by, z);
      const V pn = Clip(pl + om * (r[kSc + kPrhs] - pv - cfm * pl) * dinv, r[kSc + kPlo],
                        r[kSc + kPhi]);
      plam[e] = pn;
      Apply(r, p + bx, p + by, pn - pl, z);
    }
    const V l = lam[e];
    const V jv = Dot(r, v + bx, v + by, z);
    const V dl = (r[kSc + kRhs] - jv - cfm * l) * dinv;
    V lo, hi;
    Bounds(I, e, r, lam, &lo, &hi);
    const V ln = Clip(l + om * dl, lo, hi);
    lam[e] = ln;
    Apply(r, v + bx, v + by, ln - l, z);
  }
}

// x = x + b (x - prev), prev = the old x
template <class V>
PHYSCAP_INLINE void Extrapolate(V* x, V* prev, int64_t n, const V& b) {
  for (int64_t j = 0; j < n; ++j) {
    const V xo = x[j];
    x[j] = xo + b * (xo - prev[j]);
    prev[j] = xo;
  }
}

// The LCP residual of solver._residual: per row J v + cfm lambda - rhs, projected on the
// active bounds; returns (max |.|, sum of squares) over the entries.
template <class V>
PHYSCAP_INLINE void Residual(const Index& I, const int32_t* act, int64_t nact,
                             const V* rows, const Sparse* zs, const V* v, const V* lam,
                             V* mx, V* sq) {
  const V tol = Splat<V>(1e-7f), zero = V{};
  V m = zero, s = zero;
  for (int64_t q = 0; q < nact; ++q) {
    const int64_t e = act[q];
    const V* r = rows + e * kFields;
    const V l = lam[e];
    const V jv = Dot(r, v + static_cast<int64_t>(I.bx[e]) * 6,
                     v + static_cast<int64_t>(I.by[e]) * 6, zs[e]);
    const V res = jv + r[kSc + kCfm] * l - r[kSc + kRhs];
    V lo, hi;
    Bounds(I, e, r, lam, &lo, &hi);
    const auto at_lo = l <= lo + tol;
    const auto at_hi = l >= hi - tol;
    V viol = at_hi ? Max(res, zero) : res;
    viol = at_lo ? Min(res, zero) : viol;
    viol = (at_lo & at_hi) ? zero : viol;
    const V a = viol < zero ? -viol : viol;
    m = Max(m, a);
    s += viol * viol;
  }
  *mx = m;
  *sq = s;
}

// the solve of one gathered tile: set-up, sweeps, residual
template <class T>
PHYSCAP_INLINE void SolveTile(const Index& I, int64_t nb, int64_t nsweeps, Tile<T>& t,
                              typename T::vf* mx, typename T::vf* sq) {
  typedef typename T::vf vf;
  const int64_t nv = (nb + 1) * 6;
  SetUp(I, nb, t);
  t.p.zero();
  t.plam.zero();
  t.vprev.copy_from(t.v);
  t.lprev.copy_from(t.lam);
  t.pprev.copy_from(t.p);
  t.plprev.copy_from(t.plam);
  const vf zero = vf{};
  for (int64_t k = 0; k < nsweeps; ++k) {
    const vf& b = (k > 0 && k < nsweeps - 1) ? t.mo[0] : zero;
    Extrapolate(t.v.data(), t.vprev.data(), nv, b);
    Extrapolate(t.lam.data(), t.lprev.data(), I.ne, b);
    if (I.any_split) {
      Extrapolate(t.p.data(), t.pprev.data(), nv, b);
      Extrapolate(t.plam.data(), t.plprev.data(), I.ne, b);
    }
    Sweep(I, t.act, t.nact, t.rows.data(), t.zs, t.om[0], t.v.data(), t.p.data(),
          t.lam.data(), t.plam.data());
  }
  Residual(I, t.act, t.nact, t.rows.data(), t.zs, t.v.data(), t.lam.data(), mx, sq);
}

// the arithmetic of each width, compiled for each vector extension
PHYSCAP_CLONES void SolveWide(const Index& I, int64_t nb, int64_t nsweeps, Tile<Wide>& t,
                              Wide::vf* mx, Wide::vf* sq) {
  SolveTile(I, nb, nsweeps, t, mx, sq);
}
PHYSCAP_CLONES void SolveSingle(const Index& I, int64_t nb, int64_t nsweeps,
                                Tile<Single>& t, Single::vf* mx, Single::vf* sq) {
  SolveTile(I, nb, nsweeps, t, mx, sq);
}

struct Problem {
  const float *jx, *jy, *scal, *v0, *minv, *iinv, *omega, *momentum;
  float *v_out, *p_out, *lam_out, *rmax_out, *rrms_out;
  int64_t R, nb, nsweeps;
  Layout ljx, lsc, lv, lm, li, llam;  // jx and jy share a layout, v and p
};

// worlds w0 .. w0 + nt - 1 (nt <= T::n) in one tile of width T: gather, solve, scatter
template <class T>
void RunTile(const Index& I, const Problem& P, int64_t w0, int nt, Tile<T>& t) {
  typedef typename T::vf vf;
  const int64_t R = P.R, nb = P.nb;
  if (nt < T::n) {  // a partial tile: the unused lanes are zero
    for (auto* x : {&t.rows, &t.v, &t.minv, &t.iinv, &t.om, &t.mo}) x->zero();
  }
  for (int l = 0; l < nt; ++l) {
    Lane(t.om[0], l) = P.omega[w0 + l];
    Lane(t.mo[0], l) = P.momentum[w0 + l];
  }
  vf* rows = t.rows.data();
  Gather(rows + kJx, P.jx, P.ljx, w0, nt, I.ne, 6, I.row, kFields);
  Gather(rows + kJy, P.jy, P.ljx, w0, nt, I.ne, 6, I.row, kFields);
  Gather(rows + kSc, P.scal, P.lsc, w0, nt, I.ne, kNScal, I.row, kFields);
  Gather(t.v.data(), P.v0, P.lv, w0, nt, nb, 6, nullptr, 6);
  Gather(t.minv.data(), P.minv, P.lm, w0, nt, nb, 1, nullptr, 1);
  Gather(t.iinv.data(), P.iinv, P.li, w0, nt, nb, 9, nullptr, 9);
  vf mx, sq;
  if constexpr (T::n == Wide::n) {
    SolveWide(I, nb, P.nsweeps, t, &mx, &sq);
  } else {
    SolveSingle(I, nb, P.nsweeps, t, &mx, &sq);
  }
  const float rows_n = static_cast<float>(R > 0 ? R : 1);
  for (int l = 0; l < nt; ++l) {
    P.rmax_out[w0 + l] = Lane(mx, l);
    P.rrms_out[w0 + l] = std::sqrt(Lane(sq, l) / rows_n);
  }
  Scatter(P.v_out, t.v.data(), P.lv, w0, nt, nb, 6, nullptr);
  Scatter(P.p_out, t.p.data(), P.lv, w0, nt, nb, 6, nullptr);
  Scatter(P.lam_out, t.lam.data(), P.llam, w0, nt, I.ne, 1, I.row);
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
                     ffi::ResultBuffer<ffi::F32> rrms_out, int64_t nsweeps,
                     int64_t batch_last) {
  const auto dj = jx.dimensions();
  const auto dv = v0.dimensions();
  const bool last = batch_last != 0;
  // batch-first (W, R, 6) or batch-last (R, 6, W); the ranks are checked before any axis
  // is read
  if (dj.size() != 3 || scal.dimensions().size() != 3 || dv.size() != 3 ||
      dj[last ? 1 : 2] != 6 || scal.dimensions()[last ? 1 : 2] != kNScal)
    return ffi::Error::InvalidArgument(
        "physcap pgs: jx (W, R, 6) and scal (W, R, 9), or (R, 6, W) and (R, 9, W)");
  const int64_t W = last ? dj[2] : dj[0], R = last ? dj[0] : dj[1];
  const int64_t nb = last ? dv[0] : dv[1];
  Index I;
  I.ne = static_cast<int64_t>(erow.element_count());
  I.row = erow.typed_data();
  I.bx = ebx.typed_data();
  I.by = eby.typed_data();
  I.norm = enorm.typed_data();
  I.split = esplit.typed_data();
  I.any_split = false;
  for (int64_t e = 0; e < I.ne; ++e) I.any_split = I.any_split || I.split[e];
  Problem P{jx.typed_data(),       jy.typed_data(),        scal.typed_data(),
            v0.typed_data(),       minv.typed_data(),      iinv.typed_data(),
            omega.typed_data(),    momentum.typed_data(),  v_out->typed_data(),
            p_out->typed_data(),   lam_out->typed_data(),  rmax_out->typed_data(),
            rrms_out->typed_data(), R, nb, nsweeps,
            Strides(last, W, R, 6), Strides(last, W, R, kNScal), Strides(last, W, nb, 6),
            Strides(last, W, nb, 1), Strides(last, W, nb, 9), Strides(last, W, R, 1)};
  if (I.ne < R)  // rows without an entry (none today) keep a zero impulse
    std::memset(P.lam_out, 0, W * R * sizeof(float));
  // the tiles' buffers are kept per thread between calls (XLA may call from several)
  thread_local Tile<Wide> wide;
  thread_local Tile<Single> single;
  const int64_t full = W / kTile * kTile;
  const int left = static_cast<int>(W - full);
  if (full || left > kAlone) wide.reserve(I.ne, nb);
  for (int64_t w0 = 0; w0 < full; w0 += kTile) RunTile(I, P, w0, kTile, wide);
  if (left > kAlone) {
    RunTile(I, P, full, left, wide);
  } else if (left) {
    single.reserve(I.ne, nb);
    for (int l = 0; l < left; ++l) RunTile(I, P, full + l, 1, single);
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
                                  .Attr<int64_t>("nsweeps")
                                  .Attr<int64_t>("batch_last"));
