// C++17 test of include/failpatch.hpp, the header-only wrapper over the C ABI, against the
// real library: the handles (load, info and kernel names, dims, moves, moved-from and
// released handles), fp::Patcher::patch in f32 and bf16 (dZ = Z' - Z identical to the C
// API's in this program), fp::Policy::infer (identical to fp_policy_infer), a short
// fp::Controller run publishing to an fp::ChunkSubscriber, fp::ShmClient's refusal without
// a sidecar, the options against the C defaults, no C++ allocation on the hot paths (a
// counting operator new; valgrind replaces it), and the error paths, in the non-throwing
// form (fp::nothrow, fp::Status) and, when C++ exceptions are on, the throwing form
// (fp::Error). Built once with -fno-exceptions too: the throwing parts compile out
// (FAILPATCH_HPP_EXCEPTIONS == 0) and the rest must still pass.
//
// usage: test_cpp POLICY_DIR REB REB_WRONG_WIDTH WORKDIR   (test_policy's first four)
//   POLICY_DIR       export-test-policy --small (H=8, A=6, d=64, N=4, 6 robot dims)
//   REB              init-reb --hidden-dim 64 --expert-dim 24 --experts 3 --action-dim 6
//                    --seed 1 (matches the policy)
//   REB_WRONG_WIDTH  init-reb --hidden-dim 32 ... (does not)
//   WORKDIR          writable directory
// Exit status 0 when every check passed; each failure prints one line.
#include "failpatch.hpp"  // first: the wrapper includes what it needs
#include "check.hpp"

#include <unistd.h>

#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <string>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

// Counts the program's C++ heap allocations: the wrapper's hot paths must make none
// (libfailpatch allocates with malloc, which this does not count). Not inlined: GCC 12
// would pair the inlined free with `new` (-Wmismatched-new-delete).
static std::atomic<long> cxx_allocations{0};
[[gnu::noinline]] void *operator new(std::size_t n) {
  cxx_allocations++;
  if (void *p = std::malloc(n ? n : 1)) return p;
  std::abort();
}
[[gnu::noinline]] void operator delete(void *p) noexcept { std::free(p); }
[[gnu::noinline]] void operator delete(void *p, std::size_t) noexcept { std::free(p); }

namespace {

// Whether the counter sees allocations (not under valgrind, which replaces operator new).
bool counting_allocations() {
  static void *volatile sink;
  const long before = cxx_allocations;
  sink = ::operator new(16);
  ::operator delete(sink);
  return cxx_allocations == before + 1;
}
const bool counted = counting_allocations();
// No C++ allocation since `before` (vacuous when they cannot be counted).
bool no_allocation_since(long before) { return !counted || cxx_allocations == before; }


// An fp::Status (or fp_status) with the code `want`.
void check_code(const fp::Status &got, fp_status want, const char *call, int line) {
  checks++;
  if (got.code() == want) return;
  failures++;
  std::fprintf(stderr, "FAIL %s:%d: %s gave %s, expected %s (%s)\n", __FILE__, line, call,
               got.name(), fp::status_name(want), got.message());
}
#define CHECK_CODE(call, want) check_code((call), (want), #call, __LINE__)
#define CHECK_OK(call) check_code((call), FP_STATUS_OK, #call, __LINE__)
#define CHECK_C(call, want) check_code(fp::Status(call), (want), #call, __LINE__)

#if FAILPATCH_HPP_EXCEPTIONS
// `body` throws an fp::Error with status `want` (and a message).
template <class F>
void check_throws(F &&body, fp_status want, const char *what, int line,
                  const char *message_part = nullptr) {
  checks++;
  try {
    body();
  } catch (const fp::Error &e) {
    const bool ok = e.status() == want && e.what()[0] != '\0' &&
                    (!message_part || std::strstr(e.what(), message_part) != nullptr);
    if (!ok) {
      failures++;
      std::fprintf(stderr, "FAIL %s:%d: %s threw %s (%s), expected %s%s%s\n", __FILE__, line, what,
                   fp::status_name(e.status()), e.what(), fp::status_name(want),
                   message_part ? " mentioning " : "", message_part ? message_part : "");
    }
    return;
  } catch (...) {
    failures++;
    std::fprintf(stderr, "FAIL %s:%d: %s threw something other than fp::Error\n", __FILE__, line,
                 what);
    return;
  }
  failures++;
  std::fprintf(stderr, "FAIL %s:%d: %s did not throw\n", __FILE__, line, what);
}
// CHECK_THROWS(statement, status, part of the message or nullptr)
#define CHECK_THROWS(stmt, want, part) check_throws([&] { stmt; }, (want), #stmt, __LINE__, (part))
#endif

constexpr size_t H = 8, A = 6, D = 64, DE = 24, K = 3, N = 4, R = 6, IMG = 3 * 32 * 32, L = 5;
constexpr float kSentinel = -12345.0f;

// Every handle is move-only, and moving never throws.
template <class T>
constexpr bool move_only =
    !std::is_copy_constructible_v<T> && !std::is_copy_assignable_v<T> &&
    std::is_nothrow_move_constructible_v<T> && std::is_nothrow_move_assignable_v<T> &&
    std::is_nothrow_default_constructible_v<T>;
static_assert(move_only<fp::Reb> && move_only<fp::Patcher> && move_only<fp::Policy> &&
                  move_only<fp::Controller> && move_only<fp::ShmClient> &&
                  move_only<fp::ChunkSubscriber>,
              "fp handles are move-only");
static_assert(sizeof(fp::Span<float>) == sizeof(float *) + sizeof(size_t),
              "a pointer and a length");
static_assert(std::is_convertible_v<std::vector<float> &, fp::Span<const float>> &&
                  !std::is_convertible_v<const std::vector<float> &, fp::Span<float>>,
              "Span keeps const");

bool all_sentinel(const std::vector<float> &v) {
  for (float x : v)
    if (std::memcmp(&x, &kSentinel, sizeof x) != 0) return false;
  return true;
}

std::vector<float> make_hidden(size_t rows, size_t dim) {
  std::vector<float> h(rows * dim);
  for (size_t i = 0; i < h.size(); i++) h[i] = float(int((i * 7) % 13) - 6) / 10.0f;
  return h;
}

// The observation of the small test policy (as test_policy.cpp), as wrapper tensors.
struct Observation {
  std::vector<float> image = std::vector<float>(IMG);
  std::array<uint8_t, 1> image_mask = {1};
  std::array<int64_t, L> tokens = {1, 17, 42, 255, 3};
  std::array<uint8_t, L> lang_mask = {1, 1, 1, 1, 0};
  int64_t image_shape[4] = {1, 3, 32, 32};
  int64_t mask_shape[1] = {1};
  int64_t lang_shape[2] = {1, int64_t(L)};

