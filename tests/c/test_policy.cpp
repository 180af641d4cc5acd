// C++17 test of the policy and controller half of the C ABI (contract 4): fp_policy_load,
// fp_policy_dims, fp_policy_infer (seeded and with given noise, with and without a
// patcher, agreement with `failpatch run`, every bad input), and fp_controller_* on the
// small test policy.
//
// usage: test_policy POLICY_DIR REB REB_WRONG_WIDTH WORKDIR CLI
//   POLICY_DIR       export-test-policy --small (H=8, A=6, d=64, N=4, 6 robot dims)
//   REB              init-reb --hidden-dim 64 --expert-dim 24 --experts 3 --action-dim 6
//                    --seed 1 (matches the policy; routes some steps to experts)
//   REB_WRONG_WIDTH  init-reb --hidden-dim 32 ... (does not)
//   WORKDIR          writable directory for the CLI comparison
//   CLI              the failpatch binary
// Exit status 0 when every check passed; each failure prints one line.
#include "failpatch.h"
#include "check.hpp"
#include "st_mini.h"

#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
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

constexpr size_t H = 8, A = 6, D = 64, N = 4, R = 6, IMG = 3 * 32 * 32, L = 5;

// The observation of the small test policy, owning its buffers.
struct Observation {
  std::vector<float> image = std::vector<float>(IMG);
  uint8_t image_mask[1] = {1};
  int64_t tokens[L] = {1, 17, 42, 255, 3};
  uint8_t lang_mask[L] = {1, 1, 1, 1, 0};
  int64_t image_shape[4] = {1, 3, 32, 32};
  int64_t mask_shape[1] = {1};
  int64_t lang_shape[2] = {1, static_cast<int64_t>(L)};

  explicit Observation(float phase = 0.0f) {
    for (size_t i = 0; i < IMG; i++) image[i] = 0.5f * std::sin(0.01f * i + phase);
  }

  std::array<fp_tensor, 4> tensors() const {
    return {{
        {"image_0", FP_DTYPE_F32, image_shape, 4, image.data(), IMG * sizeof(float)},
        {"image_0_mask", FP_DTYPE_BOOL, mask_shape, 1, image_mask, 1},
        {"lang_tokens", FP_DTYPE_I64, lang_shape, 2, tokens, sizeof tokens},
        {"lang_mask", FP_DTYPE_BOOL, lang_shape, 2, lang_mask, sizeof lang_mask},
    }};
  }

  // The same observation as a safetensors file for `failpatch run --obs`.
  bool write(const std::string &path) const {
    const st_tensor t[4] = {
        {"image_0", "F32", image_shape, 4, image.data(), IMG * sizeof(float)},
        {"image_0_mask", "BOOL", mask_shape, 1, image_mask, 1},
        {"lang_tokens", "I64", lang_shape, 2, tokens, sizeof tokens},
        {"lang_mask", "BOOL", lang_shape, 2, lang_mask, sizeof lang_mask},
    };
    return st_write(path.c_str(), t, 4) == 0;
  }
};

constexpr float kSentinel = -12345.0f;
constexpr uint32_t kRouteSentinel = 0xC0FFEEu;

bool all_sentinel(const std::vector<float> &v) {
  for (float x : v)
    if (std::memcmp(&x, &kSentinel, sizeof x) != 0) return false;
  return true;
}
bool all_sentinel(const std::vector<uint32_t> &v) {
  for (uint32_t x : v)
    if (x != kRouteSentinel) return false;
  return true;
}

struct Infer {
  std::vector<float> actions = std::vector<float>(H * R, kSentinel);
  std::vector<uint32_t> routes = std::vector<uint32_t>(N, kRouteSentinel);
};

fp_status infer(fp_policy *policy, const fp_tensor *inputs, size_t n, uint64_t seed,
                fp_patcher *patcher, Infer &out, const float *noise = nullptr,
                size_t noise_len = 0) {
  return fp_policy_infer(policy, inputs, n, noise, noise_len, seed, patcher, out.actions.data(),
                         out.actions.size(), out.routes.data(), out.routes.size());
}

void test_load_and_dims(const std::string &dir, const std::string &workdir) {
  fp_policy *const sentinel = reinterpret_cast<fp_policy *>(uintptr_t{0xDEADBEEF});
  fp_policy *p = sentinel;
  const std::string missing = workdir + "/no-such-policy";
  CHECK_STATUS(fp_policy_load(missing.c_str(), nullptr, &p), FP_STATUS_IO);
  CHECK(p == sentinel, "out written on IO error");
  CHECK(std::strstr(fp_last_error(), "no-such-policy") != nullptr, "message %s",
        fp_last_error());
  CHECK_STATUS(fp_policy_load(nullptr, nullptr, &p), FP_STATUS_NULL_POINTER);
  CHECK(p == sentinel, "out written for a NULL dir");
  CHECK_STATUS(fp_policy_load(dir.c_str(), nullptr, nullptr), FP_STATUS_NULL_POINTER);
  // A directory whose policy.json is garbage.
  const std::string bad = workdir + "/bad-policy";
  std::system(("mkdir -p '" + bad + "' && echo '{not json' > '" + bad + "/policy.json'").c_str());
  CHECK_STATUS(fp_policy_load(bad.c_str(), nullptr, &p), FP_STATUS_INVALID_FORMAT);
  CHECK(p == sentinel, "out written on a format error");

  const fp_policy_options defaults = fp_policy_options_default();
  CHECK(defaults.backend == FP_BACKEND_TRACT, "default backend %d", int(defaults.backend));
  // A backend value that no FP_BACKEND_* names is refused (it is never trusted as an enum).
  fp_policy_options unknown = defaults;
  unknown.backend = 99;
  CHECK_STATUS(fp_policy_load(dir.c_str(), &unknown, &p), FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), "backend") != nullptr, "message %s", fp_last_error());
  p = nullptr;
  CHECK_STATUS(fp_policy_load(dir.c_str(), &defaults, &p), FP_STATUS_OK);
  struct fp_policy_dims d{};
  CHECK_STATUS(fp_policy_dims(p, &d), FP_STATUS_OK);
  CHECK(d.horizon == H, "horizon %zu", d.horizon);
  CHECK(d.action_dim == A, "action_dim %zu", d.action_dim);
  CHECK(d.hidden_dim == D, "hidden_dim %zu", d.hidden_dim);
  CHECK(d.num_steps == N, "num_steps %zu", d.num_steps);
  CHECK(d.n_exec == H, "n_exec %zu", d.n_exec);
  CHECK(d.robot_dims == R, "robot_dims %zu", d.robot_dims);
  CHECK(d.num_inputs == 4, "num_inputs %zu", d.num_inputs);
  CHECK_STATUS(fp_policy_dims(p, nullptr), FP_STATUS_NULL_POINTER);
  fp_policy_free(p);
}

