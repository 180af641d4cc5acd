/* C11 test of the REB half of the C ABI (contract 4): version, last error, fp_reb_*,
 * ABI version macros, fp_reb_info, fp_patcher_* (with and without options), NULL/size/NaN checks with untouched outputs, the identity of a zero-down
 * REB, agreement with `failpatch patch`, fp_*_free(NULL), and two threads sharing one REB.
 *
 * usage: test_reb REB ZERO_REB GARBAGE WORKDIR CLI VERSION
 *   REB       init-reb --hidden-dim 64 --expert-dim 24 --experts 3 --action-dim 6 --seed 2
 *   ZERO_REB  the same with --zero-down
 *   GARBAGE   a file that is not safetensors
 *   WORKDIR   a writable directory (hidden states and the CLI's output go there)
 *   CLI       the failpatch binary
 *   VERSION   the expected fp_version()
 * Exit status 0 when every check passed; each failure prints one line. */
#define _POSIX_C_SOURCE 200809L /* setenv */
#include "failpatch.h"
#include "st_mini.h"

#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

enum { D = 64, DE = 24, K = 3, A = 6, ROWS = 8 };

static int failures = 0;
static int checks = 0;

#define CHECK(cond, ...)                                                   \
  do {                                                                     \
    checks++;                                                              \
    if (!(cond)) {                                                         \
      failures++;                                                          \
      fprintf(stderr, "FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond);      \
      fprintf(stderr, __VA_ARGS__);                                        \
      fprintf(stderr, "\n");                                               \
    }                                                                      \
  } while (0)

#define CHECK_STATUS(call, want)                                                        \
  do {                                                                                  \
    fp_status got_ = (call);                                                            \
    CHECK(got_ == (want), "%s returned %d, expected %d (last error: %s)", #call,       \
          (int)got_, (int)(want), fp_last_error());                                     \
  } while (0)

/* The hidden states both the C API and the CLI patch: a fixed formula. */
static void fill_hidden(float *h, size_t n) {
  for (size_t i = 0; i < n; i++) h[i] = (float)((int)((i * 7) % 13) - 6) / 10.0f;
}

/* Output buffers of fp_patcher_patch with a sentinel pattern to prove "untouched". */
typedef struct {
  float action[ROWS * A];
  float hidden[ROWS * D];
  fp_patch_info info;
} outputs;

static void poison(outputs *o) { memset(o, 0xA5, sizeof *o); }

static int untouched(const outputs *o) {
  outputs ref;
  poison(&ref);
  return memcmp(o, &ref, sizeof ref) == 0;
}

static void test_version_and_errors(const char *version) {
  const char *v = fp_version();
  CHECK(v != NULL && v[0] != '\0', "fp_version() is empty");
  CHECK(v && strcmp(v, version) == 0, "fp_version() = %s, expected %s", v ? v : "(null)",
        version);
  const char *e = fp_last_error();
  CHECK(e != NULL && e[0] == '\0', "fp_last_error() before any failure: %s", e ? e : "(null)");
  CHECK(fp_abi_version() == FP_ABI_VERSION, "fp_abi_version() %u, header %u", fp_abi_version(),
        (unsigned)FP_ABI_VERSION);
  char macro_version[64];
  snprintf(macro_version, sizeof macro_version, "%d.%d.%d", FP_VERSION_MAJOR, FP_VERSION_MINOR,
           FP_VERSION_PATCH);
  CHECK(v && strcmp(v, macro_version) == 0, "fp_version() %s, macros %s", v ? v : "(null)",
        macro_version);
}

static void test_load_errors(const char *workdir, const char *garbage) {
  char missing[4096];
  snprintf(missing, sizeof missing, "%s/no-such-reb.safetensors", workdir);
  fp_reb *const sentinel = (fp_reb *)(uintptr_t)0xDEADBEEF;
  fp_reb *reb = sentinel;
  CHECK_STATUS(fp_reb_load(missing, &reb), FP_STATUS_IO);
  CHECK(reb == sentinel, "out written on IO error");
  CHECK(strstr(fp_last_error(), missing) != NULL, "last error %s does not name %s",
        fp_last_error(), missing);

  reb = sentinel;
  CHECK_STATUS(fp_reb_load(garbage, &reb), FP_STATUS_INVALID_FORMAT);
  CHECK(reb == sentinel, "out written on format error");
  CHECK(fp_last_error()[0] != '\0', "no message for a garbage file");

  reb = sentinel;
  CHECK_STATUS(fp_reb_load(NULL, &reb), FP_STATUS_NULL_POINTER);
  CHECK(reb == sentinel, "out written for a NULL path");
  CHECK(strstr(fp_last_error(), "path") != NULL, "message %s", fp_last_error());
  CHECK_STATUS(fp_reb_load(garbage, NULL), FP_STATUS_NULL_POINTER);

  /* A path that is not UTF-8. */
  const char bad_utf8[] = {'/', 't', 'm', 'p', '/', (char)0xff, (char)0xfe, 0};
  reb = sentinel;
  CHECK_STATUS(fp_reb_load(bad_utf8, &reb), FP_STATUS_INVALID_ARGUMENT);
  CHECK(reb == sentinel, "out written for a non-UTF-8 path");
}

static void test_null_arguments(fp_reb *reb) {
  struct fp_reb_dims dims, ref;
  memset(&dims, 0x5A, sizeof dims);
  memcpy(&ref, &dims, sizeof ref);
  CHECK_STATUS(fp_reb_dims(NULL, &dims), FP_STATUS_NULL_POINTER);
  CHECK(memcmp(&dims, &ref, sizeof dims) == 0, "dims written for a NULL reb");
  CHECK_STATUS(fp_reb_dims(reb, NULL), FP_STATUS_NULL_POINTER);

  fp_patcher *const sentinel = (fp_patcher *)(uintptr_t)0xDEADBEEF;
  fp_patcher *p = sentinel;
  CHECK_STATUS(fp_patcher_new(NULL, ROWS, &p), FP_STATUS_NULL_POINTER);
  CHECK(p == sentinel, "patcher written for a NULL reb");
  CHECK_STATUS(fp_patcher_new(reb, ROWS, NULL), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_patcher_new(reb, 0, &p), FP_STATUS_INVALID_ARGUMENT);
  CHECK(p == sentinel, "patcher written for max_rows 0");

  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  outputs o;
  poison(&o);
  CHECK_STATUS(fp_patcher_patch(NULL, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_NULL_POINTER);
  CHECK(untouched(&o), "outputs written for a NULL patcher");
  CHECK(strstr(fp_last_error(), "patcher") != NULL, "message %s", fp_last_error());

  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  CHECK_STATUS(fp_patcher_patch(p, NULL, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_NULL_POINTER);
  CHECK(untouched(&o), "outputs written for a NULL hidden");
  CHECK(strstr(fp_last_error(), "hidden") != NULL, "message %s", fp_last_error());
  fp_patcher_free(p);

  struct fp_controller_stats stats, stats_ref;
  memset(&stats, 0x5A, sizeof stats);
  stats.struct_size = sizeof stats;
  memcpy(&stats_ref, &stats, sizeof stats);
  CHECK_STATUS(fp_controller_stats(NULL, &stats), FP_STATUS_NULL_POINTER);
  CHECK(memcmp(&stats, &stats_ref, sizeof stats) == 0, "stats written for NULL");
  struct fp_policy_dims pd, pd_ref;
  memset(&pd, 0x5A, sizeof pd);
  memcpy(&pd_ref, &pd, sizeof pd);
  CHECK_STATUS(fp_policy_dims(NULL, &pd), FP_STATUS_NULL_POINTER);
  CHECK(memcmp(&pd, &pd_ref, sizeof pd) == 0, "policy dims written for NULL");
}

static void test_frees_accept_null(void) {
  fp_reb_free(NULL);
  fp_patcher_free(NULL);
  fp_policy_free(NULL);
  fp_controller_free(NULL);
  checks++;
}

static void test_dims(fp_reb *reb) {
  struct fp_reb_dims d;
  CHECK_STATUS(fp_reb_dims(reb, &d), FP_STATUS_OK);
  CHECK(d.hidden_dim == D, "hidden_dim %zu", d.hidden_dim);
  CHECK(d.expert_dim == DE, "expert_dim %zu", d.expert_dim);
  CHECK(d.num_experts == K, "num_experts %zu", d.num_experts);
  CHECK(d.action_dim == A, "action_dim %zu", d.action_dim);
}

/* fp_reb_info: the dims, the stored dtype, action_proj, the kernels; struct_size checked. */
static int one_of(const char *s, const char *const *names, int n) {
  for (int i = 0; s && i < n; i++)
    if (strcmp(s, names[i]) == 0) return 1;
  return 0;
}

static void test_info(fp_reb *reb, const char *reb_path) {
  static const char *const f32_kernels[] = {"avx512f", "avx2-fma", "portable"};
  static const char *const bf16_kernels[] = {"amx-bf16", "avx512bf16", "avx2-bf16",
                                              "bf16-portable"};
  struct fp_reb_info info, ref;
  memset(&info, 0x5A, sizeof info);
  info.struct_size = sizeof info;
  CHECK_STATUS(fp_reb_info(reb, &info), FP_STATUS_OK);
  CHECK(info.struct_size == sizeof info, "struct_size changed to %zu", info.struct_size);
  CHECK(info.dims.hidden_dim == D && info.dims.expert_dim == DE && info.dims.num_experts == K &&
            info.dims.action_dim == A,
        "dims %zu %zu %zu %zu", info.dims.hidden_dim, info.dims.expert_dim,
        info.dims.num_experts, info.dims.action_dim);
  CHECK(info.stored_dtype == FP_DTYPE_F32, "stored dtype %d", (int)info.stored_dtype);
  CHECK(info.has_action_proj, "the test REB carries action_proj");
  CHECK(one_of(info.kernel, f32_kernels, 3), "kernel %s", info.kernel ? info.kernel : "(null)");
  CHECK(one_of(info.bf16_kernel, bf16_kernels, 4), "bf16 kernel %s",
        info.bf16_kernel ? info.bf16_kernel : "(null)");
  printf("test_reb: kernels %s, %s\n", info.kernel, info.bf16_kernel);
  /* The names are the kernels chosen at load: FAILPATCH_KERNEL=portable forces both. */
  fp_reb *portable = NULL;
  setenv("FAILPATCH_KERNEL", "portable", 1);
  CHECK_STATUS(fp_reb_load(reb_path, &portable), FP_STATUS_OK);
  unsetenv("FAILPATCH_KERNEL");
  struct fp_reb_info forced;
  memset(&forced, 0, sizeof forced);
  forced.struct_size = sizeof forced;
  CHECK_STATUS(fp_reb_info(portable, &forced), FP_STATUS_OK);
  CHECK(forced.kernel && strcmp(forced.kernel, "portable") == 0, "forced kernel %s",
        forced.kernel ? forced.kernel : "(null)");
  CHECK(forced.bf16_kernel && strcmp(forced.bf16_kernel, "bf16-portable") == 0,
        "forced bf16 kernel %s", forced.bf16_kernel ? forced.bf16_kernel : "(null)");
  fp_reb_free(portable);
  /* A struct_size below the first fp_reb_info: refused, nothing written. */
  memset(&info, 0x5A, sizeof info);
  info.struct_size = sizeof info - 1;
  memcpy(&ref, &info, sizeof ref);
  CHECK_STATUS(fp_reb_info(reb, &info), FP_STATUS_INVALID_ARGUMENT);
  CHECK(memcmp(&info, &ref, sizeof info) == 0, "info written for a short struct_size");
  CHECK(strstr(fp_last_error(), "struct_size") != NULL, "message %s", fp_last_error());
  CHECK_STATUS(fp_reb_info(NULL, &info), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_reb_info(reb, NULL), FP_STATUS_NULL_POINTER);
}

static void test_patch_errors(fp_reb *reb) {
  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  float hidden[(ROWS + 1) * D];
  fill_hidden(hidden, (ROWS + 1) * D);
  outputs o;
  poison(&o);

  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D - 1, o.action, ROWS * A, o.hidden,
                                ROWS * (D - 1), &o.info),
               FP_STATUS_SHAPE_MISMATCH);
  CHECK(untouched(&o), "outputs written for a wrong dim");
  CHECK(fp_last_error()[0] != '\0', "no message for a wrong dim");

  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS + 1, D, o.action, (ROWS + 1) * A, NULL, 0,
                                &o.info),
               FP_STATUS_INVALID_ARGUMENT);
  CHECK(untouched(&o), "outputs written for rows > max_rows");

  CHECK_STATUS(fp_patcher_patch(p, hidden, 0, D, o.action, 0, o.hidden, 0, &o.info),
               FP_STATUS_INVALID_ARGUMENT);
  CHECK(untouched(&o), "outputs written for 0 rows");

  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A - 1, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_SHAPE_MISMATCH);
  CHECK(untouched(&o), "outputs written for a short action_len");

  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D + 1,
                                &o.info),
               FP_STATUS_SHAPE_MISMATCH);
  CHECK(untouched(&o), "outputs written for a long hidden_len");

  CHECK_STATUS(fp_patcher_patch(p, hidden, (size_t)-1, 2, o.action, ROWS * A, NULL, 0, &o.info),
               FP_STATUS_INVALID_ARGUMENT);
  CHECK(untouched(&o), "outputs written for an overflowing rows * dim");

  hidden[3 * D + 5] = NAN;
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_NON_FINITE);
  CHECK(untouched(&o), "outputs written for a NaN");
  hidden[3 * D + 5] = INFINITY;
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_NON_FINITE);
  CHECK(untouched(&o), "outputs written for an Inf");

  /* The patcher still works after the errors. */
  fill_hidden(hidden, ROWS * D);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_OK);
  fp_patcher_free(p);
}

