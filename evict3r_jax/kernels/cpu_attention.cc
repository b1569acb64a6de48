// Attention over the key cache for the CPU, as one XLA FFI custom call (built by cpu_attention.py).
//
// Per member, the contract of layers.blocked_attention: q [h, m, d], k and v [h, c, d], allowed [c];
// out [h, m, d] = softmax(q k^T / sqrt(d)) v over the allowed keys, and (with_totals) the Evict3R key
// statistic totals[j] = sum_q mean_h p[h, q, j] (0 for keys not allowed). The call takes M members' queries
// [M, h, m, d] and S slabs of keys, values and masks ([S, h, c, d], [S, c]); member i attends over slab slab[i].
// A slab is one layer of the cache (or one layer of one sweep member's), read where it lies.
//
// Why a kernel: XLA runs the blocked attention as separate matmul / exp / matmul loops over [h, m, block]
// tiles that go through memory, and scales poorly to two threads; torch's fused SDPA is faster on the same work.
// Here each tile of logits stays in L1/L2 between its two matmuls, the allowed keys are gathered once (so an
// evicted slot costs nothing and no block needs a mask), and the work is split over heads x query tiles.
//
//   pass 0  per head: q^T scaled, the allowed keys packed 8 at a time, the allowed values compacted
//   pass 1  per (head, 64-query tile): online softmax over key chunks (64 or 128 keys) -> out, and each row's
//           log-sum-exp; with_totals, the tile's exp(s - running max) of every chunk are kept (the whole row of
//           keys, n x 64 floats) with the running maxima, and once the row's log-sum-exp is known they are
//           scaled by exp(running max - lse) and summed over the tile's queries into the worker's totals
//   last    (with_totals) the workers' totals summed in worker order (deterministic for a thread count)
//
// The statistic needs each row's final log-sum-exp, so it cannot be summed while the row is streamed. Keeping
// the tile's probabilities (4 MiB per worker for 16k keys) costs less than computing the logits a second time,
// as an earlier pass 2 did: on mid's shapes (6 heads x 1041 queries x 64, 15615 allowed keys; AMD EPYC, 2
// threads, two alternating runs) the statistic added 50-53% to the attention that way (97-101 -> 149-151 ms)
// and adds 10-16% this way (85 -> 93-98 ms).
//
// Logits are computed transposed, st[key][query], with vectors along the queries: the softmax's max and sum are
// vertical vector ops, and P v then broadcasts 8 consecutive floats of one row of st (as a packed GEMM would).
// The vectors are GCC vector extensions as wide as the target's registers (16 floats on AVX-512, 8 on AVX/AVX2,
// 4 on NEON or SSE): a vector wider than the target is lowered to scalar code by GCC (on an AVX2 CPU a 16-float
// build ran at 3.7 GFLOP/s, 20x below the XLA form), and the micro-kernels keep their accumulators within the
// target's register file (16 vector registers on AVX2 and SSE, 32 on AVX-512 and NEON).
//
// Keys and values may be bfloat16 (the bf16 mode's cache, passed as its uint16 bits). On a CPU with AMX-BF16 (and
// a head size that is a multiple of 32) both matmuls then run on the AMX tiles with f32 accumulation, as torch's
// bf16 attention does: the logits come out as 16x16 tiles of st = K Q^T (q rounded to bf16), and each chunk's
// probabilities, rounded to bf16 pairs of consecutive keys, multiply the transposed values into o^T; the softmax
// (max, exp, sums, log-sum-exp) stays f32. Elsewhere pass 0 widens bf16 keys and values to f32 as it packs them.

#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <mutex>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

#if defined(__AMX_BF16__) && defined(__AMX_TILE__) && defined(__linux__)
#include <immintrin.h>
#define EVICT3R_AMX 1
#else
#define EVICT3R_AMX 0
#endif

namespace ffi = xla::ffi;

