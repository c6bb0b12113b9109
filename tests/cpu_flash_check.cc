// The cpu-flash kernel alone (no XLA), against a double-precision reference: every
// head dim and frame size of the suite, float32, bfloat16 and int8 caches, every valid count,
// one and several threads. Built by tests/test_cpu_flash_builds.py for each ISA this
// machine runs (native, AVX2 where native is wider, x86-64, under AddressSanitizer + UndefinedBehaviorSanitizer, with
// g++ and clang++, and for aarch64 NEON run under qemu-user).
//
//   cpu_flash_check              the full check; prints "N passed, M failed", exit 1 on a failure
//   cpu_flash_check quick        fewer head dims and frame sizes (emulated and sanitized runs);
//                                built with -D RVGGT_QUICK_ONLY the kernel has code for those
//                                head dims alone (a quarter of the compile) and only this runs
//   cpu_flash_check emulated     quick, with several threads only and no 300-token frame
//                                (under qemu-user: how rows are split over threads and keys
//                                over chunks is the same C++ on every ISA, checked by the
//                                native builds)
//   cpu_flash_check bench P H DH N THREADS REPS
//                                milliseconds per call, float32 cache (tuning the blocks)

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <functional>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

// The quick check's head dims: below one vector, not a multiple of the lanes, the full model's.
#define RVGGT_QUICK_HEAD_DIMS 8, 24, 64
#ifdef RVGGT_QUICK_ONLY
#define RVGGT_ONLY_HEAD_DIMS RVGGT_QUICK_HEAD_DIMS
#endif
#include "cpu_flash_kernel.h"

namespace rf = rvggt_flash;

// A fixed pool of threads with the two calls the kernel uses.
class Pool {
 public:
  explicit Pool(int threads) : threads_(threads) {
    for (int i = 0; i < threads - 1; ++i) workers_.emplace_back([this] { Loop(); });
  }
  ~Pool() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    wake_.notify_all();
    for (auto& t : workers_) t.join();
  }
  int64_t num_threads() const { return threads_; }
  void Schedule(std::function<void()> fn) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      queue_.push_back(std::move(fn));
    }
    wake_.notify_one();
  }

 private:
  void Loop() {
    for (;;) {
      std::function<void()> fn;
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [this] { return stop_ || !queue_.empty(); });
        if (queue_.empty()) return;
        fn = std::move(queue_.front());
        queue_.pop_front();
      }
      fn();
    }
  }
  int threads_;
  std::vector<std::thread> workers_;
  std::deque<std::function<void()>> queue_;
  std::mutex mu_;
  std::condition_variable wake_;
  bool stop_ = false;
};

uint16_t to_bf16(float x) {  // round to nearest even
  uint32_t bits;
  std::memcpy(&bits, &x, 4);
  if (std::isnan(x)) return 0x7FC0;
  bits += 0x7FFF + ((bits >> 16) & 1);
  return uint16_t(bits >> 16);
}

enum class Cache { kF32, kBF16, kInt8 };
const char* name(Cache kind) { return kind == Cache::kF32 ? "f32" : kind == Cache::kBF16 ? "bf16" : "int8"; }

struct Case {
  int64_t P, H, Dh, L, C, N;
  std::vector<float> q, k, v;           // [P, H, Dh]
  std::vector<float> kc, vc;            // [L, H, Dh, C, P], [L, H, C, P, Dh]
  std::vector<uint16_t> kc16, vc16;     // the same in bfloat16
  std::vector<int8_t> kc8, vc8;         // the same in int8 ...
  std::vector<float> ks, vs;            // ... times these scales [L, H, C, P] (one per token and head)
  std::vector<int32_t> slots;           // [N]
};