static void check_probs(const fp_patch_info *info) {
  CHECK(info->num_routes == K + 1, "num_routes %u", info->num_routes);
  double sum = 0;
  uint32_t argmax = 0;
  for (uint32_t r = 0; r < info->num_routes && r < 16; r++) {
    CHECK(info->probs[r] >= 0.0f && info->probs[r] <= 1.0f, "probs[%u] = %g", r,
          info->probs[r]);
    sum += info->probs[r];
    if (info->probs[r] > info->probs[argmax]) argmax = r;
  }
  CHECK(fabs(sum - 1.0) < 1e-5, "probs sum to %.8f", sum);
  CHECK(info->route == argmax, "route %u but argmax of probs is %u", info->route, argmax);
}

static void test_zero_down_identity(const char *zero_path) {
  fp_reb *reb = NULL;
  CHECK_STATUS(fp_reb_load(zero_path, &reb), FP_STATUS_OK);
  if (!reb) return;
  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  outputs o;
  poison(&o);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_OK);
  CHECK(memcmp(o.hidden, hidden, sizeof hidden) == 0,
        "a zero-down REB must return hidden_out == hidden exactly");
  check_probs(&o.info);
  for (size_t i = 0; i < ROWS * A; i++) CHECK(isfinite(o.action[i]), "action[%zu]", i);

  /* Fewer rows than max_rows, and every output optional. */
  poison(&o);
  CHECK_STATUS(fp_patcher_patch(p, hidden, 3, D, NULL, 0, o.hidden, 3 * D, NULL), FP_STATUS_OK);
  CHECK(memcmp(o.hidden, hidden, 3 * D * sizeof(float)) == 0, "3-row identity");
  unsigned char tail[sizeof o.hidden - 3 * D * sizeof(float)];
  memset(tail, 0xA5, sizeof tail);
  CHECK(memcmp((unsigned char *)o.hidden + 3 * D * sizeof(float), tail, sizeof tail) == 0,
        "rows past `rows` written");
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, NULL, 0, NULL, 0, NULL), FP_STATUS_OK);
  fp_patcher_free(p);
  fp_reb_free(reb);
}