// Runs `failpatch run` and reads back `actions` and `routes`.
bool run_cli(const std::string &cli, const std::string &dir, const std::string &reb,
             const std::string &obs, const std::string &noise_or_seed, const std::string &out,
             std::vector<float> &actions, std::vector<int64_t> &routes) {
  std::string cmd = "'" + cli + "' run --policy '" + dir + "' --obs '" + obs + "' --out '" +
                    out + "' " + noise_or_seed;
  if (!reb.empty()) cmd += " --reb '" + reb + "'";
  cmd += " >/dev/null";
  int rc = std::system(cmd.c_str());
  CHECK(rc == 0, "`%s` exited with %d", cmd.c_str(), rc);
  if (rc != 0) return false;
  st_file f;
  if (st_open(out.c_str(), &f) != 0) {
    CHECK(false, "open %s (written by `%s`)", out.c_str(), cmd.c_str());
    return false;
  }
  actions.assign(H * R, 0.0f);
  routes.assign(N, -1);
  bool ok = st_get_f32(&f, "actions", actions.data(), H * R) == 0 &&
            st_get_int(&f, "routes", routes.data(), N) == 0;
  st_close(&f);
  CHECK(ok, "read actions/routes from %s", out.c_str());
  return ok;
}

double max_diff(const std::vector<float> &a, const std::vector<float> &b) {
  double worst = 0;
  for (size_t i = 0; i < a.size() && i < b.size(); i++)
    worst = std::fmax(worst, std::fabs(double(a[i]) - double(b[i])));
  return a.size() == b.size() ? worst : INFINITY;
}

