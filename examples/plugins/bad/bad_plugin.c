/* Deliberately broken failpatch plugins for runtime/tests/plugin.rs: each must get a
 * clear error from the host and never crash it. Compile with one of
 *   -DBAD_NO_ENTRY      no fp_plugin_entry_v1 symbol at all
 *   -DBAD_MAJOR         abi_major = FP_PLUGIN_ABI_MAJOR + 1
 *   -DBAD_SMALL         struct_size covers only the header
 *   -DBAD_NULL_RUN_STEP the required run_step is NULL
 * or none: a well-formed entry (H = 8, A = 6, d = 64) whose behaviour the config string
 * picks: "fail-create", "fail-step", "unterminated" (an error message without a NUL
 * filling the whole buffer), "short" (success with half of hidden_out unwritten),
 * "dims" (describe disagrees with the manifest), "ok" (zeros). */
#if defined(BAD_SMALL)
/* This variant's symbol is not an fp_plugin_entry: skip the header's declaration. */
#define FAILPATCH_PLUGIN_ENTRY_DECLARED
#endif
#include "failpatch_plugin.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

enum { H = 8, A = 6, D = 64 };

#if defined(BAD_NO_ENTRY)

FP_PLUGIN_EXPORT int fp_plugin_something_else = 1;

#elif defined(BAD_SMALL)

FP_PLUGIN_EXPORT const fp_plugin_entry_header fp_plugin_entry_v1 = {
    FP_PLUGIN_ABI_MAJOR, FP_PLUGIN_ABI_MINOR, sizeof(fp_plugin_entry_header)};

#else

typedef struct {
    char mode[32];
} bad;

static int bad_create(const char *config, void **out, char *err, size_t err_len) {
    if (strcmp(config, "fail-create") == 0) {
        snprintf(err, err_len, "deliberate create failure: config `%s`", config);
        return 3;
    }
    bad *p = calloc(1, sizeof *p);
    if (p == NULL) return 1;
    snprintf(p->mode, sizeof p->mode, "%s", config);
    *out = p;
    return FP_PLUGIN_OK;
}

static void bad_destroy(void *instance) { free(instance); }

static int bad_describe(void *instance, fp_plugin_desc *out, char *err, size_t err_len) {
    (void)err;
    (void)err_len;
    const bad *p = instance;
    out->horizon = strcmp(p->mode, "dims") == 0 ? H + 1 : H;
    out->action_dim = A;
    out->hidden_dim = D;
    return FP_PLUGIN_OK;
}

#if !defined(BAD_NULL_RUN_STEP)
static int bad_run_step(void *instance, const fp_plugin_tensor *inputs, size_t n,
                        const float *x_t, size_t x_len, float timestep,
                        float *hidden_out, size_t hidden_len, char *err, size_t err_len) {
    (void)inputs;
    (void)n;
    (void)x_t;
    (void)x_len;
    const bad *p = instance;
    if (strcmp(p->mode, "fail-step") == 0) {
        snprintf(err, err_len, "deliberate step failure at t=%.2f", timestep);
        return 7;
    }
    if (strcmp(p->mode, "unterminated") == 0) {
        memset(err, 'x', err_len);
        return 1;
    }
    size_t written = strcmp(p->mode, "short") == 0 ? hidden_len / 2 : hidden_len;
    for (size_t i = 0; i < written; i++) hidden_out[i] = 0.0f;
    return FP_PLUGIN_OK;
}
#endif

FP_PLUGIN_EXPORT const fp_plugin_entry fp_plugin_entry_v1 = {
#if defined(BAD_MAJOR)
    .abi_major = FP_PLUGIN_ABI_MAJOR + 1,
#else
    .abi_major = FP_PLUGIN_ABI_MAJOR,
#endif
    .abi_minor = FP_PLUGIN_ABI_MINOR,
    .struct_size = sizeof(fp_plugin_entry),
    .name = "bad",
    .create = bad_create,
    .destroy = bad_destroy,
    .describe = bad_describe,
    .run_prefix = NULL,
#if defined(BAD_NULL_RUN_STEP)
    .run_step = NULL,
#else
    .run_step = bad_run_step,
#endif
};

#endif
