// Native CPU kernel for the lane RTRL pass of jaxdrn._rtrl_lanes (F and dF/dx of K single-output
// DRNs on the same data, eqs. (9)-(14) of the paper), as an XLA FFI custom call.
//
// Why a kernel of its own: XLA:CPU runs every step of the lane pass as separate fused loops over
// (P, 128) arrays, so eq. (14)'s update streams the sensitivity ring through memory five times a
// step (bandwidth-bound). Here one small block of members (L lanes, a few SIMD registers wide)
// runs all Q steps with its whole state (outputs, the h x P sensitivity ring, the gradient) in L1,
// so the update costs its FLOPs only. The arithmetic is the XLA pass's, term for term in the same
// order (only fused multiply-adds and tanh round differently), so both give F and the gradient to
// rounding. Built by jaxdrn._native on first use (see build flags there: no -ffast-math).

#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <stdexcept>
#ifdef __AVX__
#include <immintrin.h>
#endif
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Traits;

// tanh(x) = e / (e + 2) with e = expm1(2|x|), sign restored. expm1(z) = 2^n expm1(r) + (2^n - 1),
// z = n ln2 + r, |r| <= ln2 / 2, expm1(r) = r P(r) with P a polynomial of NT terms (kExpm1:
// truncation below the type's rounding); |x| is clamped where tanh rounds to 1. No branch, one
// division.
template <>
struct Traits<double> {
  using I = int64_t;
  static constexpr int W = 4;       // lanes per AVX2 register
  static constexpr int NT = 12;     // relative error of P below 5e-19 for |r| <= ln2 / 2
  static constexpr double CLAMP = 20.0;  // tanh(20) = 1 - 8e-18 rounds to 1
  static constexpr double MAGIC = 6755399441055744.0;  // 1.5 * 2^52: adds round to an integer
  static constexpr int MANT = 52;
  static constexpr I BIAS = 1023;
  static constexpr double LN2_HI = 6.93147180369123816490e-01;  // ln2 split so that n * hi is exact
  static constexpr double LN2_LO = 1.90821492927058770002e-10;
};

template <>
struct Traits<float> {
  using I = int32_t;
  static constexpr int W = 8;
  static constexpr int NT = 6;  // relative error of P below 2.3e-8 for |r| <= ln2 / 2
  static constexpr float CLAMP = 9.5f;  // tanh(9.5) = 1 - 1.1e-8 rounds to 1
  static constexpr float MAGIC = 12582912.0f;  // 1.5 * 2^23
  static constexpr int MANT = 23;
  static constexpr I BIAS = 127;
  static constexpr float LN2_HI = 6.9314575195e-01f;
  static constexpr float LN2_LO = 1.4286067653e-06f;
};

// P(r) = expm1(r) / r = sum_k c[k] r^k on |r| <= ln2 / 2: the Taylor series 1 / (k + 1)!
// economised (Chebyshev) to NT terms, in exact rational arithmetic: the series to 30 terms, then
// from the highest power down, each term above r^(NT - 1) replaced by its multiple of the
// Chebyshev polynomial T_n(r / a) (a = ln2 / 2) minus that polynomial; then each coefficient
// rounded once. c[0] = 1 exactly (tanh(x) ~ x for small x). The bound left on P's relative
// error, the sum of the removed multiples times a: 4.8e-19 (double, NT = 12; the Taylor series
// needed 13 terms for 1.2e-17) and 2.2e-8 (float, NT = 6, against 7 terms before). The kernel's
// tanh error (tests/test_native.py) stayed 4.33 ulp (double) and 3.93 (float) on 1.1e6 points.
template <typename T>
struct Expm1;
template <>
struct Expm1<double> {
  static constexpr double c[12] = {
      1.0, 0.5, 0.1666666666666667, 0.04166666666666668, 0.008333333333326141,
      0.0013888888888879082, 0.00019841269874802173, 2.4801587336422683e-05,
      2.755725542387984e-06, 2.755726330017862e-07, 2.510520706464424e-08,
      2.091812988660952e-09};
};
template <>
struct Expm1<float> {
  static constexpr float c[6] = {1.0f, 0.500000001346222f, 0.1666657700315021f,
                                 0.04166646497610488f, 0.008363175567145043f,
                                 0.0013933643525002237f};
};

// One SIMD register of W lanes (GCC vector extensions: AVX2 code with -march=native).
template <typename T>
struct Lanes {
  static constexpr int W = Traits<T>::W;
  typedef T V __attribute__((vector_size(sizeof(T) * W)));
  typedef typename Traits<T>::I I __attribute__((vector_size(sizeof(T) * W)));
};

// a < b ? a : b lane by lane, as one instruction (vminpd / vminps) where there is one
template <typename V>
__attribute__((always_inline)) inline V vmin(V a, V b) {
#ifdef __AVX__
  if constexpr (sizeof(V) == 32 && sizeof(a[0]) == 8) return (V)_mm256_min_pd((__m256d)a, (__m256d)b);
  if constexpr (sizeof(V) == 32 && sizeof(a[0]) == 4) return (V)_mm256_min_ps((__m256)a, (__m256)b);
#endif
  return a < b ? a : b;
}