void test_infer(const std::string &dir, const std::string &reb_path,
                const std::string &wrong_reb_path, const std::string &workdir,
                const std::string &cli) {
  fp_policy *policy = nullptr;
  CHECK_STATUS(fp_policy_load(dir.c_str(), nullptr, &policy), FP_STATUS_OK);
  if (!policy) return;
  Observation obs;
  auto inputs = obs.tensors();

  // Seeded base policy: deterministic, finite, Null routes.
  Infer a, b, c;
  CHECK_STATUS(infer(policy, inputs.data(), 4, 7, nullptr, a), FP_STATUS_OK);
  CHECK_STATUS(infer(policy, inputs.data(), 4, 7, nullptr, b), FP_STATUS_OK);
  CHECK_STATUS(infer(policy, inputs.data(), 4, 8, nullptr, c), FP_STATUS_OK);
  CHECK(a.actions == b.actions, "same seed, different actions");
  CHECK(max_diff(a.actions, c.actions) > 1e-4, "seeds 7 and 8 gave the same actions");
  for (float x : a.actions) CHECK(std::isfinite(x), "non-finite action %g", x);
  for (uint32_t r : a.routes) CHECK(r == 0, "route %u without a patcher", r);
  // routes_out may be NULL.
  std::vector<float> only(H * R, kSentinel);
  CHECK_STATUS(fp_policy_infer(policy, inputs.data(), 4, nullptr, 0, 7, nullptr, only.data(),
                               only.size(), nullptr, 0),
               FP_STATUS_OK);
  CHECK(only == a.actions, "routes_out NULL changed the actions");

  // Inputs in another order are matched by name.
  std::array<fp_tensor, 4> shuffled = {inputs[3], inputs[1], inputs[0], inputs[2]};
  Infer s;
  CHECK_STATUS(infer(policy, shuffled.data(), 4, 7, nullptr, s), FP_STATUS_OK);
  CHECK(s.actions == a.actions, "input order changed the result");

  // A different observation changes the actions.
  Observation other(1.0f);
  auto other_inputs = other.tensors();
  Infer o;
  CHECK_STATUS(infer(policy, other_inputs.data(), 4, 7, nullptr, o), FP_STATUS_OK);
  CHECK(max_diff(a.actions, o.actions) > 1e-5, "the observation does not matter");

  // Agreement with `failpatch run --seed 7` (same N(0, I) draw) and with given noise.
  const std::string obs_path = workdir + "/c_obs.safetensors";
  CHECK(obs.write(obs_path), "write %s", obs_path.c_str());
  std::vector<float> cli_actions;
  std::vector<int64_t> cli_routes;
  if (run_cli(cli, dir, "", obs_path, "--seed 7", workdir + "/c_run_seed.safetensors",
              cli_actions, cli_routes)) {
    CHECK(max_diff(cli_actions, a.actions) <= 1e-5, "C vs CLI (seed 7): %g",
          max_diff(cli_actions, a.actions));
  }

  std::vector<float> noise(H * A);
  for (size_t i = 0; i < noise.size(); i++) noise[i] = std::cos(0.37f * float(i)) * 0.8f;
  const int64_t noise_shape[3] = {1, int64_t(H), int64_t(A)};
  const st_tensor nt = {"noise", "F32", noise_shape, 3, noise.data(), noise.size() * 4};
  const std::string noise_path = workdir + "/c_noise.safetensors";
  CHECK(st_write(noise_path.c_str(), &nt, 1) == 0, "write noise");

  fp_reb *reb = nullptr;
  CHECK_STATUS(fp_reb_load(reb_path.c_str(), &reb), FP_STATUS_OK);
  fp_patcher *patcher = nullptr;
  CHECK_STATUS(fp_patcher_new(reb, H, &patcher), FP_STATUS_OK);
  if (!patcher) return;

  Infer g, gp;
  CHECK_STATUS(infer(policy, inputs.data(), 4, 0, nullptr, g, noise.data(), noise.size()),
               FP_STATUS_OK);
  CHECK_STATUS(infer(policy, inputs.data(), 4, 0, patcher, gp, noise.data(), noise.size()),
               FP_STATUS_OK);
  for (uint32_t r : gp.routes) CHECK(r <= 3, "route %u of a K=3 REB", r);
  if (run_cli(cli, dir, "", obs_path, "--noise '" + noise_path + "'",
              workdir + "/c_run_noise.safetensors", cli_actions, cli_routes)) {
    CHECK(max_diff(cli_actions, g.actions) <= 1e-5, "C vs CLI (given noise): %g",
          max_diff(cli_actions, g.actions));
  }
  if (run_cli(cli, dir, reb_path, obs_path, "--noise '" + noise_path + "'",
              workdir + "/c_run_reb.safetensors", cli_actions, cli_routes)) {
    CHECK(max_diff(cli_actions, gp.actions) <= 1e-5, "C vs CLI (patched): %g",
          max_diff(cli_actions, gp.actions));
    for (size_t i = 0; i < N; i++)
      CHECK(cli_routes[i] == int64_t(gp.routes[i]), "route %zu: CLI %lld, C %u", i,
            static_cast<long long>(cli_routes[i]), gp.routes[i]);
  }
  bool any_expert = false;
  for (uint32_t r : gp.routes) any_expert |= r != 0;
  CHECK(any_expert, "the test REB (init-reb --seed 1) should route some steps to an expert");
  CHECK(max_diff(g.actions, gp.actions) > 1e-6, "expert routes did not change the actions");
  std::printf("test_policy: patched routes [%u %u %u %u], C == failpatch run\n", gp.routes[0],
              gp.routes[1], gp.routes[2], gp.routes[3]);
  // Seeded with the patcher: deterministic too.
  Infer p1, p2;
  CHECK_STATUS(infer(policy, inputs.data(), 4, 7, patcher, p1), FP_STATUS_OK);
  CHECK_STATUS(infer(policy, inputs.data(), 4, 7, patcher, p2), FP_STATUS_OK);
  CHECK(p1.actions == p2.actions && p1.routes == p2.routes, "patched, same seed, different");

  // Bad inputs: each fails with its code and leaves actions and routes untouched.
  auto expect_fail = [&](const char *what, fp_status want, const fp_tensor *in, size_t n,
                         fp_patcher *pt = nullptr, const float *nz = nullptr,
                         size_t nz_len = 0) {
    Infer bad;
    fp_status got = infer(policy, in, n, 7, pt, bad, nz, nz_len);
    checks++;
    if (got != want) {
      failures++;
      std::fprintf(stderr, "FAIL %s: status %d, expected %d (%s)\n", what, int(got), int(want),
                   fp_last_error());
    }
    CHECK(all_sentinel(bad.actions) && all_sentinel(bad.routes), "%s: outputs written", what);
    CHECK(fp_last_error()[0] != '\0', "%s: no message", what);
  };
  expect_fail("missing input", FP_STATUS_INVALID_ARGUMENT, inputs.data(), 3);
  CHECK(std::strstr(fp_last_error(), "lang_mask") != nullptr, "message %s", fp_last_error());
  expect_fail("no inputs", FP_STATUS_INVALID_ARGUMENT, nullptr, 0);
  expect_fail("NULL inputs", FP_STATUS_NULL_POINTER, nullptr, 4);
  {
    auto t = inputs;
    const int64_t wrong[4] = {1, 3, 32, 31};
    t[0].shape = wrong;
    expect_fail("wrong shape", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
    CHECK(std::strstr(fp_last_error(), "image_0") != nullptr, "message %s", fp_last_error());
  }
  {
    auto t = inputs;
    t[0].rank = 3;
    expect_fail("wrong rank", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
  }
  {
    auto t = inputs;
    t[2].dtype = FP_DTYPE_I32;
    t[2].byte_len = L * 4;
    expect_fail("wrong dtype", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
    CHECK(std::strstr(fp_last_error(), "lang_tokens") != nullptr, "message %s", fp_last_error());
  }
  {
    auto t = inputs;
    t[2].dtype = 77;  // no fp_dtype: refused by value
    expect_fail("unknown dtype", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
  }
  {
    auto t = inputs;
    t[0].byte_len -= 4;
    expect_fail("short byte_len", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
  }
  {
    auto t = inputs;
    t[0].data = nullptr;
    expect_fail("NULL data", FP_STATUS_SHAPE_MISMATCH, t.data(), 4);
  }
  {
    auto t = inputs;
    t[1].name = nullptr;
    expect_fail("NULL name", FP_STATUS_NULL_POINTER, t.data(), 4);
  }
  {
    Observation nan_obs;
    nan_obs.image[100] = NAN;
    auto t = nan_obs.tensors();
    expect_fail("NaN image", FP_STATUS_NON_FINITE, t.data(), 4);
  }
  expect_fail("short noise", FP_STATUS_SHAPE_MISMATCH, inputs.data(), 4, nullptr, noise.data(),
              noise.size() - 1);
  {
    std::vector<float> bad_noise = noise;
    bad_noise[3] = INFINITY;
    expect_fail("Inf noise", FP_STATUS_NON_FINITE, inputs.data(), 4, nullptr, bad_noise.data(),
                bad_noise.size());
  }
  // A patcher whose REB has another hidden width.
  fp_reb *wrong = nullptr;
  CHECK_STATUS(fp_reb_load(wrong_reb_path.c_str(), &wrong), FP_STATUS_OK);
  fp_patcher *wrong_patcher = nullptr;
  CHECK_STATUS(fp_patcher_new(wrong, H, &wrong_patcher), FP_STATUS_OK);
  expect_fail("REB of width 32", FP_STATUS_SHAPE_MISMATCH, inputs.data(), 4, wrong_patcher);
  // A patcher with too few rows for H.
  fp_patcher *short_patcher = nullptr;
  CHECK_STATUS(fp_patcher_new(reb, H - 1, &short_patcher), FP_STATUS_OK);
  {
    Infer bad;
    fp_status st = infer(policy, inputs.data(), 4, 7, short_patcher, bad);
    CHECK(st == FP_STATUS_INVALID_ARGUMENT || st == FP_STATUS_SHAPE_MISMATCH,
          "patcher with max_rows H-1: status %d (%s)", int(st), fp_last_error());
    CHECK(all_sentinel(bad.actions), "patcher with max_rows H-1: outputs written");
  }
  // Output sizes.
  {
    Infer bad;
    CHECK_STATUS(fp_policy_infer(policy, inputs.data(), 4, nullptr, 0, 7, nullptr,
                                 bad.actions.data(), bad.actions.size() - 1, nullptr, 0),
                 FP_STATUS_SHAPE_MISMATCH);
    CHECK_STATUS(fp_policy_infer(policy, inputs.data(), 4, nullptr, 0, 7, nullptr,
                                 bad.actions.data(), bad.actions.size(), bad.routes.data(), N + 1),
                 FP_STATUS_SHAPE_MISMATCH);
    CHECK_STATUS(fp_policy_infer(policy, inputs.data(), 4, nullptr, 0, 7, nullptr, nullptr,
                                 bad.actions.size(), nullptr, 0),
                 FP_STATUS_NULL_POINTER);
    CHECK_STATUS(fp_policy_infer(nullptr, inputs.data(), 4, nullptr, 0, 7, nullptr,
                                 bad.actions.data(), bad.actions.size(), nullptr, 0),
                 FP_STATUS_NULL_POINTER);
    CHECK(all_sentinel(bad.actions) && all_sentinel(bad.routes), "size errors wrote outputs");
  }
  // The policy still works after all the errors.
  Infer again;
  CHECK_STATUS(infer(policy, inputs.data(), 4, 7, nullptr, again), FP_STATUS_OK);
  CHECK(again.actions == a.actions, "results changed after errors");

  fp_patcher_free(short_patcher);
  fp_patcher_free(wrong_patcher);
  fp_reb_free(wrong);
  fp_patcher_free(patcher);
  fp_reb_free(reb);
  fp_policy_free(policy);
}

void test_controller(const std::string &dir, const std::string &reb_path,
                     const std::string &wrong_reb_path) {
  const fp_controller_options defaults = fp_controller_options_default();
  CHECK(defaults.n_exec == 0 && defaults.lead == 5 && !defaults.blend && defaults.seed == 0 &&
            defaults.backend == FP_BACKEND_TRACT,
        "defaults n_exec %zu lead %zu", defaults.n_exec, defaults.lead);
  CHECK(defaults.struct_size == sizeof defaults && defaults.patcher == nullptr &&
            defaults.worker_cpu == -1 && defaults.worker_priority == 0 && !defaults.lock_memory,
        "defaults struct_size %zu, worker_cpu %d, worker_priority %d", defaults.struct_size,
        defaults.worker_cpu, defaults.worker_priority);

  fp_reb *reb = nullptr, *wrong = nullptr;
  CHECK_STATUS(fp_reb_load(reb_path.c_str(), &reb), FP_STATUS_OK);
  CHECK_STATUS(fp_reb_load(wrong_reb_path.c_str(), &wrong), FP_STATUS_OK);

  fp_controller *const sentinel = reinterpret_cast<fp_controller *>(uintptr_t{0xDEADBEEF});
  fp_controller *c = sentinel;
  CHECK_STATUS(fp_controller_new(nullptr, reb, nullptr, &c), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, nullptr, nullptr), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_controller_new(dir.c_str(), wrong, nullptr, &c), FP_STATUS_SHAPE_MISMATCH);
  fp_controller_options bad = defaults;
  bad.lead = H;  // lead must be below n_exec (8)
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &bad, &c), FP_STATUS_INVALID_ARGUMENT);
  bad = defaults;
  bad.n_exec = H + 1;
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &bad, &c), FP_STATUS_INVALID_ARGUMENT);
  bad = defaults;
  bad.struct_size = offsetof(fp_controller_options, chunk_service);
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &bad, &c), FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), "struct_size") != nullptr, "message %s", fp_last_error());
  bad = defaults;
  bad.worker_cpu = -2;
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &bad, &c), FP_STATUS_INVALID_ARGUMENT);
  CHECK(c == sentinel, "controller written on error");

  // A caller compiled before the fields after chunk_service existed: its struct ends at
  // `patcher`. The bytes past it are garbage (a wild patcher pointer, priority -1): the
  // library must not read them, and takes their defaults.
  fp_controller_options opt = defaults;
  opt.struct_size = offsetof(fp_controller_options, patcher);
  std::memset(reinterpret_cast<char *>(&opt) + opt.struct_size, 0xFF,
              sizeof opt - opt.struct_size);
  opt.n_exec = 6;
  opt.lead = 3;
  opt.seed = 11;
  c = nullptr;
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &opt, &c), FP_STATUS_OK);
  fp_reb_free(reb);  // the controller keeps its own reference
  fp_reb_free(wrong);
  if (!c) return;

  std::vector<float> action(R, kSentinel);
  fp_tick_status ts = FP_TICK_HELD;
  // Not ready before any observation: action untouched.
  CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
  CHECK(ts == FP_TICK_NOT_READY, "tick before an observation: %d", int(ts));
  CHECK(all_sentinel(action), "not-ready tick wrote the action");
  CHECK_STATUS(fp_controller_tick(c, action.data(), R - 1, &ts), FP_STATUS_SHAPE_MISMATCH);
  CHECK_STATUS(fp_controller_tick(c, nullptr, R, &ts), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_controller_tick(c, action.data(), R, nullptr), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_controller_tick(nullptr, action.data(), R, &ts), FP_STATUS_NULL_POINTER);

  Observation obs;
  auto inputs = obs.tensors();
  CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), 3), FP_STATUS_INVALID_ARGUMENT);
  {
    auto t = inputs;
    t[0].byte_len = 4;
    CHECK_STATUS(fp_controller_push_observation(c, t.data(), 4), FP_STATUS_SHAPE_MISMATCH);
  }
  CHECK_STATUS(fp_controller_push_observation(nullptr, inputs.data(), 4),
               FP_STATUS_NULL_POINTER);

  // Nothing pushed yet: nothing to wait for.
  CHECK_STATUS(fp_controller_wait_ready(c, 1000), FP_STATUS_TIMEOUT);
  CHECK_STATUS(fp_controller_wait_ready(nullptr, 1000), FP_STATUS_NULL_POINTER);

  // Tick until the first chunk arrives (push every tick, like a control loop).
  const auto start = std::chrono::steady_clock::now();
  int not_ready = 0;
  while (true) {
    CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), 4), FP_STATUS_OK);
    ts = FP_TICK_HELD;
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    if (ts == FP_TICK_OK) break;
    CHECK(ts == FP_TICK_NOT_READY, "status %d before the first chunk", int(ts));
    not_ready++;
    if (std::chrono::steady_clock::now() - start > std::chrono::seconds(60)) {
      CHECK(false, "no chunk within 60 s");
      fp_controller_free(c);
      return;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  const double first_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
  for (float x : action) CHECK(std::isfinite(x), "action %g", x);

  int ok = 1, held = 0, other = 0;
  for (int i = 0; i < 100; i++) {
    obs.image[i] += 0.01f;  // the robot moved
    CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), 4), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    if (ts == FP_TICK_OK)
      ok++;
    else if (ts == FP_TICK_HELD)
      held++;
    else
      other++;
    for (float x : action) CHECK(std::isfinite(x), "action %g", x);
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  CHECK(other == 0, "%d not-ready ticks after the first chunk", other);

  struct fp_controller_stats st;
  std::memset(&st, 0xA5, sizeof st);
  st.struct_size = 0;
  CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_INVALID_ARGUMENT);
  // An older caller's stats (up to last_routes_len): the fields past it stay untouched.
  st.struct_size = offsetof(struct fp_controller_stats, inference_p999_ns);
  CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
  CHECK(st.struct_size == offsetof(struct fp_controller_stats, inference_p999_ns),
        "struct_size rewritten: %zu", st.struct_size);
  {
    struct fp_controller_stats poisoned;
    std::memset(&poisoned, 0xA5, sizeof poisoned);
    CHECK(st.lead == poisoned.lead && st.margin_ns == poisoned.margin_ns,
          "fields past an old struct_size were written");
  }
  st.struct_size = sizeof st;
  CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
  CHECK_STATUS(fp_controller_stats(c, nullptr), FP_STATUS_NULL_POINTER);
  CHECK(st.lead == 3, "lead %zu, asked for 3", st.lead);
  CHECK(st.inference_p999_ns >= st.worst_inference_ns / 2 &&
            st.inference_p999_ns <= st.worst_inference_ns + st.worst_inference_ns / 8 + 1000,
        "p99.9 %llu ns vs worst %llu ns", (unsigned long long)st.inference_p999_ns,
        (unsigned long long)st.worst_inference_ns);
  CHECK(st.tick_period_ns > 0, "no tick period measured");
  CHECK(st.margin_ns == int64_t(st.lead * st.tick_period_ns) - int64_t(st.inference_p999_ns),
        "margin %lld for lead %zu, period %llu, p99.9 %llu", (long long)st.margin_ns, st.lead,
        (unsigned long long)st.tick_period_ns, (unsigned long long)st.inference_p999_ns);
  const uint64_t ticks = uint64_t(not_ready) + 1 + 100 + 1;  // + the one before any push
  CHECK(st.ticks == ticks, "ticks %llu, expected %llu", (unsigned long long)st.ticks,
        (unsigned long long)ticks);
  // 101 OK/held ticks at 6 per chunk: far more than one chunk, unless inference is slow.
  CHECK(st.chunks >= 2, "chunks %llu", (unsigned long long)st.chunks);
  CHECK(st.chunks <= 1 + 101 / 1, "chunks %llu", (unsigned long long)st.chunks);
  CHECK(st.errors == 0, "errors %llu", (unsigned long long)st.errors);
  CHECK(st.holds == uint64_t(held), "holds %llu vs %d held ticks", (unsigned long long)st.holds,
        held);
  CHECK(st.misses <= st.chunks + 101, "misses %llu", (unsigned long long)st.misses);
  CHECK(st.worst_inference_ns > 0 && st.worst_inference_ns < 60'000'000'000ull,
        "worst_inference_ns %llu", (unsigned long long)st.worst_inference_ns);
  CHECK(st.last_routes_len == N, "last_routes_len %zu", st.last_routes_len);
  uint64_t total = 0;
  for (size_t r = 0; r < 16; r++) {
    total += st.routes[r];
    if (r > 3) CHECK(st.routes[r] == 0, "routes[%zu] = %llu for K = 3", r,
                     (unsigned long long)st.routes[r]);
  }
  for (size_t i = 0; i < st.last_routes_len && i < 16; i++)
    CHECK(st.last_routes[i] <= 3, "last_routes[%zu] = %u", i, unsigned(st.last_routes[i]));
  CHECK(total % N == 0 && total >= N * st.chunks, "route counts %llu for %llu chunks",
        (unsigned long long)total, (unsigned long long)st.chunks);
  std::printf(
      "test_policy: controller first chunk after %.1f ms (%d not-ready ticks); ticks %llu, "
      "chunks %llu, misses %llu, holds %llu, worst inference %.2f ms\n",
      first_ms, not_ready, (unsigned long long)st.ticks, (unsigned long long)st.chunks,
      (unsigned long long)st.misses, (unsigned long long)st.holds, st.worst_inference_ns / 1e6);
  fp_controller_free(c);
}

