#!/usr/bin/env bash
# Installs what torchphong's web and node parity checks and the live page need, and only what is missing:
#   - Chromium and node from the system packages (apt; as root, or through passwordless sudo);
#   - onnxruntime-web and onnxruntime-node, pinned in package.json / package-lock.json, with npm ci into
#     export/web/node_modules (skipped when that folder already matches the lock file).
# Usage: bash export/web/setup.sh    (from anywhere; exits 2 with one line when it cannot install a piece)
set -euo pipefail
cd "$(dirname "$0")"

fail() { echo "export/web/setup.sh: $*" >&2; exit 2; }

apt_install() {  # apt_install PACKAGE...: as root, or with sudo that needs no password
  local run=()
  if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then run=(sudo -n); else
      fail "$* missing and this user cannot install system packages: run 'sudo apt-get install -y $*'"; fi
  fi
  command -v apt-get >/dev/null 2>&1 || fail "$* missing and there is no apt-get here: install $* with this system's package manager"
  echo "setup.sh: installing $* (apt)"
  "${run[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${run[@]}" apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

missing=()
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || missing+=(chromium)
command -v node >/dev/null 2>&1 || missing+=(nodejs)
command -v npm >/dev/null 2>&1 || missing+=(npm)
if [ ${#missing[@]} -gt 0 ]; then apt_install "${missing[@]}"; fi

# npm ci only when node_modules is not already the locked set (the stamp is the lock file's hash).
stamp=node_modules/.torchphong-lock.sha256
want=$(sha256sum package-lock.json | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup.sh: npm ci (onnxruntime-web, onnxruntime-node)"
  # ONNXRUNTIME_NODE_INSTALL=skip: onnxruntime-node's install script would fetch CUDA libraries from NuGet;
  # its CPU build is in the npm package itself.
  ONNXRUNTIME_NODE_INSTALL=skip npm ci --no-audit --no-fund --loglevel=error || fail "npm ci failed (above)"
  echo "$want" > "$stamp"
fi
