// The actor's policy inference as two calls per frame (po4ao.actor.compiled holds the Python side).
//
// step(o_t, c_(t-1), leak): o_t into the observation ring; layer 1 = b1 + H + W1_now * o_t (3x3
// taps read from a zero-padded grid), leaky ReLU; layer 2 as three GEMMs straight on layer 1's
// output (no im2col, below); bias + leaky ReLU; layer 3 fused with the gather at the valid
// actuators; tanh soft clip; the modal filter (the dense symmetric n_act x n_act from its upper
// triangle, or Q (Q^T y) where that streams less: po4ao.actor.compiled.modal_filter_thin_compiled);
// then v_t = clip(leak c_(t-1) + a_t, -1, 1) and the DM's action a = v_t - leak c_(t-1), pushed into
// the action ring. prepare_next(): the history part H of the next frame's layer 1 (two GEMMs).
//
// Layout (channels last): a W x W grid (W = n + 2, a zero border) with the F channels of a cell
// contiguous. Layer 1 writes each value three times, shifted by dx = 0, 1, 2 cells, into
// Z3 (W^2, 3, F); then the input of layer 2's taps (dy, *) for output cell q = y W + x is the row
// q + dy W of Z3: a strided view, so layer 2 = sum over dy of Z3[dy W ..] (L x 3F) @ W2_dy (3F x F),
// L = n W rows (the two per grid row with x >= n are computed and ignored: 2/n more work than the
// n^2 im2col GEMM, for a third of its copying).
//
// GEMMs: MKL's sgemm_ and cblas_gemm_bf16bf16f32 (AMX / AVX512-BF16 / AVX-512, chosen by MKL at
// run time), found with dlsym in the process (torch's x86 builds carry them); without them ATen's
// mm on views (fp32 only). Everything lives in buffers allocated at construction; the GIL is
// released while a call computes. The algebra: po4ao/actor/fastpolicy.py's docstring.
//
// bf16 mode: the rings, the history weights, layer 1's output, layer 2's weights and the modal
// filter's matrices in bf16 (half the bytes streamed per frame), the products accumulated and
// returned in fp32; o_t's own part of layer 1, layer 3 and the soft clip in fp32.
//
// The modal filter streams its matrices (panels of 64 columns, in memory order, the outputs in
// registers): at 17x17 it is compute-bound (~3 us), from 40x40 on it is bandwidth-bound: about
// n_act (n_act + 64) / 2 (dense) or 2 n_act m (thin) values per frame, 4 or 2 bytes each.

#include <ATen/core/Tensor.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/addmm.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <dlfcn.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#define PO4AO_STR2(x) #x
#define PO4AO_STR(x) PO4AO_STR2(x)

namespace py = pybind11;
using F32Array = py::array_t<float, py::array::c_style | py::array::forcecast>;
using I64Array = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