namespace {

#if defined(__AVX512F__)
#define EVICT3R_LANES 16
#define EVICT3R_VECTOR_REGISTERS 32
#elif defined(__AVX__)
#define EVICT3R_LANES 8
#define EVICT3R_VECTOR_REGISTERS 16
#elif defined(__aarch64__)
#define EVICT3R_LANES 4
#define EVICT3R_VECTOR_REGISTERS 32
#else
#define EVICT3R_LANES 4
#define EVICT3R_VECTOR_REGISTERS 16
#endif

constexpr int kLanes = EVICT3R_LANES;        // floats per vector
typedef float vf __attribute__((vector_size(kLanes * 4)));
typedef int32_t vi __attribute__((vector_size(kLanes * 4)));
typedef float vf_unaligned __attribute__((vector_size(kLanes * 4), aligned(4)));

constexpr bool kWideRegisterFile = EVICT3R_VECTOR_REGISTERS >= 32;
#ifndef QUERY_TILE
#define QUERY_TILE 64
#endif
constexpr int kQueryTile = QUERY_TILE;       // query rows per pass-1 task
constexpr int kQueryVecs = kQueryTile / kLanes;
// The logits micro-kernel: kRowVecs query vectors times kKeyGroup keys (one broadcast each) of accumulators; the
// P v micro-kernel: kPvRows query rows times two vectors of value columns. 16 accumulators where the register file
// has 32 vectors, 8 where it has 16 (AVX2: 8 keys x 1 vector ran 1.5x faster than 4 keys x 2 vectors).
#ifndef ROW_VECS
#define ROW_VECS (kWideRegisterFile ? 2 : 1)
#endif
#ifndef KEY_GROUP
#define KEY_GROUP 8
#endif
#ifndef PV_ROWS
#define PV_ROWS (kWideRegisterFile ? 8 : 4)
#endif
constexpr int kRowVecs = ROW_VECS;           // query vectors per logits micro-kernel step
constexpr int kRowGroup = kRowVecs * kLanes; // query rows per logits micro-kernel step
constexpr int kKeyGroup = KEY_GROUP;         // keys per logits micro-kernel step (a divisor of KEY_CHUNK)
constexpr int kPvRows = PV_ROWS;             // query rows per P v micro-kernel step
// Keys per chunk: a chunk's logits st [chunk][64] and its values stay near the core between the two matmuls. 128
// on AVX-512 (measured there: 256 was 5% slower); 64 elsewhere: on AVX2 (AMD EPYC, 32 KiB L1) st and the values
// of a 128-key chunk (32 KiB each) spilled out of L1 and P v ran at half the logits' rate; 64 keys made the whole
// attention 1.3x faster (6x1041 queries over 8192 keys: 174 -> 132 ms, two alternating runs).
#ifndef KEY_CHUNK
#define KEY_CHUNK (kWideRegisterFile ? 128 : 64)
#endif
constexpr int kKeyChunk = KEY_CHUNK;

// One row of D keys or values as f32: a copy, or bf16 (the high half of a float32) widened a vector at a time.
template <int D>
inline void widen_row(const float* src, float* dst) {
  std::memcpy(dst, src, D * sizeof(float));
}

typedef uint16_t vh __attribute__((vector_size(kLanes * 2)));
typedef uint32_t vu __attribute__((vector_size(kLanes * 4)));

template <int D>
inline void widen_row(const uint16_t* src, float* dst) {
  static_assert(D % kLanes == 0, "head dimension must be a multiple of the vector width");
  for (int dd = 0; dd < D; dd += kLanes) {
    vh half;
    std::memcpy(&half, src + dd, sizeof(half));
    const vu bits = __builtin_convertvector(half, vu) << 16;
    std::memcpy(dst + dd, &bits, sizeof(bits));
  }
}

inline vf load(const float* p) { return *reinterpret_cast<const vf_unaligned*>(p); }
inline void store(float* p, vf x) { *reinterpret_cast<vf_unaligned*>(p) = x; }
inline vf splat(float x) { return vf{} + x; }
inline vf vmax(vf a, vf b) { return a > b ? a : b; }

// exp for a vector: Cody-Waite reduction to r in [-ln2/2, ln2/2], a degree-6 polynomial, scaling by 2^n
// through the exponent bits. Relative error ~1 ulp on [-87, 88]; inputs below -87 give ~1e-38 (the rows'
// maxima are subtracted first, so those terms are negligible next to the row's 1).
inline vf vexp(vf x) {
  x = x < splat(-87.0f) ? splat(-87.0f) : x;
  x = x > splat(88.0f) ? splat(88.0f) : x;
  vf t = x * 1.44269504088896341f;
  vi n = __builtin_convertvector(t + (t < splat(0.0f) ? splat(-0.5f) : splat(0.5f)), vi);
  vf nf = __builtin_convertvector(n, vf);
  vf r = x - nf * 0.693359375f + nf * 2.12194440e-4f;
  vf p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.0f;
  vi bits = (n + 127) << 23;
  return p * (vf)bits;
}

inline bool any_differ(vf a, vf b) {
  vi ne = a != b;
  for (int i = 0; i < kLanes; ++i)
    if (ne[i]) return true;
  return false;
}

inline float hsum(vf x) {
  float s = 0.0f;
  for (int i = 0; i < kLanes; ++i) s += x[i];
  return s;
}

// st[j][r] = sum_d kp(j, d) qt[d][r] for keys j < ncols (a multiple of kKeyGroup) of a chunk and the
// kQueryTile rows of a tile. qt: q^T of the tile (row stride ldq); kp: the chunk's keys packed [j / 8][d][j % 8].
template <int D>
void tile_logits(const float* qt, int64_t ldq, const float* kp, int ncols, float* st) {
  for (int g = 0; g < ncols / kKeyGroup; ++g) {
    const float* kg = kp + g * D * kKeyGroup;
    for (int r0 = 0; r0 < kQueryTile; r0 += kRowGroup) {
      vf acc[kKeyGroup][kRowVecs] = {};
      for (int dd = 0; dd < D; ++dd) {
        vf qv[kRowVecs];
        for (int i = 0; i < kRowVecs; ++i) qv[i] = load(qt + dd * ldq + r0 + i * kLanes);
#pragma GCC unroll 8
        for (int jj = 0; jj < kKeyGroup; ++jj) {
          float kv = kg[dd * kKeyGroup + jj];
          for (int i = 0; i < kRowVecs; ++i) acc[jj][i] += kv * qv[i];
        }
      }
#pragma GCC unroll 8
      for (int jj = 0; jj < kKeyGroup; ++jj)
        for (int i = 0; i < kRowVecs; ++i) store(st + (g * kKeyGroup + jj) * kQueryTile + r0 + i * kLanes, acc[jj][i]);
    }
  }
}

// o[r][:] += sum_j st[j][r] vc[j][:] for the tile's rows; vc: the chunk's values, compacted [ncols][D].
template <int D>
void tile_pv(const float* st, int ncols, const float* vc, float* o) {
  constexpr int kPanel = std::min(2, D / kLanes);  // vectors per row and panel: up to 32 output columns
  for (int n0 = 0; n0 < D; n0 += kPanel * kLanes) {
    for (int r0 = 0; r0 < kQueryTile; r0 += kPvRows) {
      vf acc[kPvRows][kPanel] = {};  // the chunk's sum apart from o: no sequential rounding chain over the cache
      for (int j = 0; j < ncols; ++j) {
        vf vv[kPanel];
        for (int n = 0; n < kPanel; ++n) vv[n] = load(vc + j * D + n0 + n * kLanes);
        const float* pj = st + j * kQueryTile + r0;
#pragma GCC unroll 8
        for (int r = 0; r < kPvRows; ++r)
          for (int n = 0; n < kPanel; ++n) acc[r][n] += pj[r] * vv[n];
      }
#pragma GCC unroll 8
      for (int r = 0; r < kPvRows; ++r)
        for (int n = 0; n < kPanel; ++n) {
          float* dst = o + (r0 + r) * D + n0 + n * kLanes;
          store(dst, load(dst) + acc[r][n]);
        }
    }
  }
}

// One chunk's online-softmax step for a tile, on its logits st[j][r]: the new running maxima, corr = the factor
// the rows' earlier sums must be scaled by (1 where a row's max did not move; returns whether any did), exp(s -
// max) in place (0 for the padding keys up to ncols), and den scaled and increased by the chunk's sums.
inline bool softmax_chunk(float* st, int valid, int ncols, vf* mx, vf* den, vf* corr) {
  vf cmax[kQueryVecs];
  for (int i = 0; i < kQueryVecs; ++i) cmax[i] = mx[i];
  for (int j = 0; j < valid; ++j)
    for (int i = 0; i < kQueryVecs; ++i) cmax[i] = vmax(cmax[i], load(st + j * kQueryTile + i * kLanes));
  bool moved = false;
  for (int i = 0; i < kQueryVecs; ++i) {
    corr[i] = splat(1.0f);
    if (any_differ(cmax[i], mx[i])) {
      corr[i] = vexp(mx[i] - cmax[i]);
      den[i] *= corr[i];
      mx[i] = cmax[i];
      moved = true;
    }
  }
  vf chunk_sum[kQueryVecs] = {};
  for (int j = 0; j < ncols; ++j) {
    float* row = st + j * kQueryTile;
    if (j >= valid) {  // padding keys of the chunk's last group
      std::fill(row, row + kQueryTile, 0.0f);
      continue;
    }
    for (int i = 0; i < kQueryVecs; ++i) {
      vf e = vexp(load(row + i * kLanes) - mx[i]);
      store(row + i * kLanes, e);
      chunk_sum[i] += e;
    }
  }
  for (int i = 0; i < kQueryVecs; ++i) den[i] += chunk_sum[i];
  return moved;
}

// float32 -> bfloat16 bits (round to nearest even; the operands here are finite), in the low 16 bits.
inline vu bf16_bits(vf x) {
  const vu u = (vu)x;
  return (u + 0x7fffu + ((u >> 16) & 1u)) >> 16;
}

inline uint32_t bf16_bits(float x) {
  uint32_t u;
  std::memcpy(&u, &x, sizeof(u));
  return (u + 0x7fffu + ((u >> 16) & 1u)) >> 16;
}

#if EVICT3R_AMX
static_assert(kLanes == 16, "the AMX path's tiles are 16 floats wide");
// The process may use the AMX tile state once Linux grants it (once per process); each thread loads the tile
// configuration before its first tile instruction. Tiles 0-3: 16x16 f32 accumulators (one per 16-query block),
// tile 4: the A operand (16 rows x 32 bf16), tile 5: the B operand (16 pairs x 16 columns).
bool amx_granted() {
  static const bool granted = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0;
  return granted;
}

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {64, 64, 64, 64, 64, 64};
  uint8_t rows[16] = {16, 16, 16, 16, 16, 16};
};