/* Runs `failpatch patch` on the same hidden states and compares every output. */
static void test_agrees_with_cli(fp_reb *reb, const char *reb_path, const char *workdir,
                                 const char *cli) {
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  char in_path[4096], out_path[4096], cmd[16384];
  snprintf(in_path, sizeof in_path, "%s/c_hidden.safetensors", workdir);
  snprintf(out_path, sizeof out_path, "%s/c_patched.safetensors", workdir);
  const int64_t shape[2] = {ROWS, D};
  st_tensor t = {"action_hidden", "F32", shape, 2, hidden, sizeof hidden};
  CHECK(st_write(in_path, &t, 1) == 0, "write %s", in_path);
  snprintf(cmd, sizeof cmd, "'%s' patch --reb '%s' --hidden '%s' --out '%s' >/dev/null", cli,
           reb_path, in_path, out_path);
  int rc = system(cmd);
  CHECK(rc == 0, "`%s` exited with %d", cmd, rc);
  if (rc != 0) return;

  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  outputs o;
  poison(&o);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_OK);
  fp_patcher_free(p);
  check_probs(&o.info);
  CHECK(o.info.route != 0, "the test data should take an expert route (got %u)", o.info.route);

  st_file f;
  CHECK(st_open(out_path, &f) == 0, "read %s", out_path);
  if (!f.bytes) return;
  int64_t route = -1;
  float probs[K + 1], patched[ROWS * D], action[ROWS * A];
  CHECK(st_get_int(&f, "route", &route, 1) == 0, "route in %s", out_path);
  CHECK(st_get_f32(&f, "probs", probs, K + 1) == 0, "probs in %s", out_path);
  CHECK(st_get_f32(&f, "patched_hidden", patched, ROWS * D) == 0, "patched_hidden");
  CHECK(st_get_f32(&f, "action", action, ROWS * A) == 0, "action in %s", out_path);
  st_close(&f);

  CHECK(route == (int64_t)o.info.route, "route: CLI %lld, C %u", (long long)route, o.info.route);
  double worst = 0, moved = 0;
  for (int r = 0; r <= K; r++) worst = fmax(worst, fabs(probs[r] - o.info.probs[r]));
  for (int i = 0; i < ROWS * D; i++) {
    worst = fmax(worst, fabs(patched[i] - o.hidden[i]));
    moved = fmax(moved, fabs(o.hidden[i] - hidden[i]));
  }
  for (int i = 0; i < ROWS * A; i++) worst = fmax(worst, fabs(action[i] - o.action[i]));
  CHECK(worst <= 1e-5, "C API and CLI differ by %g", worst);
  CHECK(moved > 1e-4, "an expert route should change the hidden states (max |dZ| = %g)", moved);
  printf("test_reb: C API == failpatch patch (route %u, max diff %.3g, max |dZ| %.3g)\n",
         o.info.route, worst, moved);
}

