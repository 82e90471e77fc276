#!/usr/bin/env bash
# Builds gala-infer alone and inside a no_std staticlib with its own panic handler
# (panic = "abort"), in debug and release. Fails if anything links std.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../.."
target="${CARGO_TARGET_DIR:-$root/target}/nostd-check"
cargo build --manifest-path "$root/Cargo.toml" -p gala-infer
CARGO_TARGET_DIR="$target" cargo build --manifest-path "$here/Cargo.toml"
CARGO_TARGET_DIR="$target" cargo build --manifest-path "$here/Cargo.toml" --release
ls -l "$target"/release/libgala_nostd_check.a
echo "nostd-check: gala-infer builds without std"
