/* failpatch.hpp: a header-only C++17 wrapper over the C ABI of libfailpatch
 * (failpatch.h, contract 4), in the manner of ONNX Runtime's onnxruntime_cxx_api.h.
 * Written by hand (not generated); it adds nothing to the library or its ABI.
 *
 * Design
 * - Handles: fp::Reb, fp::Patcher, fp::Policy, fp::Controller, fp::ShmClient and
 *   fp::ChunkSubscriber each own one C handle: move-only, the C _free in the destructor,
 *   get() for the raw handle, release() to give it up, `explicit operator bool` (false
 *   when empty: default-constructed or moved from). Threads as in C: fp::Reb is immutable
 *   and thread-safe, the others belong to one thread at a time. Patchers and controllers
 *   keep their own reference to the REB, so an fp::Reb may go before them.
 * - Buffers: fp::Span<T> is a pointer and a length (from std::vector, std::array, a C
 *   array, or pointer + size). The wrapper checks lengths the C call cannot (hidden
 *   states against rows * dim) and passes an empty Span as NULL where an output is
 *   optional (patched hidden states, routes, noise).
 * - Errors: every fallible operation has two forms.
 *     fp::Reb reb = fp::Reb::load(path);                       // throws fp::Error
 *     fp::Reb reb;
 *     fp::Status st = fp::Reb::load(fp::nothrow, path, reb);   // noexcept
 *   The fp::nothrow form takes its results as trailing out parameters (written only on
 *   success) and returns fp::Status ([[nodiscard]]: code(), ok(), message()). fp::Error
 *   derives from std::runtime_error: status() and what() (the message of fp_last_error()).
 *   Without C++ exceptions (-fno-exceptions: neither __cpp_exceptions nor __EXCEPTIONS;
 *   or define FAILPATCH_HPP_EXCEPTIONS to 0) the throwing forms and fp::Error are compiled
 *   out and the fp::nothrow forms remain.
 * - Options: fp::PatcherOptions, fp::ControllerOptions and fp::PolicyOptions start from
 *   the C _default() functions (struct_size set) and have chainable setters; raw() is the
 *   C struct. Info and stats getters set struct_size themselves.
 * - Hot paths (Patcher::patch, Controller::push_observation and tick, ShmClient::patch,
 *   arm, loan and send_loaned, ChunkSubscriber::receive) allocate nothing in the wrapper
 *   in their fp::nothrow form: an fp::Status is a code and a pointer, and its message is
 *   read from fp_last_error() only when asked (so ask before the next failing call on
 *   that thread). The throwing forms allocate only to throw.
 */
#ifndef FAILPATCH_HPP
#define FAILPATCH_HPP

#include "failpatch.h"

#include <array>
#include <cstddef>
#include <cstdint>
#include <iterator>
#include <type_traits>
#include <vector>

#ifndef FAILPATCH_HPP_EXCEPTIONS
#if defined(__cpp_exceptions) || defined(__EXCEPTIONS) || defined(_CPPUNWIND)
#define FAILPATCH_HPP_EXCEPTIONS 1
#else
#define FAILPATCH_HPP_EXCEPTIONS 0
#endif
#endif

#if FAILPATCH_HPP_EXCEPTIONS
#include <stdexcept>
#include <string>
#endif

namespace fp {

// ---------------------------------------------------------------------------------------
// Plain names for the C structs (four of them share their name with a function).

using RebDims = struct ::fp_reb_dims;
using RebInfo = struct ::fp_reb_info;
using PolicyDims = struct ::fp_policy_dims;
using ControllerStats = struct ::fp_controller_stats;
using PatchInfo = ::fp_patch_info;
using ActionChunk = ::fp_action_chunk;
using Tensor = ::fp_tensor;

// ---------------------------------------------------------------------------------------
// Status and errors

/// Selects the non-throwing (noexcept, fp::Status-returning) form of an operation.
struct nothrow_t {
  explicit constexpr nothrow_t() = default;
};
inline constexpr nothrow_t nothrow{};

/// The name of a status code, e.g. "FP_STATUS_IO" (static storage).
inline const char *status_name(fp_status code) noexcept {
  return fp_status_name(static_cast<int32_t>(code));
}

/// The result of a non-throwing operation: a code and, on failure, a message that is
/// read when asked (fp_last_error(): valid until the next failing call on this thread)
/// unless the wrapper itself refused the call (a static message).
class [[nodiscard]] Status {
 public:
  constexpr Status() noexcept = default;
  constexpr explicit Status(fp_status code, const char *static_message = nullptr) noexcept
      : code_(code), message_(static_message) {}

  constexpr fp_status code() const noexcept { return code_; }
  constexpr bool ok() const noexcept { return code_ == FP_STATUS_OK; }
  constexpr explicit operator bool() const noexcept { return ok(); }
  /// "" when ok.
  const char *message() const noexcept {
    if (ok()) return "";
    return message_ ? message_ : ::fp_last_error();
  }
  const char *name() const noexcept { return status_name(code_); }