// kc8/vc8 and their scales from kc/vc: per token and head, max |x| over Dh -> 127. A NaN
// token (never selected) gets a NaN scale, so reading one still poisons the output.
void quantise(Case& c) {
  const int64_t P = c.P, H = c.H, Dh = c.Dh, C = c.C, L = c.L;
  c.kc8.assign(c.kc.size(), 0), c.vc8.assign(c.vc.size(), 0);
  c.ks.assign(L * H * C * P, 0.0f), c.vs.assign(L * H * C * P, 0.0f);
  auto index_of = [&](bool is_key, int64_t l, int64_t h, int64_t d, int64_t slot, int64_t j) {
    return is_key ? (((l * H + h) * Dh + d) * C + slot) * P + j : (((l * H + h) * C + slot) * P + j) * Dh + d;
  };
  for (int64_t l = 0; l < L; ++l)
    for (int64_t h = 0; h < H; ++h)
      for (int64_t slot = 0; slot < C; ++slot)
        for (int64_t j = 0; j < P; ++j) {
          const int64_t at = ((l * H + h) * C + slot) * P + j;
          for (bool is_key : {true, false}) {
            const auto& x = is_key ? c.kc : c.vc;
            auto& q = is_key ? c.kc8 : c.vc8;
            auto index = [&](int64_t l, int64_t h, int64_t d, int64_t slot, int64_t j) {
              return index_of(is_key, l, h, d, slot, j);
            };
            float top = 0.0f;
            for (int64_t d = 0; d < Dh; ++d) top = std::max(top, std::fabs(x[index(l, h, d, slot, j)]));
            if (std::isnan(x[index(l, h, 0, slot, j)])) top = std::nanf("");
            (is_key ? c.ks : c.vs)[at] = top / 127.0f;
            for (int64_t d = 0; d < Dh && top > 0; ++d)
              q[index(l, h, d, slot, j)] = int8_t(std::lround(x[index(l, h, d, slot, j)] * 127.0f / top));
          }
        }
}

// Random data; the slots never selected hold NaN, so reading one poisons the output.
Case make_case(int64_t P, int64_t Dh, uint32_t seed) {
  Case c{P, 2, Dh, 2, 6, 4};
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal;
  auto fill = [&](std::vector<float>& x, size_t n, float scale) {
    x.resize(n);
    for (auto& e : x) e = normal(rng) * scale;
  };
  fill(c.q, P * c.H * Dh, 3.0f);
  fill(c.k, P * c.H * Dh, 1.0f);
  fill(c.v, P * c.H * Dh, 1.0f);
  fill(c.kc, c.L * c.H * Dh * c.C * P, 2.0f);
  fill(c.vc, c.L * c.H * c.C * P * Dh, 1.0f);
  c.slots = {4, 0, 5, 2};  // slots 1 and 3 are never selected
  const float nan = std::nanf("");
  for (int64_t l = 0; l < c.L; ++l)
    for (int64_t h = 0; h < c.H; ++h)
      for (int64_t slot : {1, 3}) {
        for (int64_t d = 0; d < Dh; ++d)
          for (int64_t j = 0; j < P; ++j) c.kc[(((l * c.H + h) * Dh + d) * c.C + slot) * P + j] = nan;
        for (int64_t j = 0; j < P * Dh; ++j) c.vc[((l * c.H + h) * c.C + slot) * P * Dh + j] = nan;
      }
  for (float x : c.kc) c.kc16.push_back(to_bf16(x));
  for (float x : c.vc) c.vc16.push_back(to_bf16(x));
  quantise(c);
  return c;
}

// A cache entry as the kernel must read it; `scale_at` is its token's scale index.
float cache_value(const Case& c, Cache kind, bool key, size_t index, size_t scale_at) {
  if (kind == Cache::kF32) return key ? c.kc[index] : c.vc[index];
  if (kind == Cache::kInt8) return float(key ? c.kc8[index] : c.vc8[index]) * (key ? c.ks : c.vs)[scale_at];
  const uint32_t bits = uint32_t(key ? c.kc16[index] : c.vc16[index]) << 16;
  float out;
  std::memcpy(&out, &bits, 4);
  return out;
}

