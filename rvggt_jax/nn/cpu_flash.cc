// History attention for the CPU as one XLA FFI custom call: a flash-attention loop that
// keeps every logit in the cache of the core computing it.
//
// One streamed frame's queries attend to the keys [own P keys, then the P keys of each
// of the first `count` selected cache slots], normalised by one softmax. XLA's CPU
// backend has no fused attention: its loop of matmuls and exponentials writes each
// logit block to memory and reads it back several times, which made attention two
// thirds of a 392x518 frame (BENCHMARKS.md). Here a task is (head, group of queries); it
// walks the key sequence once in chunks of TK keys (whole chunks of a float32 cache frame
// read in place, the own frame and every frame's last P % TK keys packed together), and
// for each tile of TQ queries computes the chunk's logits in registers, updates the
// running max / sum (base 2) and the weighted values. It never touches a padded or
// unselected slot. Tasks run on XLA's own intra-op thread pool.
//
// Built on first use by rvggt_jax/nn/cpu_flash.py (g++ -O3 -march=native); GCC vector
// extensions give one source for AVX-512, AVX2 or NEON.

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <type_traits>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int W = 16;    // lanes of one vector
constexpr int TQ = 64;   // queries per tile: one tile's logits [TQ, TK] stay in L1
constexpr int TK = 128;  // keys per chunk
constexpr int KB = 4 * W;  // keys per register block: chunks are computed in multiples of KB
constexpr int RQ = 8;    // query rows are processed in multiples of RQ

typedef float vf __attribute__((vector_size(64), aligned(4), may_alias));
typedef int32_t vi __attribute__((vector_size(64), aligned(4), may_alias));