 private:
  fp_status code_ = FP_STATUS_OK;
  const char *message_ = nullptr;
};

#if FAILPATCH_HPP_EXCEPTIONS
/// Thrown by the throwing forms: the status and its message.
class Error : public std::runtime_error {
 public:
  explicit Error(const Status &status)
      : std::runtime_error(status.message()), code_(status.code()) {}
  Error(fp_status code, const std::string &message) : std::runtime_error(message), code_(code) {}
  fp_status status() const noexcept { return code_; }

 private:
  fp_status code_;
};

namespace detail {
inline void throw_if(const Status &status) {
  if (!status.ok()) throw Error(status);
}
}  // namespace detail
#endif

/// The message of the last failed call on this thread ("" when none failed).
inline const char *last_error() noexcept { return ::fp_last_error(); }

// ---------------------------------------------------------------------------------------
// Version

/// The library's version, e.g. "0.1.0".
inline const char *version() noexcept { return ::fp_version(); }

/// Whether the library's ABI is the one this header was written for.
inline bool abi_compatible() noexcept { return ::fp_abi_version() == FP_ABI_VERSION; }

/// FP_STATUS_UNAVAILABLE when the library's fp_abi_version() is not this header's
/// FP_ABI_VERSION: the program must not use it then. Call it at start-up.
inline Status check_abi(nothrow_t) noexcept {
  return abi_compatible() ? Status()
                          : Status(FP_STATUS_UNAVAILABLE,
                                   "libfailpatch's fp_abi_version() is not the FP_ABI_VERSION "
                                   "of failpatch.h: rebuild against the library's header");
}

#if FAILPATCH_HPP_EXCEPTIONS
inline void check_abi() {
  if (!abi_compatible())
    throw Error(FP_STATUS_UNAVAILABLE,
                "libfailpatch has ABI version " + std::to_string(::fp_abi_version()) +
                    ", failpatch.h has " + std::to_string(FP_ABI_VERSION) +
                    ": rebuild against the library's header");
}
#endif

// ---------------------------------------------------------------------------------------
// Span and tensors

namespace detail {
// Only qualification conversions (float -> const float), as std::span allows.
template <class From, class To>
using if_convertible = std::enable_if_t<std::is_convertible<From (*)[], To (*)[]>::value, int>;
}  // namespace detail

/// A borrowed pointer and length (elements): what the C calls take for a buffer.
template <class T>
class Span {
 public:
  constexpr Span() noexcept = default;
  constexpr Span(T *data, size_t size) noexcept : data_(data), size_(size) {}
  template <class U, size_t N, detail::if_convertible<U, T> = 0>
  constexpr Span(U (&array)[N]) noexcept : data_(array), size_(N) {}
  template <class U, size_t N, detail::if_convertible<U, T> = 0>
  constexpr Span(std::array<U, N> &array) noexcept : data_(array.data()), size_(N) {}
  template <class U, size_t N, detail::if_convertible<const U, T> = 0>
  constexpr Span(const std::array<U, N> &array) noexcept : data_(array.data()), size_(N) {}
  template <class U, class Alloc, detail::if_convertible<U, T> = 0>
  Span(std::vector<U, Alloc> &vector) noexcept : data_(vector.data()), size_(vector.size()) {}
  template <class U, class Alloc, detail::if_convertible<const U, T> = 0>
  Span(const std::vector<U, Alloc> &vector) noexcept
      : data_(vector.data()), size_(vector.size()) {}
  template <class U, detail::if_convertible<U, T> = 0>
  constexpr Span(const Span<U> &other) noexcept : data_(other.data()), size_(other.size()) {}

  constexpr T *data() const noexcept { return data_; }
  constexpr size_t size() const noexcept { return size_; }
  constexpr bool empty() const noexcept { return size_ == 0; }
  constexpr T &operator[](size_t i) const noexcept { return data_[i]; }
  constexpr T *begin() const noexcept { return data_; }
  constexpr T *end() const noexcept { return data_ + size_; }

