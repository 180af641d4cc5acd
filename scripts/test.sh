#!/usr/bin/env bash
# The test command (README): installs what the tests need on a fresh machine, then runs
# formatting, lints and every test. Safe to run again; installs are skipped when present.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: a C/C++ toolchain and Python 3 (with venv) for the tests.
need_apt=()
command -v gcc >/dev/null || need_apt+=(gcc)
command -v g++ >/dev/null || need_apt+=(g++)
{ command -v python3 >/dev/null && python3 -c 'import venv, ensurepip' 2>/dev/null; } || need_apt+=(python3 python3-venv)
# tests/c_abi.rs: the CMake package, the pkg-config file, and memcheck of the C tests.
command -v cmake >/dev/null || need_apt+=(cmake)
command -v pkg-config >/dev/null || need_apt+=(pkg-config)
command -v valgrind >/dev/null || need_apt+=(valgrind)
# iceoryx2 generates its POSIX bindings with bindgen, which loads libclang.
ls /usr/lib/llvm-*/lib/libclang.so* /usr/lib/*/libclang*.so* >/dev/null 2>&1 || need_apt+=(libclang-dev)
if ((${#need_apt[@]})); then
  if command -v apt-get >/dev/null; then
    # Each step on its own: under `set -e` a failure inside an `&&` list does not stop
    # the script, and a failed update must not go on as if the packages were there.
    apt-get update -qq || { echo "apt-get update failed; needed: ${need_apt[*]}" >&2; exit 1; }
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
  else
    echo "missing: ${need_apt[*]} (install them with your package manager)" >&2
    exit 1
  fi
fi

# The Python venv of the independent reference (numpy) and the ONNX Runtime peer.
# Rebuilt when the requirements changed or the venv no longer imports them.
req=tests/reference/requirements.txt
if [[ ! -x .venv/bin/python ]] || ! cmp -s "$req" .venv/.requirements 2>/dev/null ||
  ! .venv/bin/python -c 'import numpy, onnxruntime, iceoryx2' 2>/dev/null; then
  rm -rf .venv
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check -r "$req"
  cp "$req" .venv/.requirements
fi
# The failpatch Python package (python/), reinstalled from this checkout every run.
.venv/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation \
  --force-reinstall ./python

# The Python checks are asserts: never let -O (PYTHONOPTIMIZE) strip them.
unset PYTHONOPTIMIZE
rustup component add rustfmt clippy >/dev/null 2>&1 || true
# One profile (`ci`: release code with our crates' debug assertions and overflow checks)
# and one feature set (workspace-hack/) for every build below, so the dependency tree is
# compiled once (plus clippy's metadata-only pass, which shares the build scripts and
# proc-macros).
profile=ci
target_dir="${CARGO_TARGET_DIR:-target}"
cargo fmt --all --check
.venv/bin/python scripts/check_features.py
cargo clippy --workspace --all-targets --profile "$profile" --locked -- -D warnings
.venv/bin/python tests/reference/test_reference.py
.venv/bin/python tests/reference/test_policy_reference.py
# failpatch-export: the manifest writer, the openpi overlay, the CLI errors (no torch here;
# scripts/compare_lerobot_pi05.py checks the exporter against LeRobot, outside CI).
.venv/bin/python tests/reference/test_export_manifest.py
# libfailpatch (.so/.a) and the CLI for tests/c_abi.rs, the cdylib runtime/tests/plugin.rs
# loads, the trainer binary: the nested builds of those tests are then no-ops.
cargo build --workspace --profile "$profile" --locked
# The Python shared-memory client (contract 3) end to end against the real sidecar binary.
FAILPATCH_BIN="$target_dir/$profile/failpatch" .venv/bin/python examples/python/test_client.py
# The PyTorch hook: .venv has no torch (the wheel is GBs), so this only checks that
# failpatch.torch_hook imports without torch and prints "SKIPPED"; run it with a torch venv
# for the real test (examples/python/README.md).
FAILPATCH_BIN="$target_dir/$profile/failpatch" .venv/bin/python examples/python/test_torch_hook.py
# FAILPATCH_REQUIRE_TOOLS: tests/c_abi.rs fails instead of skipping when a tool is missing.
FAILPATCH_REQUIRE_TOOLS=1 cargo test --workspace --profile "$profile" --locked --no-fail-fast
