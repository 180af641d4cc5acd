// C++17 test of the shared-memory half of the C ABI (contracts 3 and 4) against a real
// `failpatch sidecar` process: fp_shm_client_* (agreement with `failpatch patch`, NULL and
// size errors, statuses passed through from the sidecar, untouched outputs on every
// error, FP_STATUS_TIMEOUT within its deadline while the sidecar is dead, the same handle
// served again after a restart) and fp_shm_chunk_subscriber_* fed by an fp_controller
// whose options name a chunk service.
//
// usage: test_shm REB SERVICE CHUNK_SERVICE POLICY_DIR POLICY_REB WORKDIR CLI
//   REB            init-reb --hidden-dim 64 --expert-dim 24 --experts 3 --action-dim 6
//                  --seed 2 (the sidecar's REB; routes fill_hidden's states to expert 1)
//   SERVICE        the patch service of the sidecar the harness started (maybe not up yet)
//   CHUNK_SERVICE  an unused action-chunk service name
//   POLICY_DIR     export-test-policy --small (H=8, A=6, d=64, N=4, 6 robot dims)
//   POLICY_REB     a REB matching the policy (init-reb ... --seed 1)
//   WORKDIR        writable directory for the CLI comparison
//   CLI            the failpatch binary
//
// The harness (tests/c_abi.rs) drives the sidecar: when this program prints the line
// "fp-test: kill-sidecar" it kills the sidecar with SIGKILL, waits for it and answers
// "done" on stdin; on "fp-test: restart-sidecar" it starts a new one and answers "done".
// Exit status 0 when every check passed; each failure prints one line.
#include "failpatch.h"
#include "check.hpp"
#include "st_mini.h"

#include <time.h>

#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <string>
#include <thread>
#include <vector>

namespace {


void check_status(fp_status got, fp_status want, const char *call, int line) {
  checks++;
  if (got == want) return;
  failures++;
  std::fprintf(stderr, "FAIL %s:%d: %s returned %d, expected %d (last error: %s)\n", __FILE__,
               line, call, static_cast<int>(got), static_cast<int>(want), fp_last_error());
}
#define CHECK_STATUS(call, want) check_status((call), (want), #call, __LINE__)

constexpr size_t D = 64, K = 3, A = 6, ROWS = 8, MAX_ROWS = 50;
constexpr size_t H = 8, N = 4, R = 6, IMG = 3 * 32 * 32, L = 5;
constexpr uint64_t kMs = 1000000ull;

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

uint64_t monotonic_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return uint64_t(ts.tv_sec) * 1000000000ull + uint64_t(ts.tv_nsec);
}

// The hidden states both the sidecar and the CLI patch (the formula of test_reb.c).
std::vector<float> make_hidden(size_t rows) {
  std::vector<float> h(rows * D);
  for (size_t i = 0; i < h.size(); i++) h[i] = float(int((i * 7) % 13) - 6) / 10.0f;
  return h;
}

// Output buffers with a sentinel pattern, to prove "untouched".
struct Outputs {
  std::vector<float> action = std::vector<float>(ROWS * A);
  std::vector<float> hidden = std::vector<float>(ROWS * D);
  fp_patch_info info{};

  Outputs() { poison(); }
  void poison() {
    std::memset(action.data(), 0xA5, action.size() * sizeof(float));
    std::memset(hidden.data(), 0xA5, hidden.size() * sizeof(float));
    std::memset(&info, 0xA5, sizeof info);
  }
  bool untouched() const {
    Outputs fresh;
    return std::memcmp(action.data(), fresh.action.data(), action.size() * sizeof(float)) == 0 &&
           std::memcmp(hidden.data(), fresh.hidden.data(), hidden.size() * sizeof(float)) == 0 &&
           std::memcmp(&info, &fresh.info, sizeof info) == 0;
  }
};

fp_status patch(fp_shm_client *c, const std::vector<float> &hidden, Outputs &o,
                uint64_t deadline_ns, bool with_hidden = true) {
  return fp_shm_client_patch(c, hidden.data(), hidden.size() / D, D, deadline_ns,
                             o.action.data(), o.action.size(),
                             with_hidden ? o.hidden.data() : nullptr,
                             with_hidden ? o.hidden.size() : 0, &o.info);
}

