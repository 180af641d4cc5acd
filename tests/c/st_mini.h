/* A minimal safetensors writer and reader for the C ABI tests (C11 and C++17).
 *
 * Format: 8-byte little-endian header length N, N bytes of JSON header
 * {"name": {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, ...},
 * then the raw little-endian data. The reader only understands what the failpatch CLI
 * writes (no nested objects other than the tensor entries and __metadata__), which is
 * all these tests need. Everything is header-only and `static`. */
#ifndef FP_ST_MINI_H
#define FP_ST_MINI_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
  const char *name;
  const char *dtype; /* "F32", "I64", "BOOL", ... */
  const int64_t *shape;
  size_t rank;
  const void *data;
  size_t byte_len;
} st_tensor;

/* Writes `n` tensors to `path`; returns 0 on success. */
static int st_write(const char *path, const st_tensor *tensors, size_t n) {
  char header[8192];
  size_t len = 0, offset = 0;
  len += (size_t)snprintf(header + len, sizeof header - len, "{");
  for (size_t i = 0; i < n; i++) {
    len += (size_t)snprintf(header + len, sizeof header - len, "%s\"%s\":{\"dtype\":\"%s\",\"shape\":[",
                            i ? "," : "", tensors[i].name, tensors[i].dtype);
    for (size_t r = 0; r < tensors[i].rank; r++)
      len += (size_t)snprintf(header + len, sizeof header - len, "%s%lld", r ? "," : "",
                              (long long)tensors[i].shape[r]);
    len += (size_t)snprintf(header + len, sizeof header - len, "],\"data_offsets\":[%zu,%zu]}",
                            offset, offset + tensors[i].byte_len);
    offset += tensors[i].byte_len;
    if (len >= sizeof header - 256) return -1;
  }
  len += (size_t)snprintf(header + len, sizeof header - len, "}");
  while (len % 8) header[len++] = ' '; /* the data starts 8-aligned, as the spec advises */
  FILE *f = fopen(path, "wb");
  if (!f) return -1;
  unsigned char size[8];
  for (int b = 0; b < 8; b++) size[b] = (unsigned char)(((uint64_t)len >> (8 * b)) & 0xff);
  int ok = fwrite(size, 1, 8, f) == 8 && fwrite(header, 1, len, f) == len;
  for (size_t i = 0; ok && i < n; i++)
    ok = tensors[i].byte_len == 0 ||
         fwrite(tensors[i].data, 1, tensors[i].byte_len, f) == tensors[i].byte_len;
  return (fclose(f) == 0 && ok) ? 0 : -1;
}

typedef struct {
  unsigned char *bytes; /* the whole file */
  size_t size;
  char *header; /* NUL-terminated copy of the JSON header */
  size_t data_start;
} st_file;

static void st_close(st_file *f) {
  free(f->bytes);
  free(f->header);
  f->bytes = NULL;
  f->header = NULL;
}

/* Reads `path`; returns 0 on success. */
static int st_open(const char *path, st_file *out) {
  memset(out, 0, sizeof *out);
  FILE *f = fopen(path, "rb");
  if (!f) return -1;
  if (fseek(f, 0, SEEK_END) != 0) { fclose(f); return -1; }
  long size = ftell(f);
  if (size < 8 || fseek(f, 0, SEEK_SET) != 0) { fclose(f); return -1; }
  out->bytes = (unsigned char *)malloc((size_t)size);
  out->size = (size_t)size;
  if (!out->bytes || fread(out->bytes, 1, out->size, f) != out->size) {
    fclose(f);
    st_close(out);
    return -1;
  }
  fclose(f);
  uint64_t n = 0;
  for (int b = 7; b >= 0; b--) n = (n << 8) | out->bytes[b];
  if (n > out->size - 8) { st_close(out); return -1; }
  out->header = (char *)malloc((size_t)n + 1);
  if (!out->header) { st_close(out); return -1; }
  memcpy(out->header, out->bytes + 8, (size_t)n);
  out->header[n] = '\0';
  out->data_start = 8 + (size_t)n;
  return 0;
}