// (Not `vf{} + x`: without -ffast-math that is an add of +0, kept as an instruction.)
inline vf splat(float x) { return vf{x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; }
inline vf load(const float* p) { return *reinterpret_cast<const vf*>(p); }
inline void store(float* p, vf x) { *reinterpret_cast<vf*>(p) = x; }

// 2^x for x <= 0: x = n + r with n = round(x), r in [-1/2, 1/2], 2^r by its degree-6
// Taylor polynomial (relative error about 1e-7), 2^n through the exponent bits; x below
// -126 (masked keys are -inf) gives exactly 0. The logits are kept in base 2 (the
// queries are scaled by log2(e)), which saves the multiply and the two-step reduction
// of a natural exp.
inline vf exp2_nonpositive(vf x) {
  const vf n = (x + 12582912.0f) - 12582912.0f;  // round to nearest (x >= -2^22)
  const vf r = x - n;
  vf p = splat(1.5403530393381606e-4f);
  p = p * r + 1.3333558146428443e-3f;
  p = p * r + 9.6181291076284772e-3f;
  p = p * r + 5.5504108664821580e-2f;
  p = p * r + 2.4022650695910071e-1f;
  p = p * r + 6.9314718055994531e-1f;
  p = p * r + 1.0f;
  const vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
  const vf result = p * reinterpret_cast<const vf&>(bits);
  return x < -126.0f ? splat(0.0f) : result;
}

inline float to_float(float x) { return x; }
inline float to_float(uint16_t bf16) {
  const uint32_t bits = uint32_t(bf16) << 16;
  float out;
  std::memcpy(&out, &bits, sizeof(out));
  return out;
}

// Where the keys and values of one call live. Own: [P, H, Dh] (the frame's projections);
// cache: keys [L, H, Dh, C, P], values [L, H, C, P, Dh] (the stream state's layout).
template <typename T>
struct Problem {
  const float* q;        // [P, H, Dh]
  const float* k_own;    // [P, H, Dh]
  const float* v_own;    // [P, H, Dh]
  const T* k_cache;      // [L, H, Dh, C, P]
  const T* v_cache;      // [L, H, C, P, Dh]
  const int32_t* slots;  // [N]
  float* out;            // [P, H, Dh]
  int64_t P, H, Dh, C, layer, count;
  int64_t dh_pad;  // Dh rounded up to W
  int64_t group;   // queries per task, a multiple of RQ

  // A cache frame's keys can be read in place (no packing) when they are float32 and
  // Dh fills whole vectors: then its keys [Dh, P] are Dh rows of P contiguous floats.
  static constexpr bool kFloat = std::is_same_v<T, float>;
  bool in_place() const { return kFloat && Dh == dh_pad; }
  const T* cache_keys(int64_t h, int64_t slot) const { return k_cache + ((layer * H + h) * Dh * C + slot) * P; }
  const T* cache_values(int64_t h, int64_t slot) const { return v_cache + ((layer * H + h) * C + slot) * P * Dh; }
};

// One chunk of at most TK keys: key j's component d at k[d * k_stride + j], its value
// at v[j * v_stride .. + dh_pad).
struct Chunk {
  const float* k;
  int64_t k_stride;
  const float* v;
  int64_t v_stride;
  int64_t len;
};

struct Scratch {
  float* q;      // [group, dh_pad] scaled queries of the task
  float* acc;    // [group, dh_pad] weighted values
  float* top;    // [group] running max (base 2)
  float* total;  // [group] running sum
  float* keys;   // [dh_pad, TK] a packed chunk's keys
  float* vals;   // [TK, dh_pad] its values
  float* s;      // [TQ, TK] one tile's logits, then weights
  float* row_max;  // [TQ] the tile's maxima over the chunk
  std::unique_ptr<float, decltype(&std::free)> memory{nullptr, &std::free};

  Scratch(int64_t group, int64_t dh_pad) {
    const int64_t n = 2 * group * dh_pad + 2 * group + 2 * dh_pad * TK + TQ * TK + TQ;
    memory.reset(static_cast<float*>(std::aligned_alloc(64, ((n * sizeof(float) + 63) / 64) * 64)));
    float* p = memory.get();
    q = p, p += group * dh_pad;
    acc = p, p += group * dh_pad;
    top = p, p += group;
    total = p, p += group;
    keys = p, p += dh_pad * TK;
    vals = p, p += TK * dh_pad;
    s = p, p += TQ * TK;
    row_max = p;
  }
};

// Keys [from, to) of one frame (0: the own frame, f >= 1: the f-th selected slot).
struct Span {
  int64_t frame, from, to;
};

// Packs the next TK keys of the spans (starting at spans[*at], key *offset into it) into
// the scratch chunk, zero-padded; advances the cursor.
template <typename T>
Chunk pack_next(const Problem<T>& pb, int64_t h, const Span* spans, int64_t n_spans, int64_t* at, int64_t* offset,
                Scratch& sc) {
  const int64_t H = pb.H, Dh = pb.Dh, dp = pb.dh_pad;
  std::fill(sc.keys, sc.keys + dp * TK, 0.0f);
  std::fill(sc.vals, sc.vals + TK * dp, 0.0f);
  int64_t done = 0;
  while (done < TK && *at < n_spans) {
    const Span& span = spans[*at];
    const int64_t j0 = span.from + *offset;
    const int64_t run = std::min(span.to - j0, TK - done);
    if (span.frame == 0) {
      for (int64_t j = 0; j < run; ++j) {
        const float* kr = pb.k_own + ((j0 + j) * H + h) * Dh;
        const float* vr = pb.v_own + ((j0 + j) * H + h) * Dh;
        for (int64_t d = 0; d < Dh; ++d) {
          sc.keys[d * TK + done + j] = kr[d];
          sc.vals[(done + j) * dp + d] = vr[d];
        }
      }
    } else {
      const int64_t slot = pb.slots[span.frame - 1];
      const T* kc = pb.cache_keys(h, slot);
      const T* vc = pb.cache_values(h, slot);
      for (int64_t d = 0; d < Dh; ++d) {
        const T* kr = kc + d * pb.C * pb.P + j0;
        float* dst = sc.keys + d * TK + done;
        for (int64_t j = 0; j < run; ++j) dst[j] = to_float(kr[j]);
      }
      for (int64_t j = 0; j < run; ++j) {
        const T* vr = vc + (j0 + j) * Dh;
        float* dst = sc.vals + (done + j) * dp;
        for (int64_t d = 0; d < Dh; ++d) dst[d] = to_float(vr[d]);
      }
    }
    done += run;
    *offset += run;
    if (span.from + *offset == span.to) ++*at, *offset = 0;
  }
  return Chunk{sc.keys, TK, sc.vals, dp, done};
}

// s[:rows, :cols] = q[t0 : t0 + rows] . keys (cols = len rounded up to KB; keys >= len
// get -inf) and row_max[:rows] their maxima; RQ / 2 rows and KB keys per register block.
template <int DV>
void chunk_logits(Scratch& sc, const Chunk& ch, int64_t t0, int64_t rows) {
  constexpr int DP = DV * W;
  constexpr int R = RQ / 2;
  const float neg_inf = -std::numeric_limits<float>::infinity();
  const float* q = sc.q + t0 * DP;
  vi lane;
  for (int l = 0; l < W; ++l) lane[l] = l;
  for (int64_t i = 0; i < rows; i += R) {
    vf mx[R];
    for (int r = 0; r < R; ++r) mx[r] = splat(neg_inf);
    for (int64_t jb = 0; jb < ch.len; jb += KB) {
      vf acc[R][4] = {};
      for (int d = 0; d < DP; ++d) {
        const float* kr = ch.k + d * ch.k_stride + jb;
        const vf k0 = load(kr), k1 = load(kr + W), k2 = load(kr + 2 * W), k3 = load(kr + 3 * W);
        for (int r = 0; r < R; ++r) {
          const vf qv = splat(q[(i + r) * DP + d]);
          acc[r][0] += qv * k0;
          acc[r][1] += qv * k1;
          acc[r][2] += qv * k2;
          acc[r][3] += qv * k3;
        }
      }
      const bool partial = jb + KB > ch.len;
      for (int r = 0; r < R; ++r)
        for (int c = 0; c < 4; ++c) {
          vf x = acc[r][c];
          if (partial) x = lane + int32_t(jb + c * W) < int32_t(ch.len) ? x : splat(neg_inf);
          mx[r] = x > mx[r] ? x : mx[r];
          store(sc.s + (i + r) * TK + jb + c * W, x);
        }
    }
    for (int r = 0; r < R; ++r) {
      float m = neg_inf;
      for (int l = 0; l < W; ++l) m = std::max(m, mx[r][l]);
      sc.row_max[i + r] = m;
    }
  }
}

// Online softmax over the chunk for rows t0 .. t0 + rows: s becomes the weights
// 2^(s - new max), acc and total are rescaled to the new max.
inline void chunk_softmax(Scratch& sc, int64_t t0, int64_t rows, int64_t cols, int64_t dh_pad) {
  for (int64_t i = 0; i < rows; ++i) {
    float* s = sc.s + i * TK;
    float& top = sc.top[t0 + i];
    const float new_top = std::max(top, sc.row_max[i]);
    const vf shift = splat(new_top);
    vf sum = {};
    for (int64_t j = 0; j < cols; j += W) {
      const vf w = exp2_nonpositive(load(s + j) - shift);
      store(s + j, w);
      sum += w;
    }
    float chunk_sum = 0.0f;
    for (int l = 0; l < W; ++l) chunk_sum += sum[l];
    if (new_top != top) {
      const float fix = std::exp2(top - new_top);  // 0 on the first chunk (top = -inf)
      sc.total[t0 + i] *= fix;
      float* a = sc.acc + (t0 + i) * dh_pad;
      for (int64_t d = 0; d < dh_pad; ++d) a[d] *= fix;
      top = new_top;
    }
    sc.total[t0 + i] += chunk_sum;
  }
}

// acc[t0 : t0 + rows] += s[:rows, :len] . values[:len], 16 / DV rows per register block.
template <int DV>
void chunk_values(Scratch& sc, const Chunk& ch, int64_t t0, int64_t rows) {
  constexpr int DP = DV * W;
  constexpr int R = DV <= 2 ? 8 : DV <= 4 ? 4 : 2;  // divides RQ
  float* out = sc.acc + t0 * DP;
  for (int64_t i = 0; i < rows; i += R) {
    vf acc[R][DV];
    for (int r = 0; r < R; ++r)
      for (int c = 0; c < DV; ++c) acc[r][c] = load(out + (i + r) * DP + c * W);
    for (int64_t j = 0; j < ch.len; ++j) {
      vf v[DV];
      for (int c = 0; c < DV; ++c) v[c] = load(ch.v + j * ch.v_stride + c * W);
      for (int r = 0; r < R; ++r) {
        const vf w = splat(sc.s[(i + r) * TK + j]);
        for (int c = 0; c < DV; ++c) acc[r][c] += w * v[c];
      }
    }
    for (int r = 0; r < R; ++r)
      for (int c = 0; c < DV; ++c) store(out + (i + r) * DP + c * W, acc[r][c]);
  }
}

// One chunk against every tile of TQ queries of the task.
template <int DV>
void attend_chunk(Scratch& sc, const Chunk& ch, int64_t padded) {
  const int64_t cols = (ch.len + KB - 1) / KB * KB;
  for (int64_t t0 = 0; t0 < padded; t0 += TQ) {
    const int64_t rows = std::min<int64_t>(TQ, padded - t0);
    chunk_logits<DV>(sc, ch, t0, rows);
    chunk_softmax(sc, t0, rows, cols, DV * W);
    chunk_values<DV>(sc, ch, t0, rows);
  }
}

// One task: head h, queries [q0, q0 + group). Whole chunks of a float32 cache frame are
// read in place; the own frame and every frame's last P % TK keys are packed together
// into chunks of TK, so a frame size that is no multiple of TK wastes no compute.
template <int DV, typename T>
void run_task(const Problem<T>& pb, int64_t task, Scratch& sc, Span* spans) {
  constexpr int DP = DV * W;
  const int64_t groups = (pb.P + pb.group - 1) / pb.group;
  const int64_t h = task / groups, q0 = (task % groups) * pb.group;
  const int64_t nq = std::min<int64_t>(pb.group, pb.P - q0);
  const int64_t padded = (nq + RQ - 1) / RQ * RQ;
  const float scale = float(1.4426950408889634 / std::sqrt(double(pb.Dh)));  // log2(e) / sqrt(Dh)
  std::fill(sc.q, sc.q + padded * DP, 0.0f);
  std::fill(sc.acc, sc.acc + padded * DP, 0.0f);
  std::fill(sc.top, sc.top + padded, -std::numeric_limits<float>::infinity());
  std::fill(sc.total, sc.total + padded, 0.0f);
  for (int64_t i = 0; i < nq; ++i) {
    const float* qr = pb.q + ((q0 + i) * pb.H + h) * pb.Dh;
    for (int64_t d = 0; d < pb.Dh; ++d) sc.q[i * DP + d] = qr[d] * scale;
  }
  const int64_t whole = pb.in_place() ? pb.P / TK * TK : 0;  // keys per cache frame read in place
  int64_t n_spans = 0;
  spans[n_spans++] = Span{0, 0, pb.P};
  for (int64_t f = 1; f <= pb.count; ++f) {
    if (whole < pb.P) spans[n_spans++] = Span{f, whole, pb.P};
    if constexpr (Problem<T>::kFloat) {
      const int64_t slot = pb.slots[f - 1];
      for (int64_t j0 = 0; j0 < whole; j0 += TK) {
        const Chunk ch{pb.cache_keys(h, slot) + j0, pb.C * pb.P, pb.cache_values(h, slot) + j0 * pb.Dh, pb.Dh, TK};
        attend_chunk<DV>(sc, ch, padded);
      }
    }
  }
  for (int64_t at = 0, offset = 0; at < n_spans;) {
    const Chunk ch = pack_next(pb, h, spans, n_spans, &at, &offset, sc);
    attend_chunk<DV>(sc, ch, padded);
  }
  for (int64_t i = 0; i < nq; ++i) {
    float* o = pb.out + ((q0 + i) * pb.H + h) * pb.Dh;
    const float inv = 1.0f / sc.total[i];
    for (int64_t d = 0; d < pb.Dh; ++d) o[d] = sc.acc[i * DP + d] * inv;
  }
}

// Tasks are claimed from an atomic counter by the calling thread and by helpers on
// XLA's pool. A helper that starts after the caller has finished does nothing, so the
// caller never waits for a helper that has not started (no deadlock on a busy pool).
struct Work {
  std::atomic<int64_t> next{0};
  int64_t tasks = 0;
  std::mutex mu;
  std::condition_variable idle;
  int running = 0;
  bool closed = false;
};

template <int DV, typename T>
void drain(const Problem<T>& pb, Work& work) {
  Scratch sc(pb.group, pb.dh_pad);
  std::unique_ptr<Span[]> spans(new Span[pb.count + 1]);
  for (int64_t t; (t = work.next.fetch_add(1)) < work.tasks;) run_task<DV>(pb, t, sc, spans.get());
}

template <int DV, typename T>
void run_all(ffi::ThreadPool& pool, const Problem<T>& pb) {
  auto work = std::make_shared<Work>();
  work->tasks = pb.H * ((pb.P + pb.group - 1) / pb.group);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->tasks) - 1;
  for (int64_t i = 0; i < helpers; ++i) {
    pool.Schedule([work, &pb] {
      {
        std::lock_guard<std::mutex> lock(work->mu);
        if (work->closed) return;
        ++work->running;
      }
      drain<DV>(pb, *work);
      std::lock_guard<std::mutex> lock(work->mu);
      --work->running;
      work->idle.notify_all();
    });
  }
  drain<DV>(pb, *work);
  std::unique_lock<std::mutex> lock(work->mu);
  work->closed = true;
  work->idle.wait(lock, [&] { return work->running == 0; });
}