/* fp_patcher_new_with_options: the defaults, bf16 (dZ against f32's), forced routes, the
 * norm clamp, and every invalid option refused with nothing created. */
/* Patches `hidden` into `o` (poisoned first) with a patcher made from `opt`, then frees it. */
static void patch_with(fp_reb *reb, const fp_patcher_options *opt, const float *hidden,
                       outputs *o) {
  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new_with_options(reb, opt, &p), FP_STATUS_OK);
  poison(o);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o->action, ROWS * A, o->hidden, ROWS * D, &o->info),
               FP_STATUS_OK);
  fp_patcher_free(p);
}

static void test_patcher_options(fp_reb *reb, const outputs *expected) {
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  fp_patcher_options opt = fp_patcher_options_default();
  CHECK(opt.struct_size == sizeof opt, "struct_size %zu, sizeof %zu", opt.struct_size, sizeof opt);
  CHECK(opt.max_rows == 50 && opt.precision == FP_PRECISION_F32 &&
            opt.route_mode == FP_ROUTE_TOP1 && opt.max_patch_norm == 0.0f,
        "unexpected defaults");
  fp_patcher *p = NULL;
  outputs o;

  /* The defaults patch exactly as fp_patcher_new does. */
  opt.max_rows = ROWS;
  patch_with(reb, &opt, hidden, &o);
  CHECK(memcmp(o.action, expected->action, sizeof o.action) == 0 &&
            memcmp(o.hidden, expected->hidden, sizeof o.hidden) == 0,
        "default options patch differently from fp_patcher_new");

  /* bf16: the same route, and dZ = Z' - Z within 1e-2 of f32's (relative). */
  opt.precision = FP_PRECISION_BF16;
  patch_with(reb, &opt, hidden, &o);
  double num = 0, den = 0;
  for (int i = 0; i < ROWS * D; i++) {
    const double dz32 = expected->hidden[i] - hidden[i], dz16 = o.hidden[i] - hidden[i];
    num += (dz16 - dz32) * (dz16 - dz32);
    den += dz32 * dz32;
  }
  CHECK(o.info.route == expected->info.route, "bf16 route %u, f32 route %u", o.info.route,
        expected->info.route);
  CHECK(den > 0 && sqrt(num / den) < 1e-2, "bf16 dZ is %g (relative) off f32's", sqrt(num / den));

  /* int8: the same route, and dZ within 5e-2 of f32's (relative). */
  opt.precision = FP_PRECISION_INT8;
  patch_with(reb, &opt, hidden, &o);
  num = 0;
  for (int i = 0; i < ROWS * D; i++) {
    const double dz32 = expected->hidden[i] - hidden[i], dz8 = o.hidden[i] - hidden[i];
    num += (dz8 - dz32) * (dz8 - dz32);
  }
  CHECK(o.info.route == expected->info.route, "int8 route %u, f32 route %u", o.info.route,
        expected->info.route);
  CHECK(sqrt(num / den) < 5e-2, "int8 dZ is %g (relative) off f32's", sqrt(num / den));

  /* Forced routes: Null leaves Z as it is; an expert is taken whatever the router says. */
  opt = fp_patcher_options_default();
  opt.max_rows = ROWS;
  opt.route_mode = FP_ROUTE_NULL;
  patch_with(reb, &opt, hidden, &o);
  CHECK(o.info.route == 0, "forced Null took route %u", o.info.route);
  CHECK(memcmp(o.hidden, hidden, sizeof hidden) == 0, "the Null route changed Z");
  opt.route_mode = FP_ROUTE_EXPERT;
  opt.expert = K;
  patch_with(reb, &opt, hidden, &o);
  CHECK(o.info.route == K, "forced expert %d took route %u", K, o.info.route);

  /* The norm clamp: no row moves by more than max_patch_norm. */
  opt = fp_patcher_options_default();
  opt.max_rows = ROWS;
  opt.max_patch_norm = 1e-3f;
  patch_with(reb, &opt, hidden, &o);
  for (int r = 0; r < ROWS; r++) {
    double n2 = 0;
    for (int j = 0; j < D; j++) {
      const double dz = o.hidden[r * D + j] - hidden[r * D + j];
      n2 += dz * dz;
    }
    CHECK(sqrt(n2) <= 1e-3 * (1 + 1e-3), "row %d moved by %g > max_patch_norm", r, sqrt(n2));
  }

  /* The first layout (ending before `threads`) is read as one thread with the defaults;
   * a one-thread patcher's fp_patcher_wake_workers is a no-op. */
  CHECK(opt.threads == 1 && opt.worker_cpu == -1 && opt.worker_fifo_priority == 0,
        "unexpected thread defaults");
  opt = fp_patcher_options_default();
  opt.max_rows = ROWS;
  opt.struct_size = offsetof(fp_patcher_options, threads);
  opt.threads = 99; /* past the caller's struct: never read */
  p = NULL;
  CHECK_STATUS(fp_patcher_new_with_options(reb, &opt, &p), FP_STATUS_OK);
  CHECK_STATUS(fp_patcher_wake_workers(p), FP_STATUS_OK);
  fp_patcher_free(p);
  CHECK_STATUS(fp_patcher_wake_workers(NULL), FP_STATUS_NULL_POINTER);

  /* NULL options are the defaults; invalid options create nothing. */
  p = NULL;
  CHECK_STATUS(fp_patcher_new_with_options(reb, NULL, &p), FP_STATUS_OK);
  CHECK(p != NULL, "NULL options: no patcher");
  fp_patcher_free(p);
  CHECK_STATUS(fp_patcher_new_with_options(NULL, NULL, &p), FP_STATUS_NULL_POINTER);
  CHECK_STATUS(fp_patcher_new_with_options(reb, NULL, NULL), FP_STATUS_NULL_POINTER);
  struct {
    const char *what;
    fp_patcher_options o;
  } bad[9];
  for (int i = 0; i < 9; i++) bad[i].o = fp_patcher_options_default();
  bad[0].what = "struct_size too small";
  bad[0].o.struct_size = sizeof(fp_patcher_options) - 1;
  bad[1].what = "unknown precision";
  bad[1].o.precision = 7;
  bad[2].what = "unknown route mode";
  bad[2].o.route_mode = 9;
  bad[3].what = "expert out of range";
  bad[3].o.route_mode = FP_ROUTE_EXPERT;
  bad[3].o.expert = K + 1;
  bad[4].what = "negative max_patch_norm";
  bad[4].o.max_patch_norm = -1.0f;
  bad[5].what = "0 rows";
  bad[5].o.max_rows = 0;
  bad[6].what = "0 threads";
  bad[6].o.threads = 0;
  bad[7].what = "2 threads for d_e = 24 (shards are 32 columns)";
  bad[7].o.threads = 2;
  bad[8].what = "worker_cpu -2";
  bad[8].o.threads = 1;
  bad[8].o.worker_cpu = -2;
  for (int i = 0; i < 9; i++) {
    p = NULL;
    CHECK_STATUS(fp_patcher_new_with_options(reb, &bad[i].o, &p), FP_STATUS_INVALID_ARGUMENT);
    CHECK(p == NULL, "%s: a patcher was created", bad[i].what);
    CHECK(fp_last_error()[0] != '\0', "%s: no message", bad[i].what);
  }
  printf("test_reb: fp_patcher_new_with_options: defaults == fp_patcher_new, bf16 dZ %.2e off f32, "
         "forced routes, norm clamp, first layout read, 9 invalid options refused\n",
         sqrt(num / den));
}

