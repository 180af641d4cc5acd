#!/usr/bin/env python3
"""Checks that the workspace compiles its dependency tree once per profile.

cargo resolves features per command: `cargo build -p failpatch`, `cargo run --release
-- demo`, `cargo build --workspace` and `cargo test --workspace` can each give a shared
dependency different features (or a build script different settings), and then cargo
compiles it, and everything above it, once per set. `workspace-hack/Cargo.toml` unifies
them; this script compares the unit graphs of the commands the README and
scripts/test.sh run and names each dependency unit that one command would build
differently from the other. Read-only: it asks cargo for the plan and compiles nothing.

`--unit-graph` is an unstable cargo flag (RUSTC_BOOTSTRAP=1 lets stable cargo print it).
Usage: python3 scripts/check_features.py
"""
import json
import os
import subprocess
import sys

# (command that must reuse every dependency unit of the other, the other).
PAIRS = [
    # README: `cargo run --release -- demo` after `cargo build --release --workspace`.
    (["build", "--release"], ["build", "--release", "--workspace"]),
    # scripts/test.sh (`ci` profile): the builds and the nested builds of the tests.
    (["build", "--workspace", "--profile", "ci"], ["test", "--workspace", "--no-run", "--profile", "ci"]),
    (["build", "-p", "failpatch", "--lib", "--profile", "ci"],
     ["test", "--workspace", "--no-run", "--profile", "ci"]),
    (["build", "-p", "failpatch-cli", "--bin", "failpatch", "--profile", "ci"],
     ["test", "--workspace", "--no-run", "--profile", "ci"]),
    (["build", "-p", "failpatch-ort-plugin", "--profile", "ci"],
     ["test", "--workspace", "--no-run", "--profile", "ci"]),
    (["build", "-p", "failpatch-trainer", "--profile", "ci"],
     ["test", "--workspace", "--no-run", "--profile", "ci"]),
    # Developers: `cargo build -p failpatch` and `cargo run` next to `cargo test`.
    (["build", "-p", "failpatch"], ["test", "--workspace", "--no-run"]),
    (["build"], ["test", "--workspace", "--no-run"]),
]


def units(args):
    env = dict(os.environ, RUSTC_BOOTSTRAP="1")
    run = subprocess.run(
        ["cargo", *args, "--locked", "--unit-graph", "-Z", "unstable-options"],
        env=env, capture_output=True, text=True,
    )
    if run.returncode != 0:
        sys.exit(f"cargo {' '.join(args)} --unit-graph failed:\n{run.stderr}")
    out = run.stdout
    plan = {}
    for u in json.loads(out)["units"]:
        if u["pkg_id"].startswith("path+"):
            continue  # the workspace's own crates
        p = dict(u["profile"])
        p.pop("name", None)
        key = (u["pkg_id"].split("#")[-1], u["target"]["name"], u["mode"])
        plan.setdefault(key, set()).add(
            (tuple(sorted(u["features"])), json.dumps(p, sort_keys=True))
        )
    return plan


def main():
    failed = False
    cache = {}
    for a, b in PAIRS:
        for args in (a, b):
            if tuple(args) not in cache:
                cache[tuple(args)] = units(args)
        ua, ub = cache[tuple(a)], cache[tuple(b)]
        diverging = []
        for key, variants in sorted(ua.items()):
            for features, _profile in variants - ub.get(key, set()):
                other = sorted(f for f, _ in ub.get(key, set()))
                diverging.append(f"  {key[0]} ({key[1]}, {key[2]}): features {list(features)}, "
                                 f"the other has {[list(f) for f in other]}")
        if diverging:
            failed = True
            print(f"`cargo {' '.join(a)}` would compile {len(diverging)} dependency units that "
                  f"`cargo {' '.join(b)}` compiles differently:", file=sys.stderr)
            print("\n".join(diverging), file=sys.stderr)
    if failed:
        print("add the missing features to workspace-hack/Cargo.toml", file=sys.stderr)
        sys.exit(1)
    print(f"check_features: {len(PAIRS)} command pairs share every dependency unit")


if __name__ == "__main__":
    main()
