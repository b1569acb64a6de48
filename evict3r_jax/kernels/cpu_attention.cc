// Attention over the key cache for the CPU, as one XLA FFI custom call (built by cpu_attention.py).
//
// Same contract as layers.blocked_attention: q [h, m, d], k and v [h, c, d], allowed [c];
// out [h, m, d] = softmax(q k^T / sqrt(d)) v over the allowed keys, and (with_totals) the Evict3R key
// statistic totals[j] = sum_q mean_h p[h, q, j] (0 for keys not allowed).
//
// Why a kernel: XLA runs the blocked attention as separate matmul / exp / matmul loops over [h, m, block]
// tiles that go through memory, and scales poorly to two threads; torch's fused SDPA is faster on the same work.
// Here each tile of logits stays in L1/L2 between its two matmuls, the allowed keys are gathered once (so an
// evicted slot costs nothing and no block needs a mask), and the work is split over heads x query tiles.
//
//   pass 0  per head: q^T scaled, the allowed keys packed 8 at a time, the allowed values compacted
//   pass 1  per (head, 64-query tile): online softmax over 128-key chunks -> out, and each row's log-sum-exp
//   pass 2  (with_totals) per 128-key chunk: exp(s - lse) summed over heads and queries -> totals
//
// Logits are computed transposed, st[key][query], with vectors along the queries: the softmax's max and sum are
// vertical vector ops, and P v then broadcasts 8 consecutive floats of one row of st (as a packed GEMM would).
// The vectors are GCC vector extensions (16 floats), so the same source compiles for AVX-512, AVX2 or NEON.
//
// Keys and values may be bfloat16 (the bf16 mode's cache): pass 0 widens them to f32 while it packs them, so a
// bf16 cache is read at half the bytes and never copied to f32 first; all arithmetic stays f32.

#include <sched.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <mutex>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

typedef float vf __attribute__((vector_size(64)));
typedef int32_t vi __attribute__((vector_size(64)));
typedef float vf_unaligned __attribute__((vector_size(64), aligned(4)));

constexpr int kLanes = 16;
constexpr int kQueryTile = 64;               // query rows per pass-1 task
constexpr int kQueryVecs = kQueryTile / kLanes;
constexpr int kRowGroup = 32;                // query rows per logits micro-kernel step (two vectors)
constexpr int kKeyGroup = 8;                 // keys per logits micro-kernel step (eight broadcasts)
constexpr int kPvRows = 8;                   // query rows per P v micro-kernel step (eight broadcasts)
#ifndef KEY_CHUNK
#define KEY_CHUNK 128
#endif
constexpr int kKeyChunk = KEY_CHUNK;         // keys per chunk: st [128][64] and a value panel stay in L1/L2

// One row of D keys or values as f32: a copy, or bf16 (the high half of a float32) widened 16 lanes at a time.
template <int D>
inline void widen_row(const float* src, float* dst) {
  std::memcpy(dst, src, D * sizeof(float));
}