// tanh(x) = num / den (see Traits), sign bit of x apart
template <typename T, typename V = typename Lanes<T>::V, typename I = typename Lanes<T>::I>
__attribute__((always_inline)) inline void vtanh_parts(V x, V& num, V& den, I& xsign) {
  using Tr = Traits<T>;
  const V zero = V{} + T(0), clamp = zero + Tr::CLAMP, magic = zero + Tr::MAGIC;
  const I sign = ((I){} + 1) << (8 * sizeof(T) - 1);  // the sign bit alone
  xsign = (I)x & sign;
  V ax = (V)((I)x ^ xsign);
  ax = vmin(ax, clamp);  // NaN -> clamp here, restored at the end
  V z = ax + ax;
  V t = z * T(1.4426950408889634) + Tr::MAGIC;  // n = round(z / ln2) sits in t's low bits
  V n = t - Tr::MAGIC;
  V r = (z - n * Tr::LN2_HI) - n * Tr::LN2_LO;
  // expm1(r) = r (1 + r/2! + ... + r^(NT-1)/NT!), by Estrin's scheme (pairs, then pairs of
  // pairs: a short dependency chain, as the step's feedback loop waits for it)
  V c[Tr::NT];
#pragma GCC unroll 16
  for (int k = 0; k < Tr::NT; ++k) c[k] = zero + Expm1<T>::c[k];
  V pw = r;
#pragma GCC unroll 8
  for (int len = Tr::NT; len > 1; len = (len + 1) / 2) {
#pragma GCC unroll 8
    for (int i = 0; i < len / 2; ++i) c[i] = c[2 * i] + c[2 * i + 1] * pw;
    if (len % 2) c[len / 2] = c[len - 1];
    pw = pw * pw;
  }
  V em_r = c[0] * r;
  I bits = ((I)t - (I)magic + Tr::BIAS) << Tr::MANT;  // 2^n: n + bias in the exponent field
  V two_n = (V)bits;
  V e = two_n * em_r + (two_n - T(1));
  num = e;
  den = e + T(2);
}

// tanh = num / den with the sign of x; NaN stays NaN
template <typename V, typename I>
__attribute__((always_inline)) inline V vtanh_done(V x, V q, I xsign) {
  V y = (V)((I)q | xsign);
  return x == x ? y : x;
}

template <typename T, typename V = typename Lanes<T>::V, typename I = typename Lanes<T>::I>
__attribute__((always_inline)) inline V vtanh(V x) {
  V num, den;
  I xsign;
  vtanh_parts<T>(x, num, den, xsign);
  return vtanh_done(x, num / den, xsign);
}

// A block of members: NV registers side by side. Every step of the recursion waits for the
// previous step's output (eq. 9's c feeds eq. 11), a chain of ~170 cycles through tanh; NV
// independent registers keep the core busy meanwhile (one register: latency-bound, measured).
#ifndef JAXDRN_NV
#define JAXDRN_NV 4
#endif
constexpr int NV = JAXDRN_NV;
#define FOR_U _Pragma("GCC unroll 8") for (int u = 0; u < NV; ++u)

template <typename T>
struct Pk {
  typename Lanes<T>::V v[NV];
};
template <typename T>
__attribute__((always_inline)) inline Pk<T> operator+(const Pk<T>& a, const Pk<T>& b) {
  Pk<T> r;
  FOR_U r.v[u] = a.v[u] + b.v[u];
  return r;
}
template <typename T>
__attribute__((always_inline)) inline Pk<T> operator-(const Pk<T>& a, const Pk<T>& b) {
  Pk<T> r;
  FOR_U r.v[u] = a.v[u] - b.v[u];
  return r;
}
template <typename T>
__attribute__((always_inline)) inline Pk<T> operator*(const Pk<T>& a, const Pk<T>& b) {
  Pk<T> r;
  FOR_U r.v[u] = a.v[u] * b.v[u];
  return r;
}
template <typename T>
__attribute__((always_inline)) inline Pk<T> operator*(const Pk<T>& a, T b) {
  Pk<T> r;
  FOR_U r.v[u] = a.v[u] * b;
  return r;
}
template <typename T>
__attribute__((always_inline)) inline Pk<T> operator-(const Pk<T>& a, T b) {
  Pk<T> r;
  FOR_U r.v[u] = a.v[u] - b;
  return r;
}
template <typename T>
__attribute__((always_inline)) inline Pk<T> splat(T a) {
  Pk<T> r;
  FOR_U r.v[u] = typename Lanes<T>::V{} + a;
  return r;
}

template <typename T>
struct Problem {
  int64_t k, p, m, di, df, h;
  std::vector<int64_t> delays;
  const T* xs;      // (K, P) flat parameters, ravel_pytree order: w1 (m, di), w3 (m, df), b1, w2, b2
  const T* zin;     // (sum Q, di) network inputs z_in(t), all experiments one after another
  const T* yn;      // (sum Q,) normalised targets
  const T* wt;      // (sum Q,) weights of eq. (12)
  const T* c0;      // (E, h): c(-1 - k) of each experiment
  const int64_t* off;  // (E + 1,) experiment boundaries in the rows above
  int64_t n_exp;
  bool grad;  // also set for gn: J^T W r is half the gradient
  bool gn;
  bool reverse;  // the gradient by the adjoint recursion (`run_block_reverse`) instead of eq. (14)
  T* f;    // (K,)
  T* g;    // (K, P) when grad
  T* jtj;  // (K, P, P) when gn
};

template <typename T>
constexpr int block_lanes() {
  return Lanes<T>::W * NV;
}

