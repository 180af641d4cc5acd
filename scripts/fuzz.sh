#!/usr/bin/env bash
# Runs failpatch's cargo-fuzz targets (fuzz/, issue 30 "Fuzzing, as trusted parsers do
# it") for a bounded time each and prints, per target, executions, seconds and findings.
#
#   scripts/fuzz.sh [--seconds N] [--seeds] [--no-build] [TARGET...]
#
#   --seconds N   time per target (default 120)
#   --seeds       regenerate the checked-in seed corpus (fuzz/corpus/<target>/) first
#   --no-build    use the binaries already built
#   --skip-known  skip inputs that only reproduce findings already reported (see
#                 fuzz/README.md), so that a run explores past them
#   TARGET...     default: every target (`cargo fuzz list`)
#
# Installs the nightly toolchain and cargo-fuzz when missing. Targets are built with
# AddressSanitizer, debug assertions and overflow checks (cargo fuzz build's defaults).
# Each run uses -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=10 and libFuzzer's fork
# mode (one worker) with -ignore_crashes/-ignore_ooms/-ignore_timeouts, so that one run
# collects every finding rather than stopping at the first. The checked-in corpus is
# copied into fuzz/target/corpus-work/<target>/ (the working corpus grows there, not in
# git); findings land in fuzz/artifacts/<target>/ (crash-*, oom-*, timeout-*), logs in
# fuzz/target/fuzz-logs/<target>.log. fuzz/dict/<target>.dict, when present, is passed as
# -dict (JSON keys and edge-case numbers for the JSON-based parsers). Minimise a finding with
#   cd fuzz && cargo +nightly fuzz tmin TARGET artifacts/TARGET/crash-...
# and keep it as fuzz/regressions/TARGET/NAME (tests/fuzz_regressions.rs runs those on
# stable).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
seconds=120
seeds=0
build=1
targets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --seconds=*) seconds="${1#*=}"; shift ;;
        --seeds) seeds=1; shift ;;
        --no-build) build=0; shift ;;
        --skip-known) export FAILPATCH_FUZZ_SKIP_KNOWN=1; shift ;;
        -h|--help) sed -n '2,27p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "fuzz.sh: unknown option $1" >&2; exit 2 ;;
        *) targets+=("$1"); shift ;;
    esac
done

if ! rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    rustup toolchain install nightly --profile minimal
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz
fi

cd "$root/fuzz"
all=0
if [ ${#targets[@]} -eq 0 ]; then
    all=1
    mapfile -t targets < <(cargo +nightly fuzz list)
fi
if [ "$build" = 1 ]; then
    # `cargo fuzz build` builds one named target, or all of them.
    if [ "$all" = 1 ]; then
        nice -n 10 cargo +nightly fuzz build
    else
        for t in "${targets[@]}"; do nice -n 10 cargo +nightly fuzz build "$t"; done
    fi
fi
bin_dir="$root/fuzz/target/x86_64-unknown-linux-gnu/release"
logs="$root/fuzz/target/fuzz-logs"
mkdir -p "$logs"

summary=()
for t in "${targets[@]}"; do
    bin="$bin_dir/$t"
    [ -x "$bin" ] || { echo "fuzz.sh: $bin is not built" >&2; exit 1; }
    corpus="$root/fuzz/corpus/$t"
    if [ "$seeds" = 1 ] || [ -z "$(ls -A "$corpus" 2>/dev/null)" ]; then
        rm -rf "$corpus"
        ASAN_OPTIONS=detect_leaks=0 FAILPATCH_FUZZ_SEEDS="$corpus" "$bin" >/dev/null 2>&1 ||
            { echo "fuzz.sh: seed generation for $t failed" >&2; exit 1; }
    fi
    work="$root/fuzz/target/corpus-work/$t"
    mkdir -p "$work" "$root/fuzz/artifacts/$t"
    cp -n "$corpus"/* "$work"/ 2>/dev/null || true
    log="$logs/$t.log"
    dict=()
    [ -f "$root/fuzz/dict/$t.dict" ] && dict=(-dict="$root/fuzz/dict/$t.dict")
    before=$(ls "$root/fuzz/artifacts/$t" | wc -l)
    # Each libFuzzer process makes its own scratch dir (fuzz/src/common.rs); keep them
    # under one dir per target and remove it afterwards.
    export FUZZ_TMPDIR="$root/fuzz/target/scratch/$t"
    mkdir -p "$FUZZ_TMPDIR"
    start=$(date +%s)
    # The fork-mode parent stops after -max_total_time; `timeout` is a backstop.
    set +e
    timeout --kill-after=30 $((seconds + 120)) nice -n 10 "$bin" \
        -max_total_time="$seconds" -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=10 \
        -fork=1 -ignore_crashes=1 -ignore_ooms=1 -ignore_timeouts=1 \
        -artifact_prefix="$root/fuzz/artifacts/$t/" -print_final_stats=1 "${dict[@]}" \
        "$work" >"$log" 2>&1
    rc=$?
    set -e
    took=$(( $(date +%s) - start ))
    rm -rf "$FUZZ_TMPDIR"
    # Fork mode prints "#EXECS: cov: ... oom/timeout/crash: O/T/C time: ...".
    line=$(grep -E '^#[0-9]+: cov:' "$log" | tail -1 || true)
    execs=$(sed -E 's/^#([0-9]+):.*/\1/' <<<"$line")
    execs=${execs:-$(grep -oE 'stat::number_of_executed_units: *[0-9]+' "$log" | grep -oE '[0-9]+$' | tail -1)}
    otc=$(grep -oE 'oom/timeout/crash: *[0-9]+/[0-9]+/[0-9]+' <<<"$line" | grep -oE '[0-9]+/[0-9]+/[0-9]+' || echo "0/0/0")
    after=$(ls "$root/fuzz/artifacts/$t" | wc -l)
    new=$((after - before))
    summary+=("$(printf '%-16s %6ss %10s execs  oom/timeout/crash %-9s new artifacts %3d  (exit %d)' \
        "$t" "$took" "${execs:-?}" "$otc" "$new" "$rc")")
    echo "${summary[-1]}"
done

echo
echo "target           seconds  executions  findings"
for s in "${summary[@]}"; do echo "$s"; done
echo "artifacts: fuzz/artifacts/<target>/   logs: fuzz/target/fuzz-logs/<target>.log"
