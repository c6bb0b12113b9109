// The cpu-flash history attention, free of XLA: a flash-attention loop that keeps every
// logit in the cache of the core computing it. `cpu_flash.cc` binds it to an XLA FFI
// custom call; `tests/cpu_flash_check.cc` runs it alone (sanitizers, other ISAs under
// qemu) against a double-precision reference.
//
// One streamed frame's queries attend to the keys [own P keys, then the P keys of each
// of the first `count` selected cache slots], normalised by one softmax. XLA's CPU
// backend has no fused attention: its loop of matmuls and exponentials writes each
// logit block to memory and reads it back several times. Here a task is (head, group
// of queries); it walks the key sequence once in chunks of TK keys (whole chunks of a
// float32 cache frame read in place, the own frame and every frame's last P % TK keys
// packed together), and for each tile of TQ queries computes the chunk's logits in
// registers, updates the running max / sum (base 2) and the weighted values. It never
// touches a padded or unselected slot.
//
// Vector width and register blocks are set by the build target (GCC vector extensions:
// one source for AVX-512, AVX2 or NEON), chosen by measurement (BENCHMARKS.md, "per
// ISA"); -D RVGGT_LANES / RVGGT_LOGIT_ROWS / RVGGT_LOGIT_VECS / RVGGT_VALUE_ACC override
// them (RVGGT_REGISTERS too). A block must fit the registers: a 64-byte vector built
// for AVX2 is two registers, and the AVX-512 blocks then spilled on every step (7x
// slower). It should also fill them: two FMA pipes of 4 cycles' latency need 8
// independent sums in flight, and each broadcast or load beside an FMA costs issue
// slots, so 12 accumulators on AVX2 (6 rows) ran its history attention 1.3-1.65x faster
// than 8 (4 rows; BENCHMARKS.md, "12 accumulators on AVX2").
//   AVX-512: 16 lanes, 32 registers: logits 8 rows x 2 vectors, up to 16 value accumulators.
//   AVX2:     8 lanes, 16 registers: logits 6 rows x 2 vectors, up to 12 value accumulators.
//   NEON:     4 lanes, 32 registers: as AVX-512's blocks (checked under qemu, not timed).
//   Other:    4 lanes, 16 registers (SSE2): logits 4 rows x 2 vectors, up to 8 value accumulators.
// In the source the arithmetic of each output does not depend on the blocks, only on the
// lanes (the softmax sums add W partial sums) and the key chunks: the default builds of
// one ISA give the same bits whatever their blocks. (What the compiler emits can differ:
// GCC's znver3 tuning turns a loop with a single accumulator chain into a multiply and an
// add instead of an FMA, so a one-row or one-accumulator override, or an -O1 build,
// rounds differently; -ffp-contract=off makes every build agree.)

#ifndef RVGGT_CPU_FLASH_KERNEL_H_
#define RVGGT_CPU_FLASH_KERNEL_H_

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <new>
#include <type_traits>

#if defined(__AVX512F__)
#define RVGGT_ISA "avx512"
#define RVGGT_DEFAULT_LANES 16
#define RVGGT_DEFAULT_LOGIT_ROWS 8
#define RVGGT_DEFAULT_LOGIT_VECS 2
#define RVGGT_DEFAULT_VALUE_ACC 16
#define RVGGT_DEFAULT_REGISTERS 32
#elif defined(__AVX2__)
#define RVGGT_ISA "avx2"
#define RVGGT_DEFAULT_LANES 8
#define RVGGT_DEFAULT_LOGIT_ROWS 6
#define RVGGT_DEFAULT_LOGIT_VECS 2
#define RVGGT_DEFAULT_VALUE_ACC 12
#define RVGGT_DEFAULT_REGISTERS 16
#elif defined(__ARM_NEON) || defined(__aarch64__)
#define RVGGT_ISA "neon"
#define RVGGT_DEFAULT_LANES 4
#define RVGGT_DEFAULT_LOGIT_ROWS 8
#define RVGGT_DEFAULT_LOGIT_VECS 2
#define RVGGT_DEFAULT_VALUE_ACC 16
#define RVGGT_DEFAULT_REGISTERS 32
#else  // SSE2 and anything else: 4 lanes, 16 registers
#define RVGGT_ISA "generic"
#define RVGGT_DEFAULT_LANES 4
#define RVGGT_DEFAULT_LOGIT_ROWS 4
#define RVGGT_DEFAULT_LOGIT_VECS 2
#define RVGGT_DEFAULT_VALUE_ACC 8
#define RVGGT_DEFAULT_REGISTERS 16
#endif
#ifndef RVGGT_REGISTERS
#define RVGGT_REGISTERS RVGGT_DEFAULT_REGISTERS
#endif
#ifndef RVGGT_LANES
#define RVGGT_LANES RVGGT_DEFAULT_LANES
#endif
#ifndef RVGGT_LOGIT_ROWS
#define RVGGT_LOGIT_ROWS RVGGT_DEFAULT_LOGIT_ROWS
#endif
#ifndef RVGGT_LOGIT_VECS
#define RVGGT_LOGIT_VECS RVGGT_DEFAULT_LOGIT_VECS
#endif
#ifndef RVGGT_VALUE_ACC
#define RVGGT_VALUE_ACC RVGGT_DEFAULT_VALUE_ACC
#endif

