#!/usr/bin/env bash
# Same bits on another CPU architecture: relight and relight-worker cross-built for aarch64 and
# run under qemu-user must give byte-identical radiosity.npy (and frames) to the x86_64 build
# in target/debug, and an aarch64 worker in a cluster with an x86_64 coordinator and worker
# must give the in-process render's bits. Needs `cargo build` first (the x86_64 binaries).
# Then that the workspace compiles for Windows.
#
#     bash .ci/cross-arch.sh
#
# Installs the aarch64 standard library (rustup), cross linker and qemu-user (Debian) if they
# are missing; where one cannot be installed it says so and skips, exit 0. Any difference in
# bits exits 1.
set -euo pipefail
cd "$(dirname "$0")/.."
target=aarch64-unknown-linux-gnu

skip() {
  echo "cross-arch: skipped: $1"
  exit 0
}
rustup target list --installed | grep -qx "$target" || rustup target add "$target" >/dev/null 2>&1 ||
  skip "cannot install the $target standard library (rustup target add $target)"
if ! command -v aarch64-linux-gnu-gcc >/dev/null || ! command -v qemu-aarch64 >/dev/null; then
  { apt-get update -qq && apt-get install -y -qq gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user; } >/dev/null 2>&1 ||
    skip "cannot install gcc-aarch64-linux-gnu and qemu-user"
fi
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
cargo build --locked --quiet --target "$target" -p relight -p relight-worker

x86=target/debug
arm() { qemu-aarch64 -L /usr/aarch64-linux-gnu "target/$target/debug/$1" "${@:2}"; }
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
failed=0
same() { # what, then two output folders: their radiosity.npy (and frames, if any) byte-equal
  if cmp -s "$2/radiosity.npy" "$3/radiosity.npy" && { [ ! -d "$2/frames" ] || diff -rq "$2/frames" "$3/frames" >/dev/null; }; then
    echo "ok   $1"
  else
    echo "FAIL $1: aarch64 and x86_64 bits differ"
    failed=1
  fi
}

# A windowed job: the paper's with reuse_window = 4.
sed "s|^scene = \"room.obj\"|scene = \"$PWD/scenes/paper/room.obj\"\nreuse_window = 4|" scenes/paper/job.toml >"$work/windowed.toml"
while read -r name job flags; do
  # shellcheck disable=SC2086  # flags are words
  "$x86/relight" render "$job" --out "$work/x86-$name" --quiet --threads 2 $flags
  # shellcheck disable=SC2086
  arm relight render "$job" --out "$work/arm-$name" --quiet --threads 2 $flags
  same "$name" "$work/x86-$name" "$work/arm-$name"
done <<EOF
cornell-reuse scenes/cornell/job.toml --paths 300
paper-reuse scenes/paper/job.toml --paths 500
paper-classical scenes/paper/job.toml --method classical --paths 3000
paper-windowed $work/windowed.toml --paths 300
closed-room-discrete scenes/closed_room/job.toml --paths 200
EOF
# The embedded example, with its EXR and PNG frames.
"$x86/relight" render --out "$work/x86-embedded" --quiet --paths 2000
arm relight render --out "$work/arm-embedded" --quiet --paths 2000
same "embedded example and its frames" "$work/x86-embedded" "$work/arm-embedded"

# A cluster of both: an x86_64 coordinator, an aarch64 worker (started first, so it takes
# batches) and an x86_64 worker; the sum must be the in-process render's.
openssl rand -hex 32 >"$work/token"
port=$((20000 + RANDOM % 20000))
"$x86/relight" serve scenes/cornell/job.toml --out "$work/cluster" --listen "127.0.0.1:$port" \
  --token-file "$work/token" --paths 2000 --batch-size 4000 --quiet &
serve=$!
arm relight-worker --coordinator "http://127.0.0.1:$port" --token-file "$work/token" --threads 1 2>"$work/arm.log" &
sleep 3
"$x86/relight-worker" --coordinator "http://127.0.0.1:$port" --token-file "$work/token" --threads 1 2>"$work/x86.log"
wait "$serve"
wait
"$x86/relight" render scenes/cornell/job.toml --out "$work/alone" --quiet --paths 2000
arm_batches=$(grep -o '[0-9]* batches traced and accepted' "$work/arm.log" | cut -d' ' -f1)
if [ "${arm_batches:-0}" -gt 0 ]; then
  same "cluster: x86_64 coordinator and worker with an aarch64 worker ($arm_batches batches)" "$work/alone" "$work/cluster"
else
  echo "FAIL cluster: the aarch64 worker traced no batch: $(cat "$work/arm.log")"
  failed=1
fi

# Windows: that it compiles (`cargo check`, with MinGW for the C parts of dependencies). Running
# it needs Wine with bcryptprimitives.dll, which Rust's standard library imports and Debian 12's
# Wine lacks, so the bits are not compared there.
windows=x86_64-pc-windows-gnu
if { rustup target list --installed | grep -qx "$windows" || rustup target add "$windows" >/dev/null 2>&1; } &&
  { command -v x86_64-w64-mingw32-gcc >/dev/null || apt-get install -y -qq gcc-mingw-w64-x86-64 >/dev/null 2>&1; }; then
  if cargo check --locked --quiet --target "$windows" --workspace --all-targets 2>"$work/windows.log" &&
    ! grep -q '^warning' "$work/windows.log"; then
    echo "ok   windows ($windows): the workspace compiles without warnings"
  else
    echo "FAIL windows ($windows): $(grep -m1 -E '^(error|warning)' "$work/windows.log")"
    failed=1
  fi
else
  echo "windows: skipped: cannot install the $windows target or MinGW"
fi
exit $failed