namespace {

constexpr float kSlope = 0.01f;  // the leaky ReLU's negative slope (networks._conv_stack)

const float* data_of(const F32Array& a, int64_t n, const char* what) {
  if (a.size() != n) throw std::invalid_argument(std::string(what) + ": expected " + std::to_string(n) + " values");
  return a.data();
}

float* mutable_of(F32Array& a, int64_t n, const char* what) {
  if (a.size() != n) throw std::invalid_argument(std::string(what) + ": expected " + std::to_string(n) + " values");
  return a.mutable_data();
}

std::vector<float> copy_of(const F32Array& a, int64_t n, const char* what) {
  const float* p = data_of(a, n, what);
  return std::vector<float>(p, p + n);
}

// ---- GEMM: row-major C (M x N, ldc) = A (M x K) @ B (K x N) + beta C, A / B possibly transposed ----
using sgemm_fn = void (*)(const char*, const char*, const int*, const int*, const int*, const float*, const float*,
                          const int*, const float*, const int*, const float*, float*, const int*);
using gemm_bf16_fn = void (*)(int, int, int, int, int, int, float, const uint16_t*, int, const uint16_t*, int, float,
                              float*, int);

void* find_symbol(const char* name) {
  if (void* p = dlsym(RTLD_DEFAULT, name)) return p;
  if (void* h = dlopen("libtorch_cpu.so", RTLD_NOLOAD | RTLD_LAZY)) return dlsym(h, name);  // torch's, already loaded
  return nullptr;
}

using vtanh_fn = void (*)(int, const float*, float*, int64_t);

struct Blas {
  sgemm_fn sgemm = reinterpret_cast<sgemm_fn>(find_symbol("sgemm_"));
  gemm_bf16_fn gemm_bf16 = reinterpret_cast<gemm_bf16_fn>(find_symbol("cblas_gemm_bf16bf16f32"));
  vtanh_fn vtanh = reinterpret_cast<vtanh_fn>(find_symbol("vmsTanh"));  // MKL VML's vector tanh
};

const Blas& blas() {
  static const Blas b;
  return b;
}

// y = tanh(y) in place: MKL's VML in its high-accuracy mode (~1 ulp, as libm's), else libm per value
void tanh_inplace(int64_t n, float* y) {
  constexpr int64_t kVmlMode = 0x2;  // VML_HA (LA measured no faster here)
  if (const auto f = blas().vtanh) {
    f(static_cast<int>(n), y, y, kVmlMode);
    return;
  }
  for (int64_t j = 0; j < n; ++j) y[j] = std::tanh(y[j]);
}

// A (M x K) is stored as (K x M) when ta, B (K x N) as (N x K) when tb; lda / ldb: the stored rows' strides.
void gemm_f32(bool ta, bool tb, int M, int N, int K, const float* A, int lda, const float* B, int ldb, float beta,
              float* C, int ldc) {
  if (const auto f = blas().sgemm) {  // column-major: C^T = B^T A^T
    const float one = 1.0f;
    f(tb ? "T" : "N", ta ? "T" : "N", &N, &M, &K, &one, B, &ldb, A, &lda, &beta, C, &ldc);
    return;
  }
  auto view = [](const float* p, int rows, int cols, int ld, bool t) {
    at::Tensor s = at::from_blob(const_cast<float*>(p), {t ? cols : rows, t ? rows : cols}, {ld, 1}, at::kFloat);
    return t ? s.t() : s;
  };
  at::Tensor c = at::from_blob(C, {M, N}, {ldc, 1}, at::kFloat);
  if (beta == 0.0f) at::mm_out(c, view(A, M, K, lda, ta), view(B, K, N, ldb, tb));
  else c.addmm_(view(A, M, K, lda, ta), view(B, K, N, ldb, tb));
}

void gemm_bf16(bool ta, bool tb, int M, int N, int K, const uint16_t* A, int lda, const uint16_t* B, int ldb,
               float beta, float* C, int ldc) {
  constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;  // CBLAS's enums
  blas().gemm_bf16(kRowMajor, ta ? kTrans : kNoTrans, tb ? kTrans : kNoTrans, M, N, K, 1.0f, A, lda, B, ldb, beta,
                   C, ldc);
}

// The hot loops, compiled for AVX-512, AVX2+FMA and baseline x86-64; the loader picks the clone the
// CPU runs (GCC function multi-versioning), so one build serves every host.
#define PO4AO_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))

inline uint16_t to_bf16(float x) {  // round to nearest even (no NaN special case: it stays non-finite)
  uint32_t u;
  std::memcpy(&u, &x, 4);
  u += 0x7FFFu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}

inline float from_bf16(uint16_t h) {
  uint32_t u = static_cast<uint32_t>(h) << 16;
  float x;
  std::memcpy(&x, &u, 4);
  return x;
}

inline float to_f32(float x) { return x; }
inline void store(float* p, float v) { *p = v; }
inline void store(uint16_t* p, float v) { *p = to_bf16(v); }

// 16 channels as one GCC vector: each clone lowers it to its ISA (one zmm, two ymm, four xmm), so
// the blocked loops below are vector code whatever the auto-vectoriser makes of them.
constexpr int64_t kLanes = 16;
typedef float vf __attribute__((vector_size(4 * kLanes)));
typedef uint32_t vu __attribute__((vector_size(4 * kLanes)));
typedef uint16_t vh __attribute__((vector_size(2 * kLanes)));

__attribute__((always_inline)) inline vf load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

__attribute__((always_inline)) inline vf leaky(vf v) { return v > 0.0f ? v : kSlope * v; }

__attribute__((always_inline)) inline void store_v(float* p, vf v) { std::memcpy(p, &v, sizeof v); }

__attribute__((always_inline)) inline void store_v(uint16_t* p, vf v) {  // round to nearest even, as to_bf16
  vu u;
  std::memcpy(&u, &v, sizeof u);
  u += 0x7FFFu + ((u >> 16) & 1u);
  vh h = __builtin_convertvector(u >> 16, vh);
  std::memcpy(p, &h, sizeof h);
}

// Layer 1 for every grid cell: leaky_relu(b1 + H[cell] + sum_e w_now[e] opad[cell + tap e]) (F,),
// written three times into Z3 (W^2, 3, F): at row p - dx, block dx, for p the cell's padded index.
// B x 16 channels (channels c0 ..) over all cells, their nine weights and bias held in registers
// (B = 2: 20 vector registers; whole cache lines stored, fp32 and bf16).
// Layer 1 runs in passes for a bf16 Z3 up to this size; cell by cell otherwise. Measured (p50 [us],
// passes / cells): bf16 17x17 F=32 3.4 / 5.7, F=64 6.3 / 8.7, 40x40 F=32 20 / 25, F=64 (677 kB) 57 / 50;
// fp32 17x17 F=32 4.8 / 4.6, F=64 13 / 9.5, 40x40 F=32 57 / 41.
constexpr int64_t kPassesMaxBytes = 512 << 10;

template <int B, typename T>
__attribute__((always_inline)) inline void layer1_pass(int64_t n, int64_t f, int64_t c0, const float* __restrict b1,
                                                       const float* __restrict h, const float* __restrict w_now,
                                                       const float* __restrict opad, T* __restrict z3) {
  const int64_t W = n + 2;
  vf w[B][9], b[B];
  for (int k = 0; k < B; ++k) {
    for (int e = 0; e < 9; ++e) w[k][e] = load(w_now + e * f + c0 + k * kLanes);
    b[k] = load(b1 + c0 + k * kLanes);
  }
  for (int64_t y = 0; y < n; ++y)
    for (int64_t x = 0; x < n; ++x) {
      const int64_t p = (y + 1) * W + x + 1;
      const float* o = opad + p - W - 1;  // tap e at o[(e / 3) W + e % 3]
      const float* hp = h + (y * n + x) * f + c0;
      T* d0 = z3 + p * 3 * f + c0;                // dx = 0
      T* d1 = z3 + (p - 1) * 3 * f + f + c0;      // dx = 1
      T* d2 = z3 + (p - 2) * 3 * f + 2 * f + c0;  // dx = 2
#pragma GCC unroll 2
      for (int k = 0; k < B; ++k) {
        const vf* wk = w[k];
        const vf r0 = wk[0] * o[0] + wk[1] * o[1] + wk[2] * o[2];
        const vf r1 = wk[3] * o[W] + wk[4] * o[W + 1] + wk[5] * o[W + 2];
        const vf r2 = wk[6] * o[2 * W] + wk[7] * o[2 * W + 1] + wk[8] * o[2 * W + 2];
        const vf v = leaky((b[k] + load(hp + k * kLanes)) + (r0 + (r1 + r2)));
        store_v(d0 + k * kLanes, v);
        store_v(d1 + k * kLanes, v);
        store_v(d2 + k * kLanes, v);
      }
    }
}

// Cell by cell, all channels (weights from L1), stores in runs of 3F (kPassesMaxBytes says where)
template <typename T>
__attribute__((always_inline)) inline void layer1_cells(int64_t n, int64_t f, const float* __restrict b1,
                                                       const float* __restrict h, const float* __restrict w_now,
                                                       const float* __restrict opad, T* __restrict z3) {
  const int64_t W = n + 2;
  float o9[9];
  for (int64_t y = 0; y < n; ++y)
    for (int64_t x = 0; x < n; ++x) {
      const int64_t p = (y + 1) * W + x + 1;
      for (int e = 0; e < 9; ++e) o9[e] = opad[p + (e / 3 - 1) * W + (e % 3 - 1)];
      const float* hp = h + (y * n + x) * f;
      T* d0 = z3 + p * 3 * f;              // dx = 0
      T* d1 = z3 + (p - 1) * 3 * f + f;    // dx = 1
      T* d2 = z3 + (p - 2) * 3 * f + 2 * f;  // dx = 2
      int64_t c0 = 0;
      for (; c0 + kLanes <= f; c0 += kLanes) {
        vf v = load(b1 + c0) + load(hp + c0);
        for (int e = 0; e < 9; ++e) v += load(w_now + e * f + c0) * o9[e];
        v = leaky(v);
        store_v(d0 + c0, v);
        store_v(d1 + c0, v);
        store_v(d2 + c0, v);
      }
      for (int64_t c = c0; c < f; ++c) {  // F not a multiple of kLanes
        float v = b1[c] + hp[c];
        for (int e = 0; e < 9; ++e) v += w_now[e * f + c] * o9[e];
        v = v > 0.0f ? v : kSlope * v;
        store(d0 + c, v);
        store(d1 + c, v);
        store(d2 + c, v);
      }
    }
}

template <typename T>
__attribute__((always_inline)) inline void layer1_body(int64_t n, int64_t f, const float* __restrict b1,
                                                       const float* __restrict h, const float* __restrict w_now,
                                                       const float* __restrict opad, T* __restrict z3) {
  const int64_t W = n + 2;
  if (sizeof(T) == 4 || static_cast<int64_t>(sizeof(T)) * W * W * 3 * f > kPassesMaxBytes)
    return layer1_cells(n, f, b1, h, w_now, opad, z3);
  int64_t c0 = 0;
  for (; c0 + 2 * kLanes <= f; c0 += 2 * kLanes) layer1_pass<2>(n, f, c0, b1, h, w_now, opad, z3);
  for (; c0 + kLanes <= f; c0 += kLanes) layer1_pass<1>(n, f, c0, b1, h, w_now, opad, z3);
  if (c0 == f) return;
  for (int64_t y = 0; y < n; ++y)  // F not a multiple of kLanes: the last channels one by one
    for (int64_t x = 0; x < n; ++x) {
      const int64_t p = (y + 1) * W + x + 1;
      const float* hp = h + (y * n + x) * f;
      for (int64_t c = c0; c < f; ++c) {
        float v = b1[c] + hp[c];
        for (int e = 0; e < 9; ++e) v += w_now[e * f + c] * opad[p + (e / 3 - 1) * W + (e % 3 - 1)];
        v = v > 0.0f ? v : kSlope * v;
        store(z3 + p * 3 * f + c, v);
        store(z3 + (p - 1) * 3 * f + f + c, v);
        store(z3 + (p - 2) * 3 * f + 2 * f + c, v);
      }
    }
}

PO4AO_CLONES void layer1_f32(int64_t n, int64_t f, const float* b1, const float* h, const float* w, const float* o,
                             float* z3) {
  layer1_body(n, f, b1, h, w, o, z3);
}

PO4AO_CLONES void layer1_bf16(int64_t n, int64_t f, const float* b1, const float* h, const float* w, const float* o,
                              uint16_t* z3) {
  layer1_body(n, f, b1, h, w, o, z3);
}

// In place on the padded grid zpad (W^2, F), whose rows W + 1 .. W + 1 + n W layer 2 wrote (output
// cell q = y W + x at row q + W + 1): leaky_relu(. + b2) at the cells x < n, zero at x = n, n + 1
// (those rows are the grid's right and left borders); the rows outside stay zero from construction.
PO4AO_CLONES void bias_lrelu(int64_t n, int64_t f, const float* __restrict b2, float* __restrict zpad) {
  const int64_t W = n + 2;
  for (int64_t y = 0; y < n; ++y) {
    float* __restrict d = zpad + ((y + 1) * W + 1) * f;
    for (int64_t x = 0; x < n; ++x, d += f)
      for (int64_t c = 0; c < f; ++c) {
        float v = d[c] + b2[c];
        d[c] = v > 0.0f ? v : kSlope * v;
      }
    for (int64_t c = 0; c < 2 * f; ++c) d[c] = 0.0f;
  }
}

__attribute__((always_inline)) inline float hsum(vf v) {  // a tree of halves: 4 shuffles + adds
  typedef float v8 __attribute__((vector_size(32)));
  typedef float v4 __attribute__((vector_size(16)));
  v8 a = __builtin_shufflevector(v, v, 0, 1, 2, 3, 4, 5, 6, 7) +
         __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15);
  v4 b = __builtin_shufflevector(a, a, 0, 1, 2, 3) + __builtin_shufflevector(a, a, 4, 5, 6, 7);
  return (b[0] + b[2]) + (b[1] + b[3]);
}