inline void configure_tiles() {
  static const TileConfig config;
  _tile_loadconfig(&config);
}

#define EVICT3R_TILE_STEP(C) _tile_loadd(5, b + (C) * kLanes, ldb); _tile_dpbf16ps(C, 4, 5)

// st[j][r] = sum_d k[j][d] q[r][d] for the chunk's ncols (a multiple of 32) keys and the tile's 64 queries:
// A = 16 keys x 32 dims of the compacted keys kc [j][D], B = the queries' (d, d+1) pairs qt2 [d / 2][r].
template <int D>
void amx_logits(const uint32_t* qt2, int64_t ldq, const uint16_t* kc, int ncols, float* st) {
  const int64_t ldb = ldq * sizeof(uint32_t);
  for (int j0 = 0; j0 < ncols; j0 += kLanes) {
    _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
    for (int s = 0; s < D / 32; ++s) {
      _tile_loadd(4, kc + j0 * D + s * 32, D * sizeof(uint16_t));
      const uint32_t* b = qt2 + s * kLanes * ldq;
      EVICT3R_TILE_STEP(0); EVICT3R_TILE_STEP(1); EVICT3R_TILE_STEP(2); EVICT3R_TILE_STEP(3);
    }
    float* c = st + j0 * kQueryTile;
    const int ldc = kQueryTile * sizeof(float);
    _tile_stored(0, c, ldc); _tile_stored(1, c + kLanes, ldc); _tile_stored(2, c + 2 * kLanes, ldc);
    _tile_stored(3, c + 3 * kLanes, ldc);
  }
}