// A block's parameters lane by lane (lanes past K copy member K - 1), and the views of eqs.
// (9)-(11) into them: w1 (m, di), w3 (m, df), b1 (m), w2 (m), b2.
template <typename T>
struct BlockWeights {
  std::vector<Pk<T>> x;
  const Pk<T> *w1, *w3, *b1, *w2;
  Pk<T> b2;
  BlockWeights(const Problem<T>& pr, int64_t k0, int64_t df) : x(pr.p) {
    constexpr int W = Lanes<T>::W, L = block_lanes<T>();
    for (int64_t q = 0; q < pr.p; ++q)
      for (int l = 0; l < L; ++l)
        x[q].v[l / W][l % W] = pr.xs[std::min(k0 + l, pr.k - 1) * pr.p + q];
    w1 = x.data();
    w3 = w1 + pr.m * pr.di;
    b1 = w3 + pr.m * df;
    w2 = b1 + pr.m;
    b2 = w2[pr.m];
  }
};

// y_j = tanh(b1_j + sum_i w1[j, i] z_in,i + sum_k w3[j, k] z_fb,k): eq. (11), then (10), (9)
template <typename T>
__attribute__((always_inline)) inline Pk<T> hidden_unit(const Pk<T>* w1, const Pk<T>* w3,
                                                        const Pk<T>* b1, int64_t j, const T* zi,
                                                        const Pk<T>* zfb, int64_t di, int64_t df) {
  Pk<T> n = b1[j];
  for (int64_t i = 0; i < di; ++i) n = n + w1[j * di + i] * zi[i];
  for (int64_t kk = 0; kk < df; ++kk) n = n + w3[j * df + kk] * zfb[kk];
  Pk<T> y;
  FOR_U y.v[u] = vtanh<T>(n.v[u]);
  return y;
}

// J^T W J of Levenberg-Marquardt (want "gn"), accumulated in the kernel: the sensitivity rows
// s(t) of GN_STEPS steps are kept (times sqrt(w(t)), so that J^T W J = sum_t (sqrt(w) s)(sqrt(w)
// s)^T; eq. (12)'s weights are never negative), then added to the upper triangle in register
// tiles of GN_TI x GN_TJ entries per register: 3 + 4 loads feed 12 FMAs, where a rank-one update
// per step would load and store every (P, P) entry for one FMA. Rows are padded to a multiple of
// both tile sizes with zeros (never written), so a tile never reads past the rows.
#ifndef JAXDRN_GN_STEPS
#define JAXDRN_GN_STEPS 16
#endif
#ifndef JAXDRN_GN_TI
#define JAXDRN_GN_TI 3
#define JAXDRN_GN_TJ 4
#endif
constexpr int GN_STEPS = JAXDRN_GN_STEPS;
constexpr int GN_TI = JAXDRN_GN_TI, GN_TJ = JAXDRN_GN_TJ;

struct GnTile {
  int i0, j0;
};

// The tiles that hold an entry with i <= j < P: enough to fill the symmetric (P, P) matrix.
inline std::vector<GnTile> gn_tiles(int64_t P) {
  std::vector<GnTile> tiles;
  for (int i0 = 0; i0 < P; i0 += GN_TI)
    for (int j0 = 0; j0 < P; j0 += GN_TJ)
      if (j0 + GN_TJ - 1 >= i0) tiles.push_back({i0, j0});
  return tiles;
}

inline int64_t gn_rows(int64_t P) {
  constexpr int64_t lcm = GN_TI * GN_TJ;  // a common multiple of both
  return (P + lcm - 1) / lcm * lcm;
}

// acc[tile] += sum over the kept steps of rows[i] rows[j], one register (W lanes) at a time;
// `rows` holds n steps of Pp padded rows, `acc` GN_TI * GN_TJ registers per tile.
template <typename V>
void gn_update(const V* rows, int n, int64_t Pp, const std::vector<GnTile>& tiles, V* acc) {
  for (size_t ti = 0; ti < tiles.size(); ++ti) {
    const int i0 = tiles[ti].i0, j0 = tiles[ti].j0;
    V a[GN_TI * GN_TJ];
#pragma GCC unroll 12
    for (int e = 0; e < GN_TI * GN_TJ; ++e) a[e] = acc[ti * GN_TI * GN_TJ + e];
    for (int t = 0; t < n; ++t) {
      const V* row = rows + t * Pp;
      V xi[GN_TI];
#pragma GCC unroll 4
      for (int r = 0; r < GN_TI; ++r) xi[r] = row[i0 + r];
      // one column register at a time: 12 sums + 3 rows + 1 column = the 16 AVX2 registers
#pragma GCC unroll 4
      for (int c = 0; c < GN_TJ; ++c) {
        const V yj = row[j0 + c];
#pragma GCC unroll 4
        for (int r = 0; r < GN_TI; ++r) a[r * GN_TJ + c] = a[r * GN_TJ + c] + xi[r] * yj;
      }
    }
#pragma GCC unroll 12
    for (int e = 0; e < GN_TI * GN_TJ; ++e) acc[ti * GN_TI * GN_TJ + e] = a[e];
  }
}