// layer 3 at the valid actuators: y_j = b3 + sum_e w3[e] . z2pad[cell_j + tap e] (tanh_inplace next);
// in passes of 32 channels, their 18 weight vectors in registers (half the loads), a third of the
// taps per accumulator; the channels past the last full pass one tap accumulator each
PO4AO_CLONES void layer3(int64_t n_act, int64_t n, int64_t f, const int32_t* __restrict cell,
                         const float* __restrict z2pad, const float* __restrict w3, float b3, float* __restrict y) {
  const int64_t W = n + 2;
  for (int64_t j = 0; j < n_act; ++j) y[j] = b3;
  int64_t c0 = 0;
  for (; c0 + 2 * kLanes <= f; c0 += 2 * kLanes) {
    vf w[9][2];
    for (int e = 0; e < 9; ++e) w[e][0] = load(w3 + e * f + c0), w[e][1] = load(w3 + e * f + c0 + kLanes);
    for (int64_t j = 0; j < n_act; ++j) {
      const float* base = z2pad + (cell[j] - W - 1) * f + c0;
      vf r[3];
#pragma GCC unroll 3
      for (int dy = 0; dy < 3; ++dy) {
        const float* z = base + dy * W * f;
        const vf* w0 = w[3 * dy];
        r[dy] = w0[0] * load(z) + w0[1] * load(z + kLanes) + w0[2] * load(z + f) + w0[3] * load(z + f + kLanes) +
                w0[4] * load(z + 2 * f) + w0[5] * load(z + 2 * f + kLanes);
      }
      y[j] += hsum(r[0] + (r[1] + r[2]));
    }
  }
  if (c0 == f) return;
  const int64_t fv = c0 + (f - c0) / kLanes * kLanes;
  for (int64_t j = 0; j < n_act; ++j) {
    const float* base = z2pad + (cell[j] - W - 1) * f;
    vf acc[9] = {};
    float s = 0.0f;
#pragma GCC unroll 9
    for (int e = 0; e < 9; ++e) {
      const float* z = base + ((e / 3) * W + e % 3) * f;
      const float* wv = w3 + e * f;
      for (int64_t c = c0; c < fv; c += kLanes) acc[e] += load(wv + c) * load(z + c);
      for (int64_t c = fv; c < f; ++c) s += wv[c] * z[c];
    }
    y[j] += s + hsum(((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + acc[8]);
  }
}

// The modal filter's matrices as panels of kPanel columns, each (rows, kPanel) contiguous (the last
// zero-padded): a matrix-vector product then streams memory in order, its kPanel outputs in registers.
constexpr int64_t kPanel = 4 * kLanes;

inline int64_t panels_of(int64_t cols) { return (cols + kPanel - 1) / kPanel; }

// out (panels * kPanel,) = M^T x, M (rows, cols) as panels (above); two rows at a time into two
// accumulator sets (eight independent FMA chains)
PO4AO_CLONES void mv_panels_f32(int64_t rows, int64_t panels, const float* __restrict m, const float* __restrict x,
                                float* __restrict out) {
  for (int64_t p = 0; p < panels; ++p) {
    const float* mp = m + p * rows * kPanel;
    vf a0 = {}, a1 = {}, a2 = {}, a3 = {}, b0 = {}, b1 = {}, b2 = {}, b3 = {};
    int64_t i = 0;
    for (; i + 1 < rows; i += 2) {
      const float* r = mp + i * kPanel;
      const float xi = x[i], xj = x[i + 1];
      a0 += xi * load(r);
      a1 += xi * load(r + kLanes);
      a2 += xi * load(r + 2 * kLanes);
      a3 += xi * load(r + 3 * kLanes);
      b0 += xj * load(r + kPanel);
      b1 += xj * load(r + kPanel + kLanes);
      b2 += xj * load(r + kPanel + 2 * kLanes);
      b3 += xj * load(r + kPanel + 3 * kLanes);
    }
    if (i < rows) {
      const float* r = mp + i * kPanel;
      a0 += x[i] * load(r);
      a1 += x[i] * load(r + kLanes);
      a2 += x[i] * load(r + 2 * kLanes);
      a3 += x[i] * load(r + 3 * kLanes);
    }
    float* o = out + p * kPanel;
    store_v(o, a0 + b0);
    store_v(o + kLanes, a1 + b1);
    store_v(o + 2 * kLanes, a2 + b2);
    store_v(o + 3 * kLanes, a3 + b3);
  }
}

// bf16 panels, each 32 columns c .. c+31 stored as pairs (c + l, c + 16 + l): one 32-bit lane holds
// two bf16, and a mask or a shift makes each an fp32 exactly (no conversion instruction)
__attribute__((always_inline)) inline void unpack2(const uint16_t* p, vf& lo, vf& hi) {
  vu u;
  std::memcpy(&u, p, sizeof u);
  vu l = u << 16, h = u & 0xFFFF0000u;
  std::memcpy(&lo, &l, sizeof lo);
  std::memcpy(&hi, &h, sizeof hi);
}

PO4AO_CLONES void mv_panels_bf16(int64_t rows, int64_t panels, const uint16_t* __restrict m,
                                 const float* __restrict x, float* __restrict out) {
  for (int64_t p = 0; p < panels; ++p) {
    const uint16_t* mp = m + p * rows * kPanel;
    vf a0 = {}, a1 = {}, a2 = {}, a3 = {}, b0 = {}, b1 = {}, b2 = {}, b3 = {}, v0, v1, v2, v3;
    int64_t i = 0;
    for (; i + 1 < rows; i += 2) {
      const uint16_t* r = mp + i * kPanel;
      const float xi = x[i], xj = x[i + 1];
      unpack2(r, v0, v1);
      unpack2(r + 2 * kLanes, v2, v3);
      a0 += xi * v0, a1 += xi * v1, a2 += xi * v2, a3 += xi * v3;
      unpack2(r + kPanel, v0, v1);
      unpack2(r + kPanel + 2 * kLanes, v2, v3);
      b0 += xj * v0, b1 += xj * v1, b2 += xj * v2, b3 += xj * v3;
    }
    if (i < rows) {
      const uint16_t* r = mp + i * kPanel;
      unpack2(r, v0, v1);
      unpack2(r + 2 * kLanes, v2, v3);
      a0 += x[i] * v0, a1 += x[i] * v1, a2 += x[i] * v2, a3 += x[i] * v3;
    }
    float* o = out + p * kPanel;
    store_v(o, a0 + b0);
    store_v(o + kLanes, a1 + b1);
    store_v(o + 2 * kLanes, a2 + b2);
    store_v(o + 3 * kLanes, a3 + b3);
  }
}

// one 64-column row of a panel as four fp32 vectors (bf16: in bf16_pairs' order)
__attribute__((always_inline)) inline void row4(const float* r, vf& v0, vf& v1, vf& v2, vf& v3) {
  v0 = load(r), v1 = load(r + kLanes), v2 = load(r + 2 * kLanes), v3 = load(r + 3 * kLanes);
}

__attribute__((always_inline)) inline void row4(const uint16_t* r, vf& v0, vf& v1, vf& v2, vf& v3) {
  unpack2(r, v0, v1);
  unpack2(r + 2 * kLanes, v2, v3);
}

// out = S x for a symmetric S (n x n) stored as its upper panels (half the bytes of the dense matrix):
// panel p holds rows 0 .. min(n, 64 (p + 1)) of its 64 columns J. Its rows above J give J's outputs by
// an axpy and, S being symmetric, their own outputs by a dot with x[J] (16 partial sums per row in t
// (n, 16), reduced at the end). x and out: panels * 64 long, x zero beyond n.
template <typename T>
__attribute__((always_inline)) inline void mv_sym_body(int64_t n, const T* __restrict m, const float* __restrict x,
                                                       float* __restrict t, float* __restrict out) {
  const int64_t panels = panels_of(n);
  for (int64_t i = 0; i < n * kLanes; ++i) t[i] = 0.0f;
  for (int64_t p = 0; p < panels; ++p) {
    const int64_t c0 = p * kPanel, rows = std::min(n, c0 + kPanel);
    const vf y0 = load(x + c0), y1 = load(x + c0 + kLanes), y2 = load(x + c0 + 2 * kLanes),
             y3 = load(x + c0 + 3 * kLanes);
    vf a0 = {}, a1 = {}, a2 = {}, a3 = {}, v0, v1, v2, v3;
    for (int64_t i = 0; i < c0; ++i) {  // above the diagonal block
      row4(m + i * kPanel, v0, v1, v2, v3);
      const float xi = x[i];
      a0 += xi * v0, a1 += xi * v1, a2 += xi * v2, a3 += xi * v3;
      store_v(t + i * kLanes, load(t + i * kLanes) + ((v0 * y0 + v1 * y1) + (v2 * y2 + v3 * y3)));
    }
    for (int64_t i = c0; i < rows; ++i) {  // the diagonal block, stored whole
      row4(m + i * kPanel, v0, v1, v2, v3);
      const float xi = x[i];
      a0 += xi * v0, a1 += xi * v1, a2 += xi * v2, a3 += xi * v3;
    }
    float* o = out + c0;
    store_v(o, a0), store_v(o + kLanes, a1), store_v(o + 2 * kLanes, a2), store_v(o + 3 * kLanes, a3);
    m += rows * kPanel;
  }
  for (int64_t i = 0; i < n; ++i) out[i] += hsum(load(t + i * kLanes));
}

PO4AO_CLONES void mv_sym_f32(int64_t n, const float* m, const float* x, float* t, float* out) {
  mv_sym_body(n, m, x, t, out);
}

PO4AO_CLONES void mv_sym_bf16(int64_t n, const uint16_t* m, const float* x, float* t, float* out) {
  mv_sym_body(n, m, x, t, out);
}

// S (n x n) row-major -> mv_sym's upper panels
std::vector<float> to_sym_panels(int64_t n, const float* s) {
  std::vector<float> out;
  for (int64_t p = 0; p < panels_of(n); ++p) {
    const int64_t c0 = p * kPanel, rows = std::min(n, c0 + kPanel);
    for (int64_t i = 0; i < rows; ++i)
      for (int64_t c = 0; c < kPanel; ++c) out.push_back(c0 + c < n ? s[i * n + c0 + c] : 0.0f);
  }
  return out;
}

// fp32 panels -> bf16 panels in mv_panels_bf16's pair order
std::vector<uint16_t> bf16_pairs(const std::vector<float>& panels) {
  std::vector<uint16_t> out(panels.size());
  for (size_t b = 0; b < panels.size(); b += 2 * kLanes)
    for (int64_t l = 0; l < kLanes; ++l) {
      out[b + 2 * l] = to_bf16(panels[b + l]);
      out[b + 2 * l + 1] = to_bf16(panels[b + kLanes + l]);
    }
  return out;
}


// M (rows, cols) row-major, M[i, j] = get(i, j), as panels
template <typename Get>
std::vector<float> to_panels(int64_t rows, int64_t cols, Get get) {
  std::vector<float> out(panels_of(cols) * rows * kPanel, 0.0f);
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t j = 0; j < cols; ++j) out[((j / kPanel) * rows + i) * kPanel + j % kPanel] = get(i, j);
  return out;
}

// a frame's 3x3 neighbourhoods (frame (n_act + 1,), its last entry a zero) into two ring slots
PO4AO_CLONES void gather_f32(int64_t m, const int32_t* __restrict src, const float* __restrict frame,
                             float* __restrict a, float* __restrict b) {
  for (int64_t i = 0; i < m; ++i) a[i] = b[i] = frame[src[i]];
}

PO4AO_CLONES void gather_bf16(int64_t m, const int32_t* __restrict src, const float* __restrict frame,
                              uint16_t* __restrict a, uint16_t* __restrict b) {
  for (int64_t i = 0; i < m; ++i) a[i] = b[i] = to_bf16(frame[src[i]]);
}

// (rows, cols) row-major -> bf16 bits
std::vector<uint16_t> bf16_of(const std::vector<float>& x) {
  std::vector<uint16_t> out(x.size());
  for (size_t i = 0; i < x.size(); ++i) out[i] = to_bf16(x[i]);
  return out;
}

}  // namespace