  explicit Observation(float phase = 0.0f) {
    for (size_t i = 0; i < IMG; i++) image[i] = 0.5f * std::sin(0.01f * i + phase);
  }
  std::array<fp::Tensor, 4> tensors() const {
    return {{
        fp::tensor("image_0", image, image_shape),
        fp::tensor("image_0_mask", image_mask, mask_shape),
        fp::tensor("lang_tokens", tokens, lang_shape),
        fp::tensor("lang_mask", lang_mask, lang_shape),
    }};
  }
};

// What one patch wrote.
struct Patched {
  std::vector<float> action = std::vector<float>(H * A, kSentinel);
  std::vector<float> hidden = std::vector<float>(H * D, kSentinel);
  fp_patch_info info{};
};

std::vector<float> delta(const std::vector<float> &patched, const std::vector<float> &hidden) {
  std::vector<float> dz(hidden.size());
  for (size_t i = 0; i < dz.size(); i++) dz[i] = patched[i] - hidden[i];
  return dz;
}

bool same_bits(const std::vector<float> &a, const std::vector<float> &b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0;
}

double norm(const std::vector<float> &v) {
  double s = 0;
  for (float x : v) s += double(x) * x;
  return std::sqrt(s);
}

void test_version() {
  CHECK_OK(fp::check_abi(fp::nothrow));
  CHECK(fp::abi_compatible(), "fp_abi_version() %u", fp_abi_version());
  CHECK(std::strcmp(fp::version(), fp_version()) == 0, "version %s", fp::version());
  const fp::Status ok;
  CHECK(ok.ok() && bool(ok) && ok.message()[0] == '\0' &&
            std::strcmp(ok.name(), "FP_STATUS_OK") == 0,
        "a default Status is OK");
  CHECK(std::strcmp(fp::status_name(FP_STATUS_PERMISSION), "FP_STATUS_PERMISSION") == 0, "%s",
        fp::status_name(FP_STATUS_PERMISSION));
  CHECK(std::strcmp(fp::status_name(FP_STATUS_BUSY), "FP_STATUS_BUSY") == 0, "%s",
        fp::status_name(FP_STATUS_BUSY));
  CHECK(std::strcmp(fp_status_name(-1), "FP_STATUS_(unknown)") == 0 &&
            std::strcmp(fp_status_name(1000), "FP_STATUS_(unknown)") == 0,
        "an undefined status value has a name too");
#if FAILPATCH_HPP_EXCEPTIONS
  fp::check_abi();  // does not throw
#endif
}

void test_options() {
  const fp_patcher_options cp = fp_patcher_options_default();
  const fp::PatcherOptions po;
  CHECK(po.raw().struct_size == sizeof(fp_patcher_options) && po.raw().max_rows == cp.max_rows &&
            po.raw().precision == cp.precision && po.raw().route_mode == cp.route_mode &&
            po.raw().expert == cp.expert && po.raw().max_patch_norm == cp.max_patch_norm,
        "PatcherOptions() is not fp_patcher_options_default()");
  fp::PatcherOptions set;
  set.max_rows(7).precision(fp::Precision::BF16).route_expert(2).max_patch_norm(0.5f);
  CHECK(set.raw().max_rows == 7 && set.raw().precision == FP_PRECISION_BF16 &&
            set.raw().route_mode == FP_ROUTE_EXPERT && set.raw().expert == 2 &&
            set.raw().max_patch_norm == 0.5f,
        "PatcherOptions setters");
  set.route_null();
  CHECK(set.raw().route_mode == FP_ROUTE_NULL && set.raw().expert == 0, "route_null");
  CHECK(po.raw().threads == 1 && po.raw().worker_cpu == -1 && po.raw().worker_spin_us == 200,
        "thread defaults");
  set.threads(2, 3).worker_fifo_priority(5).worker_spin_us(7);
  CHECK(set.raw().threads == 2 && set.raw().worker_cpu == 3 &&
            set.raw().worker_fifo_priority == 5 && set.raw().worker_spin_us == 7,
        "thread setters");

  const fp_controller_options cc = fp_controller_options_default();
  fp::ControllerOptions co;
  CHECK(co.raw().struct_size == sizeof(fp_controller_options) && co.raw().n_exec == cc.n_exec &&
            co.raw().lead == cc.lead && co.raw().blend == cc.blend && co.raw().seed == cc.seed &&
            co.raw().backend == cc.backend && co.raw().worker_cpu == -1 &&
            co.raw().worker_priority == 0 && !co.raw().lock_memory && !co.raw().plugin &&
            !co.raw().chunk_service && !co.c_struct().patcher,
        "ControllerOptions() is not fp_controller_options_default()");
  co.n_exec(6).lead_auto().blend(true).seed(9).worker_cpu(0).worker_priority(10).lock_memory(true)
      .chunk_service("svc").patcher(fp::PatcherOptions().precision(fp::Precision::BF16));
  const fp_controller_options c1 = co.c_struct();
  CHECK(c1.n_exec == 6 && c1.lead == FP_LEAD_AUTO && c1.blend && c1.seed == 9 &&
            c1.worker_cpu == 0 && c1.worker_priority == 10 && c1.lock_memory &&
            std::strcmp(c1.chunk_service, "svc") == 0 && c1.patcher &&
            c1.patcher->precision == FP_PRECISION_BF16 &&
            c1.patcher->struct_size == sizeof(fp_patcher_options),
        "ControllerOptions setters");
  // A copy's C struct points at the copy's patcher options, not the original's.
  const fp::ControllerOptions copy = co;
  const fp_controller_options c2 = copy.c_struct();
  CHECK(c2.patcher && c2.patcher != c1.patcher && c2.patcher->precision == FP_PRECISION_BF16,
        "copied ControllerOptions");
  co.lead(3);
  CHECK(co.raw().lead == 3, "lead %zu", co.raw().lead);

  const fp_policy_options cpo = fp_policy_options_default();
  fp::PolicyOptions pol;
  CHECK(pol.raw().struct_size == cpo.struct_size && pol.raw().backend == FP_BACKEND_TRACT &&
            !pol.raw().plugin,
        "PolicyOptions() is not fp_policy_options_default()");
  pol.plugin("x.so");
  CHECK(pol.raw().backend == FP_BACKEND_PLUGIN && std::strcmp(pol.raw().plugin, "x.so") == 0,
        "PolicyOptions::plugin");
}

// fp::Reb, fp::Patcher: info, patches identical to the C API's, errors, moves.
void test_reb_and_patch(const std::string &reb_path, const std::string &workdir) {
  fp::Reb reb;
  CHECK(!reb && reb.get() == nullptr, "a default Reb is empty");
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), reb));
  CHECK(bool(reb), "load left the Reb empty");
  if (!reb) return;

  // Load errors: the code, the message, and an untouched out handle.
  const std::string missing = workdir + "/no-such-reb.safetensors";
  fp::Reb bad;
  const fp::Status io = fp::Reb::load(fp::nothrow, missing.c_str(), bad);
  CHECK_CODE(io, FP_STATUS_IO);
  CHECK(std::strstr(io.message(), "no-such-reb") != nullptr, "message %s", io.message());
  CHECK(std::strcmp(io.name(), "FP_STATUS_IO") == 0 && !io && !bad, "%s", io.name());
  const std::string garbage = workdir + "/cpp-garbage.safetensors";
  if (FILE *f = std::fopen(garbage.c_str(), "wb")) {
    std::fputs("this is not a safetensors file, but it is long enough to have a header", f);
    std::fclose(f);
  }
  CHECK_CODE(fp::Reb::load(fp::nothrow, garbage.c_str(), bad), FP_STATUS_INVALID_FORMAT);
  CHECK_CODE(fp::Reb::load(fp::nothrow, nullptr, bad), FP_STATUS_NULL_POINTER);
  CHECK(!bad, "a failed load filled the Reb");
  fp::Reb kept;
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), kept));
  fp_reb *const before = kept.get();
  CHECK_CODE(fp::Reb::load(fp::nothrow, missing.c_str(), kept), FP_STATUS_IO);
  CHECK(kept.get() == before, "a failed load replaced a loaded Reb");

  // Info and dims, against the C calls.
  fp::RebInfo info{};
  CHECK_OK(reb.info(fp::nothrow, info));
  struct fp_reb_info c_info;
  std::memset(&c_info, 0, sizeof c_info);
  c_info.struct_size = sizeof c_info;
  CHECK_C(fp_reb_info(reb.get(), &c_info), FP_STATUS_OK);
  CHECK(info.struct_size == sizeof info && info.dims.hidden_dim == D &&
            info.dims.expert_dim == DE && info.dims.num_experts == K && info.dims.action_dim == A &&
            info.has_action_proj && info.stored_dtype == c_info.stored_dtype,
        "info: struct_size %zu, dims %zu %zu %zu %zu", info.struct_size, info.dims.hidden_dim,
        info.dims.expert_dim, info.dims.num_experts, info.dims.action_dim);
  CHECK(info.kernel && info.bf16_kernel && info.kernel[0] && info.bf16_kernel[0] &&
            std::strcmp(info.kernel, c_info.kernel) == 0 &&
            std::strcmp(info.bf16_kernel, c_info.bf16_kernel) == 0,
        "kernels %s, %s", info.kernel ? info.kernel : "(null)",
        info.bf16_kernel ? info.bf16_kernel : "(null)");
  fp::RebDims dims{};
  CHECK_OK(reb.dims(fp::nothrow, dims));
  CHECK(std::memcmp(&dims, &info.dims, sizeof dims) == 0, "dims() != info().dims");
  std::printf("test_cpp: kernels %s (f32), %s (bf16)\n", info.kernel, info.bf16_kernel);

  // Patches: the wrapper and the C API on the same fp_reb give identical dZ, v and routes,
  // for Top-1 and a forced expert (a non-zero dZ) in f32, and the forced expert in bf16.
  const std::vector<float> hidden = make_hidden(H, D);
  struct Case {
    const char *name;
    fp::PatcherOptions options;
  };
  const Case cases[] = {
      {"f32 Top-1", fp::PatcherOptions().max_rows(H)},
      {"f32 expert 1", fp::PatcherOptions().max_rows(H).route_expert(1)},
      {"bf16 expert 1",
       fp::PatcherOptions().max_rows(H).route_expert(1).precision(fp::Precision::BF16)},
  };
  std::vector<float> dz_f32;
  for (const Case &c : cases) {
    fp::Patcher patcher;
    CHECK_OK(fp::Patcher::create(fp::nothrow, reb, c.options, patcher));
    fp_patcher *raw = nullptr;
    CHECK_C(fp_patcher_new_with_options(reb.get(), &c.options.raw(), &raw), FP_STATUS_OK);
    Patched w, r;
    CHECK_OK(patcher.patch(fp::nothrow, hidden, H, D, w.action, w.hidden, &w.info));
    CHECK_C(fp_patcher_patch(raw, hidden.data(), H, D, r.action.data(), r.action.size(),
                             r.hidden.data(), r.hidden.size(), &r.info),
            FP_STATUS_OK);
    fp_patcher_free(raw);
    const std::vector<float> dz = delta(w.hidden, hidden);
    CHECK(same_bits(dz, delta(r.hidden, hidden)) && same_bits(w.action, r.action),
          "%s: the wrapper's dZ or v differ from the C API's", c.name);
    CHECK(std::memcmp(&w.info, &r.info, sizeof w.info) == 0 && w.info.num_routes == K + 1,
          "%s: route %u vs %u", c.name, w.info.route, r.info.route);
    if (c.options.raw().route_mode == FP_ROUTE_EXPERT) {
      CHECK(w.info.route == 1 && norm(dz) > 0, "%s: route %u, |dZ| %g", c.name, w.info.route,
            norm(dz));
      if (c.options.raw().precision == FP_PRECISION_F32) {
        dz_f32 = dz;
      } else {
        std::vector<float> diff(dz.size());
        for (size_t i = 0; i < dz.size(); i++) diff[i] = dz[i] - dz_f32[i];
        const double rel = norm(diff) / norm(dz_f32);
        CHECK(rel < 1e-2, "bf16 dZ is %g (relative) off f32's", rel);
        std::printf("test_cpp: bf16 dZ == C API's, %.2e (relative) off f32's\n", rel);
      }
    }
    // Only v, only Z' (an empty Span is "not wanted").
    Patched only_v, only_z;
    CHECK_OK(patcher.patch(fp::nothrow, hidden, H, D, only_v.action));
    CHECK_OK(patcher.patch(fp::nothrow, hidden, H, D, {}, only_z.hidden));
    CHECK(same_bits(only_v.action, w.action) && all_sentinel(only_v.hidden) &&
              same_bits(only_z.hidden, w.hidden) && all_sentinel(only_z.action),
          "%s: optional outputs", c.name);
  }

  // Patch errors leave the outputs untouched.
  fp::Patcher patcher;
  CHECK_OK(fp::Patcher::create(fp::nothrow, reb, fp::PatcherOptions().max_rows(H), patcher));
  {
    // The hot path allocates nothing in the wrapper, served or refused (fp::Status only).
    Patched o;
    const std::vector<float> narrow = make_hidden(H, 32);
    const long before = cxx_allocations;
    for (int i = 0; i < 10; i++) {
      CHECK_OK(patcher.patch(fp::nothrow, hidden, H, D, o.action, o.hidden, &o.info));
      CHECK_CODE(patcher.patch(fp::nothrow, narrow, H, 32, o.action), FP_STATUS_SHAPE_MISMATCH);
      CHECK_CODE(patcher.patch(fp::nothrow, narrow, H, D, o.action), FP_STATUS_SHAPE_MISMATCH);
    }
    CHECK(no_allocation_since(before), "fp::Patcher::patch made %ld C++ allocations",
          cxx_allocations - before);
  }
  {
    Patched o;
    const std::vector<float> narrow = make_hidden(H, 32);
    const fp::Status width = patcher.patch(fp::nothrow, narrow, H, 32, o.action, o.hidden);
    CHECK_CODE(width, FP_STATUS_SHAPE_MISMATCH);
    CHECK(width.message()[0] != '\0', "no message for a wrong width");
    // hidden.size() != rows * dim: refused by the wrapper, which says why.
    const fp::Status size = patcher.patch(fp::nothrow, narrow, H, D, o.action, o.hidden);
    CHECK_CODE(size, FP_STATUS_SHAPE_MISMATCH);
    CHECK(std::strstr(size.message(), "rows * dim") != nullptr, "message %s", size.message());
    const std::vector<float> tall = make_hidden(H + 1, D);
    CHECK(!patcher.patch(fp::nothrow, tall, H + 1, D, {}, {}).ok(), "rows above max_rows");
    CHECK_CODE(patcher.patch(fp::nothrow, hidden, H, D,
                             fp::Span<float>(o.action.data(), o.action.size() - 1)),
               FP_STATUS_SHAPE_MISMATCH);
    CHECK(all_sentinel(o.action) && all_sentinel(o.hidden), "a failed patch wrote outputs");
    fp::Patcher empty;
    CHECK_CODE(empty.patch(fp::nothrow, hidden, H, D, o.action), FP_STATUS_NULL_POINTER);
  }
  // Invalid options: refused, the out handle stays empty.
  fp::PatcherOptions invalid;
  invalid.raw().precision = 7;
  fp::Patcher refused;
  CHECK_CODE(fp::Patcher::create(fp::nothrow, reb, invalid, refused), FP_STATUS_INVALID_ARGUMENT);
  CHECK_CODE(
      fp::Patcher::create(fp::nothrow, reb, fp::PatcherOptions().route_expert(K + 1), refused),
      FP_STATUS_INVALID_ARGUMENT);
  CHECK_CODE(fp::Patcher::create(fp::nothrow, fp::Reb(), refused), FP_STATUS_NULL_POINTER);
  // d_e = 24 is one shard of 32 columns: two threads cannot split it.
  CHECK_CODE(fp::Patcher::create(fp::nothrow, reb, fp::PatcherOptions().threads(2), refused),
             FP_STATUS_INVALID_ARGUMENT);
  CHECK(!refused, "a failed create filled the Patcher");
  CHECK_CODE(patcher.wake_workers(fp::nothrow), FP_STATUS_OK);

  // Moves: the moved-from handle is empty (its destructor frees nothing: the sanitizers
  // and valgrind would see a double free); move-assignment frees the old handle.
  fp_reb *const raw = reb.get();
  fp::Reb moved(std::move(reb));
  CHECK(!reb && reb.get() == nullptr && moved.get() == raw, "move construction");
  fp::Reb target;
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), target));
  target = std::move(moved);  // frees target's own REB
  CHECK(!moved && target.get() == raw, "move assignment");
  fp::Patcher p2 = std::move(patcher);
  CHECK(!patcher && bool(p2), "Patcher move");
  CHECK_CODE(patcher.patch(fp::nothrow, hidden, H, D, {}, {}), FP_STATUS_NULL_POINTER);
  // A patcher keeps its REB alive: drop every fp::Reb, patch again.
  fp::Patcher survivor;
  CHECK_OK(fp::Patcher::create(fp::nothrow, target, fp::PatcherOptions().max_rows(H), survivor));
  { fp::Reb gone = std::move(target); }
  Patched after;
  CHECK_OK(survivor.patch(fp::nothrow, hidden, H, D, after.action, after.hidden, &after.info));
  // release(): the caller frees.
  fp::Reb released;
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), released));
  fp_reb *const own = released.release();
  CHECK(own && !released, "release");
  fp_reb_free(own);
  fp::Reb adopted(nullptr);
  CHECK(!adopted, "adopting NULL");