// One block of members [k0, k0 + block_lanes) (lanes past K copy member K - 1 and are not
// written back). With GN, also J^T W J of each member (see `gn_update`).
template <typename T, int DF, bool GN>
void run_block(const Problem<T>& pr, int64_t k0) {
  using X = Pk<T>;
  using V = typename Lanes<T>::V;
  constexpr int W = Lanes<T>::W;
  constexpr int L = block_lanes<T>();
  const int64_t m = pr.m, di = pr.di, df = DF > 0 ? DF : pr.df, h = pr.h, P = pr.p;
  const X zero = splat<T>(0), one = splat<T>(1);
  std::vector<X> slots(pr.grad ? h * P : 0), g(pr.grad ? P : 0);
  // GN only: GN_STEPS kept rows per register of the block (zero-padded to Pp), the tiles' sums
  const int64_t Pp = GN ? gn_rows(P) : 0;
  const std::vector<GnTile> tiles = GN ? gn_tiles(P) : std::vector<GnTile>();
  const int64_t per_reg = static_cast<int64_t>(tiles.size()) * GN_TI * GN_TJ;
  std::vector<V> kept(GN ? NV * GN_STEPS * Pp : 0, V{} + T(0));
  std::vector<V> jacc(GN ? NV * per_reg : 0, V{} + T(0));
  int n_kept = 0;
  auto update = [&]() {
    for (int u = 0; u < NV; ++u)
      gn_update(kept.data() + u * GN_STEPS * Pp, n_kept, Pp, tiles, jacc.data() + u * per_reg);
    n_kept = 0;
  };
  const BlockWeights<T> wb(pr, k0, df);
  const X *w1 = wb.w1, *w3 = wb.w3, *b1 = wb.b1, *w2 = wb.w2;
  const X b2 = wb.b2;
  std::vector<X> y(m), delta(m), cring(h), zfb(df), coef(df);
  std::vector<int64_t> srcs(df), back(df);
  X ftot = zero;
  // ring slots by phase counters, stepped each step (a modulo per delay and step was an integer
  // division on the step's path)
  auto next = [h](int64_t p) { return p + 1 == h ? 0 : p + 1; };
  for (int64_t e = 0; e < pr.n_exp; ++e) {
    for (int64_t kk = 0; kk < h; ++kk) cring[((-1 - kk) % h + h) % h] = splat(pr.c0[e * h + kk]);
    std::fill(slots.begin(), slots.end(), zero);  // s(-k) = 0: initial conditions fixed
    X fe = zero;
    int64_t ph = 0;  // t mod h (t counted from the experiment's start): the slot of step t
    for (int64_t kk = 0; kk < df; ++kk) back[kk] = (h - pr.delays[kk]) % h;  // (t - d_k) mod h
    for (int64_t t = pr.off[e]; t < pr.off[e + 1]; ++t) {
      const T* zi = pr.zin + t * di;
      for (int64_t kk = 0; kk < df; ++kk) {
        zfb[kk] = cring[back[kk]];
        srcs[kk] = back[kk] * P;
      }
      for (int64_t j = 0; j < m; ++j) {  // eq. (11), then eqs. (10), (9), as hidden_unit does
        X n = b1[j];  // (written out here: calling hidden_unit made this loop 12-25 % slower)
        for (int64_t i = 0; i < di; ++i) n = n + w1[j * di + i] * zi[i];
        for (int64_t kk = 0; kk < df; ++kk) n = n + w3[j * df + kk] * zfb[kk];
        X yj;
        FOR_U yj.v[u] = vtanh<T>(n.v[u]);
        y[j] = yj;
        delta[j] = w2[j] * (one - yj * yj);
      }
      X c = zero;
      for (int64_t j = 0; j < m; ++j) c = c + w2[j] * y[j];
      c = c + b2;
      const X r = c - pr.yn[t];
      const X wr = r * pr.wt[t];
      fe = fe + wr * r;
      cring[ph] = c;
      X* dst = slots.data() + ph * P;
      ph = next(ph);
      for (int64_t kk = 0; kk < df; ++kk) back[kk] = next(back[kk]);
      if (!pr.grad) continue;
      for (int64_t kk = 0; kk < df; ++kk) {  // de c / dc(t - d_k) = sum_j delta_j w3[j, k]
        X a = zero;
        for (int64_t j = 0; j < m; ++j) a = a + delta[j] * w3[j * df + kk];
        coef[kk] = a;
      }
      const X wr2 = wr * T(2);
      const X* sl = slots.data();
      // eq. (14): s(t) = explicit de c/dx + sum_k coef_k s(t - d_k), then eq. (13)'s sum.
      // The slot written is s(t - h)'s, read (when h is a delay) before it is overwritten.
      // register by register (a whole row's work on one register before the next: fewer live
      // values than op by op across the block)
      const T sqw = GN ? std::sqrt(pr.wt[t]) : T(0);
      V* keep = GN ? kept.data() + n_kept * Pp : nullptr;
      auto row = [&](int64_t q, auto ex) __attribute__((always_inline)) {
        FOR_U {
          V s = ex(u);
          for (int64_t kk = 0; kk < df; ++kk) s = s + coef[kk].v[u] * sl[srcs[kk] + q].v[u];
          dst[q].v[u] = s;
          g[q].v[u] = g[q].v[u] + wr2.v[u] * s;  // eq. (13), summed over the experiments too
          if constexpr (GN) keep[u * GN_STEPS * Pp + q] = s * sqw;
        }
      };
      int64_t q = 0;
      for (int64_t j = 0; j < m; ++j)
        for (int64_t i = 0; i < di; ++i) {
          const T z = zi[i];  // a local copy: the stores above cannot change it, no reload
          row(q++, [&, z](int u) __attribute__((always_inline)) { return delta[j].v[u] * z; });
        }
      for (int64_t j = 0; j < m; ++j)
        for (int64_t kk = 0; kk < df; ++kk)
          row(q++, [&](int u) __attribute__((always_inline)) {
            return delta[j].v[u] * zfb[kk].v[u];
          });
      for (int64_t j = 0; j < m; ++j)
        row(q++, [&](int u) __attribute__((always_inline)) { return delta[j].v[u]; });
      for (int64_t j = 0; j < m; ++j)
        row(q++, [&](int u) __attribute__((always_inline)) { return y[j].v[u]; });
      row(q++, [&](int u) __attribute__((always_inline)) { return one.v[u]; });
      if constexpr (GN)
        if (++n_kept == GN_STEPS) update();
    }
    ftot = ftot + fe;
  }
  if constexpr (GN)
    if (n_kept > 0) update();
  for (int l = 0; l < L && k0 + l < pr.k; ++l) {
    pr.f[k0 + l] = ftot.v[l / W][l % W];
    if (pr.grad)
      for (int64_t q = 0; q < P; ++q) pr.g[(k0 + l) * P + q] = g[q].v[l / W][l % W];
    if constexpr (GN) {
      const V* au = jacc.data() + (l / W) * per_reg;
      T* out = pr.jtj + (k0 + l) * P * P;
      for (size_t ti = 0; ti < tiles.size(); ++ti)
        for (int r = 0; r < GN_TI; ++r)
          for (int c = 0; c < GN_TJ; ++c) {
            const int64_t i = tiles[ti].i0 + r, j = tiles[ti].j0 + c;
            if (i > j || j >= P) continue;
            out[i * P + j] = out[j * P + i] = au[(ti * GN_TI + r) * GN_TJ + c][l % W];
          }
    }
  }
}