// sp[j / 2][r] = bf16 pair (p[j][r], p[j + 1][r]) for the chunk's ncols (even) keys and the tile's rows.
inline void pair_probabilities(const float* st, int ncols, uint32_t* sp) {
  for (int j = 0; j < ncols; j += 2)
    for (int i = 0; i < kQueryVecs; ++i) {
      const vu pair = bf16_bits(load(st + j * kQueryTile + i * kLanes)) |
                      (bf16_bits(load(st + (j + 1) * kQueryTile + i * kLanes)) << 16);
      std::memcpy(sp + (j / 2) * kQueryTile + i * kLanes, &pair, sizeof(pair));
    }
}

// ot[n][r] += sum_j v[j][n] p[j][r] over the chunk's ncols (a multiple of 32) keys: A = 16 value columns x 32 keys
// of the transposed values vt [n][j] (row stride ldv), B = the probability pairs sp [j / 2][r].
template <int D>
void amx_pv(const uint16_t* vt, int64_t ldv, const uint32_t* sp, int ncols, float* ot) {
  const int64_t ldb = kQueryTile * sizeof(uint32_t);
  const int ldc = kQueryTile * sizeof(float);
  for (int n0 = 0; n0 < D; n0 += kLanes) {
    float* c = ot + n0 * kQueryTile;
    _tile_loadd(0, c, ldc); _tile_loadd(1, c + kLanes, ldc); _tile_loadd(2, c + 2 * kLanes, ldc);
    _tile_loadd(3, c + 3 * kLanes, ldc);
    for (int k0 = 0; k0 < ncols; k0 += 32) {
      _tile_loadd(4, vt + n0 * ldv + k0, ldv * sizeof(uint16_t));
      const uint32_t* b = sp + (k0 / 2) * kQueryTile;
      EVICT3R_TILE_STEP(0); EVICT3R_TILE_STEP(1); EVICT3R_TILE_STEP(2); EVICT3R_TILE_STEP(3);
    }
    _tile_stored(0, c, ldc); _tile_stored(1, c + kLanes, ldc); _tile_stored(2, c + 2 * kLanes, ldc);
    _tile_stored(3, c + 3 * kLanes, ldc);
  }
}
#endif

