// The eviction's selection for the CPU, as one XLA FFI custom call (built with cpu_attention.cc into one library).
//
// Per row (a cache layer): keep the ``target`` best valid slots, best = (class, priority, newer) descending and
// then the lower slot index, exactly the set that eviction.evict's lax.sort ranks below ``target``. That sort is
// a full comparison sort of four operands per layer (35 ms a step at 8 layers x 16.7k slots on 2 threads of an
// AMD EPYC); the set needs only a selection: std::nth_element on one array of packed keys, O(c) per row.
//
// Keys follow lax.sort's comparator: floats in its total order (-0 equal to 0, every NaN equal and above +inf),
// integers as they are; the slot index is the last key, as the stable sort's tie order.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct SlotKey {
  int32_t cls;     // -class for a valid slot, 1 for an invalid one (sorted last)
  int32_t pri;     // -priority (+inf when invalid) as an integer in lax.sort's float order
  int32_t older;   // -order: newer slots first
  int32_t index;   // the stable sort's tie order
};

inline bool operator<(const SlotKey& a, const SlotKey& b) {
  if (a.cls != b.cls) return a.cls < b.cls;
  if (a.pri != b.pri) return a.pri < b.pri;
  if (a.older != b.older) return a.older < b.older;
  return a.index < b.index;
}

// A float as an int32 that orders as lax.sort orders floats (its comparator canonicalises -0 to 0 and NaNs to
// one NaN above +inf): the sign-magnitude bits of a negative float flipped to two's complement order.
inline int32_t float_order(float x) {
  if (x == 0.0f) return 0;
  if (std::isnan(x)) return std::numeric_limits<int32_t>::max();
  int32_t bits;
  std::memcpy(&bits, &x, sizeof bits);
  return bits < 0 ? bits ^ 0x7fffffff : bits;
}

// Two's complement negation without signed overflow (jnp's -x of int32 wraps the same way).
inline int32_t wrapping_negate(int32_t x) { return static_cast<int32_t>(0u - static_cast<uint32_t>(x)); }

ffi::Error EvictSelect(ffi::Buffer<ffi::PRED> valid, ffi::Buffer<ffi::S32> order, ffi::Buffer<ffi::S32> rank_class,
                       ffi::Buffer<ffi::F32> priority, ffi::Buffer<ffi::S32> target,
                       ffi::ResultBuffer<ffi::PRED> keep) {
  auto dims = valid.dimensions();
  if (dims.size() < 1)
    return ffi::Error::InvalidArgument("evict select: valid must be [..., c]");
  const int64_t c = dims.back();
  const int64_t rows = c > 0 ? static_cast<int64_t>(valid.element_count()) / c : 0;
  if (order.element_count() != valid.element_count() || rank_class.element_count() != valid.element_count() ||
      priority.element_count() != valid.element_count() || static_cast<int64_t>(target.element_count()) != rows)
    return ffi::Error::InvalidArgument("evict select: valid, order, rank_class, priority [..., c] and target [...] disagree");
  const bool* ok = valid.typed_data();
  const int32_t* ord = order.typed_data();
  const int32_t* cls = rank_class.typed_data();
  const float* pri = priority.typed_data();
  const int32_t* tgt = target.typed_data();
  bool* out = keep->typed_data();
  std::vector<SlotKey> keys(c);
  const int32_t invalid_pri = float_order(std::numeric_limits<float>::infinity());
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t base = r * c;
    for (int64_t j = 0; j < c; ++j) {
      const bool v = ok[base + j];
      keys[j] = SlotKey{v ? wrapping_negate(cls[base + j]) : 1, v ? float_order(-pri[base + j]) : invalid_pri,
                        wrapping_negate(ord[base + j]), static_cast<int32_t>(j)};
    }
    const int64_t t = std::clamp<int64_t>(tgt[r], 0, c);
    if (t < c) std::nth_element(keys.begin(), keys.begin() + t, keys.end());
    std::fill(out + base, out + base + c, false);
    for (int64_t i = 0; i < t; ++i) out[base + keys[i].index] = ok[base + keys[i].index];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(Evict3rEvictSelect, EvictSelect,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());