 private:
  T *data_ = nullptr;
  size_t size_ = 0;
};

namespace detail {
template <class T>
struct dtype_of;  // no mapping for uint16_t (f16 and bf16 bits): use the byte form
template <>
struct dtype_of<float> : std::integral_constant<fp_dtype, FP_DTYPE_F32> {};
template <>
struct dtype_of<int64_t> : std::integral_constant<fp_dtype, FP_DTYPE_I64> {};
template <>
struct dtype_of<int32_t> : std::integral_constant<fp_dtype, FP_DTYPE_I32> {};
template <>
struct dtype_of<uint8_t> : std::integral_constant<fp_dtype, FP_DTYPE_BOOL> {};
template <>
struct dtype_of<bool> : std::integral_constant<fp_dtype, FP_DTYPE_BOOL> {};

// An optional output or input: an empty Span is "not given" (NULL).
template <class T>
constexpr T *or_null(Span<T> s) noexcept {
  return s.empty() ? nullptr : s.data();
}

// Owns one C handle.
template <class T, void (*Free)(T *)>
class Handle {
 public:
  constexpr Handle() noexcept = default;
  explicit Handle(T *raw) noexcept : raw_(raw) {}
  Handle(Handle &&other) noexcept : raw_(other.release()) {}
  Handle &operator=(Handle &&other) noexcept {
    if (this != &other) reset(other.release());
    return *this;
  }
  Handle(const Handle &) = delete;
  Handle &operator=(const Handle &) = delete;
  ~Handle() { reset(); }

  T *get() const noexcept { return raw_; }
  T *release() noexcept {
    T *raw = raw_;
    raw_ = nullptr;
    return raw;
  }
  void reset(T *raw = nullptr) noexcept {
    T *old = raw_;
    raw_ = raw;
    if (old) Free(old);
  }

 private:
  T *raw_ = nullptr;
};
}  // namespace detail

/// An input tensor over `count` elements at `data` (dtype from T: float, int64_t,
/// int32_t, uint8_t or bool). Borrows name, data and shape.
template <class T>
Tensor tensor(const char *name, const T *data, size_t count, Span<const int64_t> shape) noexcept {
  return Tensor{name, detail::dtype_of<std::remove_cv_t<T>>::value, shape.data(), shape.size(),
                data, count * sizeof(T)};
}

/// An input tensor over a container (std::vector, std::array, C array).
template <class Container>
Tensor tensor(const char *name, const Container &data, Span<const int64_t> shape) noexcept {
  return tensor(name, std::data(data), std::size(data), shape);
}

/// An input tensor of any dtype over `byte_len` bytes (FP_DTYPE_F16 bits, ...).
inline Tensor tensor(const char *name, fp_dtype dtype, const void *data, size_t byte_len,
                     Span<const int64_t> shape) noexcept {
  return Tensor{name, dtype, shape.data(), shape.size(), data, byte_len};
}

// ---------------------------------------------------------------------------------------
// Options

enum class Precision : uint32_t {
  F32 = FP_PRECISION_F32,
  BF16 = FP_PRECISION_BF16,
  INT8 = FP_PRECISION_INT8
};

/// fp_patcher_options: from fp_patcher_options_default() (50 rows, f32, Top-1, no clamp).
class PatcherOptions {
 public:
  PatcherOptions() noexcept : raw_(::fp_patcher_options_default()) {}
  /// Most rows one patch may have (the chunk length H).
  PatcherOptions &max_rows(size_t rows) noexcept {
    raw_.max_rows = rows;
    return *this;
  }
  PatcherOptions &precision(Precision p) noexcept {
    raw_.precision = static_cast<uint32_t>(p);
    return *this;
  }
  /// The router's Top-1 choice (the default).
  PatcherOptions &route_top1() noexcept { return route(FP_ROUTE_TOP1, 0); }
  /// Always the Null route (the base policy).
  PatcherOptions &route_null() noexcept { return route(FP_ROUTE_NULL, 0); }
  /// Always expert `expert` (1..=K).
  PatcherOptions &route_expert(uint32_t expert) noexcept { return route(FP_ROUTE_EXPERT, expert); }
  /// Clamp each row's ||dZ|| to `norm` (0 = no clamp).
  PatcherOptions &max_patch_norm(float norm) noexcept {
    raw_.max_patch_norm = norm;
    return *this;
  }
  /// Split an expert route over `n` threads (the caller's and n - 1 workers), worker i
  /// pinned to CPU `first_worker_cpu + i - 1` (-1 = not pinned).
  PatcherOptions &threads(uint32_t n, int32_t first_worker_cpu = -1) noexcept {
    raw_.threads = n;
    raw_.worker_cpu = first_worker_cpu;
    return *this;
  }
  /// The workers' SCHED_FIFO priority (1..=99; 0 = the creating thread's policy).
  PatcherOptions &worker_fifo_priority(int32_t priority) noexcept {
    raw_.worker_fifo_priority = priority;
    return *this;
  }
  /// How long an idle worker polls before it parks, in microseconds.
  PatcherOptions &worker_spin_us(uint32_t us) noexcept {
    raw_.worker_spin_us = us;
    return *this;
  }

  const fp_patcher_options &raw() const noexcept { return raw_; }
  fp_patcher_options &raw() noexcept { return raw_; }