// Workers for ``tasks`` tasks on at most ``threads`` threads.
inline int worker_count(int64_t tasks, int threads) {
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, tasks)));
}

// worker(w) for w < workers, worker 0 on the calling thread.
template <typename F>
void on_workers(int workers, F&& worker) {
  std::vector<std::thread> pool;
  for (int w = 1; w < workers; ++w) pool.emplace_back(worker, w);
  worker(0);
  for (auto& th : pool) th.join();
}

// Tasks handed out as workers free up (balances a core that another process slows).
template <typename F>
void parallel_for(int64_t tasks, int threads, F&& body) {
  std::atomic<int64_t> next{0};
  on_workers(worker_count(tasks, threads), [&](int) {
    for (int64_t t; (t = next.fetch_add(1)) < tasks;) body(t);
  });
}

// Tasks t = w, w + T, w + 2T, ... on worker w of T: which worker sums which tasks is fixed, so per-worker
// partial sums added in worker order give the same result on every run with the same thread count.
template <typename F>
void parallel_for_static(int64_t tasks, int threads, F&& body) {
  const int workers = worker_count(tasks, threads);
  on_workers(workers, [&](int w) {
    for (int64_t t = w; t < tasks; t += workers) body(t, w);
  });
}

int default_threads() {
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof(set), &set) == 0) return std::max(1, CPU_COUNT(&set));
  return std::max(1u, std::thread::hardware_concurrency());
}

inline int64_t round_up(int64_t x, int64_t to) { return (x + to - 1) / to * to; }

// Packed operands, grown and reused across calls (fresh pages every call would cost page faults per layer);
// at most about twice one layer's allowed keys and values.
struct Scratch {
  std::vector<float> qt, kp, vc;
  std::vector<int32_t> idx;
  // with_totals, per worker: a tile's kept probabilities [n_pad][kQueryTile], their running maxima
  // [chunks][kQueryTile], and the worker's totals [n].
  std::vector<std::vector<float>> kept, maxima, partial;
};

#if EVICT3R_AMX
// Pass 0 of the AMX path for one head: q^T scaled and rounded to bf16 (d, d+1) pairs, the allowed keys compacted
// as rows [j][D] and the allowed values transposed [D][j] (bf16 bits, zeros beyond n).
template <int D>
void pack_amx(const float* qh, const uint16_t* kh, const uint16_t* vh, const int32_t* idx, int64_t m, int64_t m_pad,
              int64_t n, int64_t n_pad, float scale, uint32_t* qt2, uint16_t* kc, uint16_t* vt) {
  for (int dp = 0; dp < D / 2; ++dp) std::fill(qt2 + dp * m_pad + m, qt2 + (dp + 1) * m_pad, 0u);
  for (int64_t r = 0; r < m; ++r)
    for (int dp = 0; dp < D / 2; ++dp)
      qt2[dp * m_pad + r] = bf16_bits(qh[r * D + 2 * dp] * scale) | (bf16_bits(qh[r * D + 2 * dp + 1] * scale) << 16);
  for (int64_t j = 0; j < n_pad; ++j) {
    if (j < n)
      std::memcpy(kc + j * D, kh + static_cast<int64_t>(idx[j]) * D, D * sizeof(uint16_t));
    else
      std::fill(kc + j * D, kc + (j + 1) * D, uint16_t{0});
  }
  for (int dd = 0; dd < D; ++dd) {
    uint16_t* row = vt + dd * n_pad;
    for (int64_t j = 0; j < n; ++j) row[j] = vh[static_cast<int64_t>(idx[j]) * D + dd];
    std::fill(row + n, row + n_pad, uint16_t{0});
  }
}
#endif

