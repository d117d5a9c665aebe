#!/usr/bin/env bash
# Idempotent set-up: Vulkan software renderer (Mesa lavapipe >= 24.3), .venv, torch, this package.
# A second run only checks and takes a few seconds.
set -euo pipefail
cd "$(dirname "$0")/.."

MIN_MESA=24.3
say() { echo "[bootstrap] $*"; }

mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^[0-9]+://; s/[-~+].*//' || true; }
version_ge() { [ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -n1)" = "$2" ]; }

install_renderer() {
  local codename apt_cmds
  codename=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-unknown}")
  case "$codename" in
    bookworm)
      say "Debian 12 (bookworm): Mesa >= $MIN_MESA comes from bookworm-backports"
      apt_cmds="printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' > /etc/apt/sources.list.d/bookworm-backports.sources
apt-get update
DEBIAN_FRONTEND=noninteractive apt-get install -y -t bookworm-backports mesa-vulkan-drivers libvulkan1" ;;
    *)
      say "Debian '$codename': installing Mesa's Vulkan drivers from the main archive"
      apt_cmds="apt-get update
DEBIAN_FRONTEND=noninteractive apt-get install -y mesa-vulkan-drivers libvulkan1" ;;
  esac
  if [ "$(id -u)" -ne 0 ]; then
    echo "[bootstrap] The Vulkan software renderer (Mesa lavapipe >= $MIN_MESA) is missing and this is not root." >&2
    echo "[bootstrap] Run these commands as root, then run make again:" >&2
    echo "$apt_cmds" | sed 's/^/    sudo sh -c "/; s/$/"/' >&2
    echo "[bootstrap] (obs_mode=\"state\" works without a renderer.)" >&2
    exit 1
  fi
  if [ "$codename" = bookworm ] && [ ! -f /etc/apt/sources.list.d/bookworm-backports.sources ] \
     && ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
    printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      > /etc/apt/sources.list.d/bookworm-backports.sources
  fi
  apt-get update -qq
  if [ "$codename" = bookworm ]; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
}

if command -v dpkg-query >/dev/null; then
  have=$(mesa_version)
  if [ -n "$have" ] && version_ge "$have" "$MIN_MESA" && dpkg-query -W libvulkan1 >/dev/null 2>&1; then
    say "Mesa Vulkan drivers $have (>= $MIN_MESA): ok"
  else
    say "Mesa Vulkan drivers: ${have:-not installed}; need >= $MIN_MESA"
    install_renderer
    say "Mesa Vulkan drivers now $(mesa_version)"
  fi
else
  say "not a Debian system: install Mesa's lavapipe Vulkan driver (>= $MIN_MESA) yourself if you need rendering"
fi

# --- Python environment -------------------------------------------------------
PY=.venv/bin/python
# quiet, no cache (no second copy of every wheel on the disk), without pip's "Location" warnings
pip_install() { "$PY" -m pip install -q --no-cache-dir "$@" 2>&1 | { grep -v "^WARNING: Location" || true; }; }
# A fresh .venv (torch, ManiSkill, torchrl and friends) takes about 3 GiB (pip_install keeps no cache). Stop with
# a clear message rather than pip's "No space left on device" halfway in.
NEED_GIB=4
if [ ! -f .venv/.nativemem-installed ]; then
  free_kib=$(df -Pk . | awk 'NR==2 {print $4}')
  if [ -n "$free_kib" ] && [ "$free_kib" -lt $((NEED_GIB * 1024 * 1024)) ]; then
    echo "[bootstrap] only $((free_kib / 1024)) MiB free on the disk holding $(pwd); the .venv needs about ${NEED_GIB} GiB." >&2
    echo "[bootstrap] Free some space (old runs/ folders, clean clones in /tmp, ~/.cache/pip) and run make again." >&2
    exit 1
  fi
fi
# pip unpacks into $TMPDIR: keep that on the disk checked above, not on a /tmp that may be small or full.
export TMPDIR="$PWD/.venv-build-tmp"
mkdir -p "$TMPDIR"
trap 'rm -rf "$TMPDIR"' EXIT
if [ ! -x "$PY" ]; then
  if python3 -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    say "a CUDA torch is importable: creating .venv with system site-packages to reuse it"
    python3 -m venv --system-site-packages .venv
  else
    say "creating .venv"
    python3 -m venv .venv
  fi
fi

if ! "$PY" -c 'import torch' 2>/dev/null; then
  say "installing torch==2.13.0 (CPU wheel)"
  pip_install torch==2.13.0
fi

stamp=.venv/.nativemem-installed
want=$(cat pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  say "installing nativemem_rl (editable) and its dependencies"
  pip_install -e '.[dev]'
  echo "$want" > "$stamp"
else
  say "nativemem_rl already installed: ok"
fi

# MIKASA-Robo-VLA (envs/suites/mikasa.py): its own pins (torch 2.2, numpy 1.23, gymnasium 0.29) conflict
# with this stack, so the package alone, plus colorama, which its wrappers import.
if ! "$PY" -c 'import mikasa_robo_suite, colorama' 2>/dev/null; then
  say "installing mikasa-robo-suite==1.0.0 (no dependencies) and colorama"
  pip_install --no-deps mikasa-robo-suite==1.0.0 colorama
else
  say "mikasa-robo-suite already installed: ok"
fi
