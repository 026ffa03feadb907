#!/usr/bin/env bash
# Set up imaginenav from nothing but the package registries: find Python >= 3.12, make .venv,
# install the toolkit (editable) with its test extra, and check that headless OpenGL works.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
    local cands=()
    [ -n "${PYTHON:-}" ] && cands+=("$PYTHON")
    cands+=(python3.14 python3.13 python3.12 python3)
    if command -v pyenv >/dev/null 2>&1; then
        local root; root=$(pyenv root)
        for p in "$root"/versions/3.1[2-9]*/bin/python3 "$root"/versions/3.[2-9][0-9]*/bin/python3; do
            [ -x "$p" ] && cands+=("$p")
        done
    fi
    for p in /usr/local/bin/python3.1[2-9] /usr/bin/python3.1[2-9]; do
        [ -x "$p" ] && cands+=("$p")
    done
    for p in "${cands[@]}"; do
        if "$p" -c 'import sys, venv; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; then
            echo "$p"; return 0
        fi
    done
    return 1
}

if [ ! -x .venv/bin/python ]; then
    if ! PY=$(find_python); then
        echo "setup: no Python >= 3.12 found (tried \$PYTHON, python3.12+, python3, pyenv versions)." >&2
        echo "setup: install one, e.g. 'pyenv install 3.12' or 'apt-get install python3.12 python3.12-venv'," >&2
        echo "setup: or point PYTHON=/path/to/python3.12 at it, then run this script again." >&2
        exit 1
    fi
    echo "setup: using $PY ($("$PY" --version 2>&1))"
    "$PY" -m venv .venv
fi

.venv/bin/python -m pip install --upgrade --quiet pip
.venv/bin/python -m pip install --quiet -e ".[dev]"

# The renderer needs an EGL + OpenGL driver (Mesa's llvmpipe on a CPU machine).
if ! .venv/bin/python -c "import moderngl; moderngl.create_context(standalone=True, backend='egl').release()" >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing Mesa EGL/GL drivers (libegl1 libgl1-mesa-dri libgbm1)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1-mesa-dri libgbm1 >/dev/null
    fi
    .venv/bin/python -c "import moderngl; moderngl.create_context(standalone=True, backend='egl').release()" || {
        echo "setup: headless OpenGL (EGL) does not work here; install Mesa: apt-get install libegl1 libgl1-mesa-dri" >&2
        exit 1
    }
fi
# lerobot decodes videos with torchcodec, which needs FFmpeg's shared libraries (without them it
# logs a long traceback and falls back to PyAV). Debian 12 ships FFmpeg 5.1 as these packages.
FFMPEG_PKGS="libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4"
if ! .venv/bin/python -c "import torchcodec.decoders" >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
        && apt-cache policy libavutil57 2>/dev/null | grep -q "Candidate: [0-9]"; then
        echo "setup: installing FFmpeg shared libraries for torchcodec ($FFMPEG_PKGS)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $FFMPEG_PKGS >/dev/null || true
    fi
    if ! .venv/bin/python -c "import torchcodec.decoders" >/dev/null 2>&1; then
        echo "setup: note: torchcodec cannot load FFmpeg's shared libraries; LeRobot video datasets are decoded" >&2
        echo "setup: with PyAV instead (slower). On Debian 12: apt-get install $FFMPEG_PKGS" >&2
    fi
fi
echo "setup: ready — .venv/bin/imaginenav --help"
