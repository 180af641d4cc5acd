// cpp_controller: a 50 Hz robot control loop on libfailpatch's replanning controller,
// through the header-only C++ wrapper include/failpatch.hpp.
//
//   cpp_controller POLICY_DIR [REB|-] [SECONDS] [LEAD_TICKS] [--bf16] [--rt]
//
// Loads the frozen policy in POLICY_DIR (contract 2) and, unless REB is "-" or missing,
// patches it with that Residual Expert Bank (its kernels are printed; --bf16 runs the
// patch in bf16). fp::Controller::create starts the inference thread (execute 25 steps
// of each 50-step chunk, start the next inference LEAD_TICKS, default 10, ticks before
// the boundary; --rt: SCHED_FIFO 80, pinned to CPU 1 when there are two or more, memory
// locked, or a line saying why not and no real-time placement). The loop then runs at
// 50 Hz for SECONDS (default 4) against a fake robot: each joint follows the commanded
// action with a first-order lag, the camera image is rendered from the joint state and
// pushed every tick, the language tokens stay fixed. It prints the routes of every new
// chunk and, at the end, the deadline statistics. Exit status: 0 on success, 1 when a
// failpatch call fails (with its message), 2 for bad arguments, 3 when the controller
// reports failed inferences.
#include <failpatch.hpp>

#include <cctype>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

// One observation input as policy.json describes it.
struct Input {
  std::string name;
  fp_dtype dtype = FP_DTYPE_F32;
  std::vector<int64_t> shape;
  std::vector<unsigned char> data;  // row-major, owned here
  size_t count() const {
    size_t n = 1;
    for (int64_t d : shape) n *= size_t(d);
    return n;
  }
};

// What the controller needs to know about the policy: its observation inputs and the
// number of robot action values. Read from policy.json (contract 2) with a scanner that
// only understands the manifest's flat layout; a real controller would use a JSON library.
struct Manifest {
  std::vector<Input> inputs;
  size_t robot_dims = 0;
  size_t horizon = 0;
};

size_t skip_ws(const std::string &s, size_t i) {
  while (i < s.size() && std::isspace(static_cast<unsigned char>(s[i]))) i++;
  return i;
}

std::string read_string(const std::string &s, size_t &i) {  // s[i] == '"'
  std::string out;
  for (i++; i < s.size() && s[i] != '"'; i++) out += s[i];
  i++;
  return out;
}

std::vector<int64_t> read_ints(const std::string &s, size_t i) {  // s[i] == '['
  std::vector<int64_t> out;
  size_t end = s.find(']', i);
  std::istringstream in(s.substr(i + 1, end - i - 1));
  std::string item;
  while (std::getline(in, item, ','))
    if (item.find_first_not_of(" \t\r\n") != std::string::npos) out.push_back(std::stoll(item));
  return out;
}

size_t key(const std::string &s, const std::string &name, size_t from = 0) {
  size_t at = s.find("\"" + name + "\"", from);
  if (at == std::string::npos) throw std::runtime_error("policy.json: no key " + name);
  at = s.find(':', at);
  return skip_ws(s, at + 1);
}