template <int D, typename KV>
void attention(const float* q, const KV* k, const KV* v, const bool* allowed, int64_t h, int64_t m,
               int64_t c, bool with_totals, int threads, float* out, float* totals) {
  // One scratch for the process (calls come one at a time from the step); a concurrent call gets its own.
  static std::mutex shared_lock;
  static Scratch shared;
  std::unique_lock<std::mutex> hold(shared_lock, std::try_to_lock);
  Scratch own;
  Scratch& scratch = hold.owns_lock() ? shared : own;
  std::vector<int32_t>& idx = scratch.idx;
  idx.clear();
  for (int64_t j = 0; j < c; ++j)
    if (allowed[j]) idx.push_back(static_cast<int32_t>(j));
  const int64_t n = static_cast<int64_t>(idx.size());
  const int64_t n_pad = round_up(std::max<int64_t>(n, 1), kKeyChunk);  // zero keys/values beyond n
  const int64_t m_pad = round_up(m, kQueryTile);                        // zero queries beyond m
  const int64_t q_tiles = m_pad / kQueryTile;
  const int64_t chunks = (n + kKeyChunk - 1) / kKeyChunk;
  const float scale = 1.0f / std::sqrt(static_cast<float>(D));
  auto grow = [](std::vector<float>& buf, int64_t size) {
    if (static_cast<int64_t>(buf.size()) < size) buf.resize(size);
  };
  grow(scratch.qt, h * D * m_pad);
  grow(scratch.kp, h * n_pad * D);
  grow(scratch.vc, h * n_pad * D);
  float* const qt_all = scratch.qt.data();
  float* const kp_all = scratch.kp.data();
  float* const vc_all = scratch.vc.data();
#if EVICT3R_AMX
  constexpr bool kBits = std::is_same<KV, uint16_t>::value;
  const bool amx = kBits && D % 32 == 0 && amx_granted();
  // The AMX layouts live in the same buffers: qt2 [h][D/2][m_pad] pairs, kc [h][n_pad][D], vt [h][D][n_pad].
  uint32_t* const qt2_all = reinterpret_cast<uint32_t*>(qt_all);
  uint16_t* const kc_all = reinterpret_cast<uint16_t*>(kp_all);
  uint16_t* const vt_all = reinterpret_cast<uint16_t*>(vc_all);
#else
  const bool amx = false;
#endif
  const int key_step = amx ? 32 : kKeyGroup;  // the chunk's keys are padded to a multiple of this

  // Logits st[j][r] of head hh, query tile i0 and key chunk c0 (both passes use the same ones).
  auto chunk_logits = [&](int64_t hh, int64_t i0, int64_t c0, int ncols, float* st) {
#if EVICT3R_AMX
    if (amx) {
      amx_logits<D>(qt2_all + hh * (D / 2) * m_pad + i0, m_pad, kc_all + hh * n_pad * D + c0 * D, ncols, st);
      return;
    }
#endif
    tile_logits<D>(qt_all + hh * D * m_pad + i0, m_pad, kp_all + hh * n_pad * D + c0 * D, ncols, st);
  };

  parallel_for(h, threads, [&](int64_t hh) {
    const float* qh = q + hh * m * D;
    const KV* kh = k + hh * c * D;
    const KV* vh = v + hh * c * D;
#if EVICT3R_AMX
    if constexpr (kBits) {
      if (amx) {
        pack_amx<D>(qh, kh, vh, idx.data(), m, m_pad, n, n_pad, scale, qt2_all + hh * (D / 2) * m_pad,
                    kc_all + hh * n_pad * D, vt_all + hh * D * n_pad);
        return;
      }
    }
#endif
    float* qt = qt_all + hh * D * m_pad;
    for (int dd = 0; dd < D; ++dd) std::fill(qt + dd * m_pad + m, qt + (dd + 1) * m_pad, 0.0f);
    for (int64_t r = 0; r < m; ++r)
      for (int dd = 0; dd < D; ++dd) qt[dd * m_pad + r] = qh[r * D + dd] * scale;
    float* kp = kp_all + hh * n_pad * D;
    float* vc = vc_all + hh * n_pad * D;
    for (int64_t j = 0; j < n_pad; ++j) {
      float* kdst = kp + (j / kKeyGroup) * D * kKeyGroup + j % kKeyGroup;
      if (j < n) {
        alignas(64) float krow[D];
        widen_row<D>(kh + static_cast<int64_t>(idx[j]) * D, krow);
        for (int dd = 0; dd < D; ++dd) kdst[dd * kKeyGroup] = krow[dd];
        widen_row<D>(vh + static_cast<int64_t>(idx[j]) * D, vc + j * D);
      } else {
        for (int dd = 0; dd < D; ++dd) kdst[dd * kKeyGroup] = 0.0f;
        std::fill(vc + j * D, vc + (j + 1) * D, 0.0f);
      }
    }
  });

  const int workers = worker_count(h * q_tiles, threads);
  if (with_totals) {
    scratch.kept.resize(workers);
    scratch.maxima.resize(workers);
    scratch.partial.resize(workers);
    for (int w = 0; w < workers; ++w) {
      grow(scratch.kept[w], n_pad * kQueryTile);
      grow(scratch.maxima[w], (chunks + 1) * kQueryTile);
      scratch.partial[w].assign(std::max<int64_t>(n, 1), 0.0f);
    }
  }

  auto tile = [&](int64_t task, int w) {
#if EVICT3R_AMX
    if (amx) configure_tiles();
#endif
    const int64_t hh = task / q_tiles, i0 = (task % q_tiles) * kQueryTile;
    const float* vc = vc_all + hh * n_pad * D;
    alignas(64) float st_own[kKeyChunk * kQueryTile];
    alignas(64) uint32_t sp[kKeyChunk / 2 * kQueryTile];  // the AMX path's probability pairs
    alignas(64) float o[kQueryTile * D] = {};  // rows [r][d]; the AMX path keeps it transposed, [d][r]
    // with_totals, each chunk's probabilities are written where they are kept (no copy).
    float* const kept = with_totals ? scratch.kept[w].data() : nullptr;
    float* const maxima = with_totals ? scratch.maxima[w].data() : nullptr;
    vf mx[kQueryVecs], den[kQueryVecs], corr[kQueryVecs];
    for (int i = 0; i < kQueryVecs; ++i) mx[i] = splat(-std::numeric_limits<float>::infinity()), den[i] = vf{};
    for (int64_t c0 = 0; c0 < n; c0 += kKeyChunk) {
      const int valid = static_cast<int>(std::min<int64_t>(kKeyChunk, n - c0));
      const int ncols = static_cast<int>(round_up(valid, key_step));
      float* st = with_totals ? kept + c0 * kQueryTile : st_own;
      chunk_logits(hh, i0, c0, ncols, st);
      const bool moved = softmax_chunk(st, valid, ncols, mx, den, corr);  // some row's running max moved
      if (with_totals)
        for (int i = 0; i < kQueryVecs; ++i) store(maxima + (c0 / kKeyChunk) * kQueryTile + i * kLanes, mx[i]);
#if EVICT3R_AMX
      if (amx) {
        if (moved)
          for (int dd = 0; dd < D; ++dd)
            for (int i = 0; i < kQueryVecs; ++i)
              store(o + dd * kQueryTile + i * kLanes, load(o + dd * kQueryTile + i * kLanes) * corr[i]);
        pair_probabilities(st, ncols, sp);
        amx_pv<D>(vt_all + hh * D * n_pad + c0, n_pad, sp, ncols, o);
        continue;
      }
#endif
      if (moved)  // rescale what the rows hold
        for (int i = 0; i < kQueryVecs; ++i)
          for (int l = 0; l < kLanes; ++l) {
            if (corr[i][l] == 1.0f) continue;
            float* orow = o + (i * kLanes + l) * D;
            for (int dd = 0; dd < D; dd += kLanes) store(orow + dd, load(orow + dd) * corr[i][l]);
          }
      tile_pv<D>(st, ncols, vc + c0 * D, o);
    }
    const int64_t rows = std::min<int64_t>(kQueryTile, m - i0);
    alignas(64) float row_lse[kQueryTile];
    for (int64_t r = 0; r < rows; ++r) {
      const float dr = std::max(den[r / kLanes][r % kLanes], std::numeric_limits<float>::min());  // no key: 0
      float* dst = out + (hh * m + i0 + r) * D;
      for (int dd = 0; dd < D; ++dd) dst[dd] = (amx ? o[dd * kQueryTile + r] : o[r * D + dd]) / dr;
      row_lse[r] = mx[r / kLanes][r % kLanes] + std::log(dr);
    }
    if (!with_totals) return;
    // p = exp(s - max_c) exp(max_c - lse), max_c the running max when chunk c was exponentiated; the padded
    // query rows get a factor of exactly 0.
    for (int64_t r = rows; r < kQueryTile; ++r) row_lse[r] = std::numeric_limits<float>::infinity();
    float* const partial = scratch.partial[w].data();
    for (int64_t c0 = 0; c0 < n; c0 += kKeyChunk) {
      const int valid = static_cast<int>(std::min<int64_t>(kKeyChunk, n - c0));
      const float* chunk_max = maxima + (c0 / kKeyChunk) * kQueryTile;
      vf factor[kQueryVecs];
      for (int i = 0; i < kQueryVecs; ++i)
        factor[i] = vexp(load(chunk_max + i * kLanes) - load(row_lse + i * kLanes));
      const float* st = kept + c0 * kQueryTile;
      for (int j = 0; j < valid; ++j) {
        vf part{};
        for (int i = 0; i < kQueryVecs; ++i) part += load(st + j * kQueryTile + i * kLanes) * factor[i];
        partial[c0 + j] += hsum(part);
      }
    }
  };
  if (!with_totals) {
    parallel_for(h * q_tiles, threads, [&](int64_t task) { tile(task, 0); });
    return;
  }
  parallel_for_static(h * q_tiles, workers, tile);
  std::fill(totals, totals + c, 0.0f);
  const float inv_h = 1.0f / static_cast<float>(h);
  for (int64_t j = 0; j < n; ++j) {
    float sum = 0.0f;
    for (int w = 0; w < workers; ++w) sum += scratch.partial[w][j];
    totals[idx[j]] = sum * inv_h;
  }
}