class PolicyKernel {
 public:
  PolicyKernel(int64_t n, int64_t k, int64_t f, const I64Array& mask_index, bool use_bf16)
      : n_(n), P_(n * n), W_(n + 2), k_(k), f_(f), bf16_(use_bf16) {
    if (bf16_ && !blas().gemm_bf16)
      throw std::runtime_error("bf16: no cblas_gemm_bf16bf16f32 in this process (torch without MKL)");
    n_act_ = mask_index.size();
    const int64_t* idx = mask_index.data();
    std::vector<int32_t> act_of(P_, static_cast<int32_t>(n_act_));
    for (int64_t j = 0; j < n_act_; ++j) act_of[idx[j]] = static_cast<int32_t>(j);
    src_.assign(9 * P_, static_cast<int32_t>(n_act_));  // (tap, cell) -> actuator; n_act: a zero
    for (int e = 0; e < 9; ++e) {
      int dy = e / 3 - 1, dx = e % 3 - 1;
      for (int64_t p = 0; p < P_; ++p) {
        int64_t y = p / n + dy, x = p % n + dx;
        if (y >= 0 && y < n && x >= 0 && x < n) src_[e * P_ + p] = act_of[y * n + x];
      }
    }
    cells_.assign(idx, idx + n_act_);
    for (int64_t j = 0; j < n_act_; ++j) pad_cell_.push_back(static_cast<int32_t>((idx[j] / n + 1) * W_ + idx[j] % n + 1));
    const int64_t ring = 2 * k_ * 9 * P_;  // each frame twice (slots h and h + k): a window never wraps
    if (bf16_) ring_obs16_.assign(ring, 0), ring_act16_.assign(ring, 0), z3_16_.assign(W_ * W_ * 3 * f_, 0);
    else ring_obs_.assign(ring, 0.0f), ring_act_.assign(ring, 0.0f), z3_.assign(W_ * W_ * 3 * f_, 0.0f);
    H_.assign(P_ * f_, 0.0f);
    if (!bf16_) Hcf_.assign(P_ * f_, 0.0f);
    opad_.assign(W_ * W_, 0.0f);
    z2pad_.assign(W_ * W_ * f_, 0.0f);  // layer 2's output, written in place on the padded grid
    y_.assign(panels_of(n_act_) * kPanel, 0.0f);  // zero beyond n_act: the modal filter reads whole panels
    a_.assign(panels_of(n_act_) * kPanel, 0.0f);  // the modal filter writes whole panels
    obs_now_.assign(n_act_ + 1, 0.0f);
    act_frame_.assign(n_act_ + 1, 0.0f);
  }

