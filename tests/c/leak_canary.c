/* Proves that the leak checkers of tests/c_abi.rs see allocations made inside
 * libfailpatch: loads a REB and, with `leak` as the second argument, never frees it.
 * Under LeakSanitizer or valgrind --leak-check=full that run must fail; without `leak` it
 * frees everything and must pass.
 *
 * usage: leak_canary REB [leak] */
#include "failpatch.h"

#include <stdio.h>
#include <string.h>

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s REB [leak]\n", argv[0]);
    return 2;
  }
  fp_reb *reb = NULL;
  if (fp_reb_load(argv[1], &reb) != FP_STATUS_OK) {
    fprintf(stderr, "fp_reb_load: %s\n", fp_last_error());
    return 1;
  }
  fp_patcher *patcher = NULL;
  if (fp_patcher_new(reb, 4, &patcher) != FP_STATUS_OK) {
    fprintf(stderr, "fp_patcher_new: %s\n", fp_last_error());
    return 1;
  }
  const int leak = argc > 2 && strcmp(argv[2], "leak") == 0;
  if (!leak) {
    fp_patcher_free(patcher);
    fp_reb_free(reb);
  } else {
    /* Drop the only references: the REB and the patcher are now unreachable. */
    reb = NULL;
    patcher = NULL;
  }
  printf("leak_canary: %s\n", leak ? "leaked a REB and a patcher" : "freed everything");
  return 0;
}