// Steps per backward chunk of `run_block_reverse`: its lambda and z_fb are kept for these steps,
// and each gradient row is summed over them in a register before it is added.
#ifndef JAXDRN_REV_STEPS
#define JAXDRN_REV_STEPS 16
#endif
constexpr int REV_STEPS = JAXDRN_REV_STEPS;
constexpr int REV_GI = 4;  // input rows of one hidden unit summed at once

// One register u and hidden unit j: rows w1[j, i0 .. i0 + NI), and with FIRST also b1[j], w2[j]
// and w3[j, 0 .. NF) (NF = df), summed over the chunk in registers (NI, NF known when compiled).
template <typename T, int NI, int NF, bool FIRST>
__attribute__((always_inline)) inline void reverse_unit(
    const T* zin, int64_t di, int64_t i0, const Pk<T>* tape, int64_t stride, int64_t tc, int n,
    typename Lanes<T>::V w2j, const Pk<T>* lb, const Pk<T>* zb, int64_t j, int u, Pk<T>* gw1,
    Pk<T>* gw3, Pk<T>* gb1, Pk<T>* gw2) {
  using V = typename Lanes<T>::V;
  V ai[NI > 0 ? NI : 1], af[NF > 0 ? NF : 1];
  V ab1 = V{} + T(0), aw2 = V{} + T(0);
#pragma GCC unroll 8
  for (int i = 0; i < NI; ++i) ai[i] = V{} + T(0);
#pragma GCC unroll 8
  for (int k = 0; k < NF; ++k) af[k] = V{} + T(0);
  for (int tb = 0; tb < n; ++tb) {
    const V lam = lb[tb].v[u], yj = tape[(tc - tb) * stride + j].v[u];
    const V mu = lam * (w2j * (T(1) - yj * yj));  // lambda dc/dn_j
    const T* zi = zin + (tc - tb) * di + i0;
#pragma GCC unroll 8
    for (int i = 0; i < NI; ++i) ai[i] = ai[i] + mu * zi[i];
    if constexpr (FIRST) {
#pragma GCC unroll 8
      for (int k = 0; k < NF; ++k) af[k] = af[k] + mu * zb[tb * NF + k].v[u];
      ab1 = ab1 + mu;
      aw2 = aw2 + lam * yj;
    }
  }
#pragma GCC unroll 8
  for (int i = 0; i < NI; ++i) gw1[j * di + i0 + i].v[u] = gw1[j * di + i0 + i].v[u] + ai[i];
  if constexpr (FIRST) {
#pragma GCC unroll 8
    for (int k = 0; k < NF; ++k) gw3[j * NF + k].v[u] = gw3[j * NF + k].v[u] + af[k];
    gb1[j].v[u] = gb1[j].v[u] + ab1;
    gw2[j].v[u] = gw2[j].v[u] + aw2;
  }
}

