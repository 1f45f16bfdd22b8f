#!/usr/bin/env bash
# Sets up everything examples/metaworld needs, idempotently:
#   1. Debian's headless OpenGL packages (EGL / OSMesa software rendering for MuJoCo),
#   2. a Python 3.12 virtual environment at examples/metaworld/.venv,
#   3. the pinned packages: lerobot 0.6.1 (writes the LeRobot v3.0 dataset), metaworld 3.1.1
#      (the benchmark and its scripted experts; pins mujoco 3.3.0) and openpi-client 0.1.2
#      (the client of avavla serve's openpi protocol).
# Re-running it skips every step that is already done and says so.
#
# Environment: PYTHON (default: /root/.pyenv/versions/3.12.1/bin/python, else python3.12),
#              SKIP_APT=1 to leave the system packages alone, VENV=DIR for another venv path.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${VENV:-$HERE/.venv}"  # the environment variable VENV may move it
PYTHON="${PYTHON:-}"
if [[ -z "$PYTHON" ]]; then
    if [[ -x /root/.pyenv/versions/3.12.1/bin/python ]]; then
        PYTHON=/root/.pyenv/versions/3.12.1/bin/python
    else
        PYTHON="$(command -v python3.12 || true)"
    fi
fi

APT_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libgles2)
PIP_PACKAGES=("lerobot[dataset]==0.6.1" metaworld==3.1.1 packaging)
# openpi-client 0.1.2 declares numpy<2, lerobot 0.6.1 numpy>=2 (pip: ResolutionImpossible);
# the client's code (msgpack-numpy, websockets) works with numpy 2, so it goes in without its
# declared dependencies, and those (but numpy) are installed as its METADATA lists them.
OPENPI_CLIENT=openpi-client==0.1.2
OPENPI_CLIENT_DEPS=("dm-tree>=0.1.8" "msgpack>=1.0.5" "pillow>=9.0.0" "websockets>=11.0")

say() { printf '[setup] %s\n' "$*"; }

# 1. System packages for headless rendering.
if [[ "${SKIP_APT:-0}" == 1 ]]; then
    say "apt: skipped (SKIP_APT=1)"
else
    missing=()
    for p in "${APT_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
    if ((${#missing[@]} == 0)); then
        say "apt: already installed: ${APT_PACKAGES[*]}"
    else
        SUDO=""
        [[ $(id -u) -ne 0 ]] && SUDO="sudo"
        say "apt: installing ${missing[*]}"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
    fi
fi

# 2. The virtual environment.
if [[ -x "$VENV/bin/python" ]]; then
    say "venv: exists at $VENV ($("$VENV/bin/python" --version))"
else
    if [[ -z "$PYTHON" ]] || ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 12))'; then
        echo "[setup] error: need Python >= 3.12 (lerobot 0.6.1 requires it); set PYTHON=/path/to/python3.12" >&2
        exit 1
    fi
    say "venv: creating $VENV with $PYTHON ($("$PYTHON" --version))"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
fi

# 3. The pinned packages (pip itself skips what is installed at the pinned version).
if "$VENV/bin/python" - "${PIP_PACKAGES[@]}" "$OPENPI_CLIENT" <<'PY'
import sys
from importlib.metadata import version, PackageNotFoundError
ok = True
try:
    import datasets, av  # noqa: F401  (lerobot[dataset]: parquet / video writing)
except ImportError:
    ok = False
for spec in sys.argv[1:]:
    name, _, want = spec.partition("==")
    name = name.split("[")[0]
    try:
        have = version(name)
    except PackageNotFoundError:
        ok = False
        continue
    if want and have != want:
        ok = False
sys.exit(0 if ok else 1)
PY
then
    say "pip: already installed: ${PIP_PACKAGES[*]} $OPENPI_CLIENT"
else
    say "pip: installing ${PIP_PACKAGES[*]} (lerobot pulls torch: several GB, several minutes)"
    "$VENV/bin/python" -m pip install "${PIP_PACKAGES[@]}"
    say "pip: installing $OPENPI_CLIENT --no-deps, then ${OPENPI_CLIENT_DEPS[*]}"
    "$VENV/bin/python" -m pip install --no-deps "$OPENPI_CLIENT"
    "$VENV/bin/python" -m pip install "${OPENPI_CLIENT_DEPS[@]}"
    say "pip: the 'openpi-client 0.1.2 requires numpy<2.0.0' conflict pip may print is expected (see above)"
fi

# 4. Check: imports, and a MuJoCo render through EGL, else OSMesa.
say "check: imports and a headless render"
for gl in egl osmesa; do
    if MUJOCO_GL=$gl "$VENV/bin/python" - <<'PY'
import os, mujoco, metaworld, lerobot, openpi_client  # noqa: F401
import lerobot.datasets.lerobot_dataset  # noqa: F401
from importlib.metadata import version
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
r = mujoco.Renderer(m, 16, 16)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r.update_scene(d)
assert r.render().shape == (16, 16, 3)
r.close()
print("[setup] ok: MUJOCO_GL=%s, mujoco %s, metaworld %s, lerobot %s, openpi-client %s" % (
    os.environ["MUJOCO_GL"], mujoco.__version__, version("metaworld"), version("lerobot"),
    version("openpi-client")))
PY
    then
        say "rendering works with MUJOCO_GL=$gl (record.py and eval.py use egl unless MUJOCO_GL is set: export MUJOCO_GL=$gl)"
        exit 0
    fi
done
echo "[setup] error: MuJoCo could render neither with EGL nor with OSMesa" >&2
exit 1