// What `failpatch patch` computes for the same REB and hidden states.
struct Reference {
  int64_t route = -1;
  float probs[K + 1] = {};
  std::vector<float> patched = std::vector<float>(ROWS * D);
  std::vector<float> action = std::vector<float>(ROWS * A);
};

bool run_cli_patch(const std::string &cli, const std::string &reb, const std::string &workdir,
                   const std::vector<float> &hidden, Reference &ref) {
  const std::string in = workdir + "/shm_hidden.safetensors";
  const std::string out = workdir + "/shm_patched.safetensors";
  const int64_t shape[2] = {int64_t(ROWS), int64_t(D)};
  const st_tensor t = {"action_hidden", "F32", shape, 2, hidden.data(),
                       hidden.size() * sizeof(float)};
  CHECK(st_write(in.c_str(), &t, 1) == 0, "write %s", in.c_str());
  const std::string cmd = "'" + cli + "' patch --reb '" + reb + "' --hidden '" + in +
                          "' --out '" + out + "' >/dev/null";
  const int rc = std::system(cmd.c_str());
  CHECK(rc == 0, "`%s` exited with %d", cmd.c_str(), rc);
  if (rc != 0) return false;
  st_file f;
  if (st_open(out.c_str(), &f) != 0) {
    CHECK(false, "read %s", out.c_str());
    return false;
  }
  const bool ok = st_get_int(&f, "route", &ref.route, 1) == 0 &&
                  st_get_f32(&f, "probs", ref.probs, K + 1) == 0 &&
                  st_get_f32(&f, "patched_hidden", ref.patched.data(), ROWS * D) == 0 &&
                  st_get_f32(&f, "action", ref.action.data(), ROWS * A) == 0;
  st_close(&f);
  CHECK(ok, "route/probs/patched_hidden/action in %s", out.c_str());
  return ok;
}

// The largest difference between a served patch and the CLI's (INFINITY on a route or
// count mismatch).
double diff_to_reference(const Outputs &o, const Reference &ref, bool with_hidden) {
  if (int64_t(o.info.route) != ref.route || o.info.num_routes != K + 1) return INFINITY;
  double worst = 0;
  for (size_t r = 0; r <= K; r++) worst = std::fmax(worst, std::fabs(o.info.probs[r] - ref.probs[r]));
  for (size_t i = 0; i < ROWS * A; i++)
    worst = std::fmax(worst, std::fabs(o.action[i] - ref.action[i]));
  if (with_hidden)
    for (size_t i = 0; i < ROWS * D; i++)
      worst = std::fmax(worst, std::fabs(o.hidden[i] - ref.patched[i]));
  return worst;
}

// Asks the harness to do something to the sidecar and waits for its "done".
bool harness(const char *request) {
  std::printf("fp-test: %s\n", request);
  std::fflush(stdout);
  std::string answer;
  const bool ok = bool(std::getline(std::cin, answer)) && answer == "done";
  CHECK(ok, "harness answered %s to %s", answer.c_str(), request);
  return ok;
}

// Patches until the sidecar answers (it may still be starting), at most `limit_s`.
// Returns the status of the last try; `tries` counts them.
fp_status patch_until_served(fp_shm_client *c, const std::vector<float> &hidden, Outputs &o,
                             double limit_s, int &tries) {
  const auto start = Clock::now();
  fp_status st = FP_STATUS_TIMEOUT;
  tries = 0;
  while (seconds_since(start) < limit_s) {
    o.poison();
    tries++;
    st = patch(c, hidden, o, 200 * kMs);
    if (st != FP_STATUS_TIMEOUT) break;
    CHECK(o.untouched(), "a timed-out try (%d) wrote outputs", tries);
  }
  return st;
}

