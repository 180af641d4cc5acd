/* A failpatch policy-backend plugin in plain C (contract 5): a small analytic
 * pi0.5-shaped policy.
 *
 *   prefix (once per chunk):  m = mean(image_0);  ctx[j] = c[j] + m * k[j]
 *   step (N times):           Z[h][j] = tanh(sum_a x_t[h][a] * W[a][j] + t * u[j] + ctx[j])
 *
 * W [A][d], u, c, k [d] are drawn from splitmix64(seed) in that order, each value
 * uniform in [-1, 1) times 0.5 (exact in float; runtime/tests/plugin.rs builds the same
 * function as an ONNX policy). Config: "seed=3;horizon=8;action_dim=6;hidden_dim=64"
 * (any order; all keys required).
 *
 * Built with -DANALYTIC_NO_PREFIX, run_prefix is NULL and every step computes ctx from
 * the observation it receives.
 *
 *   gcc -std=c11 -O2 -shared -fPIC -Iinclude examples/plugins/analytic_policy.c -o libanalytic.so -lm
 */
#include "failpatch_plugin.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    size_t horizon, action_dim, hidden_dim;
    float *w;   /* [A][d] */
    float *u;   /* [d] */
    float *c;   /* [d] */
    float *k;   /* [d] */
    float *ctx; /* [d], the prefix output kept for the steps */
    int have_prefix;
} analytic;