// FP_LEAD_AUTO with a bf16 patcher and a SCHED_FIFO, pinned inference thread: the lead
// the controller picks is in range, and the options reach the patcher (a bad one fails).
void test_controller_auto_rt(const std::string &dir, const std::string &reb_path) {
  fp_reb *reb = nullptr;
  CHECK_STATUS(fp_reb_load(reb_path.c_str(), &reb), FP_STATUS_OK);
  if (!reb) return;
  fp_patcher_options patcher = fp_patcher_options_default();
  patcher.precision = FP_PRECISION_BF16;
  fp_controller_options opt = fp_controller_options_default();
  opt.n_exec = 6;
  opt.lead = FP_LEAD_AUTO;
  opt.patcher = &patcher;
  opt.worker_cpu = 0;
  opt.worker_priority = 10;
  fp_patcher_options bad_patcher = patcher;
  bad_patcher.precision = 7;
  fp_controller_options bad = opt;
  bad.patcher = &bad_patcher;
  fp_controller *c = nullptr;
  CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &bad, &c), FP_STATUS_INVALID_ARGUMENT);
  const fp_status status = fp_controller_new(dir.c_str(), reb, &opt, &c);
  if (status == FP_STATUS_PERMISSION) {
    // Not root and no CAP_SYS_NICE: the refusal names what is missing.
    CHECK(std::strstr(fp_last_error(), "CAP_SYS_NICE") != nullptr, "message %s",
          fp_last_error());
    std::printf("test_policy: SCHED_FIFO refused here: %s\n", fp_last_error());
    opt.worker_priority = 0;
    CHECK_STATUS(fp_controller_new(dir.c_str(), reb, &opt, &c), FP_STATUS_OK);
  } else {
    CHECK_STATUS(status, FP_STATUS_OK);
  }
  fp_reb_free(reb);  // the controller keeps its own reference
  if (!c) return;
  Observation obs;
  auto inputs = obs.tensors();
  std::vector<float> action(R, kSentinel);
  struct fp_controller_stats st;
  std::memset(&st, 0, sizeof st);
  st.struct_size = sizeof st;
  const auto start = std::chrono::steady_clock::now();
  while (st.chunks < 4 && std::chrono::steady_clock::now() - start < std::chrono::seconds(90)) {
    fp_tick_status ts;
    CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), 4), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  CHECK(st.chunks >= 4, "chunks %llu within 60 s", (unsigned long long)st.chunks);
  // Start-up as a robot does it: the chunk in flight waited for, then a fresh action.
  CHECK_STATUS(fp_controller_push_observation(c, inputs.data(), 4), FP_STATUS_OK);
  CHECK_STATUS(fp_controller_wait_ready(c, 60'000'000'000ull), FP_STATUS_OK);
  CHECK(st.errors == 0, "errors %llu", (unsigned long long)st.errors);
  CHECK(st.lead >= 1 && st.lead <= 5, "auto lead %zu outside 1..=n_exec-1", st.lead);
  std::printf("test_policy: auto lead %zu ticks at %.2f ms, inference p99.9 %.2f ms, margin %.2f ms\n",
              st.lead, st.tick_period_ns / 1e6, st.inference_p999_ns / 1e6, st.margin_ns / 1e6);
  fp_controller_free(c);
}

// Raw inputs (a version-2 policy with LeRobot's pi0.5 preprocessing, written by
// tests/c_abi.rs): the builder's frame, state and task give exactly the chunk
// `failpatch run --image --state --task` gives; bad inputs are refused by status with
// nothing written; the controller takes raw pushes and keeps the last good one.
std::vector<unsigned char> read_file(const std::string &path) {
  std::vector<unsigned char> bytes;
  if (FILE *f = std::fopen(path.c_str(), "rb")) {
    unsigned char buf[4096];
    size_t n;
    while ((n = std::fread(buf, 1, sizeof buf, f)) > 0) bytes.insert(bytes.end(), buf, buf + n);
    std::fclose(f);
  }
  return bytes;
}

void test_raw(const std::string &workdir, const std::string &small_dir) {
  const std::string dir = workdir + "/raw";
  const std::vector<unsigned char> frame = read_file(workdir + "/raw_frame.bin");
  const std::vector<unsigned char> state_bytes = read_file(workdir + "/raw_state.bin");
  const std::vector<unsigned char> task_bytes = read_file(workdir + "/raw_task.txt");
  const std::vector<unsigned char> shape_bytes = read_file(workdir + "/raw_shape.txt");
  char camera[128] = {0};
  size_t h = 0, w = 0;
  const std::string shape_text(shape_bytes.begin(), shape_bytes.end());
  CHECK(std::sscanf(shape_text.c_str(), "%127s %zu %zu", camera, &h, &w) == 3,
        "raw_shape.txt: %s", shape_text.c_str());
  CHECK(frame.size() == h * w * 3 && !frame.empty(), "raw_frame.bin holds %zu bytes", frame.size());
  std::vector<float> state(state_bytes.size() / sizeof(float));
  if (!state.empty()) std::memcpy(state.data(), state_bytes.data(), state.size() * sizeof(float));
  const std::string task(task_bytes.begin(), task_bytes.end());
  if (frame.size() != h * w * 3 || frame.empty()) return;

  std::vector<float> want(H * R, 0.0f);
  st_file f;
  const std::string cli_out = workdir + "/raw_cli.safetensors";
  const bool opened = st_open(cli_out.c_str(), &f) == 0;
  CHECK(opened, "open %s", cli_out.c_str());
  if (opened) {
    CHECK(st_get_f32(&f, "actions", want.data(), H * R) == 0, "read actions of %s", cli_out.c_str());
    st_close(&f);
  }

  fp_raw_observation *const sentinel = reinterpret_cast<fp_raw_observation *>(uintptr_t{0xBEEF});
  fp_raw_observation *raw = sentinel;
  CHECK_STATUS(fp_raw_observation_new(small_dir.c_str(), &raw), FP_STATUS_INVALID_FORMAT);
  CHECK(std::strstr(fp_last_error(), "preprocess") != nullptr, "message %s", fp_last_error());
  CHECK(raw == sentinel, "out written for a policy without preprocessing");
  CHECK_STATUS(fp_raw_observation_new(nullptr, &raw), FP_STATUS_NULL_POINTER);
  raw = nullptr;
  CHECK_STATUS(fp_raw_observation_new(dir.c_str(), &raw), FP_STATUS_OK);
  fp_policy *p = nullptr;
  CHECK_STATUS(fp_policy_load(dir.c_str(), nullptr, &p), FP_STATUS_OK);
  if (raw == nullptr || p == nullptr) return;

  Infer out;
  auto infer_raw = [&](Infer &o) {
    return fp_policy_infer_raw(p, raw, nullptr, 0, 11, nullptr, o.actions.data(), o.actions.size(),
                               o.routes.data(), o.routes.size());
  };
  // Nothing set yet: the task is empty; then the camera is missing.
  CHECK_STATUS(infer_raw(out), FP_STATUS_INVALID_ARGUMENT);
  CHECK_STATUS(fp_raw_observation_set_state(raw, state.data(), state.size()), FP_STATUS_OK);
  CHECK_STATUS(fp_raw_observation_set_task(raw, task.c_str()), FP_STATUS_OK);
  CHECK_STATUS(infer_raw(out), FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), camera) != nullptr, "message %s", fp_last_error());
  CHECK(all_sentinel(out.actions), "actions written on a refused raw observation");
  CHECK_STATUS(fp_raw_observation_set_image(raw, camera, frame.data(), h, w, 3), FP_STATUS_OK);
  CHECK_STATUS(fp_raw_observation_check(raw), FP_STATUS_OK);
  char prompt[512];
  size_t prompt_len = 0;
  CHECK_STATUS(fp_raw_observation_prompt(raw, prompt, sizeof prompt, &prompt_len), FP_STATUS_OK);
  CHECK(std::strncmp(prompt, "Task: ", 6) == 0 && std::strstr(prompt, "State: ") != nullptr &&
            std::strlen(prompt) == prompt_len,
        "prompt %s", prompt);
  CHECK_STATUS(fp_raw_observation_prompt(raw, prompt, 4, &prompt_len), FP_STATUS_SHAPE_MISMATCH);
  CHECK_STATUS(infer_raw(out), FP_STATUS_OK);
  // The same code on both sides; 1e-5 leaves room for the kernels valgrind's CPU picks
  // (AVX2 instead of AVX-512), where another task or frame moves actions by > 1e-2.
  CHECK(max_diff(out.actions, want) <= 1e-5,
        "fp_policy_infer_raw vs `failpatch run --image --state --task`: %g",
        max_diff(out.actions, want));

  // Bad inputs: refused by status, the builder keeps its last good values.
  CHECK_STATUS(fp_raw_observation_set_image(raw, "observation.images.top", frame.data(), h, w, 3),
               FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), "observation.images.top") != nullptr, "message %s",
        fp_last_error());
  CHECK_STATUS(fp_raw_observation_set_image(raw, camera, frame.data(), h, w / 3, 4),
               FP_STATUS_SHAPE_MISMATCH);
  CHECK_STATUS(fp_raw_observation_set_image(raw, camera, nullptr, h, w, 3), FP_STATUS_NULL_POINTER);
  Infer again;
  CHECK_STATUS(infer_raw(again), FP_STATUS_OK);
  CHECK(again.actions == out.actions, "a refused frame changed the builder");
  std::vector<float> short_state(state.begin(), state.end() - 1);
  CHECK_STATUS(fp_raw_observation_set_state(raw, short_state.data(), short_state.size()), FP_STATUS_OK);
  Infer bad;
  CHECK_STATUS(infer_raw(bad), FP_STATUS_SHAPE_MISMATCH);
  CHECK(std::strstr(fp_last_error(), "observation.state") != nullptr, "message %s", fp_last_error());
  CHECK(all_sentinel(bad.actions), "actions written for a short state");
  std::vector<float> nan_state = state;
  nan_state[1] = std::nanf("");
  CHECK_STATUS(fp_raw_observation_set_state(raw, nan_state.data(), nan_state.size()), FP_STATUS_OK);
  CHECK_STATUS(infer_raw(bad), FP_STATUS_NON_FINITE);
  CHECK_STATUS(fp_raw_observation_set_state(raw, state.data(), state.size()), FP_STATUS_OK);
  CHECK_STATUS(fp_raw_observation_set_task(raw, " \n "), FP_STATUS_OK);
  CHECK_STATUS(infer_raw(bad), FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), "task") != nullptr, "message %s", fp_last_error());
  std::string long_task;
  for (int i = 0; i < 40; i++) long_task += "pick up the red cube ";
  CHECK_STATUS(fp_raw_observation_set_task(raw, long_task.c_str()), FP_STATUS_OK);
  CHECK_STATUS(infer_raw(bad), FP_STATUS_INVALID_ARGUMENT);
  CHECK(std::strstr(fp_last_error(), "tokens") != nullptr, "message %s", fp_last_error());
  CHECK(all_sentinel(bad.actions), "actions written for a too long prompt");
  CHECK_STATUS(fp_raw_observation_set_task(raw, task.c_str()), FP_STATUS_OK);

  // A builder of another policy is refused.
  fp_policy *small = nullptr;
  CHECK_STATUS(fp_policy_load(small_dir.c_str(), nullptr, &small), FP_STATUS_OK);
  CHECK_STATUS(fp_policy_infer_raw(small, raw, nullptr, 0, 11, nullptr, bad.actions.data(),
                                   bad.actions.size(), nullptr, 0),
               FP_STATUS_INVALID_ARGUMENT);
  fp_policy_free(small);

  // The controller: raw pushes; a refused one keeps the previous observation.
  fp_controller *c = nullptr;
  CHECK_STATUS(fp_controller_new(dir.c_str(), nullptr, nullptr, &c), FP_STATUS_OK);
  if (c != nullptr) {
    CHECK_STATUS(fp_controller_push_raw_observation(c, raw), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_wait_ready(c, 60'000'000'000ull), FP_STATUS_OK);
    std::vector<float> action(R, kSentinel);
    fp_tick_status ts;
    CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
    CHECK(ts == FP_TICK_OK, "tick status %d after wait_ready", int(ts));
    CHECK(!all_sentinel(action), "no action from a raw observation");
    CHECK_STATUS(fp_raw_observation_set_task(raw, ""), FP_STATUS_OK);
    CHECK_STATUS(fp_controller_push_raw_observation(c, raw), FP_STATUS_INVALID_ARGUMENT);
    CHECK_STATUS(fp_controller_push_raw_observation(c, nullptr), FP_STATUS_NULL_POINTER);
    struct fp_controller_stats st{};
    st.struct_size = sizeof st;
    CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
    CHECK(st.errors == 0, "controller errors %llu", (unsigned long long)st.errors);
    fp_controller_free(c);
  }
  fp_policy_free(p);
  fp_raw_observation_free(raw);
  fp_raw_observation_free(nullptr);
  std::printf("test_policy: raw inputs (%zux%zu frame, %zu joints): C == failpatch run --image\n", h,
              w, state.size());
}

// Issue 30: push from a camera thread while another ticks and a third reads the stats
// (contract 4's advice, under ASan in CI); two threads on one policy get a right chunk or
// FP_STATUS_BUSY, never a wrong one; a bad observation fails one inference, is reported,
// and the next good one is served.
void test_concurrency(const std::string &dir) {
  fp_controller_options opt = fp_controller_options_default();
  opt.n_exec = 4;
  opt.lead = 2;
  fp_controller *c = nullptr;
  CHECK_STATUS(fp_controller_new(dir.c_str(), nullptr, &opt, &c), FP_STATUS_OK);
  if (!c) return;
  std::atomic<bool> stop{false};
  std::atomic<int> push_failures{0}, stats_failures{0}, pushes{0};
  std::thread camera([&] {
    Observation obs;
    auto inputs = obs.tensors();
    for (int i = 0; !stop.load(); i++) {
      obs.image[i % IMG] += 0.001f;
      if (fp_controller_push_observation(c, inputs.data(), 4) != FP_STATUS_OK) push_failures++;
      pushes++;
      // A 5 kHz camera: far faster than any real one, and under valgrind (which runs one
      // thread at a time) it still leaves the inference thread its turns.
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
  });
  std::thread monitor([&] {
    while (!stop.load()) {
      struct fp_controller_stats st;
      st.struct_size = sizeof st;
      if (fp_controller_stats(c, &st) != FP_STATUS_OK) stats_failures++;
      std::this_thread::sleep_for(std::chrono::microseconds(500));
    }
  });
  std::vector<float> action(R, kSentinel);
  int fresh = 0, busy = 0;
  const auto start = std::chrono::steady_clock::now();
  // 200 fresh ticks (50 chunks), or what valgrind's pace allows in 90 s (at least one).
  while (fresh < 200 && std::chrono::steady_clock::now() - start < std::chrono::seconds(90)) {
    fp_controller_wait_ready(c, 2'000'000'000);
    fp_tick_status ts = FP_TICK_NOT_READY;
    fp_status s = fp_controller_tick(c, action.data(), R, &ts);
    if (s == FP_STATUS_BUSY) busy++;
    CHECK(s == FP_STATUS_OK, "tick: %d (%s)", int(s), fp_last_error());
    if (ts == FP_TICK_OK) fresh++;
    for (float x : action) CHECK(std::isfinite(x) || x == kSentinel, "action %g", x);
  }
  // A second thread ticking at the same time gets BUSY or a tick, never a crash.
  std::thread second([&] {
    std::vector<float> mine(R);
    for (int i = 0; i < 200; i++) {
      fp_tick_status ts;
      fp_status s = fp_controller_tick(c, mine.data(), R, &ts);
      if (s != FP_STATUS_OK && s != FP_STATUS_BUSY) push_failures++;
    }
  });
  for (int i = 0; i < 200; i++) {
    fp_tick_status ts;
    fp_status s = fp_controller_tick(c, action.data(), R, &ts);
    CHECK(s == FP_STATUS_OK || s == FP_STATUS_BUSY, "two tickers: %d", int(s));
  }
  second.join();
  stop = true;
  camera.join();
  monitor.join();
  CHECK(fresh >= 4, "%d fresh ticks while a thread pushed", fresh);
  CHECK(busy == 0, "a lone ticker got BUSY %d times", busy);
  CHECK(pushes.load() > 0 && push_failures.load() == 0, "%d of %d pushes failed",
        push_failures.load(), pushes.load());
  CHECK(stats_failures.load() == 0, "%d stats calls failed", stats_failures.load());
  struct fp_controller_stats st;
  st.struct_size = sizeof st;
  CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
  CHECK(st.errors == 0 && st.last_error == FP_STATUS_OK, "errors %llu, last %d",
        static_cast<unsigned long long>(st.errors), int(st.last_error));

  // A token id far outside the vocabulary: that inference fails, the failure is counted
  // and reported, and the next good observation is served.
  CHECK_STATUS(fp_controller_take_inference_error(c), FP_STATUS_OK);
  {
    Observation bad;
    bad.tokens[2] = int64_t{1} << 40;
    auto inputs = bad.tensors();
    fp_status s = fp_controller_push_observation(c, inputs.data(), 4);
    if (s == FP_STATUS_OK) {
      // Let the controller run out of its chunk so that the next request is the bad one.
      for (int i = 0; i < int(H) + 2; i++) {
        fp_tick_status ts;
        fp_controller_tick(c, action.data(), R, &ts);
        fp_controller_wait_ready(c, 2'000'000'000);
      }
      st.struct_size = sizeof st;
      CHECK_STATUS(fp_controller_stats(c, &st), FP_STATUS_OK);
      CHECK(st.errors >= 1 && st.last_error != FP_STATUS_OK, "bad tokens: errors %llu",
            static_cast<unsigned long long>(st.errors));
      fp_status e = fp_controller_take_inference_error(c);
      CHECK(e != FP_STATUS_OK && std::strstr(fp_last_error(), "inference failed"),
            "take_inference_error: %d (%s)", int(e), fp_last_error());
    } else {
      // Refused at the push (validated there): that is reporting too.
      CHECK(s == FP_STATUS_INVALID_ARGUMENT, "push of bad tokens: %d (%s)", int(s),
            fp_last_error());
    }
    Observation good;
    auto ok_inputs = good.tensors();
    const auto t0 = std::chrono::steady_clock::now();
    int served = 0;
    while (served == 0 && std::chrono::steady_clock::now() - t0 < std::chrono::seconds(60)) {
      CHECK_STATUS(fp_controller_push_observation(c, ok_inputs.data(), 4), FP_STATUS_OK);
      fp_controller_wait_ready(c, 2'000'000'000);
      fp_tick_status ts;
      CHECK_STATUS(fp_controller_tick(c, action.data(), R, &ts), FP_STATUS_OK);
      st.struct_size = sizeof st;
      fp_controller_stats(c, &st);
      if (ts == FP_TICK_OK && st.chunks > 0) served++;
    }
    CHECK(served > 0, "no chunk after a bad observation");
  }
  fp_controller_free(c);

  // One policy, two threads: each call is a right chunk or BUSY with nothing written.
  fp_policy *policy = nullptr;
  CHECK_STATUS(fp_policy_load(dir.c_str(), nullptr, &policy), FP_STATUS_OK);
  if (!policy) return;
  Observation obs;
  auto inputs = obs.tensors();
  Infer want;
  CHECK_STATUS(infer(policy, inputs.data(), 4, 5, nullptr, want), FP_STATUS_OK);
  std::atomic<int> right{0}, wrong{0}, busy_calls{0}, errors{0};
  auto worker = [&] {
    for (int i = 0; i < 60; i++) {
      Infer got;
      fp_status s = infer(policy, inputs.data(), 4, 5, nullptr, got);
      if (s == FP_STATUS_OK) {
        (got.actions == want.actions ? right : wrong)++;
      } else if (s == FP_STATUS_BUSY) {
        busy_calls++;
        if (!all_sentinel(got.actions)) wrong++;
      } else {
        errors++;
      }
    }
  };
  std::thread a(worker), b(worker);
  a.join();
  b.join();
  CHECK(wrong.load() == 0 && errors.load() == 0, "shared policy: %d wrong, %d errors",
        wrong.load(), errors.load());
  CHECK(right.load() + busy_calls.load() == 120 && right.load() > 0,
        "shared policy: %d right, %d busy", right.load(), busy_calls.load());
  std::printf("concurrency: %d fresh ticks beside %d pushes; shared policy %d right, %d busy\n",
              fresh, pushes.load(), right.load(), busy_calls.load());
  fp_policy_free(policy);
}

}  // namespace

int main(int argc, char **argv) {
  if (argc != 6) {
    std::fprintf(stderr, "usage: %s POLICY_DIR REB REB_WRONG_WIDTH WORKDIR CLI\n", argv[0]);
    return 2;
  }
  const std::string dir = argv[1], reb = argv[2], wrong = argv[3], workdir = argv[4],
                    cli = argv[5];
  test_load_and_dims(dir, workdir);
  test_infer(dir, reb, wrong, workdir, cli);
  test_controller(dir, reb, wrong);
  test_controller_auto_rt(dir, reb);
  test_raw(workdir, dir);
  test_concurrency(dir);
  std::printf("test_policy: %d checks, %d failures\n", checks, failures);
  return failures == 0 ? 0 : 1;
}