namespace rvggt_flash {

constexpr int W = RVGGT_LANES;         // lanes of one vector
constexpr int LR = RVGGT_LOGIT_ROWS;   // logits register block: LR query rows ...
constexpr int LV = RVGGT_LOGIT_VECS;   // ... x LV vectors of keys
// Query rows are processed in multiples of RQ: 8 where the logit rows divide it (room
// for value blocks of up to 8 rows), else the logit rows themselves (6 on AVX2: a
// 271-token frame then pads to 276 rows, not 288).
constexpr int RQ = 8 % LR == 0 ? 8 : LR;
constexpr int TQ = 64 / RQ * RQ;       // queries per tile: one tile's logits [TQ, TK] stay near L1
constexpr int TK = 128;                // keys per chunk
constexpr int KB = LV * W;             // keys per logits block: chunks are computed in multiples of KB
constexpr int VA = RVGGT_VALUE_ACC;    // vector accumulators of the values block (at most)
// Vectors the registers hold: RVGGT_REGISTERS of the ISA's width (a wider vector than the
// registers, e.g. 16 lanes built for AVX2, takes several).
constexpr int kRegisterBytes = RVGGT_DEFAULT_LANES * 4;
constexpr int kRegisters = RVGGT_REGISTERS * kRegisterBytes / (4 * W > kRegisterBytes ? 4 * W : kRegisterBytes);
constexpr int kMaxHeadDim = 128;
static_assert(W == 4 || W == 8 || W == 16, "lanes must be 4, 8 or 16");
static_assert(LR >= 1 && LR <= 64 && TQ % RQ == 0 && RQ % LR == 0, "logit rows must tile the query tile");
static_assert(TK % KB == 0, "logit blocks must tile TK keys");
static_assert(VA >= 1, "at least one value accumulator");

// Which head dims have code: every one up to kMaxHeadDim (one instantiation per vector
// count DV = ceil(Dh / W)), or, with -D RVGGT_ONLY_HEAD_DIMS=8,24,64 (the check's builds
// that run only its quick case list), just those: an emulated or sanitized build then
// compiles 3 instantiations instead of up to 32. Other head dims return kHeadDimTooLarge.
#ifdef RVGGT_ONLY_HEAD_DIMS
constexpr int kOnlyHeadDims[] = {RVGGT_ONLY_HEAD_DIMS};
constexpr bool has_code(int dv) {
  for (int dh : kOnlyHeadDims)
    if ((dh + W - 1) / W == dv) return true;
  return false;
}
#else
constexpr bool has_code(int) { return true; }
#endif

typedef float vf __attribute__((vector_size(4 * W), aligned(4), may_alias));
typedef int32_t vi __attribute__((vector_size(4 * W), aligned(4), may_alias));

// A broadcast as an initializer list, which GCC compiles to one broadcast instruction
// (a lane-by-lane loop and `vf{} + x` both cost extra instructions on the FMA port).
inline vf splat(float x) {
#if RVGGT_LANES == 16
  return vf{x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x};
#elif RVGGT_LANES == 8
  return vf{x, x, x, x, x, x, x, x};
#else
  return vf{x, x, x, x};
#endif
}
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
  // Masked keys (-inf) give n = -inf, and a NaN logit n = NaN, whose conversions to int
  // are undefined: clamp first (-inf lanes become 0 below; NaN lanes stay NaN through p).
  const vf n_clamped = n >= -127.0f ? n : splat(-127.0f);
  const vi bits = (__builtin_convertvector(n_clamped, vi) + 127) << 23;
  vf scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  const vf result = p * scale;
  return x < -126.0f ? splat(0.0f) : result;
}

inline float to_float(float x) { return x; }
inline float to_float(int8_t x) { return float(x); }
inline float to_float(uint16_t bf16) {
  const uint32_t bits = uint32_t(bf16) << 16;
  float out;
  std::memcpy(&out, &bits, sizeof(out));
  return out;
}