/* Patchers outlive the REB handle they were created from. */
static void test_patcher_outlives_reb(const char *reb_path, const outputs *expected) {
  fp_reb *reb = NULL;
  CHECK_STATUS(fp_reb_load(reb_path, &reb), FP_STATUS_OK);
  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  fp_reb_free(reb);
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  outputs o;
  poison(&o);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D,
                                &o.info),
               FP_STATUS_OK);
  CHECK(memcmp(&o, expected, sizeof o) == 0, "patch after fp_reb_free differs");
  fp_patcher_free(p);
}

typedef struct {
  const fp_reb *reb;
  int iterations;
  outputs result;
  int consistent;
  int ok;
  char error[256];
} worker;

static void *patch_worker(void *arg) {
  worker *w = (worker *)arg;
  fp_patcher *p = NULL;
  w->ok = fp_patcher_new(w->reb, ROWS, &p) == FP_STATUS_OK;
  w->consistent = 1;
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  for (int i = 0; w->ok && i < w->iterations; i++) {
    outputs o;
    poison(&o);
    if (fp_patcher_patch(p, hidden, ROWS, D, o.action, ROWS * A, o.hidden, ROWS * D, &o.info) !=
        FP_STATUS_OK) {
      w->ok = 0;
      break;
    }
    if (i == 0)
      w->result = o;
    else if (memcmp(&o, &w->result, sizeof o) != 0)
      w->consistent = 0;
  }
  /* fp_last_error is per thread: a failure here must not show on the other thread. */
  if (w->ok && fp_patcher_patch(p, hidden, ROWS, D - 2, NULL, 0, NULL, 0, NULL) == FP_STATUS_OK)
    w->ok = 0;
  snprintf(w->error, sizeof w->error, "%s", fp_last_error());
  fp_patcher_free(p);
  return NULL;
}