template <ffi::DataType KV>
ffi::Error CacheAttention(ffi::Buffer<ffi::F32> q, ffi::Buffer<KV> k, ffi::Buffer<KV> v,
                          ffi::Buffer<ffi::PRED> allowed, ffi::Buffer<ffi::S32> slab,
                          ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> totals, bool with_totals,
                          int64_t threads) {
  auto qd = q.dimensions(), kd = k.dimensions(), ad = allowed.dimensions();
  if (qd.size() != 4 || kd.size() != 4 || v.dimensions().size() != 4 || ad.size() != 2)
    return ffi::Error::InvalidArgument(
        "cache attention: q, k, v, allowed must be [M, h, m, d], [S, h, c, d], [S, h, c, d], [S, c]");
  const int64_t members = qd[0], h = qd[1], m = qd[2], d = qd[3], slabs = kd[0], c = kd[2];
  if (kd[1] != h || kd[3] != d || ad[0] != slabs || ad[1] != c ||
      slab.element_count() != static_cast<size_t>(members))
    return ffi::Error::InvalidArgument("cache attention: shapes of q, k, v, allowed and slab disagree");
  const int32_t* which = slab.typed_data();
  for (int64_t i = 0; i < members; ++i)
    if (which[i] < 0 || which[i] >= slabs)
      return ffi::Error::InvalidArgument("cache attention: a slab index is out of range");
  const int nthreads = threads > 0 ? static_cast<int>(threads) : default_threads();
  // Members one after another, each on all threads: member i reads slab which[i] of the cache in place (a
  // layer of the whole [L, h, c, d] buffer, or of one sweep member's), so no layer is copied out first.
  auto run = [&](auto dim) {
    for (int64_t i = 0; i < members; ++i) {
      const int64_t s = which[i];
      attention<decltype(dim)::value>(q.typed_data() + i * h * m * d, k.typed_data() + s * h * c * d,
                                      v.typed_data() + s * h * c * d, allowed.typed_data() + s * c, h, m, c,
                                      with_totals, nthreads, out->typed_data() + i * h * m * d,
                                      with_totals ? totals->typed_data() + i * c : nullptr);
    }
  };
  switch (d) {
    case 16: run(std::integral_constant<int, 16>{}); break;
    case 32: run(std::integral_constant<int, 32>{}); break;
    case 64: run(std::integral_constant<int, 64>{}); break;
    case 128: run(std::integral_constant<int, 128>{}); break;
    default: return ffi::Error::InvalidArgument("cache attention: head dimension must be 16, 32, 64 or 128");
  }
  return ffi::Error::Success();
}