// g += sum over the chunk's n steps t = tc, tc - 1, ... of lambda(t) times eq. (14)'s explicit
// derivatives: mu_j z_in,i (w1), mu_j z_fb,k (w3), mu_j (b1), lambda y_j (w2), lambda (b2), with
// mu_j = lambda phi_j, phi_j = w2_j (1 - y_j^2) from the tape's y, lambda (lb: n), z_fb (zb:
// n x df). One register (W lanes) and one hidden unit at a time, its rows' sums in registers
// (`reverse_unit`): with di <= 4 and df = 2, per step 6 loads feed 10 operations, and each row
// of g is loaded and stored once per chunk, not once per step. A general df (DF = 0) sums its
// feedback rows one at a time.
template <typename T, int DF>
void reverse_rows(const Problem<T>& pr, const Pk<T>* w2, const Pk<T>* tape, int64_t stride,
                  int64_t tc, int n, const Pk<T>* lb, const Pk<T>* zb, Pk<T>* g) {
  using V = typename Lanes<T>::V;
  const int64_t m = pr.m, di = pr.di, df = DF > 0 ? DF : pr.df;
  Pk<T>* gw1 = g;
  Pk<T>* gw3 = gw1 + m * di;
  Pk<T>* gb1 = gw3 + m * df;
  Pk<T>* gw2 = gb1 + m;
  constexpr int NF = DF > 0 ? DF : 0;  // DF = 0: the feedback rows below, one at a time
  const int64_t first = std::min<int64_t>(di, REV_GI);
  for (int u = 0; u < NV; ++u) {
    V ab2 = V{} + T(0);
    for (int tb = 0; tb < n; ++tb) ab2 = ab2 + lb[tb].v[u];
    gw2[m].v[u] = gw2[m].v[u] + ab2;
    for (int64_t j = 0; j < m; ++j) {
#define JAXDRN_UNIT(NI, F, I0) \
  reverse_unit<T, NI, NF, F>(pr.zin, di, I0, tape, stride, tc, n, w2[j].v[u], lb, zb, j, u, gw1, \
                             gw3, gb1, gw2)
      switch (first) {
        case 0: JAXDRN_UNIT(0, true, 0); break;
        case 1: JAXDRN_UNIT(1, true, 0); break;
        case 2: JAXDRN_UNIT(2, true, 0); break;
        case 3: JAXDRN_UNIT(3, true, 0); break;
        default: JAXDRN_UNIT(4, true, 0); break;
      }
      for (int64_t i0 = REV_GI; i0 < di; i0 += REV_GI) {
        switch (std::min<int64_t>(REV_GI, di - i0)) {
          case 1: JAXDRN_UNIT(1, false, i0); break;
          case 2: JAXDRN_UNIT(2, false, i0); break;
          case 3: JAXDRN_UNIT(3, false, i0); break;
          default: JAXDRN_UNIT(4, false, i0); break;
        }
      }
#undef JAXDRN_UNIT
      if constexpr (DF == 0)
        for (int64_t k = 0; k < df; ++k) {
          V a = V{} + T(0);
          for (int tb = 0; tb < n; ++tb) {
            const V yj = tape[(tc - tb) * stride + j].v[u];
            a = a + (lb[tb].v[u] * (w2[j].v[u] * (T(1) - yj * yj))) * zb[tb * df + k].v[u];
          }
          gw3[j * df + k].v[u] = gw3[j * df + k].v[u] + a;
        }
    }
  }
}

// The reverse-mode tape of the calling thread: reused by the blocks it takes and by later calls
// (no allocation and page faults per block), given back after a call that made it larger than
// KEEP_TAPE bytes (run_all), so a long record's tape does not stay allocated.
template <typename T>
std::vector<Pk<T>>& reverse_tape() {
  static thread_local std::vector<Pk<T>> tape;
  return tape;
}
constexpr size_t KEEP_TAPE = size_t{64} << 20;