#if FAILPATCH_HPP_EXCEPTIONS
  // The throwing form: the same results, fp::Error on failure.
  CHECK_THROWS(fp::Reb::load(missing), FP_STATUS_IO, "no-such-reb");
  CHECK_THROWS(fp::Reb::load(garbage.c_str()), FP_STATUS_INVALID_FORMAT, nullptr);
  try {
    (void)fp::Reb::load(missing);
  } catch (const std::runtime_error &e) {  // fp::Error is a std::runtime_error
    CHECK(std::strstr(e.what(), "no-such-reb") != nullptr, "what() %s", e.what());
  }
  const fp::Reb t = fp::Reb::load(reb_path);
  const fp::RebInfo ti = t.info();
  CHECK(ti.struct_size == sizeof ti && std::strcmp(ti.kernel, info.kernel) == 0 &&
            std::strcmp(ti.bf16_kernel, info.bf16_kernel) == 0 && t.dims().hidden_dim == D,
        "throwing info()/dims()");
  fp::Patcher tp = fp::Patcher::create(t, fp::PatcherOptions().max_rows(H).route_expert(1));
  Patched thrown;
  const fp::PatchInfo pi = tp.patch(hidden, H, D, thrown.action, thrown.hidden);
  CHECK(pi.route == 1 && same_bits(delta(thrown.hidden, hidden), dz_f32), "throwing patch");
  Patched untouched;
  const std::vector<float> narrow = make_hidden(H, 32);
  CHECK_THROWS(tp.patch(narrow, H, 32, untouched.action), FP_STATUS_SHAPE_MISMATCH, nullptr);
  CHECK_THROWS(tp.patch(narrow, H, D, untouched.action), FP_STATUS_SHAPE_MISMATCH, "rows * dim");
  CHECK(all_sentinel(untouched.action), "a throwing patch wrote outputs");
  CHECK_THROWS(fp::Patcher::create(t, invalid), FP_STATUS_INVALID_ARGUMENT, "precision");
