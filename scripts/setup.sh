#!/usr/bin/env bash
# Idempotent set-up: software Vulkan driver where no Vulkan device exists, a virtual environment in
# .venv, a CPU build of PyTorch where no NVIDIA GPU exists, and the package with its dev extras.
# Usage: bash scripts/setup.sh        (then use .venv/bin/python)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MV_VENV:-.venv}"
PY="${PYTHON:-python3}"

say() { echo "[setup] $*"; }
die() { echo "[setup] ERROR: $*" >&2; exit 1; }

# ---- 1. Vulkan: SAPIEN renders through Vulkan; without a GPU driver it needs Mesa lavapipe >= 24.3.
have_gpu_vulkan() {
  for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
    ls "$d"/nvidia_icd*.json >/dev/null 2>&1 && return 0
  done
  return 1
}
# apt_mirror SUITE [DIR]: "URI KEYRING" of the first enabled deb source this machine's apt reads
# (DIR/sources.list, DIR/sources.list.d/*.list, then *.sources; DIR is /etc/apt) that serves SUITE;
# KEYRING is "-" where the source names no keyring file; nothing where no source serves SUITE.
apt_mirror() {
  local suite=$1 dir=${2:-/etc/apt} f found
  for f in "$dir/sources.list" "$dir"/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    # one-line format: deb [option=value ...] URI SUITE COMPONENT...
    found="$(awk -v suite="$suite" '
      $1 == "deb" {
        key = "-"; i = 2
        if ($2 ~ /^\[/) {
          for (; i <= NF; i++) {
            if ($i ~ /signed-by=/) { key = $i; sub(/.*signed-by=/, "", key); sub(/\].*/, "", key) }
            if ($i ~ /\]$/) break
          }
          i++
        }
        if ($(i + 1) == suite) { print $i, (key ~ /^\// ? key : "-"); exit }
      }' "$f")"
    if [ -n "$found" ]; then echo "$found"; return; fi
  done
  for f in "$dir"/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    # deb822 format: paragraphs of Types:, URIs:, Suites:, Signed-By: (a file, or a key inline) and Enabled:
    found="$(awk -v suite="$suite" '
      function flush() {
        if (!done && types ~ / deb( |$)/ && suites ~ (" " suite "( |$)") && enabled != "no" && uri != "") {
          print uri, (key ~ /^\// ? key : "-"); done = 1
        }
        types = suites = uri = key = enabled = ""
      }
      /^[ \t]*#/ { next }
      /^[ \t]*$/ { flush(); next }
      tolower($1) == "types:" { types = " " substr($0, index($0, ":") + 1) }
      tolower($1) == "suites:" { suites = " " substr($0, index($0, ":") + 1) }
      tolower($1) == "uris:" { uri = $2 }
      tolower($1) == "signed-by:" { key = $2 }
      tolower($1) == "enabled:" { enabled = tolower($2) }
      END { flush() }' "$f")"
    if [ -n "$found" ]; then echo "$found"; return; fi
  done
}
mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }
mesa_ok() {
  local v; v="$(mesa_version)"
  [ -n "$v" ] && [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] && dpkg --compare-versions "$v" ge 24.3
}
if have_gpu_vulkan; then
  say "NVIDIA Vulkan driver found; no software renderer needed"
elif mesa_ok; then
  say "software Vulkan (Mesa lavapipe $(mesa_version)) already installed"
else
  hint="install Mesa's Vulkan drivers (lavapipe) version 24.3 or newer, e.g. on Debian 12: add the bookworm-backports suite and run 'apt-get install -t bookworm-backports mesa-vulkan-drivers'; on Debian 13 or Ubuntu 24.10+: 'apt-get install mesa-vulkan-drivers'"
  [ "$(id -u)" = 0 ] || die "no Vulkan device and not root, cannot install the software driver; $hint"
  command -v apt-get >/dev/null || die "no Vulkan device and no apt-get; $hint"
  . /etc/os-release
  export DEBIAN_FRONTEND=noninteractive
  if [ "${VERSION_CODENAME:-}" = bookworm ]; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      # the mirror (and keyring) this machine already uses for bookworm, never an address of our own
      read -r uri key <<< "$(apt_mirror bookworm)" || true
      [ -n "$uri" ] || die "no apt source of this machine serves bookworm, so there is no mirror to take bookworm-backports from; $hint"
      [ "$key" != - ] || key=/usr/share/keyrings/debian-archive-keyring.gpg
      say "adding bookworm-backports ($uri)"
      printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: %s\n' \
        "$uri" "$key" > /etc/apt/sources.list.d/bookworm-backports.sources
    fi
    apt-get update -qq
    apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  elif [ "${ID:-}" = debian ] || [ "${ID:-}" = ubuntu ]; then
    apt-get update -qq
    apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    die "no Vulkan device on an unsupported OS (${ID:-unknown}); $hint"
  fi
  mesa_ok || die "installed mesa-vulkan-drivers $(mesa_version) is older than 24.3; $hint"
  say "software Vulkan (Mesa lavapipe $(mesa_version)) installed"
fi

# ---- 2. Virtual environment and Python packages.
[ -x "$VENV/bin/python" ] || { say "creating $VENV"; "$PY" -m venv "$VENV"; }
VPY="$VENV/bin/python"
stamp="$VENV/.mv_setup_stamp"
want="$(cat pyproject.toml | sha1sum | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VPY" -c "import mv_maniskill" 2>/dev/null; then
  say "Python packages up to date"
else
  "$VPY" -m pip install -q --upgrade pip >/dev/null
  if ! "$VPY" -c "import torch" 2>/dev/null; then
    if command -v nvidia-smi >/dev/null 2>&1; then
      say "installing PyTorch (CUDA build)"; "$VPY" -m pip install -q torch
    else
      say "installing PyTorch (CPU build)"; "$VPY" -m pip install -q "torch==2.13.0"
    fi
  fi
  say "installing mv_maniskill[dev]"
  "$VPY" -m pip install -q -e ".[dev]"
  echo "$want" > "$stamp"
fi
say "ready: $VPY"