  // The policy's weights, already scaled (po4ao.actor.fastpolicy.PackedPolicy's layout, fp32);
  // modal: (n_act, n_act) dense, or (n_act, m) Q scaled with q the unscaled Q (thin).
  void set_weights(const F32Array& w_now, const F32Array& w_obs, const F32Array& w_act, const F32Array& b1,
                   const F32Array& w2, const F32Array& b2, const F32Array& w3, float b3, const F32Array& modal,
                   const F32Array& q, int64_t m) {
    const int64_t f = f_;
    std::vector<float> wn = copy_of(w_now, f * 9, "w_now");  // (F, 9) -> (9, F)
    w_now_.assign(9 * f, 0.0f);
    for (int64_t c = 0; c < f; ++c)
      for (int e = 0; e < 9; ++e) w_now_[e * f + c] = wn[c * 9 + e];
    w_obs_ = copy_of(w_obs, f * 9 * (k_ - 1), "w_obs");
    w_act_ = copy_of(w_act, f * 9 * k_, "w_act");
    b1_ = copy_of(b1, f, "b1");
    std::vector<float> v2 = copy_of(w2, f * 9 * f, "w2");  // (F_out, F_in, 3, 3) -> (dy, dx, F_in, F_out)
    w2_.assign(9 * f * f, 0.0f);
    for (int64_t o = 0; o < f; ++o)
      for (int64_t c = 0; c < f; ++c)
        for (int e = 0; e < 9; ++e) w2_[(e * f + c) * f + o] = v2[(o * f + c) * 9 + e];
    b2_ = copy_of(b2, f, "b2");
    std::vector<float> v3 = copy_of(w3, 9 * f, "w3");  // (9, F) already
    w3_ = v3;
    b3_ = b3;
    thin_ = m > 0;
    m_ = thin_ ? m : 0;
    if (thin_) {  // u = Q^T y: rows n_act, cols m; a = Q_s u: rows m, cols n_act
      const float* qq = data_of(q, n_act_ * m, "q");
      const float* qs = data_of(modal, n_act_ * m, "modal");
      set_panels(0, n_act_, m, to_panels(n_act_, m, [&](int64_t i, int64_t j) { return qq[i * m + j]; }));
      set_panels(1, m, n_act_, to_panels(m, n_act_, [&](int64_t i, int64_t j) { return qs[j * m + i]; }));
      u_.assign(panels_of(m) * kPanel, 0.0f);
    } else {
      set_panels(0, n_act_, n_act_, to_sym_panels(n_act_, data_of(modal, n_act_ * n_act_, "modal")));  // symmetric
      t_.assign(n_act_ * kLanes, 0.0f);
    }
    if (bf16_) {
      w_obs16_ = bf16_of(w_obs_);
      w_act16_ = bf16_of(w_act_);
      w2_16_ = bf16_of(w2_);
    }
    has_weights_ = true;
    ++generation_;
  }

