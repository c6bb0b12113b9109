// The cpu-flash history attention (`cpu_flash_kernel.h`) as one XLA FFI custom call,
// run on XLA's own intra-op thread pool.
//
// Built on first use by rvggt_jax/kernels/cpu_flash.py (-O3 -march=<target>): the target's
// vector ISA sets the kernel's lanes and register blocks. The handler symbol carries no
// ISA in its name; cpu_flash.py registers each build under a target name of its own.

#include <cstdint>

#include "cpu_flash_kernel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
namespace rf = rvggt_flash;

namespace {

ffi::Error history_attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k_own,
                             ffi::Buffer<ffi::F32> v_own, ffi::AnyBuffer k_cache, ffi::AnyBuffer v_cache,
                             ffi::Buffer<ffi::F32> k_scale, ffi::Buffer<ffi::F32> v_scale,
                             ffi::Buffer<ffi::S32> slots, ffi::Buffer<ffi::S32> count_layer,
                             ffi::ResultBuffer<ffi::F32> out) {
  const auto qd = q.dimensions();
  const auto kd = k_cache.dimensions();
  if (qd.size() != 3 || kd.size() != 5 || count_layer.element_count() != 2)
    return ffi::Error::InvalidArgument("cpu-flash: q [P, H, Dh], k_cache [L, H, Dh, C, P], count_layer [2]");
  if (k_cache.element_type() != v_cache.element_type())
    return ffi::Error::InvalidArgument("cpu-flash: the key and value caches differ in dtype");
  const int64_t P = qd[0], H = qd[1], Dh = qd[2];
  if (kd[1] != H || kd[2] != Dh || kd[4] != P)
    return ffi::Error::InvalidArgument("cpu-flash: the cache's [H, Dh, P] differ from the queries'");
  const auto vd = v_cache.dimensions();
  if (vd.size() != 5 || vd[0] != kd[0] || vd[1] != H || vd[2] != kd[3] || vd[3] != P || vd[4] != Dh)
    return ffi::Error::InvalidArgument("cpu-flash: the value cache is not [L, H, C, P, Dh] of the key cache's");
  for (const auto& own : {k_own.dimensions(), v_own.dimensions(), out->dimensions()})
    if (own.size() != 3 || own[0] != P || own[1] != H || own[2] != Dh)
      return ffi::Error::InvalidArgument("cpu-flash: own keys, values and the output must be [P, H, Dh]");
  if (Dh > rf::kMaxHeadDim) return ffi::Error::InvalidArgument("cpu-flash supports head dims up to 128");
  const int32_t count = count_layer.typed_data()[0], layer = count_layer.typed_data()[1];
  if (count < 0 || count > slots.element_count() || layer < 0 || layer >= kd[0])
    return ffi::Error::InvalidArgument("cpu-flash: count or layer out of range");
  for (int32_t i = 0; i < count; ++i)
    if (slots.typed_data()[i] < 0 || slots.typed_data()[i] >= kd[3])
      return ffi::Error::InvalidArgument("cpu-flash: a selected slot is out of range");
  const bool int8 = k_cache.element_type() == ffi::S8;
  const int64_t scales = int8 ? kd[0] * H * kd[3] * P : 0;  // [L, H, C, P] for int8, else empty
  if (k_scale.element_count() != scales || v_scale.element_count() != scales)
    return ffi::Error::InvalidArgument("cpu-flash: an int8 cache needs scales [L, H, C, P]; a float cache none");
  auto solve = [&](auto* k_data, auto* v_data) {
    const auto pb = rf::make_problem(q.typed_data(), k_own.typed_data(), v_own.typed_data(), k_data, v_data,
                                     int8 ? k_scale.typed_data() : nullptr, int8 ? v_scale.typed_data() : nullptr,
                                     slots.typed_data(), out->typed_data(), P, H, Dh, kd[3], layer, count,
                                     pool.num_threads());
    switch (rf::run(pool, pb)) {
      case rf::Status::kOk:
        return ffi::Error::Success();
      case rf::Status::kHeadDimTooLarge:
        return ffi::Error::InvalidArgument("cpu-flash supports head dims up to 128");
      case rf::Status::kOutOfMemory:
        break;
    }
    return ffi::Error(ffi::ErrorCode::kResourceExhausted, "cpu-flash: out of memory for its working buffers");
  };
  switch (k_cache.element_type()) {
    case ffi::F32:
      return solve(static_cast<const float*>(k_cache.untyped_data()), static_cast<const float*>(v_cache.untyped_data()));
    case ffi::BF16:
      return solve(static_cast<const uint16_t*>(k_cache.untyped_data()),
                   static_cast<const uint16_t*>(v_cache.untyped_data()));
    case ffi::S8:
      return solve(static_cast<const int8_t*>(k_cache.untyped_data()), static_cast<const int8_t*>(v_cache.untyped_data()));
    default:
      return ffi::Error::InvalidArgument("cpu-flash: caches must be float32, bfloat16 or int8");
  }
}

}  // namespace

// The ISA this build's kernel was made for ("avx512", "avx2", "neon", "generic") and its
// lanes, so a loaded library can be checked against what was asked for.
extern "C" const char* RvggtKernelIsa() { return RVGGT_ISA; }
extern "C" int RvggtKernelLanes() { return rf::W; }

XLA_FFI_DEFINE_HANDLER_SYMBOL(RvggtHistoryAttention, history_attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q [P, H, Dh]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // own keys [P, H, Dh]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // own values [P, H, Dh]
                                  .Arg<ffi::AnyBuffer>()         // key cache [L, H, Dh, C, P]
                                  .Arg<ffi::AnyBuffer>()         // value cache [L, H, C, P, Dh]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // int8 key scales [L, H, C, P], else [0]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // int8 value scales [L, H, C, P], else [0]
                                  .Arg<ffi::Buffer<ffi::S32>>()  // slots [N]
                                  .Arg<ffi::Buffer<ffi::S32>>()  // (valid count, layer) [2]
                                  .Ret<ffi::Buffer<ffi::F32>>());  // [P, H, Dh]
