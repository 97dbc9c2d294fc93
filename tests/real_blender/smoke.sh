#!/usr/bin/env bash
# Smoke test of the real-Blender chroot (no extension involved): versions, headless Python, exit codes, and the full
# UI under Xvfb with screenshots and a real xdotool click. Writes out/blender_smoke/{facts.txt,ui.png,clicked.png,
# no_splash.png,ui.log}; exits non-zero when a check fails. Usage: tests/real_blender/smoke.sh   (as root)
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
CHROOT="$HERE/chroot.sh"
OUT="$REPO/out/blender_smoke"
mkdir -p "$OUT"
fail() { echo "smoke.sh: FAIL: $*" >&2; exit 1; }

"$CHROOT" ensure </dev/null
facts="$OUT/facts.txt"
: >"$facts"

"$CHROOT" run blender --version </dev/null | head -n1 | tee -a "$facts"
"$CHROOT" run blender -b --factory-startup --python-expr '
import bpy, sys, numpy
print("FACT blender", bpy.app.version_string)
print("FACT python", sys.version.split()[0])
print("FACT numpy", numpy.__version__, numpy.__file__)
print("FACT sys.executable", sys.executable)
print("FACT bpy.app.python_args", getattr(bpy.app, "python_args", "(missing)"))
print("FACT bpy.app.binary_path", bpy.app.binary_path)
print("FACT background", bpy.app.background)
' </dev/null 2>&1 | sed -n 's/^FACT //p' | tee -a "$facts"
grep -q '^blender 4\.3\.' "$facts" || fail "Blender 4.3 not found"
grep -q '^numpy 2\.' "$facts" || fail "numpy 2.x not found"

rc=0; "$CHROOT" run blender -b --factory-startup --python-exit-code 5 --python-expr 'raise RuntimeError("smoke")' \
    </dev/null >/dev/null 2>&1 || rc=$?
echo "exit code of a failing --python-expr with --python-exit-code 5: $rc" | tee -a "$facts"
[ "$rc" = 5 ] || fail "exit code not passed through"

# The UI: Blender in the background of an Xvfb session, screenshots and a click from another process.
"$CHROOT" run --xvfb bash -c '
set -u
out=/work_in/out/blender_smoke
start=$(date +%s)
blender --factory-startup --python tests/real_blender/smoke_ui.py -- 30 >"$out/ui.log" 2>&1 &
blender_pid=$!
for _ in $(seq 120); do grep -q "^READY" "$out/ui.log" && break; sleep 1; done  # as long as tier.py waits
echo "UI ready after about $(( $(date +%s) - start )) s"
grep -q "^READY" "$out/ui.log" || { echo "Blender UI did not start" >&2; kill $blender_pid; exit 1; }
sleep 2
import -window root "$out/ui.png"
wid=$(xdotool search --name "Blender" | head -n1)
echo "window $wid: $(xdotool getwindowname "$wid")"
xdotool getwindowgeometry "$wid"
eval "$(xdotool getwindowgeometry --shell "$wid")"
# the first start of a fresh user folder shows the splash (Quick Setup): close it with Escape
xdotool mousemove $((X + WIDTH / 2)) $((Y + HEIGHT / 2)) key Escape
sleep 1.5
import -window root "$out/no_splash.png"
# an empty spot in the 3D viewport: a left click there deselects the default cube
x=$((X + WIDTH / 4)); y=$((Y + HEIGHT / 4))
xdotool mousemove "$x" "$y" click 1
sleep 1.5
echo "mouse after click: $(xdotool getmouselocation)"
import -window root "$out/clicked.png"
wait $blender_pid
echo "blender exit code $?"
' </dev/null 2>&1 | tee -a "$facts"
grep -E '^(GPU|READY|EVENT|SELECTED|QUIT)' "$OUT/ui.log" | tee -a "$facts"
grep -q '^EVENT LEFTMOUSE' "$OUT/ui.log" || fail "Blender did not see the click"
grep -q '^SELECTED -$' "$OUT/ui.log" || fail "the click did not deselect the cube"
grep -q '^blender exit code 0' "$facts" || fail "Blender UI did not quit cleanly"
echo "smoke.sh: OK (screenshots in $OUT)"