 private:
  PatcherOptions &route(uint32_t mode, uint32_t expert) noexcept {
    raw_.route_mode = mode;
    raw_.expert = expert;
    return *this;
  }
  fp_patcher_options raw_;
};

/// fp_policy_options: from fp_policy_options_default() (tract).
class PolicyOptions {
 public:
  PolicyOptions() noexcept : raw_(::fp_policy_options_default()) {}
  PolicyOptions &backend(fp_backend b) noexcept {
    raw_.backend = b;
    return *this;
  }
  /// FP_BACKEND_PLUGIN with the shared library "PATH[?config]" (borrowed until load).
  PolicyOptions &plugin(const char *spec) noexcept {
    raw_.backend = FP_BACKEND_PLUGIN;
    raw_.plugin = spec;
    return *this;
  }
  const fp_policy_options &raw() const noexcept { return raw_; }
  fp_policy_options &raw() noexcept { return raw_; }

 private:
  fp_policy_options raw_;
};

/// fp_controller_options: from fp_controller_options_default() (the manifest's n_exec,
/// lead 5 ticks, no blending, seed 0, tract, no chunk service, the default patcher, no
/// real-time placement). Strings are borrowed until Controller::create.
class ControllerOptions {
 public:
  ControllerOptions() noexcept : raw_(::fp_controller_options_default()) {}
  /// Steps executed per chunk (0 = the manifest's).
  ControllerOptions &n_exec(size_t steps) noexcept {
    raw_.n_exec = steps;
    return *this;
  }
  /// Start the next inference `ticks` before the boundary (below n_exec).
  ControllerOptions &lead(size_t ticks) noexcept {
    raw_.lead = ticks;
    return *this;
  }
  /// Let the controller choose the lead (FP_LEAD_AUTO).
  ControllerOptions &lead_auto() noexcept {
    raw_.lead = FP_LEAD_AUTO;
    return *this;
  }
  ControllerOptions &blend(bool on) noexcept {
    raw_.blend = on;
    return *this;
  }
  ControllerOptions &seed(uint64_t value) noexcept {
    raw_.seed = value;
    return *this;
  }
  ControllerOptions &backend(fp_backend b) noexcept {
    raw_.backend = b;
    return *this;
  }
  /// FP_BACKEND_PLUGIN with the shared library "PATH[?config]".
  ControllerOptions &plugin(const char *spec) noexcept {
    raw_.backend = FP_BACKEND_PLUGIN;
    raw_.plugin = spec;
    return *this;
  }
  /// Publish every chunk on this action-chunk service (contract 3).
  ControllerOptions &chunk_service(const char *service) noexcept {
    raw_.chunk_service = service;
    return *this;
  }
  /// The patcher of the REB (copied; max_rows is raised to the horizon).
  ControllerOptions &patcher(const PatcherOptions &options) noexcept {
    patcher_ = options;
    has_patcher_ = true;
    return *this;
  }
  /// Pin the inference thread to `cpu` (-1 = any).
  ControllerOptions &worker_cpu(int32_t cpu) noexcept {
    raw_.worker_cpu = cpu;
    return *this;
  }
  /// SCHED_FIFO at `priority` (1..=99; 0 = default scheduling).
  ControllerOptions &worker_priority(int32_t priority) noexcept {
    raw_.worker_priority = priority;
    return *this;
  }
  /// mlockall and a prefaulted inference stack.
  ControllerOptions &lock_memory(bool on) noexcept {
    raw_.lock_memory = on;
    return *this;
  }
  /// Hold /dev/cpu_dma_latency at 0 while the controller lives (faster wake-ups).
  ControllerOptions &hold_cpu_dma_latency(bool on) noexcept {
    raw_.hold_cpu_dma_latency = on;
    return *this;
  }

  /// The C struct to pass: `patcher` points into this object when patcher() was called.
  fp_controller_options c_struct() const noexcept {
    fp_controller_options o = raw_;
    if (has_patcher_) o.patcher = &patcher_.raw();
    return o;
  }
  /// The fields as set (`patcher` is replaced by c_struct() after a patcher() call).
  const fp_controller_options &raw() const noexcept { return raw_; }
  fp_controller_options &raw() noexcept { return raw_; }

 private:
  fp_controller_options raw_;
  PatcherOptions patcher_;
  bool has_patcher_ = false;
};

// ---------------------------------------------------------------------------------------
// fp::Reb: a loaded Residual Expert Bank (immutable, thread-safe)

class Reb {
 public:
  Reb() noexcept = default;
  /// Takes ownership of a handle from fp_reb_load.
  explicit Reb(fp_reb *raw) noexcept : h_(raw) {}

