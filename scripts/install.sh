#!/usr/bin/env bash
# Create (or update) a virtual environment with rectify installed in it.
#   scripts/install.sh [VENV_DIR] [full|core]
# full (default): every extra (nuscenes, av2, deepscenario, tensorboard, video, ray, dev), editable install.
# core: the core package plus the test tools only (numpy 2), a regular (non-editable) install.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${1:-.venv}"
FLAVOUR="${2:-full}"
PY="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
"${PIP[@]}" install --upgrade pip setuptools wheel
# torch first, pinned: on these machines 2.13.0 is the CPU wheel on disk; anything that asked for
# an open range before it is installed would pull a multi-GB CUDA build.
"${PIP[@]}" install "torch==2.13.0"
case "$FLAVOUR" in
    full)
        # All extras resolved in ONE pip command (one by one has broken numpy here).
        "${PIP[@]}" install -e ".[nuscenes,av2,deepscenario,tensorboard,video,ray,dev]"
        # av2's own requirements pull a CUDA torch and opencv-python: install it without them;
        # the packages it really needs come with the av2 extra above.
        "${PIP[@]}" install --no-deps "av2>=0.2"
        ;;
    core)
        "${PIP[@]}" install ".[dev]"
        ;;
    *)
        echo "unknown flavour '$FLAVOUR' (use full or core)" >&2
        exit 2
        ;;
esac
"$VENV/bin/python" -c "import rectify, torch; print('rectify', rectify.__version__, 'torch', torch.__version__, 'in $VENV')"
