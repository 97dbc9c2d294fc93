#!/usr/bin/env bash
# The real-Blender tier (`make test-blender`): the packaged extension in Debian's Blender 4.3.2 (trixie chroot).
#
#   tests/real_blender/run.sh                 build the zip, install it into a fresh Blender user folder, bake the
#                                        Cornell box headless (operator and CLI), check the saved files, the
#                                        failing cases, then click the panel's Bake button under Xvfb and cancel
#                                        a second bake with Esc; bake and render the wooden staircase (glTF
#                                        import) when ../shared/scenes is there; compare with the bpy-module
#                                        bake of the same file
#   tests/real_blender/run.sh --update-docs   the same, then copy the screenshots into docs/ for the README
#
# Prints one PASS/FAIL line per check with its figures; exits 1 when any check failed (2: setup error). Writes
# out/blender_tier/ (gitignored): logs, JSON of each baked file, screenshots. Run as root (chroot, mounts).
# See tests/real_blender/README.md.
set -euo pipefail

{ : 3<&0; } 2>/dev/null || exec </dev/null   # CI may start us with stdin closed
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
OUT_REL="out/blender_tier"
OUT="$REPO/$OUT_REL"
CHROOT="$HERE/chroot.sh"
UPDATE_DOCS=0
case "${1:-}" in
    --update-docs) UPDATE_DOCS=1 ;;
    "") ;;
    -h|--help) sed -n '2,15s/^# \{0,1\}//p' "$0"; exit 0 ;;
    *) echo "run.sh: unknown argument $1" >&2; exit 2 ;;
esac
[ "$(id -u)" = 0 ] || { echo "run.sh: must run as root (the chroot needs it)" >&2; exit 2; }
cd "$REPO"
t0=$(date +%s)
step() { printf '::: %s (%d s)\n' "$*" "$(( $(date +%s) - t0 ))"; }

rm -rf "$OUT"
mkdir -p "$OUT"
step "make extension"
make --no-print-directory extension </dev/null >"$OUT/make_extension.log" 2>&1 \
    || { tail -n 30 "$OUT/make_extension.log" >&2; exit 2; }
ZIP_REL="$(cd "$REPO" && ls dist/photon_bake-*-linux_x64.zip | head -n1)"
[ -f "$ZIP_REL" ] || { echo "run.sh: no linux-x64 zip in dist/" >&2; exit 2; }

step "chroot ensure"
"$CHROOT" ensure

# llvmpipe compiles EEVEE's shaders for Material Preview in about a minute; Mesa's disk cache, kept beside the
# chroot, makes later runs much faster. The per-run /tmp inside would lose it.
MESA_CACHE="$(dirname "$("$CHROOT" path)")/mesa-shader-cache"
mkdir -p "$MESA_CACHE"

# the shared real scenes, read-only at /scenes (the staircase check); without them that check is skipped
SCENES="${PHOTON_BAKE_SCENES:-$REPO/../shared/scenes}"
SCENE_BIND=()
[ -d "$SCENES" ] && SCENE_BIND=(--ro-bind "$(cd "$SCENES" && pwd):/scenes")

rc=0
step "checks in Blender (chroot, Xvfb)"
"$CHROOT" run --xvfb --bind "$MESA_CACHE:/tmp/mesa-shader-cache" --env MESA_SHADER_CACHE_DIR=/tmp/mesa-shader-cache \
    "${SCENE_BIND[@]}" -- python3 tests/real_blender/tier.py run "$ZIP_REL" "$OUT_REL" || rc=$?

step "reference: the bpy module bakes the same file"
if [ -f "$OUT/cornell_unbaked.blend" ]; then
    mkdir -p "$OUT/reference"
    cp "$OUT/cornell_unbaked.blend" "$OUT/reference/cornell.blend"
    if "$REPO/.venv/bin/python" tests/real_blender/bl_tier.py reference "$OUT/reference/cornell.blend" \
        "$OUT/reference.json" >"$OUT/reference.log" 2>&1; then
        python3 tests/real_blender/tier.py compare "$OUT_REL" "$OUT/reference.json" || rc=1
    else
        echo "FAIL reference bake in the bpy module: $(tail -n 3 "$OUT/reference.log" | tr '\n' ' ')"
        rc=1
    fi
else
    echo "FAIL reference: no scene was built"
    rc=1
fi

if [ "$UPDATE_DOCS" = 1 ]; then
    if [ "$rc" = 0 ] && [ -f "$OUT/panel.png" ] && [ -f "$OUT/viewport.png" ]; then
        cp "$OUT/panel.png" docs/real_blender_panel.png
        cp "$OUT/viewport.png" docs/real_blender_viewport.png
        echo "run.sh: updated docs/real_blender_panel.png and docs/real_blender_viewport.png"
        if [ -f "$OUT/staircase.png" ]; then
            cp "$OUT/staircase.png" docs/real_blender_staircase.png
            echo "run.sh: updated docs/real_blender_staircase.png"
        fi
    else
        echo "run.sh: not updating docs/ (a check failed or a screenshot is missing)" >&2
    fi
fi

if [ "$rc" = 0 ]; then
    echo "run.sh: real-Blender tier passed in $(( $(date +%s) - t0 )) s (results in $OUT_REL/)"
else
    echo "run.sh: real-Blender tier FAILED in $(( $(date +%s) - t0 )) s (logs in $OUT_REL/)" >&2
fi
exit "$rc"