  void reset() {
    std::fill(ring_obs_.begin(), ring_obs_.end(), 0.0f);
    std::fill(ring_act_.begin(), ring_act_.end(), 0.0f);
    std::fill(ring_obs16_.begin(), ring_obs16_.end(), 0);
    std::fill(ring_act16_.begin(), ring_act16_.end(), 0);
    std::fill(obs_now_.begin(), obs_now_.end(), 0.0f);
    head_obs_ = head_act_ = 0;
    ++n_obs_;
    ++n_actions_;
  }

  void push_obs(const F32Array& obs) {
    const float* o = data_of(obs, n_act_, "obs");
    py::gil_scoped_release nogil;
    head_obs_ = (head_obs_ + k_ - 1) % k_;
    write_slot(true, head_obs_, o);
    ++n_obs_;
  }

  void push_action(const F32Array& action) {
    const float* a = data_of(action, n_act_, "action");
    py::gil_scoped_release nogil;
    head_act_ = (head_act_ + k_ - 1) % k_;
    write_slot(false, head_act_, a);
    ++n_actions_;
  }

  void correct_action(const F32Array& action) {
    const float* a = data_of(action, n_act_, "action");
    py::gil_scoped_release nogil;
    write_slot(false, head_act_, a);
    ++n_actions_;
  }

  // a_t for the state whose newest observation is the last one pushed, into out (n_act,) [command units].
  void act(F32Array& out) {
    float* dst = mutable_of(out, n_act_, "out");
    py::gil_scoped_release nogil;
    critical_path();
    std::memcpy(dst, a_.data(), n_act_ * sizeof(float));
  }

  // The whole frame: o_t in, a_t into a_out, v_t = clip(leak c_(t-1) + a_t) into v_out, and the
  // action the DM takes from v_t (a = v_t - leak c_(t-1), float32 as po4ao.actor.rows.dm_action
  // forms it) into `expected` and the action ring. False (nothing pushed but o_t) if a_t is not finite.
  bool step(const F32Array& obs, const F32Array& c_prev, float leak, F32Array& v_out, F32Array& expected,
            F32Array& a_out) {
    const float* o = data_of(obs, n_act_, "obs");
    const float* c = data_of(c_prev, n_act_, "c_prev");
    float* v = mutable_of(v_out, n_act_, "v_out");
    float* e = mutable_of(expected, n_act_, "expected");
    float* ao = mutable_of(a_out, n_act_, "a_out");
    py::gil_scoped_release nogil;
    head_obs_ = (head_obs_ + k_ - 1) % k_;
    write_slot(true, head_obs_, o);
    ++n_obs_;
    critical_path();
    const float* a = a_.data();
    bool finite = true;
    for (int64_t j = 0; j < n_act_; ++j) {
      ao[j] = a[j];
      finite = finite && std::isfinite(a[j]);
      float lc = c[j] * leak;
      v[j] = std::min(1.0f, std::max(-1.0f, lc + a[j]));
      e[j] = v[j] - lc;
    }
    if (!finite) return false;
    head_act_ = (head_act_ + k_ - 1) % k_;
    write_slot(false, head_act_, e);
    ++n_actions_;
    return true;
  }