static uint64_t splitmix64(uint64_t *state) {
    uint64_t z = (*state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

/* Uniform in [-0.5, 0.5), exactly representable. */
static float draw(uint64_t *state) {
    return ((float)(splitmix64(state) >> 40) / 16777216.0f * 2.0f - 1.0f) * 0.5f;
}

static int fail(char *err, size_t err_len, const char *message) {
    if (err != NULL && err_len > 0) {
        snprintf(err, err_len, "%s", message);
    }
    return FP_PLUGIN_ERROR;
}

static void analytic_free(analytic *p) {
    if (p == NULL) return;
    free(p->w);
    free(p->u);
    free(p->c);
    free(p->k);
    free(p->ctx);
    free(p);
}

/* Reads "key=value;key=value" into the four numbers; 0 on success. */
static int parse_config(const char *config, unsigned long long values[4], char *err, size_t err_len) {
    static const char *keys[4] = {"seed", "horizon", "action_dim", "hidden_dim"};
    int seen[4] = {0, 0, 0, 0};
    const char *p = config;
    char message[160];
    while (*p != '\0') {
        const char *end = strchr(p, ';');
        size_t len = end ? (size_t)(end - p) : strlen(p);
        const char *eq = memchr(p, '=', len);
        int matched = 0;
        if (eq != NULL) {
            for (int i = 0; i < 4; i++) {
                if ((size_t)(eq - p) == strlen(keys[i]) && strncmp(p, keys[i], strlen(keys[i])) == 0) {
                    char *stop = NULL;
                    values[i] = strtoull(eq + 1, &stop, 10);
                    if (stop != p + len || stop == eq + 1) break;
                    seen[i] = 1;
                    matched = 1;
                }
            }
        }
        if (!matched && len > 0) {
            snprintf(message, sizeof message, "bad config entry `%.*s` (expected seed, horizon, action_dim, hidden_dim = integers)", (int)len, p);
            return fail(err, err_len, message);
        }
        p += len;
        if (*p == ';') p++;
    }
    for (int i = 0; i < 4; i++) {
        if (!seen[i] || (i > 0 && (values[i] == 0 || values[i] > 4096))) {
            snprintf(message, sizeof message, "config needs %s (a positive integer up to 4096)", keys[i]);
            return fail(err, err_len, message);
        }
    }
    return FP_PLUGIN_OK;
}

static int analytic_create(const char *config, void **out, char *err, size_t err_len) {
    if (config == NULL || out == NULL) return fail(err, err_len, "NULL argument");
    unsigned long long v[4];
    if (parse_config(config, v, err, err_len) != FP_PLUGIN_OK) return FP_PLUGIN_ERROR;
    analytic *p = calloc(1, sizeof *p);
    if (p == NULL) return fail(err, err_len, "out of memory");
    p->horizon = v[1];
    p->action_dim = v[2];
    p->hidden_dim = v[3];
    size_t a = p->action_dim, d = p->hidden_dim;
    p->w = malloc(a * d * sizeof(float));
    p->u = malloc(d * sizeof(float));
    p->c = malloc(d * sizeof(float));
    p->k = malloc(d * sizeof(float));
    p->ctx = malloc(d * sizeof(float));
    if (!p->w || !p->u || !p->c || !p->k || !p->ctx) {
        analytic_free(p);
        return fail(err, err_len, "out of memory");
    }
    uint64_t state = v[0];
    for (size_t i = 0; i < a * d; i++) p->w[i] = draw(&state);
    for (size_t j = 0; j < d; j++) p->u[j] = draw(&state);
    for (size_t j = 0; j < d; j++) p->c[j] = draw(&state);
    for (size_t j = 0; j < d; j++) p->k[j] = draw(&state);
    *out = p;
    return FP_PLUGIN_OK;
}

static void analytic_destroy(void *instance) { analytic_free(instance); }

static int analytic_describe(void *instance, fp_plugin_desc *out, char *err, size_t err_len) {
    const analytic *p = instance;
    if (p == NULL || out == NULL) return fail(err, err_len, "NULL argument");
    if (out->struct_size < sizeof(fp_plugin_desc)) return fail(err, err_len, "fp_plugin_desc too small");
    out->horizon = p->horizon;
    out->action_dim = p->action_dim;
    out->hidden_dim = p->hidden_dim;
    return FP_PLUGIN_OK;
}

/* ctx from image_0 (f32), checking the descriptor. */
static int compute_ctx(analytic *p, const fp_plugin_tensor *inputs, size_t n, char *err, size_t err_len) {
    for (size_t i = 0; i < n; i++) {
        const fp_plugin_tensor *t = &inputs[i];
        if (t->name == NULL || strcmp(t->name, "image_0") != 0) continue;
        if (t->dtype != FP_PLUGIN_DTYPE_F32) return fail(err, err_len, "image_0 must be f32");
        size_t count = 1;
        for (size_t r = 0; r < t->rank; r++) count *= (size_t)t->shape[r];
        if (count == 0 || t->data == NULL || t->byte_len != count * sizeof(float)) {
            return fail(err, err_len, "image_0: byte_len disagrees with its shape");
        }
        const float *x = t->data;
        double sum = 0.0;
        for (size_t e = 0; e < count; e++) sum += x[e];
        float mean = (float)(sum / (double)count);
        for (size_t j = 0; j < p->hidden_dim; j++) p->ctx[j] = p->c[j] + mean * p->k[j];
        p->have_prefix = 1;
        return FP_PLUGIN_OK;
    }
    return fail(err, err_len, "the observation has no image_0");
}

#ifndef ANALYTIC_NO_PREFIX
static int analytic_run_prefix(void *instance, const fp_plugin_tensor *inputs, size_t n, char *err, size_t err_len) {
    if (instance == NULL || (inputs == NULL && n > 0)) return fail(err, err_len, "NULL argument");
    return compute_ctx(instance, inputs, n, err, err_len);
}
#endif

static int analytic_run_step(void *instance, const fp_plugin_tensor *inputs, size_t n,
                             const float *x_t, size_t x_len, float timestep,
                             float *hidden_out, size_t hidden_len, char *err, size_t err_len) {
    analytic *p = instance;
    if (p == NULL || x_t == NULL || hidden_out == NULL) return fail(err, err_len, "NULL argument");
    size_t h = p->horizon, a = p->action_dim, d = p->hidden_dim;
    if (x_len != h * a || hidden_len != h * d) return fail(err, err_len, "x_len or hidden_len disagrees with describe");
#ifdef ANALYTIC_NO_PREFIX
    if (compute_ctx(p, inputs, n, err, err_len) != FP_PLUGIN_OK) return FP_PLUGIN_ERROR;
#else
    (void)inputs;
    (void)n;
    if (!p->have_prefix) return fail(err, err_len, "run_prefix must run before run_step (no prefix output yet)");
#endif
    for (size_t r = 0; r < h; r++) {
        for (size_t j = 0; j < d; j++) {
            float z = 0.0f;
            for (size_t c = 0; c < a; c++) z += x_t[r * a + c] * p->w[c * d + j];
            hidden_out[r * d + j] = tanhf(z + timestep * p->u[j] + p->ctx[j]);
        }
    }
    return FP_PLUGIN_OK;
}

FP_PLUGIN_EXPORT const fp_plugin_entry fp_plugin_entry_v1 = {
    .abi_major = FP_PLUGIN_ABI_MAJOR,
    .abi_minor = FP_PLUGIN_ABI_MINOR,
    .struct_size = sizeof(fp_plugin_entry),
#ifdef ANALYTIC_NO_PREFIX
    .name = "analytic-c-noprefix",
    .run_prefix = NULL,
#else
    .name = "analytic-c",
    .run_prefix = analytic_run_prefix,
#endif
    .create = analytic_create,
    .destroy = analytic_destroy,
    .describe = analytic_describe,
    .run_step = analytic_run_step,
};