static void test_threads(const fp_reb *reb, const outputs *expected) {
  worker w[2];
  pthread_t th[2];
  memset(w, 0, sizeof w);
  for (int i = 0; i < 2; i++) {
    w[i].reb = reb;
    w[i].iterations = 200;
    CHECK(pthread_create(&th[i], NULL, patch_worker, &w[i]) == 0, "pthread_create");
  }
  for (int i = 0; i < 2; i++) pthread_join(th[i], NULL);
  for (int i = 0; i < 2; i++) {
    CHECK(w[i].ok, "thread %d failed: %s", i, w[i].error);
    CHECK(w[i].consistent, "thread %d got different results across iterations", i);
    CHECK(memcmp(&w[i].result, expected, sizeof *expected) == 0,
          "thread %d differs from the main thread", i);
    CHECK(strstr(w[i].error, "62") != NULL, "thread %d error: %s", i, w[i].error);
  }
  CHECK(memcmp(&w[0].result, &w[1].result, sizeof w[0].result) == 0, "threads disagree");
  CHECK(strstr(fp_last_error(), "62") == NULL, "a worker's error leaked to the main thread: %s",
        fp_last_error());
}

int main(int argc, char **argv) {
  if (argc != 7) {
    fprintf(stderr, "usage: %s REB ZERO_REB GARBAGE WORKDIR CLI VERSION\n", argv[0]);
    return 2;
  }
  const char *reb_path = argv[1], *zero_path = argv[2], *garbage = argv[3], *workdir = argv[4],
             *cli = argv[5], *version = argv[6];

  test_version_and_errors(version);
  test_frees_accept_null();
  test_load_errors(workdir, garbage);

  fp_reb *reb = NULL;
  CHECK_STATUS(fp_reb_load(reb_path, &reb), FP_STATUS_OK);
  if (!reb) {
    fprintf(stderr, "test_reb: cannot continue without %s\n", reb_path);
    return 1;
  }
  test_null_arguments(reb);
  test_dims(reb);
  test_info(reb, reb_path);
  test_patch_errors(reb);
  test_zero_down_identity(zero_path);
  test_agrees_with_cli(reb, reb_path, workdir, cli);

  /* The reference result of the main thread. */
  outputs expected;
  poison(&expected);
  fp_patcher *p = NULL;
  CHECK_STATUS(fp_patcher_new(reb, ROWS, &p), FP_STATUS_OK);
  float hidden[ROWS * D];
  fill_hidden(hidden, ROWS * D);
  CHECK_STATUS(fp_patcher_patch(p, hidden, ROWS, D, expected.action, ROWS * A, expected.hidden,
                                ROWS * D, &expected.info),
               FP_STATUS_OK);
  fp_patcher_free(p);

  /* Give the main thread its own last error so the thread test can see isolation. */
  CHECK_STATUS(fp_reb_dims(reb, NULL), FP_STATUS_NULL_POINTER);
  test_threads(reb, &expected);
  test_patcher_options(reb, &expected);
  test_patcher_outlives_reb(reb_path, &expected);
  fp_reb_free(reb);

  printf("test_reb: %d checks, %d failures\n", checks, failures);
  return failures == 0 ? 0 : 1;
}