fp_shm_client *open_client(const std::string &service, double limit_s, int &tries) {
  const auto start = Clock::now();
  fp_shm_client *c = nullptr;
  tries = 0;
  while (seconds_since(start) < limit_s) {
    tries++;
    const fp_status st = fp_shm_client_open(service.c_str(), MAX_ROWS, D, &c);
    if (st == FP_STATUS_OK) return c;
    CHECK(st == FP_STATUS_UNAVAILABLE, "open while the sidecar starts: status %d (%s)", int(st),
          fp_last_error());
    if (st != FP_STATUS_UNAVAILABLE) return nullptr;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  CHECK(false, "the sidecar's service %s did not appear within %.0f s", service.c_str(), limit_s);
  return nullptr;
}

void test_open_errors(const std::string &service) {
  fp_shm_client *const sentinel = reinterpret_cast<fp_shm_client *>(uintptr_t{0xDEADBEEF});
  fp_shm_client *c = sentinel;
  CHECK_STATUS(fp_shm_client_open(nullptr, MAX_ROWS, D, &c), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_client_open(service.c_str(), MAX_ROWS, D, nullptr), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_client_open(service.c_str(), 0, D, &c), FP_STATUS_INVALID_ARGUMENT);
  CHECK_STATUS(fp_shm_client_open(service.c_str(), MAX_ROWS, 0, &c), FP_STATUS_INVALID_ARGUMENT);
  CHECK_STATUS(fp_shm_client_open("", MAX_ROWS, D, &c), FP_STATUS_INVALID_ARGUMENT);
  const std::string nobody = service + "/nobody-serves-this";
  CHECK_STATUS(fp_shm_client_open(nobody.c_str(), MAX_ROWS, D, &c), FP_STATUS_UNAVAILABLE);
  CHECK(std::strstr(fp_last_error(), "nobody-serves-this") != nullptr, "message %s",
        fp_last_error());
  CHECK(c == sentinel, "out written on error");
  fp_shm_client_free(nullptr);
}

void test_patch_errors(fp_shm_client *c, const std::vector<float> &hidden,
                       const std::string &service) {
  Outputs o;
  auto expect = [&](const char *what, fp_status want, fp_status got) {
    checks++;
    if (got != want) {
      failures++;
      std::fprintf(stderr, "FAIL %s: status %d, expected %d (%s)\n", what, int(got), int(want),
                   fp_last_error());
    }
    CHECK(o.untouched(), "%s: outputs written", what);
    CHECK(fp_last_error()[0] != '\0', "%s: no message", what);
    o.poison();
  };
  const uint64_t dl = 2000 * kMs;
  expect("NULL client", FP_STATUS_NULL_POINTER,
         fp_shm_client_patch(nullptr, hidden.data(), ROWS, D, dl, o.action.data(), ROWS * A,
                             o.hidden.data(), ROWS * D, &o.info));
  expect("NULL hidden", FP_STATUS_NULL_POINTER,
         fp_shm_client_patch(c, nullptr, ROWS, D, dl, o.action.data(), ROWS * A,
                             o.hidden.data(), ROWS * D, &o.info));
  expect("NULL action_out", FP_STATUS_NULL_POINTER,
         fp_shm_client_patch(c, hidden.data(), ROWS, D, dl, nullptr, ROWS * A, o.hidden.data(),
                             ROWS * D, &o.info));
  expect("wrong dim", FP_STATUS_SHAPE_MISMATCH,
         fp_shm_client_patch(c, hidden.data(), ROWS, D - 1, dl, o.action.data(), ROWS * A,
                             o.hidden.data(), ROWS * D, &o.info));
  CHECK(std::strstr(fp_last_error(), "dim") != nullptr, "message %s", fp_last_error());
  expect("short hidden_out", FP_STATUS_SHAPE_MISMATCH,
         fp_shm_client_patch(c, hidden.data(), ROWS, D, dl, o.action.data(), ROWS * A,
                             o.hidden.data(), ROWS * D - 1, &o.info));
  expect("0 rows", FP_STATUS_INVALID_ARGUMENT,
         fp_shm_client_patch(c, hidden.data(), 0, D, dl, o.action.data(), 0, nullptr, 0,
                             &o.info));
  {
    const std::vector<float> big(51 * D, 0.1f);
    expect("51 rows for max_rows 50", FP_STATUS_INVALID_ARGUMENT,
           fp_shm_client_patch(c, big.data(), 51, D, dl, o.action.data(), ROWS * A, nullptr, 0,
                               &o.info));
  }
  // Known only from the answer: action_len is not rows * A.
  expect("short action_out", FP_STATUS_INVALID_ARGUMENT,
         fp_shm_client_patch(c, hidden.data(), ROWS, D, dl, o.action.data(), ROWS * A - 1,
                             o.hidden.data(), ROWS * D, &o.info));
  // The sidecar's own verdict, passed through: NaN hidden states.
  {
    std::vector<float> nan = hidden;
    nan[3 * D + 5] = NAN;
    expect("NaN hidden (sidecar)", FP_STATUS_NON_FINITE, patch(c, nan, o, dl));
    CHECK(std::strstr(fp_last_error(), "rejected") != nullptr, "message %s", fp_last_error());
  }
  // A client opened for more rows than the sidecar's --max-rows: the sidecar refuses.
  {
    fp_shm_client *wide = nullptr;
    CHECK_STATUS(fp_shm_client_open(service.c_str(), 64, D, &wide), FP_STATUS_OK);
    if (wide) {
      const std::vector<float> rows60(60 * D, 0.1f);
      std::vector<float> action(60 * A, 0.0f);
      const fp_status st = fp_shm_client_patch(wide, rows60.data(), 60, D, dl, action.data(),
                                               action.size(), nullptr, 0, &o.info);
      expect("60 rows for a sidecar of max 50 (sidecar)", FP_STATUS_INVALID_ARGUMENT, st);
      CHECK(std::strstr(fp_last_error(), "rejected") != nullptr, "message %s", fp_last_error());
      // The same client is served once its request fits.
      Outputs w;
      CHECK_STATUS(patch(wide, hidden, w, dl), FP_STATUS_OK);
      fp_shm_client_free(wide);
    }
  }
}

void test_patch(const std::string &reb, const std::string &service, const std::string &workdir,
                const std::string &cli) {
  test_open_errors(service);
  const std::vector<float> hidden = make_hidden(ROWS);
  Reference ref;
  const bool have_ref = run_cli_patch(cli, reb, workdir, hidden, ref);
  CHECK(ref.route != 0, "the test data should take an expert route (CLI route %lld)",
        static_cast<long long>(ref.route));

  int tries = 0;
  const auto t0 = Clock::now();
  fp_shm_client *c = open_client(service, 60.0, tries);
  if (!c) return;
  Outputs o;
  CHECK_STATUS(patch_until_served(c, hidden, o, 60.0, tries), FP_STATUS_OK);
  std::printf("test_shm: sidecar served after %.2f s (%d patch tries)\n", seconds_since(t0),
              tries);
  if (have_ref) {
    const double d = diff_to_reference(o, ref, true);
    CHECK(d <= 1e-5, "sidecar vs failpatch patch: max diff %g (route %u vs %lld)", d,
          o.info.route, static_cast<long long>(ref.route));
    for (size_t r = K + 1; r < 16; r++)
      CHECK(o.info.probs[r] == 0.0f, "probs[%zu] = %g past num_routes", r, o.info.probs[r]);
    std::printf("test_shm: fp_shm_client_patch == failpatch patch (route %u, max diff %.3g)\n",
                o.info.route, d);
  }
  const Outputs first = o;

  // Without Z' and without info_out.
  Outputs v;
  CHECK_STATUS(fp_shm_client_patch(c, hidden.data(), ROWS, D, 2000 * kMs, v.action.data(),
                                   v.action.size(), nullptr, 0, nullptr),
               FP_STATUS_OK);
  CHECK(v.action == first.action, "v without Z' differs");
  // Armed ahead of the request (as when the step's forward pass starts): served the same.
  CHECK_STATUS(fp_shm_client_arm(nullptr), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_client_arm(c), FP_STATUS_OK);
  Outputs armed;
  CHECK_STATUS(fp_shm_client_patch(c, hidden.data(), ROWS, D, 2000 * kMs, armed.action.data(),
                                   armed.action.size(), nullptr, 0, nullptr),
               FP_STATUS_OK);
  CHECK(armed.action == first.action, "v after arm differs");
  // Zero-copy on the caller's side: Z written straight into the loaned request.
  {
    float *slot = nullptr;
    Outputs loaned;
    CHECK_STATUS(fp_shm_client_loan(nullptr, ROWS, &slot), FP_STATUS_NULL_POINTER);
    CHECK_STATUS(fp_shm_client_loan(c, ROWS, nullptr), FP_STATUS_NULL_POINTER);
    CHECK_STATUS(fp_shm_client_loan(c, 0, &slot), FP_STATUS_INVALID_ARGUMENT);
    CHECK_STATUS(fp_shm_client_send_loaned(c, 2000 * kMs, loaned.action.data(),
                                           loaned.action.size(), nullptr, 0, nullptr),
                 FP_STATUS_INVALID_ARGUMENT);
    CHECK(loaned.untouched(), "send_loaned without a loan wrote outputs");
    CHECK_STATUS(fp_shm_client_loan(c, ROWS, &slot), FP_STATUS_OK);
    CHECK(slot != nullptr, "no loan address");
    if (slot) std::memcpy(slot, hidden.data(), size_t(ROWS) * D * sizeof(float));
    CHECK_STATUS(fp_shm_client_send_loaned(c, 2000 * kMs, loaned.action.data(),
                                           loaned.action.size(), nullptr, 0, &loaned.info),
                 FP_STATUS_OK);
    CHECK(loaned.action == first.action, "v of a loaned request differs");
    CHECK(loaned.info.route == first.info.route, "route of a loaned request differs");
    CHECK_STATUS(fp_shm_client_send_loaned(c, 2000 * kMs, loaned.action.data(),
                                           loaned.action.size(), nullptr, 0, nullptr),
                 FP_STATUS_INVALID_ARGUMENT);
  }
  CHECK(std::memcmp(v.hidden.data(), Outputs().hidden.data(), v.hidden.size() * 4) == 0,
        "hidden_out NULL, yet Z' written");
  // Fewer rows than max_rows: the first rows of the answer are the same rows' patch only
  // when the route agrees, so just check sizes and finiteness.
  {
    const std::vector<float> three(hidden.begin(), hidden.begin() + 3 * D);
    std::vector<float> action(3 * A, NAN);
    fp_patch_info info{};
    CHECK_STATUS(fp_shm_client_patch(c, three.data(), 3, D, 2000 * kMs, action.data(),
                                     action.size(), nullptr, 0, &info),
                 FP_STATUS_OK);
    for (float x : action) CHECK(std::isfinite(x), "3-row action %g", x);
    CHECK(info.num_routes == K + 1 && info.route <= K, "3-row route %u of %u", info.route,
          info.num_routes);
  }

  test_patch_errors(c, hidden, service);
  // Served as before after all the errors.
  o.poison();
  CHECK_STATUS(patch(c, hidden, o, 2000 * kMs), FP_STATUS_OK);
  CHECK(o.action == first.action && o.hidden == first.hidden, "results changed after errors");

  // Latency of a served round trip (debug builds are slow; only reported).
  {
    double worst = 0, total = 0;
    const int n = 50;
    for (int i = 0; i < n; i++) {
      const auto t = Clock::now();
      CHECK_STATUS(patch(c, hidden, o, 2000 * kMs), FP_STATUS_OK);
      const double s = seconds_since(t);
      worst = std::fmax(worst, s);
      total += s;
    }
    std::printf("test_shm: %d round trips of %zux%zu: mean %.1f us, worst %.1f us\n", n, ROWS, D,
                total / n * 1e6, worst * 1e6);
  }

  // The sidecar dies: every call returns FP_STATUS_TIMEOUT by its deadline, outputs untouched.
  if (!harness("kill-sidecar")) {
    fp_shm_client_free(c);
    return;
  }
  for (int i = 0; i < 3; i++) {
    o.poison();
    const auto t = Clock::now();
    const fp_status st = patch(c, hidden, o, 200 * kMs);
    const double s = seconds_since(t);
    CHECK_STATUS(st, FP_STATUS_TIMEOUT);
    CHECK(s >= 0.19 && s < 1.0, "a 200 ms deadline returned after %.3f s", s);
    CHECK(o.untouched(), "a timeout wrote outputs");
    CHECK(std::strstr(fp_last_error(), "deadline") != nullptr, "message %s", fp_last_error());
    if (i == 0) std::printf("test_shm: sidecar killed: FP_STATUS_TIMEOUT after %.3f s\n", s);
  }
  // A zero deadline returns at once.
  {
    o.poison();
    const auto t = Clock::now();
    CHECK_STATUS(patch(c, hidden, o, 0), FP_STATUS_TIMEOUT);
    CHECK(seconds_since(t) < 0.1, "deadline 0 took %.3f s", seconds_since(t));
    CHECK(o.untouched(), "a timeout wrote outputs");
  }

  // A new sidecar: the same handle is served again.
  if (!harness("restart-sidecar")) {
    fp_shm_client_free(c);
    return;
  }
  const auto t1 = Clock::now();
  CHECK_STATUS(patch_until_served(c, hidden, o, 60.0, tries), FP_STATUS_OK);
  std::printf("test_shm: restarted sidecar served the same client after %.2f s (%d tries)\n",
              seconds_since(t1), tries);
  CHECK(o.action == first.action && o.hidden == first.hidden &&
            std::memcmp(&o.info, &first.info, sizeof o.info) == 0,
        "the restarted sidecar answers differently");
  for (int i = 0; i < 5; i++) {
    Outputs again;
    CHECK_STATUS(patch(c, hidden, again, 2000 * kMs), FP_STATUS_OK);
    CHECK(again.action == first.action, "restarted: answer %d differs", i);
  }
  fp_shm_client_free(c);
}

// The observation of the small test policy (as in test_policy.cpp).
struct Observation {
  std::vector<float> image = std::vector<float>(IMG);
  uint8_t image_mask[1] = {1};
  int64_t tokens[L] = {1, 17, 42, 255, 3};
  uint8_t lang_mask[L] = {1, 1, 1, 1, 0};
  int64_t image_shape[4] = {1, 3, 32, 32};
  int64_t mask_shape[1] = {1};
  int64_t lang_shape[2] = {1, static_cast<int64_t>(L)};

  Observation() {
    for (size_t i = 0; i < IMG; i++) image[i] = 0.5f * std::sin(0.01f * i);
  }
  std::vector<fp_tensor> tensors() const {
    return {
        {"image_0", FP_DTYPE_F32, image_shape, 4, image.data(), IMG * sizeof(float)},
        {"image_0_mask", FP_DTYPE_BOOL, mask_shape, 1, image_mask, 1},
        {"lang_tokens", FP_DTYPE_I64, lang_shape, 2, tokens, sizeof tokens},
        {"lang_mask", FP_DTYPE_BOOL, lang_shape, 2, lang_mask, sizeof lang_mask},
    };
  }
};

void test_chunks(const std::string &service, const std::string &policy_dir,
                 const std::string &reb_path) {
  fp_shm_chunk_subscriber *const sentinel =
      reinterpret_cast<fp_shm_chunk_subscriber *>(uintptr_t{0xDEADBEEF});
  fp_shm_chunk_subscriber *s = sentinel;
  CHECK_STATUS(fp_shm_chunk_subscriber_open(nullptr, &s), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_chunk_subscriber_open(service.c_str(), nullptr), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_chunk_subscriber_open("", &s), FP_STATUS_INVALID_ARGUMENT);
  CHECK(s == sentinel, "out written on error");
  fp_shm_chunk_subscriber_free(nullptr);
  s = nullptr;
  // Before any publisher: the subscriber creates the service.
  CHECK_STATUS(fp_shm_chunk_subscriber_open(service.c_str(), &s), FP_STATUS_OK);
  if (!s) return;

  std::vector<float> actions(H * R + 4);
  auto poison = [&](fp_action_chunk &h) {
    std::memset(actions.data(), 0xA5, actions.size() * sizeof(float));
    std::memset(&h, 0xA5, sizeof h);
  };
  auto untouched = [&](const fp_action_chunk &h) {
    std::vector<float> fresh(actions.size());
    fp_action_chunk fh;
    std::memset(fresh.data(), 0xA5, fresh.size() * sizeof(float));
    std::memset(&fh, 0xA5, sizeof fh);
    return std::memcmp(fresh.data(), actions.data(), fresh.size() * sizeof(float)) == 0 &&
           std::memcmp(&fh, &h, sizeof h) == 0;
  };
  fp_action_chunk header;
  poison(header);
  CHECK_STATUS(fp_shm_chunk_subscriber_receive(s, 0, actions.data(), actions.size(), &header),
               FP_STATUS_TIMEOUT);
  CHECK(untouched(header), "a timeout wrote outputs");
  {
    const auto t = Clock::now();
    CHECK_STATUS(
        fp_shm_chunk_subscriber_receive(s, 50 * kMs, actions.data(), actions.size(), &header),
        FP_STATUS_TIMEOUT);
    const double sec = seconds_since(t);
    CHECK(sec >= 0.045 && sec < 1.0, "a 50 ms receive timeout took %.3f s", sec);
    CHECK(untouched(header), "a timeout wrote outputs");
  }
  CHECK_STATUS(fp_shm_chunk_subscriber_receive(nullptr, 0, actions.data(), actions.size(), &header),
               FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_chunk_subscriber_receive(s, 0, nullptr, actions.size(), &header),
               FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_shm_chunk_subscriber_receive(s, 0, actions.data(), actions.size(), nullptr),
               FP_STATUS_NULL_POINTER);
  CHECK(untouched(header), "NULL arguments wrote outputs");

  // A controller publishing on the service.
  const fp_controller_options defaults = fp_controller_options_default();
  CHECK(defaults.chunk_service == nullptr, "default chunk_service is not NULL");
  fp_reb *reb = nullptr;
  CHECK_STATUS(fp_reb_load(reb_path.c_str(), &reb), FP_STATUS_OK);
  fp_controller_options opt = defaults;
  opt.n_exec = 6;
  opt.lead = 3;
  opt.seed = 11;
  opt.chunk_service = "";
  fp_controller *const csentinel = reinterpret_cast<fp_controller *>(uintptr_t{0xDEADBEEF});
  fp_controller *c = csentinel;
  CHECK_STATUS(fp_controller_new(policy_dir.c_str(), reb, &opt, &c), FP_STATUS_INVALID_ARGUMENT);
  CHECK(c == csentinel, "controller written on error");
  CHECK(std::strstr(fp_last_error(), "chunk service") != nullptr, "message %s", fp_last_error());
  opt.chunk_service = service.c_str();
  c = nullptr;
  CHECK_STATUS(fp_controller_new(policy_dir.c_str(), reb, &opt, &c), FP_STATUS_OK);
  fp_reb_free(reb);
  if (!c) {
    fp_shm_chunk_subscriber_free(s);
    return;
  }
  Observation obs;
  const auto inputs = obs.tensors();
  std::vector<float> action(R);
  fp_tick_status ts = FP_TICK_NOT_READY;
  const uint64_t before = monotonic_ns();
  const auto start = Clock::now();
  while (ts != FP_TICK_OK && seconds_since(start) < 60.0) {
    CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), inputs.size()), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    if (ts != FP_TICK_OK) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  CHECK(ts == FP_TICK_OK, "no chunk within 60 s");
  // The worker publishes a chunk before handing it to the controller: chunk 0 is there.
  poison(header);
  CHECK_STATUS(
      fp_shm_chunk_subscriber_receive(s, 5000 * kMs, actions.data(), actions.size(), &header),
      FP_STATUS_OK);
  CHECK(header.version == 1 && header.flags == 0, "version %u flags %u", header.version,
        header.flags);
  CHECK(header.seq == 0 && header.chunk == 0 && header.episode == 0, "seq %llu chunk %u",
        (unsigned long long)header.seq, header.chunk);
  CHECK(header.rows == H && header.action_dim == R && header.n_exec == 6,
        "rows %u action_dim %u n_exec %u", header.rows, header.action_dim, header.n_exec);
  for (size_t i = 0; i < 16; i++) {
    if (i < N)
      CHECK(header.routes[i] <= K, "routes[%zu] = %u", i, unsigned(header.routes[i]));
    else
      CHECK(header.routes[i] == 255, "routes[%zu] = %u past N", i, unsigned(header.routes[i]));
  }
  const uint64_t now = monotonic_ns();
  CHECK(before <= header.t_obs_ns && header.t_obs_ns <= header.t_ready_ns &&
            header.t_ready_ns <= now,
        "timestamps: before %llu obs %llu ready %llu now %llu", (unsigned long long)before,
        (unsigned long long)header.t_obs_ns, (unsigned long long)header.t_ready_ns,
        (unsigned long long)now);
  for (size_t i = 0; i < H * R; i++) CHECK(std::isfinite(actions[i]), "action %g", actions[i]);
  CHECK(std::memcmp(actions.data(), action.data(), R * sizeof(float)) == 0,
        "the first tick's action is not row 0 of the published chunk");
  for (size_t i = H * R; i < actions.size(); i++) {
    uint32_t bits;
    std::memcpy(&bits, &actions[i], 4);
    CHECK(bits == 0xA5A5A5A5u, "actions_out[%zu] past rows * action_dim written", i);
  }
  std::printf("test_shm: chunk 0 received (routes %u %u %u %u, ready %.2f ms after obs)\n",
              unsigned(header.routes[0]), unsigned(header.routes[1]), unsigned(header.routes[2]),
              unsigned(header.routes[3]), (header.t_ready_ns - header.t_obs_ns) / 1e6);

  // Keep ticking: the next chunk arrives with seq 1. A too small buffer is an error that
  // writes nothing and keeps the chunk, so the next call returns seq 1 in full, then 2.
  bool small_checked = false;
  uint64_t last_seq = 0;
  const auto t2 = Clock::now();
  while (last_seq < 2 && seconds_since(t2) < 60.0) {
    CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), inputs.size()), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    poison(header);
    const fp_status st = small_checked
                             ? fp_shm_chunk_subscriber_receive(s, 0, actions.data(),
                                                               actions.size(), &header)
                             : fp_shm_chunk_subscriber_receive(s, 0, actions.data(),
                                                               H * R - 1, &header);
    if (st == FP_STATUS_TIMEOUT) {
      CHECK(untouched(header), "a timeout wrote outputs");
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      continue;
    }
    if (!small_checked) {
      CHECK_STATUS(st, FP_STATUS_INVALID_ARGUMENT);
      CHECK(untouched(header), "a too small buffer was written");
      small_checked = true;
      continue;
    }
    CHECK_STATUS(st, FP_STATUS_OK);
    if (st != FP_STATUS_OK) break;
    CHECK(header.seq == last_seq + 1 && header.chunk == header.seq, "seq %llu after %llu",
          (unsigned long long)header.seq, (unsigned long long)last_seq);
    CHECK(header.rows == H && header.action_dim == R, "rows %u dims %u", header.rows,
          header.action_dim);
    last_seq = header.seq;
  }
  CHECK(last_seq == 2, "chunks 1 and 2 did not arrive within 60 s (last seq %llu)",
        (unsigned long long)last_seq);
  struct fp_controller_stats st;
  std::memset(&st, 0, sizeof st);
  st.struct_size = sizeof st;
  CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
  CHECK(st.errors == 0, "controller errors %llu", (unsigned long long)st.errors);
  std::printf("test_shm: controller published chunks 0..%llu to the subscriber\n",
              (unsigned long long)last_seq);
  fp_controller_free(c);
  fp_shm_chunk_subscriber_free(s);
}

}  // namespace

int main(int argc, char **argv) {
  if (argc != 8) {
    std::fprintf(stderr,
                 "usage: %s REB SERVICE CHUNK_SERVICE POLICY_DIR POLICY_REB WORKDIR CLI\n",
                 argv[0]);
    return 2;
  }
  const std::string reb = argv[1], service = argv[2], chunk_service = argv[3],
                    policy_dir = argv[4], policy_reb = argv[5], workdir = argv[6],
                    cli = argv[7];
  test_patch(reb, service, workdir, cli);
  test_chunks(chunk_service, policy_dir, policy_reb);
  std::printf("test_shm: %d checks, %d failures\n", checks, failures);
  return failures == 0 ? 0 : 1;
}
