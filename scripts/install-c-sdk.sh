#!/usr/bin/env bash
# Installs the C SDK of failpatch into PREFIX: include/failpatch.h (and failpatch.hpp, its
# header-only C++ wrapper), lib/libfailpatch.so
# and lib/libfailpatch.a, lib/pkgconfig/failpatch.pc, lib/cmake/failpatch/*.cmake.
#
#   scripts/install-c-sdk.sh PREFIX [PROFILE]     # PROFILE: release (default) or debug
#
# FAILPATCH_INSTALL_SYMLINK=1 links the libraries instead of copying them (a development
# install that follows rebuilds; the debug libraries are several hundred MB).
# Build the library first: cargo build --release -p failpatch --lib
# Then: PKG_CONFIG_PATH=PREFIX/lib/pkgconfig pkg-config --cflags --libs failpatch
#   or: find_package(failpatch CONFIG REQUIRED) with CMAKE_PREFIX_PATH=PREFIX
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
prefix="${1:?usage: install-c-sdk.sh PREFIX [release|debug]}"
profile="${2:-release}"
target="${CARGO_TARGET_DIR:-$root/target}/$profile"
for f in libfailpatch.so libfailpatch.a; do
  [[ -f "$target/$f" ]] || { echo "install-c-sdk: $target/$f is missing: run cargo build$([[ $profile == release ]] && echo ' --release') -p failpatch --lib" >&2; exit 1; }
done
version="$(sed -n 's/^version = "\(.*\)"/\1/p' "$root/Cargo.toml" | head -n1)"
mkdir -p "$prefix/include" "$prefix/lib/pkgconfig" "$prefix/lib/cmake/failpatch"
prefix="$(cd "$prefix" && pwd)"
install -m 644 "$root/include/failpatch.h" "$root/include/failpatch.hpp" "$prefix/include/"
if [[ "${FAILPATCH_INSTALL_SYMLINK:-0}" == 1 ]]; then
  ln -sfn "$(cd "$target" && pwd)/libfailpatch.so" "$prefix/lib/libfailpatch.so"
  ln -sfn "$(cd "$target" && pwd)/libfailpatch.a" "$prefix/lib/libfailpatch.a"
else
  install -m 755 "$target/libfailpatch.so" "$prefix/lib/"
  install -m 644 "$target/libfailpatch.a" "$prefix/lib/"
fi
sed -e "s|@PREFIX@|$prefix|g" -e "s|@VERSION@|$version|g" \
  "$root/pkgconfig/failpatch.pc.in" >"$prefix/lib/pkgconfig/failpatch.pc"
install -m 644 "$root/cmake/failpatchConfig.cmake" "$root/cmake/failpatchConfigVersion.cmake" \
  "$prefix/lib/cmake/failpatch/"
echo "$version" >"$prefix/lib/cmake/failpatch/VERSION"
echo "installed failpatch $version ($profile) into $prefix"