Manifest read_manifest(const std::string &dir) {
  std::ifstream file(dir + "/policy.json");
  if (!file) throw std::runtime_error("cannot read " + dir + "/policy.json");
  std::stringstream buf;
  buf << file.rdbuf();
  const std::string s = buf.str();
  Manifest m;
  m.robot_dims = read_ints(s, key(s, "robot_action_dims")).size();
  m.horizon = size_t(std::stoll(s.substr(key(s, "horizon"))));
  // "observation": { "name": { "dtype": "...", "shape": [...] }, ... }
  size_t i = key(s, "observation");
  if (s[i] != '{') throw std::runtime_error("policy.json: observation is not an object");
  i = skip_ws(s, i + 1);
  while (i < s.size() && s[i] == '"') {
    Input in;
    in.name = read_string(s, i);
    size_t open = s.find('{', i), close = s.find('}', open);
    const std::string entry = s.substr(open, close - open + 1);
    size_t d = key(entry, "dtype");
    const std::string dtype = read_string(entry, d);
    in.shape = read_ints(entry, key(entry, "shape"));
    size_t elem = 0;
    if (dtype == "f32") in.dtype = FP_DTYPE_F32, elem = 4;
    else if (dtype == "f16") in.dtype = FP_DTYPE_F16, elem = 2;
    else if (dtype == "i64") in.dtype = FP_DTYPE_I64, elem = 8;
    else if (dtype == "i32") in.dtype = FP_DTYPE_I32, elem = 4;
    else if (dtype == "bool") in.dtype = FP_DTYPE_BOOL, elem = 1;
    else throw std::runtime_error("policy.json: unknown dtype " + dtype);
    in.data.assign(in.count() * elem, 0);
    m.inputs.push_back(std::move(in));
    i = skip_ws(s, close + 1);
    if (i < s.size() && s[i] == ',') i = skip_ws(s, i + 1);
  }
  if (m.inputs.empty()) throw std::runtime_error("policy.json: no observation inputs");
  return m;
}

// The fake robot: joint j follows its command with time constant tau (first order).
struct Robot {
  std::vector<float> q;
  explicit Robot(size_t joints) : q(joints, 0.0f) {}
  void step(const float *command, double dt, double tau = 0.1) {
    const float a = float(dt / (tau + dt));
    for (size_t j = 0; j < q.size(); j++) q[j] += a * (command[j] - q[j]);
  }
};

// Fills the observation from the robot state: float inputs are "camera images" rendered
// from the joint angles, integer inputs are a fixed instruction, masks are all valid.
void observe(const Robot &robot, std::vector<Input> &inputs) {
  for (Input &in : inputs) {
    const size_t n = in.count();
    switch (in.dtype) {
      case FP_DTYPE_F32: {
        auto *px = reinterpret_cast<float *>(in.data.data());
        const size_t joints = robot.q.size();
        for (size_t k = 0; k < n; k++) {
          const float pattern = float((k * 2654435761u) % 1000) / 1000.0f - 0.5f;
          px[k] = 0.8f * std::tanh(robot.q[k % joints]) + 0.2f * pattern;
        }
        break;
      }
      case FP_DTYPE_I64: {
        auto *t = reinterpret_cast<int64_t *>(in.data.data());
        for (size_t k = 0; k < n; k++) t[k] = int64_t((k * 37 + 1) % 256);
        break;
      }
      case FP_DTYPE_I32: {
        auto *t = reinterpret_cast<int32_t *>(in.data.data());
        for (size_t k = 0; k < n; k++) t[k] = int32_t((k * 37 + 1) % 256);
        break;
      }
      case FP_DTYPE_BOOL:
        std::memset(in.data.data(), 1, n);
        break;
      case FP_DTYPE_F16:
      case FP_DTYPE_BF16:  // not an input dtype (read_manifest never yields it)
        std::memset(in.data.data(), 0, in.data.size());
        break;
    }
  }
}

// "REB: ..." with the REB's shape and the kernels chosen for this CPU.
void print_reb(const fp::Reb &reb, bool bf16) {
  const fp::RebInfo info = reb.info();
  const char *stored = info.stored_dtype == FP_DTYPE_BF16  ? "bf16"
                       : info.stored_dtype == FP_DTYPE_F16 ? "f16"
                                                           : "f32";
  std::printf("REB: d %zu, %zu experts of width %zu, stored %s; kernels f32 %s, bf16 %s; "
              "patching in %s\n",
              info.dims.hidden_dim, info.dims.num_experts, info.dims.expert_dim, stored,
              info.kernel, info.bf16_kernel, bf16 ? "bf16" : "f32");
}