// Where the keys and values of one call live. Own: [P, H, Dh] (the frame's projections);
// cache: keys [L, H, Dh, C, P], values [L, H, C, P, Dh] (the stream state's layout),
// float32, bfloat16 (T = uint16_t) or int8; an int8 cache's token (key or value vector)
// is its int8 entries times its float32 scale, scales [L, H, C, P] (nullptr otherwise).
template <typename T>
struct Problem {
  const float* q;        // [P, H, Dh]
  const float* k_own;    // [P, H, Dh]
  const float* v_own;    // [P, H, Dh]
  const T* k_cache;      // [L, H, Dh, C, P]
  const T* v_cache;      // [L, H, C, P, Dh]
  const float* k_scale;  // [L, H, C, P] int8 only
  const float* v_scale;  // [L, H, C, P] int8 only
  const int32_t* slots;  // [N]
  float* out;            // [P, H, Dh]
  int64_t P, H, Dh, C, layer, count;
  int64_t dh_pad;  // Dh rounded up to W
  int64_t group;   // queries per task, a multiple of RQ

  // A cache frame's keys can be read in place (no packing) when they are float32 and
  // Dh fills whole vectors: then its keys [Dh, P] are Dh rows of P contiguous floats.
  static constexpr bool kFloat = std::is_same_v<T, float>;
  static constexpr bool kInt8 = std::is_same_v<T, int8_t>;
  bool in_place() const { return kFloat && Dh == dh_pad; }
  const T* cache_keys(int64_t h, int64_t slot) const { return k_cache + ((layer * H + h) * Dh * C + slot) * P; }
  const T* cache_values(int64_t h, int64_t slot) const { return v_cache + ((layer * H + h) * C + slot) * P * Dh; }
  int64_t scale_row(int64_t h, int64_t slot) const { return ((layer * H + h) * C + slot) * P; }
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

// Keys [from, to) of one frame (0: the own frame, f >= 1: the f-th selected slot).
struct Span {
  int64_t frame, from, to;
};

// One thread's working memory, one checked allocation (`ok()` false if it failed).
struct Scratch {
  float* q;        // [group, dh_pad] scaled queries of the task
  float* acc;      // [group, dh_pad] weighted values
  float* top;      // [group] running max (base 2)
  float* total;    // [group] running sum
  float* keys;     // [dh_pad, TK] a packed chunk's keys
  float* vals;     // [TK, dh_pad] its values
  float* s;        // [TQ, TK] one tile's logits, then weights
  float* row_max;  // [TQ] the tile's maxima over the chunk
  Span* spans;     // [count + 1] the task's key spans
  std::unique_ptr<float, decltype(&std::free)> memory{nullptr, &std::free};

  Scratch(int64_t group, int64_t dh_pad, int64_t count) {
    // The spans come last, at an offset rounded up to their alignment.
    const int64_t floats = (2 * group * dh_pad + 2 * group + 2 * dh_pad * TK + TQ * TK + TQ + 15) / 16 * 16;
    const int64_t span_floats = ((count + 1) * int64_t(sizeof(Span)) + 3) / 4;
    const size_t bytes = size_t((floats + span_floats) * sizeof(float) + 63) / 64 * 64;
    memory.reset(static_cast<float*>(std::aligned_alloc(64, bytes)));
    float* p = memory.get();
    if (!p) return;
    q = p, p += group * dh_pad;
    acc = p, p += group * dh_pad;
    top = p, p += group;
    total = p, p += group;
    keys = p, p += dh_pad * TK;
    vals = p, p += TK * dh_pad;
    s = p, p += TQ * TK;
    row_max = p;
    spans = reinterpret_cast<Span*>(memory.get() + floats);
  }
  bool ok() const { return memory != nullptr; }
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
      if constexpr (Problem<T>::kInt8) {  // dequantised as packed: int8 times the token's scale
        const float* ks = pb.k_scale + pb.scale_row(h, slot) + j0;
        const float* vs = pb.v_scale + pb.scale_row(h, slot) + j0;
        for (int64_t d = 0; d < Dh; ++d) {
          const T* kr = kc + d * pb.C * pb.P + j0;
          float* dst = sc.keys + d * TK + done;
          for (int64_t j = 0; j < run; ++j) dst[j] = to_float(kr[j]) * ks[j];
        }
        for (int64_t j = 0; j < run; ++j) {
          const T* vr = vc + (j0 + j) * Dh;
          float* dst = sc.vals + (done + j) * dp;
          for (int64_t d = 0; d < Dh; ++d) dst[d] = to_float(vr[d]) * vs[j];
        }
      } else {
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
    }
    done += run;
    *offset += run;
    if (span.from + *offset == span.to) ++*at, *offset = 0;
  }
  return Chunk{sc.keys, TK, sc.vals, dp, done};
}