  static Status load(nothrow_t, const char *path, Reb &out) noexcept {
    fp_reb *raw = nullptr;
    const Status st(::fp_reb_load(path, &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  Status dims(nothrow_t, RebDims &out) const noexcept { return Status(::fp_reb_dims(get(), &out)); }
  /// Dimensions, stored dtype, action_proj, and the f32 and bf16 kernels of this CPU.
  Status info(nothrow_t, RebInfo &out) const noexcept {
    RebInfo info{};
    info.struct_size = sizeof info;
    const Status st(::fp_reb_info(get(), &info));
    if (st) out = info;
    return st;
  }

#if FAILPATCH_HPP_EXCEPTIONS
  static Reb load(const char *path) {
    Reb reb;
    detail::throw_if(load(nothrow, path, reb));
    return reb;
  }
  static Reb load(const std::string &path) { return load(path.c_str()); }
  RebDims dims() const {
    RebDims d{};
    detail::throw_if(dims(nothrow, d));
    return d;
  }
  RebInfo info() const {
    RebInfo i{};
    detail::throw_if(info(nothrow, i));
    return i;
  }
#endif

  fp_reb *get() const noexcept { return h_.get(); }
  fp_reb *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_reb, ::fp_reb_free> h_;
};

// ---------------------------------------------------------------------------------------
// fp::RawObservation: camera frames, joint state and task for a version-2 policy

class RawObservation {
 public:
  RawObservation() noexcept = default;
  explicit RawObservation(fp_raw_observation *raw) noexcept : h_(raw) {}

  /// A builder for the policy in `policy_dir` (its manifest declares `preprocess`).
  static Status create(nothrow_t, const char *policy_dir, RawObservation &out) noexcept {
    fp_raw_observation *raw = nullptr;
    const Status st(::fp_raw_observation_new(policy_dir, &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  /// Copies an HWC uint8 RGB frame of any size for `camera`.
  Status set_image(nothrow_t, const char *camera, Span<const uint8_t> hwc, size_t height,
                   size_t width, size_t channels = 3) noexcept {
    if (hwc.size() != height * width * channels)
      return Status(FP_STATUS_SHAPE_MISMATCH, "the frame holds height * width * channels bytes");
    return Status(::fp_raw_observation_set_image(get(), camera, hwc.data(), height, width, channels));
  }
  Status clear_image(nothrow_t, const char *camera) noexcept {
    return Status(::fp_raw_observation_clear_image(get(), camera));
  }
  Status set_state(nothrow_t, Span<const float> state) noexcept {
    return Status(::fp_raw_observation_set_state(get(), detail::or_null(state), state.size()));
  }
  Status set_task(nothrow_t, const char *task) noexcept {
    return Status(::fp_raw_observation_set_task(get(), task));
  }
  /// OK when the policy would accept the current inputs.
  Status check(nothrow_t) noexcept { return Status(::fp_raw_observation_check(get())); }

#if FAILPATCH_HPP_EXCEPTIONS
  static RawObservation create(const char *policy_dir) {
    RawObservation r;
    detail::throw_if(create(nothrow, policy_dir, r));
    return r;
  }
  static RawObservation create(const std::string &policy_dir) { return create(policy_dir.c_str()); }
  RawObservation &set_image(const char *camera, Span<const uint8_t> hwc, size_t height,
                            size_t width, size_t channels = 3) {
    detail::throw_if(set_image(nothrow, camera, hwc, height, width, channels));
    return *this;
  }
  RawObservation &set_state(Span<const float> state) {
    detail::throw_if(set_state(nothrow, state));
    return *this;
  }
  RawObservation &set_task(const char *task) {
    detail::throw_if(set_task(nothrow, task));
    return *this;
  }
  RawObservation &set_task(const std::string &task) { return set_task(task.c_str()); }
  /// The prompt the policy would tokenise (pi0.5: task and state bins).
  std::string prompt() {
    size_t len = 0;
    (void)::fp_raw_observation_prompt(get(), nullptr, 0, &len);
    std::string text(len + 1, '\0');
    detail::throw_if(Status(::fp_raw_observation_prompt(get(), &text[0], text.size(), &len)));
    text.resize(len);
    return text;
  }
#endif

  fp_raw_observation *get() const noexcept { return h_.get(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_raw_observation, ::fp_raw_observation_free> h_;
};

// ---------------------------------------------------------------------------------------
// fp::Patcher: patches hidden states with a REB (one thread at a time)

class Patcher {
 public:
  Patcher() noexcept = default;
  explicit Patcher(fp_patcher *raw) noexcept : h_(raw) {}

  static Status create(nothrow_t, const Reb &reb, const PatcherOptions &options,
                       Patcher &out) noexcept {
    fp_patcher *raw = nullptr;
    const Status st(::fp_patcher_new_with_options(reb.get(), &options.raw(), &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  static Status create(nothrow_t, const Reb &reb, Patcher &out) noexcept {
    return create(nothrow, reb, PatcherOptions(), out);
  }

  /// Patches `rows` x `dim` hidden states (row-major, hidden.size() == rows * dim):
  /// v to `action_out` and Z' to `hidden_out` (empty = not wanted), the route to `info`
  /// (may be NULL). Allocation-free; on an error nothing is written.
  Status patch(nothrow_t, Span<const float> hidden, size_t rows, size_t dim,
               Span<float> action_out, Span<float> hidden_out = {},
               PatchInfo *info = nullptr) noexcept {
    if (hidden.size() != rows * dim)
      return Status(FP_STATUS_SHAPE_MISMATCH, "fp::Patcher::patch: hidden.size() != rows * dim");
    return Status(::fp_patcher_patch(get(), hidden.data(), rows, dim, detail::or_null(action_out),
                                     action_out.size(), detail::or_null(hidden_out),
                                     hidden_out.size(), info));
  }

  /// Makes parked workers poll again ahead of the next patch (a no-op with one thread).
  Status wake_workers(nothrow_t) noexcept { return Status(::fp_patcher_wake_workers(get())); }

#if FAILPATCH_HPP_EXCEPTIONS
  static Patcher create(const Reb &reb, const PatcherOptions &options = PatcherOptions()) {
    Patcher p;
    detail::throw_if(create(nothrow, reb, options, p));
    return p;
  }
  PatchInfo patch(Span<const float> hidden, size_t rows, size_t dim, Span<float> action_out,
                  Span<float> hidden_out = {}) {
    PatchInfo info{};
    detail::throw_if(patch(nothrow, hidden, rows, dim, action_out, hidden_out, &info));
    return info;
  }
#endif

  fp_patcher *get() const noexcept { return h_.get(); }
  fp_patcher *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_patcher, ::fp_patcher_free> h_;
};

// ---------------------------------------------------------------------------------------
// fp::Policy: a frozen policy and its backend (one thread at a time)

class Policy {
 public:
  Policy() noexcept = default;
  explicit Policy(fp_policy *raw) noexcept : h_(raw) {}

  static Status load(nothrow_t, const char *dir, const PolicyOptions &options,
                     Policy &out) noexcept {
    fp_policy *raw = nullptr;
    const Status st(::fp_policy_load(dir, &options.raw(), &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  static Status load(nothrow_t, const char *dir, Policy &out) noexcept {
    return load(nothrow, dir, PolicyOptions(), out);
  }
  Status dims(nothrow_t, PolicyDims &out) const noexcept {
    return Status(::fp_policy_dims(get(), &out));
  }
  /// One chunk: `noise` (H * A floats; empty = N(0, I) drawn from `seed`), `patcher`
  /// (NULL = the base policy), H * robot_dims actions to `actions_out`, N routes to
  /// `routes_out` (empty = not wanted).
  Status infer(nothrow_t, Span<const Tensor> inputs, Span<const float> noise, uint64_t seed,
               Patcher *patcher, Span<float> actions_out,
               Span<uint32_t> routes_out = {}) noexcept {
    return Status(::fp_policy_infer(get(), inputs.data(), inputs.size(), detail::or_null(noise),
                                    noise.size(), seed, patcher ? patcher->get() : nullptr,
                                    actions_out.data(), actions_out.size(),
                                    detail::or_null(routes_out), routes_out.size()));
  }

  /// One chunk from raw inputs (the builder's frames, state and task).
  Status infer_raw(nothrow_t, RawObservation &raw, Span<const float> noise, uint64_t seed,
                   Patcher *patcher, Span<float> actions_out,
                   Span<uint32_t> routes_out = {}) noexcept {
    return Status(::fp_policy_infer_raw(get(), raw.get(), detail::or_null(noise), noise.size(),
                                        seed, patcher ? patcher->get() : nullptr,
                                        actions_out.data(), actions_out.size(),
                                        detail::or_null(routes_out), routes_out.size()));
  }

#if FAILPATCH_HPP_EXCEPTIONS
  static Policy load(const char *dir, const PolicyOptions &options = PolicyOptions()) {
    Policy p;
    detail::throw_if(load(nothrow, dir, options, p));
    return p;
  }
  static Policy load(const std::string &dir, const PolicyOptions &options = PolicyOptions()) {
    return load(dir.c_str(), options);
  }
  PolicyDims dims() const {
    PolicyDims d{};
    detail::throw_if(dims(nothrow, d));
    return d;
  }
  void infer(Span<const Tensor> inputs, Span<const float> noise, uint64_t seed, Patcher *patcher,
             Span<float> actions_out, Span<uint32_t> routes_out = {}) {
    detail::throw_if(infer(nothrow, inputs, noise, seed, patcher, actions_out, routes_out));
  }
  void infer_raw(RawObservation &raw, Span<const float> noise, uint64_t seed, Patcher *patcher,
                 Span<float> actions_out, Span<uint32_t> routes_out = {}) {
    detail::throw_if(infer_raw(nothrow, raw, noise, seed, patcher, actions_out, routes_out));
  }
#endif

  fp_policy *get() const noexcept { return h_.get(); }
  fp_policy *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_policy, ::fp_policy_free> h_;
};

// ---------------------------------------------------------------------------------------
// fp::Controller: replanning on an inference thread; one thread ticks it

class Controller {
 public:
  Controller() noexcept = default;
  explicit Controller(fp_controller *raw) noexcept : h_(raw) {}

  /// Starts a controller on `policy_dir`, patched by `reb` (NULL = the base policy).
  /// FP_STATUS_PERMISSION when the OS refuses the real-time placement asked for.
  static Status create(nothrow_t, const char *policy_dir, const Reb *reb,
                       const ControllerOptions &options, Controller &out) noexcept {
    const fp_controller_options o = options.c_struct();
    fp_controller *raw = nullptr;
    const Status st(::fp_controller_new(policy_dir, reb ? reb->get() : nullptr, &o, &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  /// The latest observation (copied).
  Status push_observation(nothrow_t, Span<const Tensor> inputs) noexcept {
    return Status(::fp_controller_push_observation(get(), inputs.data(), inputs.size()));
  }
  /// The latest observation from raw inputs (preprocessed here; tokenising allocates).
  Status push_raw_observation(nothrow_t, RawObservation &raw) noexcept {
    return Status(::fp_controller_push_raw_observation(get(), raw.get()));
  }
  /// The next action (robot_dims floats); never blocks on inference. `status`: fresh,
  /// held, or not ready (then `action_out` is untouched).
  Status tick(nothrow_t, Span<float> action_out, fp_tick_status &status) noexcept {
    return Status(::fp_controller_tick(get(), action_out.data(), action_out.size(), &status));
  }
  /// Waits up to `timeout_ns` for the inference in flight (start-up: push, wait, then
  /// run the loop). FP_STATUS_TIMEOUT when no chunk is ready; never call it in the loop.
  Status wait_ready(nothrow_t, uint64_t timeout_ns) noexcept {
    return Status(::fp_controller_wait_ready(get(), timeout_ns));
  }
  Status stats(nothrow_t, ControllerStats &out) const noexcept {
    ControllerStats s{};
    s.struct_size = sizeof s;
    const Status st(::fp_controller_stats(get(), &s));
    if (st) out = s;
    return st;
  }

#if FAILPATCH_HPP_EXCEPTIONS
  static Controller create(const char *policy_dir, const Reb *reb = nullptr,
                           const ControllerOptions &options = ControllerOptions()) {
    Controller c;
    detail::throw_if(create(nothrow, policy_dir, reb, options, c));
    return c;
  }
  static Controller create(const std::string &policy_dir, const Reb *reb = nullptr,
                           const ControllerOptions &options = ControllerOptions()) {
    return create(policy_dir.c_str(), reb, options);
  }
  void push_observation(Span<const Tensor> inputs) {
    detail::throw_if(push_observation(nothrow, inputs));
  }
  void push_raw_observation(RawObservation &raw) {
    detail::throw_if(push_raw_observation(nothrow, raw));
  }
  fp_tick_status tick(Span<float> action_out) {
    fp_tick_status status = FP_TICK_NOT_READY;
    detail::throw_if(tick(nothrow, action_out, status));
    return status;
  }
  /// True when a chunk is ready within `timeout_ns`; false on a timeout (not an error).
  bool wait_ready(uint64_t timeout_ns) {
    const Status st = wait_ready(nothrow, timeout_ns);
    if (st.code() == FP_STATUS_TIMEOUT) return false;
    detail::throw_if(st);
    return true;
  }
  ControllerStats stats() const {
    ControllerStats s{};
    detail::throw_if(stats(nothrow, s));
    return s;
  }
#endif

  fp_controller *get() const noexcept { return h_.get(); }
  fp_controller *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_controller, ::fp_controller_free> h_;
};

// ---------------------------------------------------------------------------------------
// fp::ShmClient: a client of a patch sidecar (contract 3; one thread at a time)

class ShmClient {
 public:
  ShmClient() noexcept = default;
  /// Takes ownership of a handle from fp_shm_client_open(..., dim, ...).
  ShmClient(fp_shm_client *raw, size_t dim) noexcept : h_(raw), dim_(dim) {}

  /// FP_STATUS_UNAVAILABLE while no sidecar serves `service` (retry later).
  static Status open(nothrow_t, const char *service, size_t max_rows, size_t dim,
                     ShmClient &out) noexcept {
    fp_shm_client *raw = nullptr;
    const Status st(::fp_shm_client_open(service, max_rows, dim, &raw));
    if (st) {
      out.h_.reset(raw);
      out.dim_ = dim;
    }
    return st;
  }
  /// Wakes the sidecar ahead of the next request.
  Status arm(nothrow_t) noexcept { return Status(::fp_shm_client_arm(get())); }
  /// As Patcher::patch, served by the sidecar within `deadline_ns` (FP_STATUS_TIMEOUT:
  /// keep the unpatched result). `action_out` may be empty only for a REB without W_v.
  Status patch(nothrow_t, Span<const float> hidden, size_t rows, size_t dim,
               uint64_t deadline_ns, Span<float> action_out, Span<float> hidden_out = {},
               PatchInfo *info = nullptr) noexcept {
    if (hidden.size() != rows * dim)
      return Status(FP_STATUS_SHAPE_MISMATCH, "fp::ShmClient::patch: hidden.size() != rows * dim");
    return Status(::fp_shm_client_patch(get(), hidden.data(), rows, dim, deadline_ns,
                                        detail::or_null(action_out), action_out.size(),
                                        detail::or_null(hidden_out), hidden_out.size(), info));
  }
  /// A request of `rows` rows in shared memory: write Z into `z_out` (rows * dim), then
  /// send_loaned(). Valid until send_loaned, the next loan or the client's end.
  Status loan(nothrow_t, size_t rows, Span<float> &z_out) noexcept {
    float *z = nullptr;
    const Status st(::fp_shm_client_loan(get(), rows, &z));
    if (st) z_out = Span<float>(z, rows * dim_);
    return st;
  }
  Status send_loaned(nothrow_t, uint64_t deadline_ns, Span<float> action_out,
                     Span<float> hidden_out = {}, PatchInfo *info = nullptr) noexcept {
    return Status(::fp_shm_client_send_loaned(get(), deadline_ns, detail::or_null(action_out),
                                              action_out.size(), detail::or_null(hidden_out),
                                              hidden_out.size(), info));
  }

#if FAILPATCH_HPP_EXCEPTIONS
  static ShmClient open(const char *service, size_t max_rows, size_t dim) {
    ShmClient c;
    detail::throw_if(open(nothrow, service, max_rows, dim, c));
    return c;
  }
  void arm() { detail::throw_if(arm(nothrow)); }
  PatchInfo patch(Span<const float> hidden, size_t rows, size_t dim, uint64_t deadline_ns,
                  Span<float> action_out, Span<float> hidden_out = {}) {
    PatchInfo info{};
    detail::throw_if(patch(nothrow, hidden, rows, dim, deadline_ns, action_out, hidden_out, &info));
    return info;
  }
  Span<float> loan(size_t rows) {
    Span<float> z;
    detail::throw_if(loan(nothrow, rows, z));
    return z;
  }
  PatchInfo send_loaned(uint64_t deadline_ns, Span<float> action_out, Span<float> hidden_out = {}) {
    PatchInfo info{};
    detail::throw_if(send_loaned(nothrow, deadline_ns, action_out, hidden_out, &info));
    return info;
  }
#endif

  /// The width the client was opened with.
  size_t dim() const noexcept { return dim_; }
  fp_shm_client *get() const noexcept { return h_.get(); }
  fp_shm_client *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_shm_client, ::fp_shm_client_free> h_;
  size_t dim_ = 0;
};

// ---------------------------------------------------------------------------------------
// fp::ChunkSubscriber: receives published action chunks (contract 3; one thread at a time)

class ChunkSubscriber {
 public:
  ChunkSubscriber() noexcept = default;
  explicit ChunkSubscriber(fp_shm_chunk_subscriber *raw) noexcept : h_(raw) {}

  /// Creates the service when no publisher has yet.
  static Status open(nothrow_t, const char *service, ChunkSubscriber &out) noexcept {
    fp_shm_chunk_subscriber *raw = nullptr;
    const Status st(::fp_shm_chunk_subscriber_open(service, &raw));
    if (st) out.h_.reset(raw);
    return st;
  }
  /// Waits up to `timeout_ns` (0 = just look) for the next chunk: its header to `header`,
  /// its rows * action_dim actions to the front of `actions_out`. FP_STATUS_TIMEOUT when
  /// none arrived.
  Status receive(nothrow_t, uint64_t timeout_ns, Span<float> actions_out,
                 ActionChunk &header) noexcept {
    return Status(::fp_shm_chunk_subscriber_receive(get(), timeout_ns, actions_out.data(),
                                                    actions_out.size(), &header));
  }

#if FAILPATCH_HPP_EXCEPTIONS
  static ChunkSubscriber open(const char *service) {
    ChunkSubscriber s;
    detail::throw_if(open(nothrow, service, s));
    return s;
  }
  /// false when no chunk arrived within the timeout (not an error here).
  bool receive(uint64_t timeout_ns, Span<float> actions_out, ActionChunk &header) {
    const Status st = receive(nothrow, timeout_ns, actions_out, header);
    if (st.code() == FP_STATUS_TIMEOUT) return false;
    detail::throw_if(st);
    return true;
  }
#endif

  fp_shm_chunk_subscriber *get() const noexcept { return h_.get(); }
  fp_shm_chunk_subscriber *release() noexcept { return h_.release(); }
  explicit operator bool() const noexcept { return get() != nullptr; }

 private:
  detail::Handle<fp_shm_chunk_subscriber, ::fp_shm_chunk_subscriber_free> h_;
};

}  // namespace fp

#endif  // FAILPATCH_HPP