int run(int argc, char **argv) {
  std::vector<std::string> args;
  bool bf16 = false, rt = false, unknown = false;
  for (int i = 1; i < argc; i++) {
    const std::string a = argv[i];
    if (a == "--bf16") bf16 = true;
    else if (a == "--rt") rt = true;
    else if (a.rfind("--", 0) == 0) unknown = true;
    else args.push_back(a);
  }
  if (unknown || args.empty() || args.size() > 4) {
    std::fprintf(stderr, "usage: %s POLICY_DIR [REB|-] [SECONDS] [LEAD_TICKS] [--bf16] [--rt]\n",
                 argv[0]);
    return 2;
  }
  const std::string policy_dir = args[0];
  const std::string reb_path = args.size() > 1 ? args[1] : "-";
  const double seconds = args.size() > 2 ? std::atof(args[2].c_str()) : 4.0;
  if (!(seconds > 0)) {
    std::fprintf(stderr, "SECONDS must be positive\n");
    return 2;
  }
  const long lead_ticks = args.size() > 3 ? std::atol(args[3].c_str()) : 10;
  if (lead_ticks < 1) {
    std::fprintf(stderr, "LEAD_TICKS must be at least 1\n");
    return 2;
  }
  fp::check_abi();  // this header against the library
  std::printf("failpatch %s, policy %s, REB %s, %.1f s at 50 Hz\n", fp::version(),
              policy_dir.c_str(), reb_path == "-" ? "(none: base policy)" : reb_path.c_str(),
              seconds);

  Manifest manifest = read_manifest(policy_dir);
  fp::Reb reb;
  if (reb_path != "-") {
    reb = fp::Reb::load(reb_path);
    print_reb(reb, bf16);
  } else if (bf16) {
    std::printf("--bf16: no REB, nothing to patch\n");
  }

  fp::ControllerOptions options;
  size_t n_exec = 25;  // execute half of each 50-step chunk, then switch
  size_t lead = size_t(lead_ticks);  // start the next inference this many ticks early
  if (n_exec > manifest.horizon) n_exec = manifest.horizon;
  if (lead >= n_exec) lead = n_exec / 2;
  options.n_exec(n_exec).lead(lead).patcher(
      fp::PatcherOptions().precision(bf16 ? fp::Precision::BF16 : fp::Precision::F32));
  const int cpu = std::thread::hardware_concurrency() >= 2 ? 1 : -1;
  if (rt) options.worker_priority(80).worker_cpu(cpu).lock_memory(true).hold_cpu_dma_latency(true);
  fp::Controller controller;
  const fp::Reb *patch_with = reb ? &reb : nullptr;
  fp::Status created =
      fp::Controller::create(fp::nothrow, policy_dir.c_str(), patch_with, options, controller);
  // FP_STATUS_PERMISSION: no CAP_SYS_NICE / RLIMIT_RTPRIO, no CAP_IPC_LOCK or too small a
  // RLIMIT_MEMLOCK, no write access to /dev/cpu_dma_latency; FP_STATUS_UNAVAILABLE: the
  // OS lacks a setting (e.g. no /dev/cpu_dma_latency).
  if (rt && (created.code() == FP_STATUS_PERMISSION || created.code() == FP_STATUS_UNAVAILABLE)) {
    std::printf("rt: refused (%s: %s); running without real-time placement\n", created.name(),
                created.message());
    options.worker_priority(0).worker_cpu(-1).lock_memory(false).hold_cpu_dma_latency(false);
    created =
        fp::Controller::create(fp::nothrow, policy_dir.c_str(), patch_with, options, controller);
  } else if (rt && created) {
    std::printf("rt: inference thread SCHED_FIFO 80 on %s, memory locked, cpu_dma_latency 0\n",
                cpu >= 0 ? "CPU 1" : "any CPU");
  }
  if (!created) throw fp::Error(created);
  reb = fp::Reb();  // the controller keeps its own reference

  std::vector<fp::Tensor> tensors;
  for (const Input &in : manifest.inputs)
    tensors.push_back(fp::tensor(in.name.c_str(), in.dtype, in.data.data(), in.data.size(),
                                 in.shape));

  Robot robot(manifest.robot_dims);
  std::vector<float> action(manifest.robot_dims, 0.0f);
  const auto period = std::chrono::milliseconds(20);
  const long ticks = std::lround(seconds * 50.0);
  long fresh = 0, held = 0, not_ready = 0, overruns = 0;
  uint64_t chunks_seen = 0;
  double worst_tick_us = 0;
  // The 50 Hz loop uses the fp::nothrow form: no exceptions, no allocation in the wrapper.
  auto failed = [](const fp::Status &st, const char *call) {
    std::fprintf(stderr, "cpp_controller: %s failed with %s: %s\n", call, st.name(),
                 st.message());
    return 1;
  };
  const auto start = Clock::now();
  auto next = start;
  for (long t = 0; t < ticks; t++) {
    const auto tick_start = Clock::now();
    observe(robot, manifest.inputs);
    if (const fp::Status st = controller.push_observation(fp::nothrow, tensors); !st)
      return failed(st, "push_observation");
    fp_tick_status status = FP_TICK_NOT_READY;
    if (const fp::Status st = controller.tick(fp::nothrow, action, status); !st)
      return failed(st, "tick");
    if (status == FP_TICK_OK) fresh++;
    else if (status == FP_TICK_HELD) held++;
    else not_ready++;
    if (status != FP_TICK_NOT_READY) robot.step(action.data(), 0.02);

    fp::ControllerStats stats{};
    if (const fp::Status st = controller.stats(fp::nothrow, stats); !st)
      return failed(st, "stats");
    if (stats.chunks != chunks_seen) {
      chunks_seen = stats.chunks;
      std::printf("t=%6.2fs chunk %llu: routes [", std::chrono::duration<double>(
                                                       tick_start - start).count(),
                  static_cast<unsigned long long>(stats.chunks));
      for (size_t i = 0; i < stats.last_routes_len; i++)
        std::printf("%s%u", i ? " " : "", unsigned(stats.last_routes[i]));
      std::printf("], q0 %+.3f, worst inference so far %.1f ms\n", robot.q[0],
                  stats.worst_inference_ns / 1e6);
    }
    worst_tick_us = std::fmax(
        worst_tick_us,
        std::chrono::duration<double, std::micro>(Clock::now() - tick_start).count());
    next += period;
    if (Clock::now() > next) overruns++;  // the loop itself was late
    std::this_thread::sleep_until(next);
  }

  const fp::ControllerStats stats = controller.stats();
  controller = fp::Controller();  // stops the inference thread
  std::printf(
      "ticks %llu (fresh %ld, held %ld, not ready %ld), chunks %llu, loop overruns %ld, worst "
      "tick %.0f us\n",
      static_cast<unsigned long long>(stats.ticks), fresh, held, not_ready,
      static_cast<unsigned long long>(stats.chunks), overruns, worst_tick_us);
  std::printf("routes per denoising step:");
  for (size_t r = 0; r < 16; r++)
    if (stats.routes[r])
      std::printf(" %zu:%llu", r, static_cast<unsigned long long>(stats.routes[r]));
  std::printf("\n");
  std::printf("inference: worst %.1f ms (budget: lead %zu ticks = %zu ms)\n",
              stats.worst_inference_ns / 1e6, lead, lead * 20);
  std::printf("deadline: misses=%llu holds=%llu errors=%llu\n",
              static_cast<unsigned long long>(stats.misses),
              static_cast<unsigned long long>(stats.holds),
              static_cast<unsigned long long>(stats.errors));
  return stats.errors == 0 ? 0 : 3;
}

}  // namespace

int main(int argc, char **argv) {
  try {
    return run(argc, argv);
  } catch (const fp::Error &e) {
    std::fprintf(stderr, "cpp_controller: %s: %s\n", fp::status_name(e.status()), e.what());
    return 1;
  } catch (const std::exception &e) {
    std::fprintf(stderr, "cpp_controller: %s\n", e.what());
    return 2;
  }
}