ffi::Error CacheAttentionF32(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                             ffi::Buffer<ffi::PRED> allowed, ffi::Buffer<ffi::S32> slab,
                             ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> totals,
                             bool with_totals, int64_t threads) {
  return CacheAttention<ffi::F32>(q, k, v, allowed, slab, out, totals, with_totals, threads);
}

ffi::Error CacheAttentionBf16(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::U16> k, ffi::Buffer<ffi::U16> v,
                              ffi::Buffer<ffi::PRED> allowed, ffi::Buffer<ffi::S32> slab,
                              ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> totals,
                              bool with_totals, int64_t threads) {
  return CacheAttention<ffi::U16>(q, k, v, allowed, slab, out, totals, with_totals, threads);
}

}  // namespace

// q is always f32; keys and values f32, or bf16 passed as their uint16 bits (how the cache stores them).
#define EVICT3R_CACHE_ATTENTION_BINDING(KV)          \
  ffi::Ffi::Bind()                                   \
      .Arg<ffi::Buffer<ffi::F32>>()                  \
      .Arg<ffi::Buffer<KV>>()                        \
      .Arg<ffi::Buffer<KV>>()                        \
      .Arg<ffi::Buffer<ffi::PRED>>()                 \
      .Arg<ffi::Buffer<ffi::S32>>()                  \
      .Ret<ffi::Buffer<ffi::F32>>()                  \
      .Ret<ffi::Buffer<ffi::F32>>()                  \
      .Attr<bool>("with_totals")                     \
      .Attr<int64_t>("threads")

XLA_FFI_DEFINE_HANDLER_SYMBOL(Evict3rCacheAttention, CacheAttentionF32, EVICT3R_CACHE_ATTENTION_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(Evict3rCacheAttentionBf16, CacheAttentionBf16,
                              EVICT3R_CACHE_ATTENTION_BINDING(ffi::U16));