  // Between frames: H for the next frame (o_t .. o_(t-k+2), a_t .. a_(t-k+1)); false if already done.
  bool prepare_next() {
    if (!has_weights_) return false;
    if (h_valid_ && h_obs_ == n_obs_ + 1 && h_act_ == n_actions_ && h_gen_ == generation_) return false;
    py::gil_scoped_release nogil;
    history_part(0);
    return true;
  }


  bool prepared() const { return h_valid_ && h_obs_ == n_obs_ && h_act_ == n_actions_ && h_gen_ == generation_; }

  // act() with its time per stage [ns]: {"history", "layer1", "layer2", "bias_relu", "layer3_tanh", "modal"}
  py::dict profile_act() {
    int64_t t[7];
    {
      py::gil_scoped_release nogil;
      critical_path(t);
    }
    py::dict out;
    const char* names[6] = {"history", "layer1", "layer2", "bias_relu", "layer3_tanh", "modal"};
    for (int i = 0; i < 6; ++i) out[names[i]] = t[i + 1] - t[i];
    return out;
  }

  // Layer 2's GEMMs alone, on the current buffers (benchmarks: the arithmetic's floor in this path).
  void layer2_only() {
    py::gil_scoped_release nogil;
    layer2();
  }

  // The history as (2k, n_act) raw units, newest first: o_t .. o_(t-k+1), a_(t-1) .. a_(t-k).
  void read_history(F32Array& out) {
    float* dst = mutable_of(out, 2 * k_ * n_act_, "out");
    for (int64_t r = 0; r < k_; ++r) {
      read_slot(true, (head_obs_ + r) % k_, dst + r * n_act_);
      read_slot(false, (head_act_ + r) % k_, dst + (k_ + r) * n_act_);
    }
  }

  void load_history(const F32Array& state) {
    const float* s = data_of(state, 2 * k_ * n_act_, "state");
    head_obs_ = head_act_ = 0;
    for (int64_t r = k_ - 1; r >= 0; --r) {  // the newest last: it stays in obs_now_
      write_slot(true, r, s + r * n_act_);
      write_slot(false, r, s + (k_ + r) * n_act_);
    }
    ++n_obs_;
    ++n_actions_;
  }

  bool is_bf16() const { return bf16_; }
  bool thin() const { return thin_; }

 private:
  // a frame (n_act,) as its 3x3 neighbourhoods into a ring slot (both copies); kept in fp32 in `frame`
  void write_slot(bool obs, int64_t slot, const float* x) {
    std::vector<float>& frame = obs ? obs_now_ : act_frame_;
    std::memcpy(frame.data(), x, n_act_ * sizeof(float));
    frame[n_act_] = 0.0f;
    const int64_t m = 9 * P_, off = slot * m, twin = k_ * m;
    if (bf16_) {
      uint16_t* r = (obs ? ring_obs16_ : ring_act16_).data();
      gather_bf16(m, src_.data(), frame.data(), r + off, r + off + twin);
    } else {
      float* r = (obs ? ring_obs_ : ring_act_).data();
      gather_f32(m, src_.data(), frame.data(), r + off, r + off + twin);
    }
  }

  void read_slot(bool obs, int64_t slot, float* out) const {
    const int64_t base = slot * 9 * P_ + 4 * P_;  // the centre tap: the frame itself
    if (bf16_) {
      const uint16_t* a = (obs ? ring_obs16_ : ring_act16_).data() + base;
      for (int64_t j = 0; j < n_act_; ++j) out[j] = from_bf16(a[cells_[j]]);
    } else {
      const float* a = (obs ? ring_obs_ : ring_act_).data() + base;
      for (int64_t j = 0; j < n_act_; ++j) out[j] = a[cells_[j]];
    }
  }

  // H (P, F) = (W_obs @ obs frames of recency start .. start+k-2 + W_act @ action frames 0 .. k-1)^T;
  // b1 is added in layer 1. Each product: window^T (P x 9m) @ W^T (9m x F), both read transposed.
  void history_part(int64_t obs_start) {
    const int P = static_cast<int>(P_), F = static_cast<int>(f_);
    const int Ka = static_cast<int>(9 * k_), Ko = static_cast<int>(9 * (k_ - 1));
    const int64_t win_obs = (head_obs_ + obs_start) * 9 * P_, win_act = head_act_ * 9 * P_;
    if (bf16_) {
      gemm_bf16(true, true, P, F, Ka, ring_act16_.data() + win_act, P, w_act16_.data(), Ka, 0.0f, H_.data(), F);
      if (k_ > 1)
        gemm_bf16(true, true, P, F, Ko, ring_obs16_.data() + win_obs, P, w_obs16_.data(), Ko, 1.0f, H_.data(), F);
    } else {  // MKL's fp32 GEMM is faster in this orientation (F, P); then one transpose into H
      gemm_f32(false, false, F, P, Ka, w_act_.data(), Ka, ring_act_.data() + win_act, P, 0.0f, Hcf_.data(), P);
      if (k_ > 1)
        gemm_f32(false, false, F, P, Ko, w_obs_.data(), Ko, ring_obs_.data() + win_obs, P, 1.0f, Hcf_.data(), P);
      for (int64_t c = 0; c < f_; ++c)
        for (int64_t q = 0; q < P_; ++q) H_[q * f_ + c] = Hcf_[c * P_ + q];
    }
    h_valid_ = true;
    h_obs_ = n_obs_ + 1 - obs_start;
    h_act_ = n_actions_;
    h_gen_ = generation_;
  }

  // modal-filter matrix i (0, 1) as panels: fp32, or bf16 in bf16 mode (half the bytes streamed per frame)
  void set_panels(int i, int64_t rows, int64_t cols, std::vector<float> panels) {
    mrows_[i] = rows;
    mpanels_[i] = panels_of(cols);
    if (bf16_) mat16_[i] = bf16_pairs(panels), mat_[i].clear();
    else mat_[i] = std::move(panels), mat16_[i].clear();
  }