// Head h's keys and values [own P, then the P of each of slots[:count]] of `layer`, in
// double, row-major [keys, Dh].
struct Keys {
  std::vector<double> k, v;
};
Keys gather_keys(const Case& c, Cache kind, int64_t layer, int64_t count, int64_t h) {
  const int64_t P = c.P, H = c.H, Dh = c.Dh, C = c.C;
  Keys out;
  for (int64_t j = 0; j < P; ++j)
    for (int64_t d = 0; d < Dh; ++d) {
      out.k.push_back(c.k[(j * H + h) * Dh + d]);
      out.v.push_back(c.v[(j * H + h) * Dh + d]);
    }
  for (int64_t f = 0; f < count; ++f)
    for (int64_t j = 0; j < P; ++j)
      for (int64_t d = 0; d < Dh; ++d) {
        const int64_t slot = c.slots[f], scale_at = ((layer * H + h) * C + slot) * P + j;
        out.k.push_back(cache_value(c, kind, true, (((layer * H + h) * Dh + d) * C + slot) * P + j, scale_at));
        out.v.push_back(cache_value(c, kind, false, (((layer * H + h) * C + slot) * P + j) * Dh + d, scale_at));
      }
  return out;
}

// The attention of query row i, head h in double over `keys`.
void reference(const Case& c, const Keys& keys, int64_t i, int64_t h, double* out) {
  const int64_t Dh = c.Dh, n = int64_t(keys.k.size()) / Dh;
  std::vector<double> logits(n);
  const float* q = &c.q[(i * c.H + h) * Dh];
  double top = -INFINITY, total = 0;
  for (int64_t j = 0; j < n; ++j) {
    double s = 0;
    for (int64_t d = 0; d < Dh; ++d) s += double(q[d]) * keys.k[j * Dh + d];
    logits[j] = s / std::sqrt(double(Dh));
    top = std::max(top, logits[j]);
  }
  for (int64_t d = 0; d < Dh; ++d) out[d] = 0;
  for (int64_t j = 0; j < n; ++j) {
    const double w = std::exp(logits[j] - top);
    total += w;
    for (int64_t d = 0; d < Dh; ++d) out[d] += w * keys.v[j * Dh + d];
  }
  for (int64_t d = 0; d < Dh; ++d) out[d] /= total;
}

template <typename T>
bool run_kernel(Pool& pool, const Case& c, const T* kc, const T* vc, int64_t layer, int64_t count,
                std::vector<float>& out) {
  out.assign(c.P * c.H * c.Dh, NAN);
  const bool int8 = std::is_same_v<T, int8_t>;
  const auto pb = rf::make_problem(c.q.data(), c.k.data(), c.v.data(), kc, vc, int8 ? c.ks.data() : nullptr,
                                   int8 ? c.vs.data() : nullptr, c.slots.data(), out.data(), c.P, c.H, c.Dh, c.C,
                                   layer, count, pool.num_threads());
  return rf::run(pool, pb) == rf::Status::kOk;
}

// Rows checked: all of them for small frames, else a spread that covers every tile edge.
std::vector<int64_t> rows_to_check(int64_t P) {
  std::vector<int64_t> rows;
  for (int64_t i = 0; i < P; ++i)
    if (P <= 129 || i % 37 == 0 || i % rf::TQ == 0 || (i + 1) % rf::TQ == 0 || i >= P - 9) rows.push_back(i);
  return rows;
}