#endif
}

// fp::Policy::infer against fp_policy_infer on the same handle.
void test_policy(const std::string &dir, const std::string &reb_path,
                 const std::string &wrong_path, const std::string &workdir) {
  fp::Policy policy;
  CHECK_OK(fp::Policy::load(fp::nothrow, dir.c_str(), policy));
  if (!policy) return;
  fp::PolicyDims d{};
  CHECK_OK(policy.dims(fp::nothrow, d));
  CHECK(d.horizon == H && d.action_dim == A && d.hidden_dim == D && d.num_steps == N &&
            d.robot_dims == R && d.num_inputs == 4,
        "dims H %zu A %zu d %zu N %zu", d.horizon, d.action_dim, d.hidden_dim, d.num_steps);
  fp::Policy missing;
  CHECK_CODE(fp::Policy::load(fp::nothrow, (workdir + "/no-such-policy").c_str(), missing),
             FP_STATUS_IO);
  CHECK(!missing, "a failed load filled the Policy");

  fp::Reb reb, wrong;
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), reb));
  CHECK_OK(fp::Reb::load(fp::nothrow, wrong_path.c_str(), wrong));
  fp::Patcher patcher, wrong_patcher;
  CHECK_OK(fp::Patcher::create(fp::nothrow, reb, fp::PatcherOptions().max_rows(H), patcher));
  CHECK_OK(
      fp::Patcher::create(fp::nothrow, wrong, fp::PatcherOptions().max_rows(H), wrong_patcher));

  Observation obs;
  const auto inputs = obs.tensors();
  // fp::tensor builds what a C caller writes by hand.
  const fp_tensor by_hand = {"image_0", FP_DTYPE_F32, obs.image_shape, 4, obs.image.data(),
                             IMG * sizeof(float)};
  CHECK(inputs[0].name == by_hand.name && inputs[0].dtype == by_hand.dtype &&
            inputs[0].shape == by_hand.shape && inputs[0].rank == by_hand.rank &&
            inputs[0].data == by_hand.data && inputs[0].byte_len == by_hand.byte_len &&
            inputs[1].dtype == FP_DTYPE_BOOL &&
            inputs[1].byte_len == 1 && inputs[2].dtype == FP_DTYPE_I64 &&
            inputs[2].byte_len == L * 8 && inputs[3].rank == 2,
        "fp::tensor");

  std::vector<float> noise(H * A);
  for (size_t i = 0; i < noise.size(); i++) noise[i] = std::cos(0.37f * float(i)) * 0.8f;
  for (fp::Patcher *p : {static_cast<fp::Patcher *>(nullptr), &patcher}) {
    for (bool given : {false, true}) {
      std::vector<float> wa(H * R, kSentinel), ca(H * R, kSentinel);
      std::vector<uint32_t> wr(N, 99), cr(N, 99);
      const fp::Span<const float> nz =
          given ? fp::Span<const float>(noise) : fp::Span<const float>();
      CHECK_OK(policy.infer(fp::nothrow, inputs, nz, 7, p, wa, wr));
      CHECK_C(fp_policy_infer(policy.get(), inputs.data(), inputs.size(),
                              given ? noise.data() : nullptr, given ? noise.size() : 0, 7,
                              p ? p->get() : nullptr, ca.data(), ca.size(), cr.data(), cr.size()),
              FP_STATUS_OK);
      CHECK(same_bits(wa, ca) && wr == cr, "infer (patcher %d, noise %d) differs from the C API's",
            p != nullptr, given);
      for (uint32_t r : wr) CHECK(r <= K, "route %u", r);
    }
  }
  {
    std::vector<float> actions(H * R, kSentinel);
    CHECK_OK(policy.infer(fp::nothrow, inputs, {}, 7, &patcher, actions));  // no routes
    CHECK_CODE(policy.infer(fp::nothrow, inputs, {}, 7, &wrong_patcher, actions),
               FP_STATUS_SHAPE_MISMATCH);  // a REB of width 32
    std::vector<float> short_actions(H * R - 1, kSentinel);
    CHECK_CODE(policy.infer(fp::nothrow, inputs, {}, 7, nullptr, short_actions),
               FP_STATUS_SHAPE_MISMATCH);
    CHECK(all_sentinel(short_actions), "a failed infer wrote actions");
    CHECK_CODE(policy.infer(fp::nothrow, fp::Span<const fp::Tensor>(inputs.data(), 3), {}, 7,
                            nullptr, actions),
               FP_STATUS_INVALID_ARGUMENT);
  }