  void modal_mv(int i, const float* x, float* out) {
    if (bf16_) mv_panels_bf16(mrows_[i], mpanels_[i], mat16_[i].data(), x, out);
    else mv_panels_f32(mrows_[i], mpanels_[i], mat_[i].data(), x, out);
  }

  // layer 2 (n W, F) = sum over dy of Z3[dy W ..] (n W x 3F, rows 3F apart) @ W2_dy (3F x F), written
  // into z2pad from row W + 1 (bias_lrelu)
  void layer2() {
    const int L = static_cast<int>(n_ * W_), F = static_cast<int>(f_), K = 3 * F;
    for (int dy = 0; dy < 3; ++dy) {
      const float beta = dy ? 1.0f : 0.0f;
      if (bf16_)
        gemm_bf16(false, false, L, F, K, z3_16_.data() + dy * W_ * K, K, w2_16_.data() + dy * K * F, F, beta,
                  z2pad_.data() + (W_ + 1) * f_, F);
      else
        gemm_f32(false, false, L, F, K, z3_.data() + dy * W_ * K, K, w2_.data() + dy * K * F, F, beta,
                 z2pad_.data() + (W_ + 1) * f_, F);
    }
  }

  // The critical path; with `marks`, the clock after each stage (history part if not prepared,
  // layer 1, layer 2, bias + ReLU, layer 3 + tanh, modal filter) [ns].
  void critical_path(int64_t* marks = nullptr) {
    auto mark = [&](int i) {
      if (marks) marks[i] = std::chrono::duration_cast<std::chrono::nanoseconds>(
                                std::chrono::steady_clock::now().time_since_epoch()).count();
    };
    mark(0);
    if (!prepared()) history_part(1);  // o_t is in the ring already: skip it
    mark(1);
    for (int64_t j = 0; j < n_act_; ++j) opad_[pad_cell_[j]] = obs_now_[j];
    if (bf16_) layer1_bf16(n_, f_, b1_.data(), H_.data(), w_now_.data(), opad_.data(), z3_16_.data());
    else layer1_f32(n_, f_, b1_.data(), H_.data(), w_now_.data(), opad_.data(), z3_.data());
    mark(2);
    layer2();
    mark(3);
    bias_lrelu(n_, f_, b2_.data(), z2pad_.data());
    mark(4);
    layer3(n_act_, n_, f_, pad_cell_.data(), z2pad_.data(), w3_.data(), b3_, y_.data());
    tanh_inplace(n_act_, y_.data());
    mark(5);
    if (thin_) {
      modal_mv(0, y_.data(), u_.data());  // u = Q^T y
      modal_mv(1, u_.data(), a_.data());  // a = Q_s u
    } else {
      if (bf16_) mv_sym_bf16(n_act_, mat16_[0].data(), y_.data(), t_.data(), a_.data());
      else mv_sym_f32(n_act_, mat_[0].data(), y_.data(), t_.data(), a_.data());
    }
    mark(6);
  }

  int64_t n_, P_, W_, k_, f_, n_act_ = 0, m_ = 0;
  bool bf16_, thin_ = false, has_weights_ = false;
  std::vector<int32_t> src_, pad_cell_;
  std::vector<int64_t> cells_;
  std::vector<float> obs_now_, act_frame_;  // the newest frames, fp32, then a zero
  std::vector<float> ring_obs_, ring_act_, z3_, H_, Hcf_, opad_, z2pad_, y_, u_, a_, t_;
  std::vector<uint16_t> ring_obs16_, ring_act16_, z3_16_;
  std::vector<float> w_now_, w_obs_, w_act_, b1_, w2_, b2_, w3_;
  std::vector<float> mat_[2];  // the modal filter's matrices as panels (dense: one; thin: Q, then Q_s^T)
  std::vector<uint16_t> mat16_[2];
  int64_t mrows_[2] = {0, 0}, mpanels_[2] = {0, 0};
  std::vector<uint16_t> w_obs16_, w_act16_, w2_16_;
  float b3_ = 0.0f;
  int64_t head_obs_ = 0, head_act_ = 0, n_obs_ = 0, n_actions_ = 0, generation_ = 0;
  bool h_valid_ = false;
  int64_t h_obs_ = 0, h_act_ = 0, h_gen_ = 0;
};

std::string gemm_backend() {
  std::string out = blas().sgemm ? (blas().gemm_bf16 ? "MKL sgemm + gemm_bf16bf16f32" : "MKL sgemm") : "ATen mm";
  return out + (blas().vtanh ? ", MKL VML tanh" : ", libm tanh");
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "PO4AO's policy inference in two calls per frame (po4ao.actor.compiled)";
  m.attr("SOURCE_HASH") = PO4AO_STR(PO4AO_SOURCE_HASH);
  m.def("gemm_backend", &gemm_backend, "the GEMMs this process found (MKL's, or ATen's)");
  m.def("bf16_gemm", []() { return blas().gemm_bf16 != nullptr; }, "whether the bf16 x bf16 -> fp32 GEMM is there");
  py::class_<PolicyKernel>(m, "PolicyKernel")
      .def(py::init<int64_t, int64_t, int64_t, const I64Array&, bool>(), py::arg("n_across"), py::arg("history"),
           py::arg("filters"), py::arg("mask_index"), py::arg("bf16"))
      .def("set_weights", &PolicyKernel::set_weights)
      .def("reset", &PolicyKernel::reset)
      .def("push_obs", &PolicyKernel::push_obs)
      .def("push_action", &PolicyKernel::push_action)
      .def("correct_action", &PolicyKernel::correct_action)
      .def("act", &PolicyKernel::act)
      .def("step", &PolicyKernel::step)
      .def("prepare_next", &PolicyKernel::prepare_next)
      .def("layer2_only", &PolicyKernel::layer2_only)
      .def("profile_act", &PolicyKernel::profile_act)
      .def_property_readonly("prepared", &PolicyKernel::prepared)
      .def("read_history", &PolicyKernel::read_history)
      .def("load_history", &PolicyKernel::load_history)
      .def_property_readonly("bf16", &PolicyKernel::is_bf16)
      .def_property_readonly("thin", &PolicyKernel::thin);
}