template <typename T>
ffi::Error dispatch(ffi::ThreadPool& pool, const Problem<T>& pb) {
  switch (pb.dh_pad / W) {
    case 1: run_all<1>(pool, pb); break;
    case 2: run_all<2>(pool, pb); break;
    case 3: run_all<3>(pool, pb); break;
    case 4: run_all<4>(pool, pb); break;
    case 5: run_all<5>(pool, pb); break;
    case 6: run_all<6>(pool, pb); break;
    case 7: run_all<7>(pool, pb); break;
    case 8: run_all<8>(pool, pb); break;
    default: return ffi::Error::InvalidArgument("cpu-flash supports head dims up to 128");
  }
  return ffi::Error::Success();
}

ffi::Error history_attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k_own,
                             ffi::Buffer<ffi::F32> v_own, ffi::AnyBuffer k_cache, ffi::AnyBuffer v_cache,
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
  const int32_t count = count_layer.typed_data()[0], layer = count_layer.typed_data()[1];
  if (count < 0 || count > slots.element_count() || layer < 0 || layer >= kd[0])
    return ffi::Error::InvalidArgument("cpu-flash: count or layer out of range");
  for (int32_t i = 0; i < count; ++i)
    if (slots.typed_data()[i] < 0 || slots.typed_data()[i] >= kd[3])
      return ffi::Error::InvalidArgument("cpu-flash: a selected slot is out of range");
  const int64_t dh_pad = (Dh + W - 1) / W * W;
  // Queries per task: the fewer tasks a head's queries are split into, the fewer times its
  // keys are packed; about four tasks per thread keep the threads evenly loaded.
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t splits = std::clamp<int64_t>((4 * threads + H - 1) / H, 1, (P + TQ - 1) / TQ);
  const int64_t group = ((P + splits - 1) / splits + RQ - 1) / RQ * RQ;
  auto problem = [&](auto* k_data, auto* v_data) {
    using T = std::remove_const_t<std::remove_pointer_t<decltype(k_data)>>;
    return Problem<T>{q.typed_data(), k_own.typed_data(), v_own.typed_data(), k_data, v_data,
                      slots.typed_data(), out->typed_data(), P, H, Dh, kd[3], layer, count, dh_pad, group};
  };
  switch (k_cache.element_type()) {
    case ffi::F32:
      return dispatch(pool, problem(static_cast<const float*>(k_cache.untyped_data()),
                                    static_cast<const float*>(v_cache.untyped_data())));
    case ffi::BF16:
      return dispatch(pool, problem(static_cast<const uint16_t*>(k_cache.untyped_data()),
                                    static_cast<const uint16_t*>(v_cache.untyped_data())));
    default:
      return ffi::Error::InvalidArgument("cpu-flash: caches must be float32 or bfloat16");
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RvggtHistoryAttention, history_attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q [P, H, Dh]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // own keys [P, H, Dh]
                                  .Arg<ffi::Buffer<ffi::F32>>()  // own values [P, H, Dh]
                                  .Arg<ffi::AnyBuffer>()         // key cache [L, H, Dh, C, P]
                                  .Arg<ffi::AnyBuffer>()         // value cache [L, H, C, P, Dh]
                                  .Arg<ffi::Buffer<ffi::S32>>()  // slots [N]
                                  .Arg<ffi::Buffer<ffi::S32>>()  // (valid count, layer) [2]
                                  .Ret<ffi::Buffer<ffi::F32>>());  // [P, H, Dh]
