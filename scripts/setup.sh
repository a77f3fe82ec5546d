#!/usr/bin/env bash
# Install what the testbed needs on Debian 12 (or Raspberry Pi OS bookworm), idempotently:
# system packages from apt (OpenCV 4.6 with contrib and clang for the vision crate, a C
# toolchain and pkg-config, DejaVu fonts for the figures' text), then the Rust crates through
# cargo. Safe to run again.
set -euo pipefail

packages=(build-essential pkg-config git clang libclang-dev libopencv-dev libopencv-contrib-dev fonts-dejavu-core)

missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    echo "setup: installing ${missing[*]}"
    $sudo apt-get update
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "${missing[@]}"
fi

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo not found. Debian 12's packaged Rust (1.63) is too old for this workspace" >&2
    echo "       (it needs 1.89 or newer): install a current toolchain with rustup, then rerun." >&2
    exit 1
fi
need="1.89"
have=$(rustc --version | awk '{print $2}')
if [ "$(printf '%s\n%s\n' "$need" "$have" | sort -V | head -n1)" != "$need" ]; then
    echo "setup: rustc $have is older than $need; run 'rustup update'" >&2
    exit 1
fi

# The style and lint gates (`make lint`) need rustfmt and clippy; rustup's default profile has
# them, a minimal one does not.
if command -v rustup >/dev/null 2>&1; then
    rustup component list --installed 2>/dev/null | grep -q '^rustfmt' || rustup component add rustfmt
    rustup component list --installed 2>/dev/null | grep -q '^clippy' || rustup component add clippy
fi

# Crates: fetched once, then builds work offline.
cargo fetch --locked 2>/dev/null || cargo fetch
