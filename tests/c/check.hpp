// The check helper of the C++ test programs (test_policy, test_shm, test_cpp): CHECK(cond,
// fmt, ...) counts a check and prints one "FAIL file:line" line when it fails. Header-only,
// one test program per translation unit.
#ifndef FP_TEST_CHECK_HPP
#define FP_TEST_CHECK_HPP

#include <cstdio>

namespace {

int failures = 0;
int checks = 0;

template <typename... Args>
void check(bool cond, const char *what, const char *file, int line, const char *fmt = "",
           Args... args) {
  checks++;
  if (cond) return;
  failures++;
  std::fprintf(stderr, "FAIL %s:%d: %s: ", file, line, what);
  if constexpr (sizeof...(Args) == 0) {
    std::fputs(fmt, stderr);
  } else {
    std::fprintf(stderr, fmt, args...);
  }
  std::fputc('\n', stderr);
}

}  // namespace

#define CHECK(cond, ...) check((cond), #cond, __FILE__, __LINE__, ##__VA_ARGS__)

#endif