/* Finds tensor `name`: its dtype (copied into `dtype`, up to 15 chars), its shape (up to
 * 8 dims) and its data. Returns 0 on success. */
static int st_get(const st_file *f, const char *name, char dtype[16], int64_t shape[8],
                  size_t *rank, const unsigned char **data, size_t *byte_len) {
  char key[256];
  snprintf(key, sizeof key, "\"%s\"", name);
  const char *entry = strstr(f->header, key);
  if (!entry) return -1;
  const char *end = strchr(entry, '}'); /* the entry object has no nested objects */
  const char *dt = strstr(entry, "\"dtype\"");
  const char *sh = strstr(entry, "\"shape\"");
  const char *off = strstr(entry, "\"data_offsets\"");
  if (!end || !dt || !sh || !off || dt > end || sh > end || off > end) return -1;
  dt = strchr(dt + 7, '"');
  if (!dt) return -1;
  size_t k = 0;
  for (dt++; *dt && *dt != '"' && k < 15; dt++) dtype[k++] = *dt;
  dtype[k] = '\0';
  const char *p = strchr(sh, '[');
  *rank = 0;
  if (!p) return -1;
  p++;
  while (*p && *p != ']') {
    char *next;
    long long v = strtoll(p, &next, 10);
    if (next == p) { p++; continue; }
    if (*rank >= 8) return -1;
    shape[(*rank)++] = v;
    p = next;
  }
  p = strchr(off, '[');
  if (!p) return -1;
  char *next;
  unsigned long long begin = strtoull(p + 1, &next, 10);
  p = strchr(next, ',');
  if (!p) return -1;
  unsigned long long stop = strtoull(p + 1, &next, 10);
  if (stop < begin || f->data_start + stop > f->size) return -1;
  *data = f->bytes + f->data_start + begin;
  *byte_len = (size_t)(stop - begin);
  return 0;
}

/* Reads F32 tensor `name` into `out` (exactly `count` values). Returns 0 on success. */
static int st_get_f32(const st_file *f, const char *name, float *out, size_t count) {
  char dtype[16];
  int64_t shape[8];
  size_t rank, len;
  const unsigned char *data;
  if (st_get(f, name, dtype, shape, &rank, &data, &len) != 0) return -1;
  if (strcmp(dtype, "F32") != 0 || len != count * sizeof(float)) return -1;
  memcpy(out, data, len);
  return 0;
}

/* Reads integer tensor `name` (I64, I32, U32, U8 or I8) into `out` (exactly `count`
 * values). Returns 0 on success. */
static int st_get_int(const st_file *f, const char *name, int64_t *out, size_t count) {
  char dtype[16];
  int64_t shape[8];
  size_t rank, len;
  const unsigned char *data;
  if (st_get(f, name, dtype, shape, &rank, &data, &len) != 0) return -1;
  for (size_t i = 0; i < count; i++) {
    if (!strcmp(dtype, "I64") && len == count * 8) {
      int64_t v;
      memcpy(&v, data + 8 * i, 8);
      out[i] = v;
    } else if ((!strcmp(dtype, "I32") || !strcmp(dtype, "U32")) && len == count * 4) {
      int32_t v;
      memcpy(&v, data + 4 * i, 4);
      out[i] = !strcmp(dtype, "U32") ? (int64_t)(uint32_t)v : (int64_t)v;
    } else if ((!strcmp(dtype, "U8") || !strcmp(dtype, "I8")) && len == count) {
      out[i] = !strcmp(dtype, "U8") ? (int64_t)data[i] : (int64_t)(int8_t)data[i];
    } else {
      return -1;
    }
  }
  return 0;
}

#endif /* FP_ST_MINI_H */