template <int D>
inline void widen_row(const uint16_t* src, float* dst) {
  typedef uint16_t vh __attribute__((vector_size(32)));
  typedef uint32_t vu __attribute__((vector_size(64)));
  static_assert(D % 16 == 0, "head dimension must be a multiple of 16");
  for (int dd = 0; dd < D; dd += 16) {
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
      vf acc[kKeyGroup][2] = {};
      for (int dd = 0; dd < D; ++dd) {
        vf q0 = load(qt + dd * ldq + r0), q1 = load(qt + dd * ldq + r0 + kLanes);
#pragma GCC unroll 8
        for (int jj = 0; jj < kKeyGroup; ++jj) {
          float kv = kg[dd * kKeyGroup + jj];
          acc[jj][0] += kv * q0;
          acc[jj][1] += kv * q1;
        }
      }
#pragma GCC unroll 8
      for (int jj = 0; jj < kKeyGroup; ++jj) {
        store(st + (g * kKeyGroup + jj) * kQueryTile + r0, acc[jj][0]);
        store(st + (g * kKeyGroup + jj) * kQueryTile + r0 + kLanes, acc[jj][1]);
      }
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

template <typename F>
void parallel_for(int64_t tasks, int threads, F&& body) {
  threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, tasks)));
  if (threads == 1) {
    for (int64_t t = 0; t < tasks; ++t) body(t);
    return;
  }
  std::atomic<int64_t> next{0};
  auto worker = [&] {
    for (int64_t t; (t = next.fetch_add(1)) < tasks;) body(t);
  };
  std::vector<std::thread> pool;
  for (int i = 1; i < threads; ++i) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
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
  std::vector<float> qt, kp, vc, lse;
  std::vector<int32_t> idx;
};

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
  grow(scratch.lse, h * m_pad);
  float* const qt_all = scratch.qt.data();
  float* const kp_all = scratch.kp.data();
  float* const vc_all = scratch.vc.data();
  float* const lse = scratch.lse.data();

  parallel_for(h, threads, [&](int64_t hh) {
    float* qt = qt_all + hh * D * m_pad;
    const float* qh = q + hh * m * D;
    for (int dd = 0; dd < D; ++dd) std::fill(qt + dd * m_pad + m, qt + (dd + 1) * m_pad, 0.0f);
    for (int64_t r = 0; r < m; ++r)
      for (int dd = 0; dd < D; ++dd) qt[dd * m_pad + r] = qh[r * D + dd] * scale;
    float* kp = kp_all + hh * n_pad * D;
    float* vc = vc_all + hh * n_pad * D;
    const KV* kh = k + hh * c * D;
    const KV* vh = v + hh * c * D;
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

  parallel_for(h * q_tiles, threads, [&](int64_t task) {
    const int64_t hh = task / q_tiles, i0 = (task % q_tiles) * kQueryTile;
    const float* qt = qt_all + hh * D * m_pad + i0;
    const float* kp = kp_all + hh * n_pad * D;
    const float* vc = vc_all + hh * n_pad * D;
    alignas(64) float st[kKeyChunk * kQueryTile];
    alignas(64) float o[kQueryTile * D] = {};
    vf mx[kQueryVecs], den[kQueryVecs];
    for (int i = 0; i < kQueryVecs; ++i) mx[i] = splat(-std::numeric_limits<float>::infinity()), den[i] = vf{};
    for (int64_t c0 = 0; c0 < n; c0 += kKeyChunk) {
      const int valid = static_cast<int>(std::min<int64_t>(kKeyChunk, n - c0));
      const int ncols = static_cast<int>(round_up(valid, kKeyGroup));
      tile_logits<D>(qt, m_pad, kp + c0 * D, ncols, st);
      vf cmax[kQueryVecs];
      for (int i = 0; i < kQueryVecs; ++i) cmax[i] = mx[i];
      for (int j = 0; j < valid; ++j)
        for (int i = 0; i < kQueryVecs; ++i) cmax[i] = vmax(cmax[i], load(st + j * kQueryTile + i * kLanes));
      for (int i = 0; i < kQueryVecs; ++i) {
        if (any_differ(cmax[i], mx[i])) {  // some row's running max moves: rescale what it holds
          vf corr = vexp(mx[i] - cmax[i]);
          den[i] *= corr;
          for (int l = 0; l < kLanes; ++l) {
            if (corr[l] == 1.0f) continue;
            float* orow = o + (i * kLanes + l) * D;
            for (int dd = 0; dd < D; dd += kLanes) store(orow + dd, load(orow + dd) * corr[l]);
          }
          mx[i] = cmax[i];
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
      tile_pv<D>(st, ncols, vc + c0 * D, o);
    }
    const int64_t rows = std::min<int64_t>(kQueryTile, m - i0);
    for (int64_t r = 0; r < rows; ++r) {
      const float dr = std::max(den[r / kLanes][r % kLanes], std::numeric_limits<float>::min());  // no key: 0
      float* dst = out + (hh * m + i0 + r) * D;
      for (int dd = 0; dd < D; ++dd) dst[dd] = o[r * D + dd] / dr;
      lse[hh * m_pad + i0 + r] = mx[r / kLanes][r % kLanes] + std::log(dr);
    }
    for (int64_t r = rows; r < kQueryTile; ++r) lse[hh * m_pad + i0 + r] = std::numeric_limits<float>::infinity();
  });

  if (!with_totals) return;
  std::fill(totals, totals + c, 0.0f);
  parallel_for(chunks, threads, [&](int64_t chunk) {
    const int64_t c0 = chunk * kKeyChunk;
    const int valid = static_cast<int>(std::min<int64_t>(kKeyChunk, n - c0));
    const int ncols = static_cast<int>(round_up(valid, kKeyGroup));
    alignas(64) float st[kKeyChunk * kQueryTile];
    std::vector<vf> col(valid, vf{});
    for (int64_t hh = 0; hh < h; ++hh) {
      const float* kp = kp_all + hh * n_pad * D + c0 * D;
      for (int64_t i0 = 0; i0 < m_pad; i0 += kQueryTile) {
        tile_logits<D>(qt_all + hh * D * m_pad + i0, m_pad, kp, ncols, st);
        vf shift[kQueryVecs], keep[kQueryVecs];  // padded query rows: lse = inf, and masked to exactly 0
        for (int i = 0; i < kQueryVecs; ++i) {
          shift[i] = load(lse + hh * m_pad + i0 + i * kLanes);
          for (int l = 0; l < kLanes; ++l) keep[i][l] = i0 + i * kLanes + l < m ? 1.0f : 0.0f;
        }
        for (int j = 0; j < valid; ++j) {
          vf part{};
          for (int i = 0; i < kQueryVecs; ++i) part += keep[i] * vexp(load(st + j * kQueryTile + i * kLanes) - shift[i]);
          col[j] += part;
        }
      }
    }
    const float inv_h = 1.0f / static_cast<float>(h);
    for (int j = 0; j < valid; ++j) totals[idx[c0 + j]] = hsum(col[j]) * inv_h;
  });
}

template <ffi::DataType KV>
ffi::Error CacheAttention(ffi::Buffer<ffi::F32> q, ffi::Buffer<KV> k, ffi::Buffer<KV> v,
                          ffi::Buffer<ffi::PRED> allowed, ffi::ResultBuffer<ffi::F32> out,
                          ffi::ResultBuffer<ffi::F32> totals, bool with_totals, int64_t threads) {
  auto qd = q.dimensions(), kd = k.dimensions();
  if (qd.size() != 3 || kd.size() != 3 || v.dimensions().size() != 3)
    return ffi::Error::InvalidArgument("cache attention: q, k, v must be [h, m, d], [h, c, d], [h, c, d]");
  const int64_t h = qd[0], m = qd[1], d = qd[2], c = kd[1];
  if (kd[0] != h || kd[2] != d || allowed.element_count() != static_cast<size_t>(c))
    return ffi::Error::InvalidArgument("cache attention: shapes of q, k, v and allowed disagree");
  const int nthreads = threads > 0 ? static_cast<int>(threads) : default_threads();
  float* tot = with_totals ? totals->typed_data() : nullptr;
  auto run = [&](auto dim) {
    attention<decltype(dim)::value>(q.typed_data(), k.typed_data(), v.typed_data(), allowed.typed_data(), h, m,
                                    c, with_totals, nthreads, out->typed_data(), tot);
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
                             ffi::Buffer<ffi::PRED> allowed, ffi::ResultBuffer<ffi::F32> out,
                             ffi::ResultBuffer<ffi::F32> totals, bool with_totals, int64_t threads) {
  return CacheAttention<ffi::F32>(q, k, v, allowed, out, totals, with_totals, threads);
}

ffi::Error CacheAttentionBf16(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::U16> k, ffi::Buffer<ffi::U16> v,
                              ffi::Buffer<ffi::PRED> allowed, ffi::ResultBuffer<ffi::F32> out,
                              ffi::ResultBuffer<ffi::F32> totals, bool with_totals, int64_t threads) {
  return CacheAttention<ffi::U16>(q, k, v, allowed, out, totals, with_totals, threads);
}

}  // namespace

// q is always f32; keys and values f32, or bf16 passed as their uint16 bits (how the cache stores them).
#define EVICT3R_CACHE_ATTENTION_BINDING(KV)          \
  ffi::Ffi::Bind()                                   \
      .Arg<ffi::Buffer<ffi::F32>>()                  \
      .Arg<ffi::Buffer<KV>>()                        \
      .Arg<ffi::Buffer<KV>>()                        \
      .Arg<ffi::Buffer<ffi::PRED>>()                 \
      .Ret<ffi::Buffer<ffi::F32>>()                  \
      .Ret<ffi::Buffer<ffi::F32>>()                  \
      .Attr<bool>("with_totals")                     \
      .Attr<int64_t>("threads")

XLA_FFI_DEFINE_HANDLER_SYMBOL(Evict3rCacheAttention, CacheAttentionF32, EVICT3R_CACHE_ATTENTION_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(Evict3rCacheAttentionBf16, CacheAttentionBf16,
                              EVICT3R_CACHE_ATTENTION_BINDING(ffi::U16));