#if FAILPATCH_HPP_EXCEPTIONS
  fp::Policy tp = fp::Policy::load(dir);
  CHECK(tp.dims().horizon == H, "throwing dims()");
  std::vector<float> ta(H * R), na(H * R);
  std::vector<uint32_t> tr(N), nr(N);
  tp.infer(inputs, noise, 0, &patcher, ta, tr);
  CHECK_OK(policy.infer(fp::nothrow, inputs, noise, 0, &patcher, na, nr));
  CHECK(same_bits(ta, na) && tr == nr, "throwing infer");
  CHECK_THROWS(tp.infer(inputs, {}, 7, &wrong_patcher, ta), FP_STATUS_SHAPE_MISMATCH, nullptr);
  CHECK_THROWS(fp::Policy::load(workdir + "/no-such-policy"), FP_STATUS_IO, "no-such-policy");
#endif
}

// A short fp::Controller run (bf16 patcher, FP_LEAD_AUTO) publishing its chunks to an
// fp::ChunkSubscriber, and fp::ShmClient without a sidecar.
void test_controller_and_shm(const std::string &dir, const std::string &reb_path,
                             const std::string &wrong_path) {
  const std::string base = "failpatch-test-cpp-" + std::to_string(getpid());
  const std::string chunks = base + "/actions", nobody = base + "/patch";

  fp::ShmClient client;
  CHECK_CODE(fp::ShmClient::open(fp::nothrow, nobody.c_str(), H, D, client), FP_STATUS_UNAVAILABLE);
  CHECK(!client && client.dim() == 0, "a failed open filled the ShmClient");
  fp::Span<float> z;
  CHECK_CODE(client.loan(fp::nothrow, H, z), FP_STATUS_NULL_POINTER);
  CHECK(z.empty(), "a failed loan gave a buffer");

  fp::ChunkSubscriber subscriber;
  CHECK_OK(fp::ChunkSubscriber::open(fp::nothrow, chunks.c_str(), subscriber));
  std::vector<float> chunk(H * R, kSentinel);
  fp::ActionChunk header{};
  CHECK_CODE(subscriber.receive(fp::nothrow, 0, chunk, header), FP_STATUS_TIMEOUT);

  fp::Reb reb, wrong;
  CHECK_OK(fp::Reb::load(fp::nothrow, reb_path.c_str(), reb));
  CHECK_OK(fp::Reb::load(fp::nothrow, wrong_path.c_str(), wrong));
  fp::Controller c;
  CHECK_CODE(fp::Controller::create(fp::nothrow, dir.c_str(), &wrong, fp::ControllerOptions(), c),
             FP_STATUS_SHAPE_MISMATCH);
  CHECK_CODE(fp::Controller::create(fp::nothrow, dir.c_str(), &reb,
                                    fp::ControllerOptions().n_exec(6).lead(6), c),
             FP_STATUS_INVALID_ARGUMENT);
  fp::PatcherOptions bad_patcher;
  bad_patcher.raw().precision = 7;
  CHECK_CODE(fp::Controller::create(fp::nothrow, dir.c_str(), &reb,
                                    fp::ControllerOptions().patcher(bad_patcher), c),
             FP_STATUS_INVALID_ARGUMENT);
  CHECK(!c, "a failed create filled the Controller");
#if FAILPATCH_HPP_EXCEPTIONS
  CHECK_THROWS(fp::Controller::create(dir, &wrong), FP_STATUS_SHAPE_MISMATCH, nullptr);
  CHECK_THROWS(fp::ShmClient::open(nobody.c_str(), H, D), FP_STATUS_UNAVAILABLE, nullptr);
  CHECK(!subscriber.receive(0, chunk, header), "a throwing receive of nothing is false");
#endif

  fp::ControllerOptions options;
  options.n_exec(6).lead_auto().seed(3).chunk_service(chunks.c_str());
  options.patcher(fp::PatcherOptions().precision(fp::Precision::BF16));
  CHECK_OK(fp::Controller::create(fp::nothrow, dir.c_str(), &reb, options, c));
  { fp::Reb gone = std::move(reb); }  // the controller keeps its own reference
  if (!c) return;

  Observation obs;
  const auto inputs = obs.tensors();
  std::vector<float> action(R, kSentinel);
  fp_tick_status ts = FP_TICK_HELD;
  CHECK_OK(c.tick(fp::nothrow, action, ts));
  CHECK(ts == FP_TICK_NOT_READY && all_sentinel(action), "tick before an observation: %d", int(ts));
  CHECK_CODE(c.tick(fp::nothrow, fp::Span<float>(action.data(), R - 1), ts),
             FP_STATUS_SHAPE_MISMATCH);
  CHECK_CODE(c.push_observation(fp::nothrow, fp::Span<const fp::Tensor>(inputs.data(), 3)),
             FP_STATUS_INVALID_ARGUMENT);
  // The refused push requested nothing: there is nothing to wait for.
  CHECK_CODE(c.wait_ready(fp::nothrow, 1000), FP_STATUS_TIMEOUT);
#if FAILPATCH_HPP_EXCEPTIONS
  CHECK(!c.wait_ready(1000), "a throwing wait for nothing is false");
#endif

  // Tick (2 ms period) until the controller has switched to its third chunk.
  fp::ControllerStats st{};
  uint64_t ticks = 1, fresh = 0;
  const long before = cxx_allocations;
  const auto start = std::chrono::steady_clock::now();
  while (st.chunks < 3 && std::chrono::steady_clock::now() - start < std::chrono::seconds(120)) {
#if FAILPATCH_HPP_EXCEPTIONS
    if (ticks % 2) {  // every other tick through the throwing form
      c.push_observation(inputs);
      ts = c.tick(action);
      st = c.stats();
    } else
#endif
    {
      CHECK_OK(c.push_observation(fp::nothrow, inputs));
      CHECK_OK(c.tick(fp::nothrow, action, ts));
      CHECK_OK(c.stats(fp::nothrow, st));
    }
    ticks++;
    if (ts == FP_TICK_OK) fresh++;
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  CHECK(no_allocation_since(before), "push_observation/tick/stats made %ld C++ allocations",
        cxx_allocations - before);
  CHECK(st.struct_size == sizeof st && st.chunks >= 3 && st.errors == 0 && st.ticks == ticks,
        "stats: struct_size %zu, chunks %llu, errors %llu, ticks %llu of %llu", st.struct_size,
        (unsigned long long)st.chunks, (unsigned long long)st.errors,
        (unsigned long long)st.ticks, (unsigned long long)ticks);
  CHECK(st.lead >= 1 && st.lead <= 5 && fresh > 0, "auto lead %zu, %llu fresh ticks", st.lead,
        (unsigned long long)fresh);
  for (float x : action) CHECK(std::isfinite(x), "action %g", x);

  // The controller published its chunks: the subscriber (open before it) has them.
  uint64_t received = 0;
  fp::Status got;
  const long before_receive = cxx_allocations;
  while ((got = subscriber.receive(fp::nothrow, received ? 0 : 5'000'000'000ull, chunk, header)))
    received++;
  CHECK(no_allocation_since(before_receive), "receive made %ld C++ allocations",
        cxx_allocations - before_receive);
  CHECK_CODE(got, FP_STATUS_TIMEOUT);
  CHECK(received >= 1 && header.rows == H && header.action_dim == R && header.n_exec == 6,
        "%llu chunks received, rows %u, action_dim %u, n_exec %u", (unsigned long long)received,
        header.rows, header.action_dim, header.n_exec);
  for (float x : chunk) CHECK(std::isfinite(x), "chunk action %g", x);
  std::printf(
      "test_cpp: controller (bf16, auto lead %zu): %llu ticks, %llu chunks, %llu received\n",
      st.lead, (unsigned long long)st.ticks, (unsigned long long)st.chunks,
      (unsigned long long)received);

  fp::Controller moved = std::move(c);
  CHECK(!c && bool(moved), "Controller move");
  CHECK_CODE(c.stats(fp::nothrow, st), FP_STATUS_NULL_POINTER);
}

// fp::RawObservation on the raw-input policy tests/c_abi.rs writes to WORKDIR/raw: the
// wrapper's infer_raw equals fp_policy_infer_raw bit for bit, and a controller takes it.
void test_raw(const std::string &workdir) {
  const std::string dir = workdir + "/raw";
  std::vector<uint8_t> frame;
  std::vector<float> state;
  std::string task, shape;
  auto slurp = [](const std::string &path) {
    std::string text;
    if (FILE *f = std::fopen(path.c_str(), "rb")) {
      char buf[4096];
      size_t n;
      while ((n = std::fread(buf, 1, sizeof buf, f)) > 0) text.append(buf, n);
      std::fclose(f);
    }
    return text;
  };
  const std::string fb = slurp(workdir + "/raw_frame.bin"), sb = slurp(workdir + "/raw_state.bin");
  frame.assign(fb.begin(), fb.end());
  state.resize(sb.size() / sizeof(float));
  if (!state.empty()) std::memcpy(state.data(), sb.data(), state.size() * sizeof(float));
  task = slurp(workdir + "/raw_task.txt");
  shape = slurp(workdir + "/raw_shape.txt");
  char camera[128] = {0};
  size_t h = 0, w = 0;
  CHECK(std::sscanf(shape.c_str(), "%127s %zu %zu", camera, &h, &w) == 3 && frame.size() == h * w * 3,
        "raw inputs in %s", workdir.c_str());
  if (frame.size() != h * w * 3 || frame.empty()) return;

  fp::RawObservation raw;
  CHECK_OK(fp::RawObservation::create(fp::nothrow, dir.c_str(), raw));
  fp::Policy policy;
  CHECK_OK(fp::Policy::load(fp::nothrow, dir.c_str(), policy));
  if (!raw || !policy) return;
  CHECK_OK(raw.set_image(fp::nothrow, camera, frame, h, w));
  CHECK_CODE(raw.set_image(fp::nothrow, camera, frame, h, w + 1), FP_STATUS_SHAPE_MISMATCH);
  CHECK_OK(raw.set_state(fp::nothrow, state));
  CHECK_OK(raw.set_task(fp::nothrow, task.c_str()));
  CHECK_OK(raw.check(fp::nothrow));
  std::vector<float> wa(H * R, kSentinel), ca(H * R, kSentinel);
  CHECK_OK(policy.infer_raw(fp::nothrow, raw, {}, 11, nullptr, wa));
  CHECK_C(fp_policy_infer_raw(policy.get(), raw.get(), nullptr, 0, 11, nullptr, ca.data(),
                              ca.size(), nullptr, 0),
          FP_STATUS_OK);
  CHECK(same_bits(wa, ca) && !all_sentinel(wa), "infer_raw differs from the C API's");
  CHECK_OK(raw.set_task(fp::nothrow, ""));
  CHECK_CODE(policy.infer_raw(fp::nothrow, raw, {}, 11, nullptr, wa), FP_STATUS_INVALID_ARGUMENT);
#if FAILPATCH_HPP_EXCEPTIONS
  fp::RawObservation tr = fp::RawObservation::create(dir);
  tr.set_image(camera, frame, h, w).set_state(state).set_task(task);
  CHECK(tr.prompt().rfind("Task: ", 0) == 0, "prompt %s", tr.prompt().c_str());
  std::vector<float> ta(H * R);
  policy.infer_raw(tr, {}, 11, nullptr, ta);
  CHECK(same_bits(ta, ca), "throwing infer_raw");
  tr.set_task(" ");
  CHECK_THROWS(policy.infer_raw(tr, {}, 11, nullptr, ta), FP_STATUS_INVALID_ARGUMENT, "task");
#endif
  std::printf("test_cpp: fp::RawObservation (%s %zux%zu): infer_raw == C API\n", camera, h, w);
}

}  // namespace

int main(int argc, char **argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: %s POLICY_DIR REB REB_WRONG_WIDTH WORKDIR\n", argv[0]);
    return 2;
  }
  const std::string dir = argv[1], reb = argv[2], wrong = argv[3], workdir = argv[4];
  std::printf("test_cpp: C++ exceptions %s\n",
              FAILPATCH_HPP_EXCEPTIONS ? "on: both forms" : "off: the fp::nothrow form only");
  std::printf("test_cpp: C++ allocations %s\n",
              counted ? "counted (hot paths must make none)" : "not counted here (valgrind)");
  test_version();
  test_options();
  test_reb_and_patch(reb, workdir);
  test_policy(dir, reb, wrong, workdir);
  test_controller_and_shm(dir, reb, wrong);
  test_raw(workdir);
  std::printf("test_cpp: %d checks, %d failures\n", checks, failures);
  return failures == 0 ? 0 : 1;
}