// s[:rows, :cols] = q[t0 : t0 + rows] . keys (cols = len rounded up to KB; keys >= len
// get -inf) and row_max[:rows] their maxima; LR rows x LV vectors of keys per register block.
template <int DV>
void chunk_logits(Scratch& sc, const Chunk& ch, int64_t t0, int64_t rows) {
  constexpr int DP = DV * W;
  const float neg_inf = -std::numeric_limits<float>::infinity();
  const float* q = sc.q + t0 * DP;
  vi lane;
  for (int l = 0; l < W; ++l) lane[l] = l;
  for (int64_t i = 0; i < rows; i += LR) {
    vf mx[LR];
    for (int r = 0; r < LR; ++r) mx[r] = splat(neg_inf);
    for (int64_t jb = 0; jb < ch.len; jb += KB) {
      vf acc[LR][LV] = {};
      for (int d = 0; d < DP; ++d) {
        const float* kr = ch.k + d * ch.k_stride + jb;
        vf k[LV];
        for (int c = 0; c < LV; ++c) k[c] = load(kr + c * W);
        for (int r = 0; r < LR; ++r) {
          const vf qv = splat(q[(i + r) * DP + d]);
          for (int c = 0; c < LV; ++c) acc[r][c] += qv * k[c];
        }
      }
      const bool partial = jb + KB > ch.len;
      for (int r = 0; r < LR; ++r)
        for (int c = 0; c < LV; ++c) {
          vf x = acc[r][c];
          if (partial) x = lane + int32_t(jb + c * W) < int32_t(ch.len) ? x : splat(neg_inf);
          mx[r] = x > mx[r] ? x : mx[r];
          store(sc.s + (i + r) * TK + jb + c * W, x);
        }
    }
    for (int r = 0; r < LR; ++r) {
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

// The values block for DV vectors a row: VR rows (dividing RQ) x VC vectors of columns
// (dividing DV) with the most accumulators VA allows and the registers hold (VR * VC
// sums, VC value vectors and a broadcast weight), then the fewest loads per FMA
// (VR + VC), then the most columns. (On AVX2 at Dh 64 that is 6 x 2, where a whole row
// of 1 x 8 needed a load per FMA.)
struct ValueBlock {
  int rows, cols;
};
constexpr ValueBlock value_block(int dv) {
  ValueBlock best{1, 1};
  for (int r = 1; r <= RQ; ++r) {
    for (int c = 1; c <= dv; ++c) {
      if (RQ % r || dv % c || r * c > VA || r * c + c + 1 > kRegisters) continue;
      const int n = r * c, best_n = best.rows * best.cols, loads = r + c, best_loads = best.rows + best.cols;
      if (n > best_n || (n == best_n && (loads < best_loads || (loads == best_loads && c > best.cols))))
        best = ValueBlock{r, c};
    }
  }
  return best;
}

// acc[t0 : t0 + rows] += s[:rows, :len] . values[:len].
template <int DV>
void chunk_values(Scratch& sc, const Chunk& ch, int64_t t0, int64_t rows) {
  constexpr int DP = DV * W;
  constexpr int VC = value_block(DV).cols, VR = value_block(DV).rows;
  static_assert(RQ % VR == 0 && DV % VC == 0, "value blocks must tile the rows and columns");
  float* out = sc.acc + t0 * DP;
  for (int64_t i = 0; i < rows; i += VR) {
    for (int c0 = 0; c0 < DV; c0 += VC) {
      vf acc[VR][VC];
      for (int r = 0; r < VR; ++r)
        for (int c = 0; c < VC; ++c) acc[r][c] = load(out + (i + r) * DP + (c0 + c) * W);
      for (int64_t j = 0; j < ch.len; ++j) {
        vf v[VC];
        for (int c = 0; c < VC; ++c) v[c] = load(ch.v + j * ch.v_stride + (c0 + c) * W);
        for (int r = 0; r < VR; ++r) {
          const vf w = splat(sc.s[(i + r) * TK + j]);
          for (int c = 0; c < VC; ++c) acc[r][c] += w * v[c];
        }
      }
      for (int r = 0; r < VR; ++r)
        for (int c = 0; c < VC; ++c) store(out + (i + r) * DP + (c0 + c) * W, acc[r][c]);
    }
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
void run_task(const Problem<T>& pb, int64_t task, Scratch& sc) {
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
  Span* spans = sc.spans;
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

// Tasks are claimed from an atomic counter by the calling thread and by helpers on the
// pool. A helper that starts after the caller has finished does nothing, so the caller
// never waits for a helper that has not started (no deadlock on a busy pool).
struct Work {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
  int64_t tasks = 0;
  std::mutex mu;
  std::condition_variable idle;
  int running = 0;
  bool closed = false;
};

template <int DV, typename T>
void drain(const Problem<T>& pb, Work& work) {
  Scratch sc(pb.group, pb.dh_pad, pb.count);
  if (!sc.ok()) return;  // out of memory: this thread claims nothing, the others go on
  for (int64_t t; (t = work.next.fetch_add(1)) < work.tasks;) {
    run_task<DV>(pb, t, sc);
    work.done.fetch_add(1);
  }
}

// `pool`: anything with num_threads() and Schedule(std::function<void()>) (XLA's
// intra-op pool, or the test driver's). False if not every task ran (out of memory).
template <int DV, typename T, typename Pool>
bool run_all(Pool& pool, const Problem<T>& pb) {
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
  return work->done.load() == work->tasks;
}

enum class Status { kOk, kHeadDimTooLarge, kOutOfMemory };

// Runs the problem (its `group` and `dh_pad` already set by `make_problem`).
template <typename T, typename Pool>
Status run(Pool& pool, const Problem<T>& pb) {
  if (pb.P == 0 || pb.H == 0 || pb.Dh == 0) return Status::kOk;  // nothing to attend
  bool ok = true;
  switch (pb.dh_pad / W) {
#define RVGGT_CASE(dv)                  \
  case dv:                              \
    if constexpr (has_code(dv)) {       \
      ok = run_all<dv>(pool, pb);       \
      break;                            \
    } else {                            \
      return Status::kHeadDimTooLarge;  \
    }
    RVGGT_CASE(1)
    RVGGT_CASE(2)
    RVGGT_CASE(3)
    RVGGT_CASE(4)
    RVGGT_CASE(5)
    RVGGT_CASE(6)
    RVGGT_CASE(7)
    RVGGT_CASE(8)
#if RVGGT_LANES <= 8
    RVGGT_CASE(9)
    RVGGT_CASE(10)
    RVGGT_CASE(11)
    RVGGT_CASE(12)
    RVGGT_CASE(13)
    RVGGT_CASE(14)
    RVGGT_CASE(15)
    RVGGT_CASE(16)
#endif
#if RVGGT_LANES <= 4
    RVGGT_CASE(17)
    RVGGT_CASE(18)
    RVGGT_CASE(19)
    RVGGT_CASE(20)
    RVGGT_CASE(21)
    RVGGT_CASE(22)
    RVGGT_CASE(23)
    RVGGT_CASE(24)
    RVGGT_CASE(25)
    RVGGT_CASE(26)
    RVGGT_CASE(27)
    RVGGT_CASE(28)
    RVGGT_CASE(29)
    RVGGT_CASE(30)
    RVGGT_CASE(31)
    RVGGT_CASE(32)
#endif
#undef RVGGT_CASE
    default:
      return Status::kHeadDimTooLarge;
  }
  return ok ? Status::kOk : Status::kOutOfMemory;
}

// The problem's derived sizes. Queries per task: the fewer tasks a head's queries are
// split into, the fewer times its keys are packed; about four tasks per thread keep the
// threads evenly loaded.
template <typename T>
Problem<T> make_problem(const float* q, const float* k_own, const float* v_own, const T* k_cache, const T* v_cache,
                        const float* k_scale, const float* v_scale, const int32_t* slots, float* out, int64_t P,
                        int64_t H, int64_t Dh, int64_t C, int64_t layer, int64_t count, int64_t threads) {
  const int64_t dh_pad = (Dh + W - 1) / W * W;
  threads = std::max<int64_t>(1, threads);
  const int64_t splits = std::clamp<int64_t>((4 * threads + H - 1) / std::max<int64_t>(H, 1), 1,
                                             std::max<int64_t>(1, (P + TQ - 1) / TQ));
  const int64_t group = ((P + splits - 1) / splits + RQ - 1) / RQ * RQ;
  return Problem<T>{q,     k_own, v_own, k_cache, v_cache, k_scale, v_scale, slots, out, P,
                    H,     Dh,    C,     layer,   count,   dh_pad,  group};
}

}  // namespace rvggt_flash

#endif  // RVGGT_CPU_FLASH_KERNEL_H_