// The same F and dF/dx as `run_block`, by reverse mode (want 3: dynamic backpropagation through
// time, the transpose of eq. (14)'s recursion). eq. (14) carries P sensitivity rows forward, each
// step loading two earlier rows and storing one, plus the gradient sum; here the forward pass
// keeps y_j(t), c(t) and psi_k(t) = dc(t)/dc(t - d_k) of every step on a tape, and a backward
// pass carries one adjoint per lane, lambda(t) = dF/dc(t) = 2 w(t) r(t) + sum_k psi_k(t + d_k)
// lambda(t + d_k), adding lambda(t) times each of eq. (14)'s explicit derivatives (the same
// rows) to the gradient, summed over REV_STEPS steps in registers (`reverse_rows`). Measured
// (K = 1024, Q = 1000, m = 10, one thread, CPU ns a network-step): float64 33 against eq. (14)'s
// 40 and the rollout alone's 23; float32 13.4 against 17.4 and 8.8. The price is the tape,
// (m + 1 + df) values per step and lane, growing with the record (reverse_tape_bytes in
// jaxdrn._native). The forward pass is run_block's, operation for operation, so F is bit for bit
// the same; the gradient's sums run in another order (equal to rounding).
template <typename T, int DF>
void run_block_reverse(const Problem<T>& pr, int64_t k0) {
  using X = Pk<T>;
  constexpr int W = Lanes<T>::W;
  constexpr int L = block_lanes<T>();
  const int64_t m = pr.m, di = pr.di, df = DF > 0 ? DF : pr.df, h = pr.h, P = pr.p;
  const int64_t stride = m + 1 + df;  // tape entries per step: y_1..y_m, c, psi_1..psi_df
  const X zero = splat<T>(0), one = splat<T>(1);
  std::vector<X>& tape = reverse_tape<T>();
  const size_t need = static_cast<size_t>(pr.off[pr.n_exp] * stride);
  if (tape.size() < need) tape.resize(need);
  std::vector<X> g(P, zero);
  const BlockWeights<T> wb(pr, k0, df);
  const X *w1 = wb.w1, *w3 = wb.w3, *b1 = wb.b1, *w2 = wb.w2;
  const X b2 = wb.b2;
  std::vector<X> cring(h), zfb(df), pend(h);
  std::vector<X> lbuf(REV_STEPS), zbuf(REV_STEPS * df);  // one chunk's lambda (n), z_fb (n x df)
  std::vector<int64_t> back(df), fwd(df);
  X ftot = zero;
  auto next = [h](int64_t p) { return p + 1 == h ? 0 : p + 1; };
  auto prev = [h](int64_t p) { return p == 0 ? h - 1 : p - 1; };
  for (int64_t e = 0; e < pr.n_exp; ++e) {
    const int64_t t0 = pr.off[e], t1 = pr.off[e + 1];
    // forward: run_block's rollout (eqs. 11, 10, 9 and eq. 12's sum), keeping y(t) and c(t)
    for (int64_t kk = 0; kk < h; ++kk) cring[((-1 - kk) % h + h) % h] = splat(pr.c0[e * h + kk]);
    X fe = zero;
    int64_t ph = 0;
    for (int64_t kk = 0; kk < df; ++kk) back[kk] = (h - pr.delays[kk]) % h;
    for (int64_t t = t0; t < t1; ++t) {
      const T* zi = pr.zin + t * di;
      X* tp = tape.data() + t * stride;
      for (int64_t kk = 0; kk < df; ++kk) zfb[kk] = cring[back[kk]];
      for (int64_t j = 0; j < m; ++j) tp[j] = hidden_unit(w1, w3, b1, j, zi, zfb.data(), di, df);
      X c = zero;
      for (int64_t j = 0; j < m; ++j) c = c + w2[j] * tp[j];
      c = c + b2;
      tp[m] = c;
      const X r = c - pr.yn[t];
      const X wr = r * pr.wt[t];
      fe = fe + wr * r;
      cring[ph] = c;
      ph = next(ph);
      for (int64_t kk = 0; kk < df; ++kk) back[kk] = next(back[kk]);
      // psi_k = dc(t)/dc(t - d_k) = sum_j phi_j w3[j, k], phi_j = dc/dn_j = w2_j (1 - y_j^2):
      // off the step's chain (c is out), so the core fits it in while tanh's latency runs
      X* psi = tp + m + 1;
      for (int64_t kk = 0; kk < df; ++kk) psi[kk] = zero;
      for (int64_t j = 0; j < m; ++j) {
        const X phi = w2[j] * (one - tp[j] * tp[j]);
        for (int64_t kk = 0; kk < df; ++kk) psi[kk] = psi[kk] + phi * w3[j * df + kk];
      }
    }
    ftot = ftot + fe;
    // backward, REV_STEPS steps at a time from the last to the first. First the adjoint
    // recursion, step by step: lambda(t) = 2 w r + pend[t mod h], where pend collects
    // lambda(t + d_k) psi_k(t + d_k) of the steps already visited (those aimed before the
    // experiment's start reach c0, which is fixed, and are never read): two operations from one
    // step to the next. Then the gradient rows of the chunk's steps (`reverse_rows`).
    std::fill(pend.begin(), pend.end(), zero);
    ph = (t1 - 1 - t0) % h;  // slot of the last step
    for (int64_t kk = 0; kk < df; ++kk) fwd[kk] = ((ph - pr.delays[kk]) % h + h) % h;
    for (int64_t tc = t1 - 1; tc >= t0; tc -= REV_STEPS) {
      const int n = static_cast<int>(std::min<int64_t>(REV_STEPS, tc - t0 + 1));
      for (int tb = 0; tb < n; ++tb) {
        const int64_t t = tc - tb, tl = t - t0;
        const X* tp = tape.data() + t * stride;
        for (int64_t kk = 0; kk < df; ++kk) {  // z_fb(t): c(t - d_k), or c0 before the start
          const int64_t d = pr.delays[kk];
          zbuf[tb * df + kk] =
              tl >= d ? tape[(t - d) * stride + m] : splat(pr.c0[e * h + (d - 1 - tl)]);
        }
        const X r = tp[m] - pr.yn[t];
        const X wr = r * pr.wt[t];
        const X lam = wr * T(2) + pend[ph];
        pend[ph] = zero;
        lbuf[tb] = lam;
        for (int64_t kk = 0; kk < df; ++kk) {  // lambda(t) psi_k(t), for step t - d_k
          pend[fwd[kk]] = pend[fwd[kk]] + lam * tp[m + 1 + kk];
          fwd[kk] = prev(fwd[kk]);
        }
        ph = prev(ph);
      }
      reverse_rows<T, DF>(pr, w2, tape.data(), stride, tc, n, lbuf.data(), zbuf.data(), g.data());
    }
  }
  for (int l = 0; l < L && k0 + l < pr.k; ++l) {
    pr.f[k0 + l] = ftot.v[l / W][l % W];
    for (int64_t q = 0; q < P; ++q) pr.g[(k0 + l) * P + q] = g[q].v[l / W][l % W];
  }
}

template <typename T, int DF>
struct Stepwise {
  static void run(const Problem<T>& pr, int64_t k0) {
    if (pr.reverse)
      run_block_reverse<T, DF>(pr, k0);
    else if (pr.gn)
      run_block<T, DF, true>(pr, k0);
    else
      run_block<T, DF, false>(pr, k0);
  }
};

// The member blocks split over `threads` threads (the calling one included), each taking the
// next block not yet taken: on a shared machine a core that is slowed down takes fewer blocks,
// instead of the whole call waiting for a fixed share. Blocks are independent and each is
// computed the same way by whichever thread takes it, so the results do not depend on the
// thread count.
template <typename T, typename Block>
bool run_all(const Problem<T>& pr, int64_t threads) {
  constexpr int L = block_lanes<T>();
  const int64_t blocks = (pr.k + L - 1) / L;
  threads = std::max<int64_t>(1, std::min(threads, blocks));
  // a block that cannot allocate (the reverse-mode tape of a very long record) stops the call
  // with an error instead of ending the process (an exception must not leave a thread)
  std::atomic<bool> failed{false};
  std::atomic<int64_t> next{0};
  auto part = [&]() {
    try {
      for (int64_t b; !failed.load(std::memory_order_relaxed) &&
                      (b = next.fetch_add(1, std::memory_order_relaxed)) < blocks;)
        Block::run(pr, b * L);
    } catch (const std::exception&) {  // bad_alloc, length_error: the tape did not fit
      failed = true;
    }
  };
  std::vector<std::thread> pool;
  for (int64_t i = 1; i < threads; ++i) pool.emplace_back(part);
  part();
  for (auto& th : pool) th.join();
  auto& tape = reverse_tape<T>();  // (the pool's threads have ended, their tapes with them)
  if (tape.capacity() * sizeof(Pk<T>) > KEEP_TAPE) std::vector<Pk<T>>().swap(tape);
  return !failed;
}

