/* A deliberately misbehaving failpatch plugin for the `plugin_entry` fuzz target
 * (fuzz/src/common.rs compiles it once per process with gcc). Everything the host reads
 * from a plugin -- the entry's version, size, name and function pointers, and every
 * answer of create/describe/run_prefix/run_step with its error text -- comes from the
 * bytes last passed to `fuzz_plugin_set` (copied; zero past the end). It stays within
 * the ABI's memory rules (writes only within the lengths the host passes), so anything
 * the host does wrong with these answers is the host's fault.
 *
 * Layout of the configuration (offsets in bytes):
 *   0  u8   entry flags: bit0 wrong abi_major (byte 1), bit1 struct_size = byte 2,
 *           bit2 name NULL, bit3 name of 200 bytes, bit4 no create, bit5 no destroy,
 *           bit6 no describe, bit7 no run_step
 *   3  u8   bit0 no run_prefix; bit1 create fails; bit2 create returns NULL;
 *           bit3 describe fails; bit4 run_prefix fails; bit5 run_step fails;
 *           bit6 error texts fill err_len without a NUL; bit7 describe answers bytes 8..32
 *   4  u32  abi_minor
 *   8  3 x u64  describe's horizon, action_dim, hidden_dim (when byte 3 bit7)
 *   32 u64  H*A*d as the host expects (the harness writes them here): horizon
 *   40 u64  action_dim
 *   48 u64  hidden_dim
 *   56 ...  floats run_step writes (cycled); none = 0.25 everywhere
 */
#include "failpatch_plugin.h"

#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define CFG_MAX 4096
static unsigned char cfg[CFG_MAX];
static size_t cfg_len;
static char long_name[201];
static int instance_token;

/* The header declares the entry const; this one is rewritten by fuzz_plugin_set, so it is
 * a writable object exported under the entry's symbol name. */
FP_PLUGIN_EXPORT fp_plugin_entry fz_entry __asm__("fp_plugin_entry_v1");

static uint64_t u64_at(size_t off) {
    uint64_t v;
    memcpy(&v, cfg + off, sizeof v);
    return v;
}

static int32_t fail(char *err, size_t err_len, const char *message) {
    if (err != NULL && err_len > 0) {
        if (cfg[3] & 64) {
            memset(err, 'E', err_len);
        } else {
            size_t n = strlen(message);
            if (n >= err_len) n = err_len - 1;
            memcpy(err, message, n);
            err[n] = 0;
        }
    }
    return FP_PLUGIN_ERROR;
}

static int32_t fz_create(const char *config, void **out, char *err, size_t err_len) {
    (void)config;
    if (cfg[3] & 2) return fail(err, err_len, "create refused");
    *out = (cfg[3] & 4) ? NULL : (void *)&instance_token;
    return FP_PLUGIN_OK;
}

static void fz_destroy(void *instance) { (void)instance; }

static int32_t fz_describe(void *instance, fp_plugin_desc *out, char *err, size_t err_len) {
    (void)instance;
    if (cfg[3] & 8) return fail(err, err_len, "describe refused");
    size_t base = (cfg[3] & 128) ? 8 : 32;
    out->horizon = (size_t)u64_at(base);
    out->action_dim = (size_t)u64_at(base + 8);
    out->hidden_dim = (size_t)u64_at(base + 16);
    return FP_PLUGIN_OK;
}

static int32_t fz_run_prefix(void *instance, const fp_plugin_tensor *inputs, size_t num_inputs,
                             char *err, size_t err_len) {
    (void)instance;
    (void)inputs;
    (void)num_inputs;
    if (cfg[3] & 16) return fail(err, err_len, "run_prefix refused");
    return FP_PLUGIN_OK;
}

static int32_t fz_run_step(void *instance, const fp_plugin_tensor *inputs, size_t num_inputs,
                           const float *x_t, size_t x_len, float timestep, float *hidden_out,
                           size_t hidden_len, char *err, size_t err_len) {
    (void)instance;
    (void)inputs;
    (void)num_inputs;
    (void)x_t;
    (void)x_len;
    (void)timestep;
    if (cfg[3] & 32) return fail(err, err_len, "run_step refused");
    size_t nvals = cfg_len > 56 ? (cfg_len - 56) / 4 : 0;
    for (size_t i = 0; i < hidden_len; i++) {
        float v = 0.25f;
        if (nvals > 0) memcpy(&v, cfg + 56 + (i % nvals) * 4, 4);
        hidden_out[i] = v;
    }
    return FP_PLUGIN_OK;
}

FP_PLUGIN_EXPORT void fuzz_plugin_set(const unsigned char *data, size_t len) {
    memset(cfg, 0, sizeof cfg);
    cfg_len = len < CFG_MAX ? len : CFG_MAX;
    memcpy(cfg, data, cfg_len);
    memset(long_name, 'n', 200);
    long_name[200] = 0;
    fp_plugin_entry e;
    memset(&e, 0, sizeof e);
    e.abi_major = (cfg[0] & 1) ? cfg[1] : FP_PLUGIN_ABI_MAJOR;
    memcpy(&e.abi_minor, cfg + 4, 4);
    e.struct_size = (cfg[0] & 2) ? cfg[2] : sizeof(fp_plugin_entry);
    e.name = (cfg[0] & 4) ? NULL : (cfg[0] & 8) ? long_name : "fuzz-plugin";
    e.create = (cfg[0] & 16) ? NULL : fz_create;
    e.destroy = (cfg[0] & 32) ? NULL : fz_destroy;
    e.describe = (cfg[0] & 64) ? NULL : fz_describe;
    e.run_step = (cfg[0] & 128) ? NULL : fz_run_step;
    e.run_prefix = (cfg[3] & 1) ? NULL : fz_run_prefix;
    fz_entry = e;
}