int check(bool quick, bool emulated) {
  // quick (emulated or instrumented runs): head dims below one vector, not a multiple of
  // the lanes, and the full model's; frame sizes of one token, below one tile, past the
  // query tiles' edges, and two whole key chunks with a packed tail. Emulated (qemu, where
  // a P x P frame costs about 30x native) leaves out the 300-token frame: what it adds is
  // the chunk and tail logic, the same C++ on every ISA (checked by the native builds),
  // while 129 tokens still run every vector path (whole and partial query tiles, whole
  // and partial key chunks: its history makes 5 chunks and a tail).
  const std::vector<int64_t> dims =
      quick ? std::vector<int64_t>{RVGGT_QUICK_HEAD_DIMS} : std::vector<int64_t>{8, 16, 24, 32, 48, 64, 128};
  const std::vector<int64_t> sizes = emulated ? std::vector<int64_t>{1, 7, 129}
                                     : quick  ? std::vector<int64_t>{1, 7, 129, 300}
                                              : std::vector<int64_t>{1, 7, 127, 128, 129, 300, 1041};
  Pool one(1), several(3);
  std::vector<Pool*> pools{&several};
  if (!emulated) pools.insert(pools.begin(), &one);
  int passed = 0, failed = 0;
  std::vector<float> out;
  for (int64_t Dh : dims)
    for (int64_t P : sizes) {
      const Case c = make_case(P, Dh, uint32_t(Dh * 7919 + P));
      const auto rows = rows_to_check(P);
      for (Cache kind : {Cache::kF32, Cache::kBF16, Cache::kInt8})
        for (int64_t count = 0; count <= c.N; ++count) {
          const int64_t layer = count % c.L;
          std::vector<double> want(rows.size() * c.H * Dh);  // [rows, H, Dh], shared by both pools
          for (int64_t h = 0; h < c.H; ++h) {
            const Keys keys = gather_keys(c, kind, layer, count, h);
            for (size_t r = 0; r < rows.size(); ++r) reference(c, keys, rows[r], h, &want[(r * c.H + h) * Dh]);
          }
          for (Pool* pool : pools) {
            const bool ran = kind == Cache::kBF16   ? run_kernel(*pool, c, c.kc16.data(), c.vc16.data(), layer, count, out)
                             : kind == Cache::kInt8 ? run_kernel(*pool, c, c.kc8.data(), c.vc8.data(), layer, count, out)
                                                    : run_kernel(*pool, c, c.kc.data(), c.vc.data(), layer, count, out);
            double worst = ran ? 0.0 : INFINITY;
            size_t at = 0;
            for (int64_t i : rows)
              for (int64_t h = 0; h < c.H; ++h)
                for (int64_t d = 0; d < Dh; ++d, ++at) {
                  const double got = out[(i * c.H + h) * Dh + d], exp = want[at];
                  const double err = std::fabs(got - exp) / (2e-5 + 2e-5 * std::fabs(exp));
                  worst = std::isnan(got) ? INFINITY : std::max(worst, err);
                }
            if (worst <= 1.0) {
              ++passed;
            } else {
              ++failed;
              std::printf("FAILED Dh %lld P %lld %s count %lld threads %lld: error %.3g of the tolerance\n",
                          (long long)Dh, (long long)P, name(kind), (long long)count,
                          (long long)pool->num_threads(), worst);
            }
          }
        }
    }
  std::printf("isa %s lanes %d: %d passed, %d failed\n", RVGGT_ISA, rf::W, passed, failed);
  return failed ? 1 : 0;
}

int bench(int64_t P, int64_t H, int64_t Dh, int64_t N, int threads, int reps) {
  Case c{P, H, Dh, 1, N, N};
  std::mt19937 rng(0);
  std::normal_distribution<float> normal;
  for (auto* x : {&c.q, &c.k, &c.v}) x->resize(P * H * Dh);
  c.kc.resize(H * Dh * N * P);
  c.vc.resize(H * N * P * Dh);
  for (auto* x : {&c.q, &c.k, &c.v, &c.kc, &c.vc})
    for (auto& e : *x) e = normal(rng);
  for (int64_t i = 0; i < N; ++i) c.slots.push_back(int32_t(i));
  Pool pool(threads);
  std::vector<float> out;
  run_kernel(pool, c, c.kc.data(), c.vc.data(), 0, N, out);
  double best = INFINITY;
  for (int r = 0; r < reps; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    run_kernel(pool, c, c.kc.data(), c.vc.data(), 0, N, out);
    best = std::min(best, std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  const double flops = 4.0 * H * P * double(P) * (N + 1) * Dh;
  std::printf("isa %s lanes %d rows %d vecs %d acc %d: %.2f ms (%.1f GFLOP/s)\n", RVGGT_ISA, rf::W, rf::LR, rf::LV,
              rf::VA, best, flops / best / 1e6);
  return 0;
}

int main(int argc, char** argv) {
  const std::string mode = argc >= 2 ? argv[1] : "";
  const bool quick = mode == "quick" || mode == "emulated";
#ifdef RVGGT_QUICK_ONLY
  if (!quick) {
    std::fprintf(stderr, "built with RVGGT_QUICK_ONLY: only `cpu_flash_check quick` runs\n");
    return 2;
  }
#endif
  if (argc >= 8 && std::string(argv[1]) == "bench")
    return bench(std::atoll(argv[2]), std::atoll(argv[3]), std::atoll(argv[4]), std::atoll(argv[5]), std::atoi(argv[6]),
                 std::atoi(argv[7]));
  return check(quick, mode == "emulated");
}