template <ffi::DataType DT>
ffi::Error LanesImpl(ffi::Buffer<DT> xs, ffi::Buffer<DT> zin, ffi::Buffer<DT> yn, ffi::Buffer<DT> wt,
                 ffi::Buffer<DT> c0, ffi::Buffer<ffi::S64> off, ffi::ResultBuffer<DT> f,
                 ffi::ResultBuffer<DT> g, ffi::ResultBuffer<DT> jtj, int64_t m,
                 ffi::Span<const int64_t> delays, int64_t want, int64_t threads) {
  using T = ffi::NativeType<DT>;
  auto xd = xs.dimensions(), zd = zin.dimensions(), cd = c0.dimensions();
  if (xd.size() != 2 || zd.size() != 2 || cd.size() != 2)
    return ffi::Error::InvalidArgument("jaxdrn lanes: xs, zin and c0 must be 2-d");
  Problem<T> pr;
  pr.k = xd[0];
  pr.p = xd[1];
  pr.m = m;
  pr.di = zd[1];
  pr.df = static_cast<int64_t>(delays.size());
  pr.h = cd[1];
  pr.delays.assign(delays.begin(), delays.end());
  pr.n_exp = cd[0];
  if (pr.p != m * (pr.di + pr.df + 2) + 1 || pr.df < 1 || pr.h < 1 ||
      static_cast<int64_t>(off.element_count()) != pr.n_exp + 1)
    return ffi::Error::InvalidArgument("jaxdrn lanes: inconsistent shapes");
  for (int64_t d : pr.delays)
    if (d < 1 || d > pr.h) return ffi::Error::InvalidArgument("jaxdrn lanes: bad delay");
  pr.xs = xs.typed_data();
  pr.zin = zin.typed_data();
  pr.yn = yn.typed_data();
  pr.wt = wt.typed_data();
  pr.c0 = c0.typed_data();
  pr.off = off.typed_data();
  // want: 0 F alone, 1 F and dF/dx, 2 F, J^T W J and 2 J^T W r (= dF/dx), 3 F and dF/dx by
  // reverse mode (run_block_reverse)
  if (want < 0 || want > 3) return ffi::Error::InvalidArgument("jaxdrn lanes: bad want");
  pr.grad = want >= 1;
  pr.gn = want == 2;
  pr.reverse = want == 3;
  pr.f = f->typed_data();
  pr.g = g->typed_data();
  pr.jtj = jtj->typed_data();
  if (pr.grad && static_cast<int64_t>(g->element_count()) != pr.k * pr.p)
    return ffi::Error::InvalidArgument("jaxdrn lanes: gradient output has the wrong size");
  if (pr.gn && static_cast<int64_t>(jtj->element_count()) != pr.k * pr.p * pr.p)
    return ffi::Error::InvalidArgument("jaxdrn lanes: J^T W J output has the wrong size");
  bool ok;
  switch (pr.df) {  // the common feedback-delay counts with the inner loops unrolled
    case 1: ok = run_all<T, Stepwise<T, 1>>(pr, threads); break;
    case 2: ok = run_all<T, Stepwise<T, 2>>(pr, threads); break;
    default: ok = run_all<T, Stepwise<T, 0>>(pr, threads); break;
  }
  if (!ok)
    return ffi::Error(ffi::ErrorCode::kResourceExhausted,
                      "jaxdrn lanes: out of memory (the reverse-mode tape grows with the record)");
  return ffi::Error::Success();
}

template <typename T>
void tanh_array(const T* x, T* y, int64_t n) {
  using V = typename Lanes<T>::V;
  constexpr int W = Lanes<T>::W;
  int64_t i = 0;
  for (; i + W <= n; i += W) {
    V v;
    std::memcpy(&v, x + i, sizeof(V));
    v = vtanh<T>(v);
    std::memcpy(y + i, &v, sizeof(V));
  }
  V v = V{};
  for (int l = 0; i + l < n; ++l) v[l] = x[i + l];
  v = vtanh<T>(v);
  for (int l = 0; i + l < n; ++l) y[i + l] = v[l];
}

}  // namespace

#define JAXDRN_BIND(DT)                              \
  ffi::Ffi::Bind()                                   \
      .Arg<ffi::Buffer<DT>>()                        \
      .Arg<ffi::Buffer<DT>>()                        \
      .Arg<ffi::Buffer<DT>>()                        \
      .Arg<ffi::Buffer<DT>>()                        \
      .Arg<ffi::Buffer<DT>>()                        \
      .Arg<ffi::Buffer<ffi::S64>>()                  \
      .Ret<ffi::Buffer<DT>>()                        \
      .Ret<ffi::Buffer<DT>>()                        \
      .Ret<ffi::Buffer<DT>>()                        \
      .Attr<int64_t>("m")                            \
      .Attr<ffi::Span<const int64_t>>("delays")      \
      .Attr<int64_t>("want")                         \
      .Attr<int64_t>("threads")

XLA_FFI_DEFINE_HANDLER_SYMBOL(jaxdrn_lanes_f64, LanesImpl<ffi::F64>, JAXDRN_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(jaxdrn_lanes_f32, LanesImpl<ffi::F32>, JAXDRN_BIND(ffi::F32));

// The kernel's tanh on an array, for measuring its error (tests, benchmarks/limits.py).
extern "C" void jaxdrn_tanh_f64(const double* x, double* y, int64_t n) { tanh_array(x, y, n); }
extern "C" void jaxdrn_tanh_f32(const float* x, float* y, int64_t n) { tanh_array(x, y, n); }
