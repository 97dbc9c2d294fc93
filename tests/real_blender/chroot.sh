#!/usr/bin/env bash
# Real-Blender test tier: a Debian trixie chroot holding Blender 4.3.2, Xvfb and friends.
#
#   tests/real_blender/chroot.sh ensure            create the chroot once (cached outside the repo)
#   tests/real_blender/chroot.sh run [OPTS] CMD... run CMD inside it (repo bound at /work_in)
#   tests/real_blender/chroot.sh path              print the chroot directory
#   tests/real_blender/chroot.sh info              print what the chroot was built with
#   tests/real_blender/chroot.sh clean             delete the chroot (refuses while anything is mounted in it)
#
# Run as root. See tests/real_blender/README.md for the options and the facts measured.
set -euo pipefail

{ : 3<&0; } 2>/dev/null || exec </dev/null   # CI may start us with stdin closed
SCRIPT="$(readlink -f "${BASH_SOURCE[0]}")"
REPO="$(cd "$(dirname "$SCRIPT")/../.." && pwd)"
ROOT="${PHOTON_BAKE_CHROOT:-/var/cache/photon_bake/trixie-blender}"
ROOT="$(readlink -m "$ROOT")"
SUITE="${PHOTON_BAKE_SUITE:-trixie}"
# python3-numpy: Debian's blender uses the system Python 3.13 and does not pull numpy in by itself.
PACKAGES="blender python3-numpy xvfb xauth libgl1-mesa-dri xdotool imagemagick ${PHOTON_BAKE_CHROOT_EXTRA_PACKAGES:-}"
MARKER=".photon_bake_ready"
# Bump when the build recipe changes; together with suite and packages it decides whether a cached chroot is reused.
RECIPE_VERSION=2
DEFAULT_SCREEN="1600x900x24"
# This script's own settings, not passed into the chroot (every other PHOTON_BAKE_* variable is).
OWN_VARS="CHROOT|CHROOT_EXTRA_PACKAGES|SUITE|MIRROR|BUILD_MIRROR|NO_UNSHARE"
GUEST_PATH="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"

log() { printf 'chroot.sh: %s\n' "$*" >&2; }
die() { log "error: $*"; exit 2; }

need_root() {
    [ "$(id -u)" = 0 ] || die "must run as root (debootstrap, mount and chroot need it)"
    case "$ROOT/" in "$REPO"/*) die "PHOTON_BAKE_CHROOT must be outside the repo (got $ROOT)" ;; esac
    [ -n "${ROOT%/*}" ] || die "PHOTON_BAKE_CHROOT must be at least two levels deep (got $ROOT)"
}

recipe() { printf 'recipe=%s suite=%s packages=%s\n' "$RECIPE_VERSION" "$SUITE" "$(echo $PACKAGES | tr ' ' '\n' | sort -u | tr '\n' ' ')"; }

is_ready() { [ -f "$ROOT/$MARKER" ] && [ "$(head -n1 "$ROOT/$MARKER")" = "$(recipe)" ]; }

# The Debian mirror the host's apt already uses (deb822 .sources or one-line .list), unless PHOTON_BAKE_MIRROR is set.
host_mirror() {
    if [ -n "${PHOTON_BAKE_MIRROR:-}" ]; then echo "$PHOTON_BAKE_MIRROR"; return; fi
    local f uri=""
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] || continue
        uri="$(sed -n -e 's/^[[:space:]]*URIs:[[:space:]]*//p' \
                      -e 's/^[[:space:]]*deb[[:space:]]\+\(\[[^]]*\][[:space:]]\+\)\?\([^[:space:]]\+\).*/\2/p' "$f" \
               | tr ' ' '\n' | grep -E '^(https?|file)://.*/debian/?$' | head -n1 || true)"
        [ -n "$uri" ] && break
    done
    echo "${uri:-http://deb.debian.org/debian}"
}

# ---------------------------------------------------------------- children and signals
# Long steps run in the background and are waited for, so that TERM/INT reach this shell at once (a foreground
# child would delay the trap until it ends); the trap passes the signal on, and the EXIT trap cleans up.
CHILD=""
on_signal() {  # on_signal EXIT_CODE
    [ -n "$CHILD" ] && kill -TERM "$CHILD" 2>/dev/null
    exit "$1"
}
trap 'on_signal 130' INT
trap 'on_signal 143' TERM

run_child() {  # run_child CMD... : CMD's exit status; stdin is passed on (a background job would get /dev/null)
    local rc=0
    exec 3<&0
    "$@" <&3 3<&- &
    CHILD=$!
    wait "$CHILD" || rc=$?
    CHILD=""
    exec 3<&-
    return "$rc"
}

# ---------------------------------------------------------------- mounts
# Each mount is recorded; undo_mounts takes them down in reverse order. Mounting is done inside a private mount
# namespace (unshare) whenever possible, so nothing is visible on the host and a killed run leaves nothing behind;
# the trap still unmounts explicitly.
MOUNTS=()

do_mount() {  # do_mount TARGET mount-args...
    local target="$1"; shift
    mkdir -p "$target"
    mount "$@" "$target"
    MOUNTS+=("$target")
}

undo_mounts() {
    local i t
    for ((i = ${#MOUNTS[@]} - 1; i >= 0; i--)); do
        t="${MOUNTS[i]}"
        umount "$t" 2>/dev/null || umount -l "$t" 2>/dev/null || log "warning: could not unmount $t"
    done
    MOUNTS=()
}

# Mounts under a directory, as seen by this process (mountinfo field 5 is the mount point, octal-escaped).
mounts_under() {
    local dir; dir="$(readlink -f "$1")"
    awk -v d="$dir" '{ p = $5; gsub(/\\040/, " ", p); if (p == d || index(p, d "/") == 1) print p }' /proc/self/mountinfo
}

# Without a private namespace a run killed by SIGKILL leaves its mounts on the host; take them down (deepest first).
# Only called while holding the run lock, so no other run is using them.
umount_stale() {
    local t
    mounts_under "$1" | sort -r | while read -r t; do
        log "unmounting stale $t"
        umount "$t" 2>/dev/null || umount -l "$t"
    done
}

# Kill what was left running inside the chroot: the processes in our mount namespace whose root is the chroot.
# With a private namespace these are exactly what this run started; without one (run lock held) they are ours or
# left over by a killed earlier run.
kill_leftovers() {
    local me="$$" sig pid ours left
    ours="$(readlink /proc/$me/ns/mnt)"
    for sig in TERM KILL; do
        left=0
        for pid in /proc/[0-9]*; do
            pid="${pid#/proc/}"
            [ "$pid" = "$me" ] && continue
            [ "$(readlink /proc/$pid/ns/mnt 2>/dev/null)" = "$ours" ] || continue
            [ "$(readlink /proc/$pid/root 2>/dev/null)" = "$CUR_ROOT" ] || continue
            kill -"$sig" "$pid" 2>/dev/null && left=1
        done
        [ "$left" = 0 ] && return 0
        [ "$sig" = TERM ] && sleep 1
    done
}

# Mount what a program inside the chroot at $1 needs: proc, sys (read-only), dev, dev/pts, a fresh dev/shm and /tmp.
mount_basics() {
    local r="$1"
    do_mount "$r/proc" -t proc proc
    do_mount "$r/sys" --bind /sys
    mount -o remount,bind,ro "$r/sys" 2>/dev/null || true
    do_mount "$r/dev" --bind /dev
    do_mount "$r/dev/pts" --bind /dev/pts
    do_mount "$r/dev/shm" -t tmpfs -o mode=1777,nosuid,nodev tmpfs
    do_mount "$r/tmp" -t tmpfs -o mode=1777,nosuid,nodev tmpfs
}

# Re-run this script in a private mount namespace when we can.
in_private_ns() {  # in_private_ns SUBCOMMAND ARGS...
    if [ -z "${PHOTON_BAKE_NO_UNSHARE:-}" ] && unshare --mount --propagation private true 2>/dev/null; then
        PRIVATE_NS=1 exec unshare --mount --propagation private -- "$SCRIPT" "$@"
    fi
    exec "$SCRIPT" "$@"
}

# Removing a tree that still has something mounted in it could delete the host's /dev or the repo: refuse.
safe_rm() {
    local d="$1"
    [ -e "$d" ] || return 0
    if [ -n "$(mounts_under "$d")" ]; then
        die "not removing $d: still mounted: $(mounts_under "$d" | tr '\n' ' ')"
    fi
    rm -rf --one-file-system -- "$d"
}

# ---------------------------------------------------------------- ensure
host_debootstrap() {
    command -v debootstrap >/dev/null 2>&1 && return 0
    log "installing debootstrap on the host"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q </dev/null
    apt-get install -y -q --no-install-recommends debootstrap </dev/null
}

cmd_ensure() {
    need_root
    is_ready && return 0
    mkdir -p "$(dirname "$ROOT")"
    exec 9>"$ROOT.lock"
    flock 9
    is_ready && return 0                       # another process built it while we waited
    host_debootstrap
    local partial="$ROOT.partial" mirror start
    mirror="$(host_mirror)"
    start=$(date +%s)
    safe_rm "$partial"                         # an interrupted earlier build: never reuse it
    log "building $SUITE chroot in $partial from $mirror (packages: $PACKAGES)"
    export PHOTON_BAKE_BUILD_MIRROR="$mirror"
    run_child in_private_ns __build "$partial" </dev/null || die "building the chroot failed (left in $partial, removed by the next ensure)"
    if [ -e "$ROOT" ]; then                    # stale recipe: swap in the new one, then drop the old
        mv -- "$ROOT" "$ROOT.old.$$"
        mv -- "$partial" "$ROOT"
        safe_rm "$ROOT.old.$$"
    else
        mv -- "$partial" "$ROOT"
    fi
    log "chroot ready in $ROOT ($(( $(date +%s) - start )) s, $(du -sh --one-file-system "$ROOT" | cut -f1))"
}

# Runs in a private mount namespace.
inner_build() {
    local r="$1" mirror="$PHOTON_BAKE_BUILD_MIRROR"
    CUR_ROOT="$r"
    trap 'kill_leftovers; undo_mounts' EXIT
    mkdir -p "$r"
    run_child debootstrap --variant=minbase "$SUITE" "$r" "$mirror" >&2
    cp /etc/resolv.conf "$r/etc/resolv.conf" 2>/dev/null || true
    printf '#!/bin/sh\nexit 101\n' >"$r/usr/sbin/policy-rc.d"; chmod +x "$r/usr/sbin/policy-rc.d"
    mount_basics "$r"
    run_child chroot "$r" /usr/bin/env -i PATH="$GUEST_PATH" HOME=/root LANG=C.UTF-8 DEBIAN_FRONTEND=noninteractive \
        sh -c 'apt-get update -q && apt-get install -y -q --no-install-recommends "$@" && apt-get clean' sh $PACKAGES >&2
    mkdir -p "$r/work_in"
    # minbase has no /etc/mtab; Blender's file browser wants it ("could not get a list of mounted file-systems")
    [ -e "$r/etc/mtab" ] || ln -s ../proc/self/mounts "$r/etc/mtab"
    {
        recipe
        echo "mirror=$mirror"
        echo "built=$(date -u +%Y-%m-%dT%H:%M:%SZ)"
        chroot "$r" dpkg-query -W -f='${Package}=${Version}\n' blender python3 python3-numpy xvfb libgl1-mesa-dri 2>/dev/null || true
    } >"$r/$MARKER.tmp"
    undo_mounts
    mv "$r/$MARKER.tmp" "$r/$MARKER"
}

# ---------------------------------------------------------------- run
usage_run() {
    cat >&2 <<EOF
usage: chroot.sh run [options] [--] CMD [ARGS...]
  --xvfb               run CMD under xvfb-run -a -s "-screen 0 $DEFAULT_SCREEN" (DISPLAY is set for CMD)
  --screen WxHxD       screen for --xvfb (default $DEFAULT_SCREEN)
  --bind HOST[:GUEST]  bind-mount a host path (read-write); GUEST defaults to HOST
  --ro-bind HOST[:GUEST]  the same, read-only
  --ro                 bind the repo at /work_in read-only (default: read-write)
  --no-repo            don't bind the repo
  --env NAME=VALUE     set a variable for CMD (the environment is otherwise clean: PATH, HOME=/tmp/home,
                       LANG=C.UTF-8, TERM, CI and the PHOTON_BAKE_* variables that are not this script's own)
  --chdir DIR          working directory inside the chroot (default /work_in)
Runs as root inside the chroot with fresh tmpfs /tmp and /dev/shm; exits with CMD's exit code.
EOF
}

cmd_run() {
    need_root
    [ $# -gt 0 ] || { usage_run; exit 2; }
    case "$1" in -h|--help) usage_run; exit 0 ;; esac
    cmd_ensure
    in_private_ns __run "$@"
}

inner_run() {
    local xvfb="" screen="$DEFAULT_SCREEN" repo_mode="rw" chdir="/work_in" spec host guest
    local -a binds=() envs=()
    while [ $# -gt 0 ]; do
        case "$1" in
            --xvfb) xvfb=1; shift ;;
            --screen) screen="$2"; shift 2 ;;
            --bind|--ro-bind) [[ "$2" == /* ]] || die "$1 wants an absolute HOST[:GUEST] path"
                binds+=("$1=$2"); shift 2 ;;
            --ro) repo_mode="ro"; shift ;;
            --no-repo) repo_mode=""; shift ;;
            --env) [[ "$2" == *=* ]] || die "--env wants NAME=VALUE, got '$2'"; envs+=("$2"); shift 2 ;;
            --chdir) chdir="$2"; shift 2 ;;
            --) shift; break ;;
            -*) usage_run; die "unknown option $1" ;;
            *) break ;;
        esac
    done
    [ $# -gt 0 ] || { usage_run; exit 2; }

    if [ -z "${PRIVATE_NS:-}" ]; then          # mounts are shared with the host: one run at a time
        exec 8>"$ROOT.run.lock"
        flock 8
        CUR_ROOT="$ROOT" kill_leftovers
        umount_stale "$ROOT"
    fi
    CUR_ROOT="$ROOT"
    trap 'kill_leftovers; undo_mounts' EXIT

    mount_basics "$ROOT"
    if [ -n "$repo_mode" ]; then
        do_mount "$ROOT/work_in" --bind "$REPO"
        [ "$repo_mode" = ro ] && mount -o remount,bind,ro "$ROOT/work_in"
    fi
    for spec in "${binds[@]}"; do
        local kind="${spec%%=*}" hg="${spec#*=}"
        host="${hg%%:*}"; guest="${hg#*:}"; [ "$guest" = "$hg" ] && guest="$host"
        [ -e "$host" ] || die "$kind: no such host path: $host"
        [ -d "$host" ] || { mkdir -p "$(dirname "$ROOT$guest")"; touch "$ROOT$guest"; }
        do_mount "$ROOT$guest" --bind "$host"
        [ "$kind" = --ro-bind ] && mount -o remount,bind,ro "$ROOT$guest"
    done

    local -a env=(PATH="$GUEST_PATH" HOME=/tmp/home LANG=C.UTF-8 TERM="${TERM:-dumb}")
    [ -n "${CI:-}" ] && env+=(CI="$CI")
    local name
    for name in $(compgen -e | grep '^PHOTON_BAKE_' | grep -Ev "^PHOTON_BAKE_($OWN_VARS)\$" || true); do
        env+=("$name=${!name}")
    done
    env+=("${envs[@]}")
    local -a cmd=("$@")
    if [ -n "$xvfb" ]; then
        # -a only looks at lock files in /tmp, which is private to each run; start it above the displays whose
        # abstract sockets exist (those are shared by all runs), so that parallel runs don't collide.
        local display=99
        while grep -q "@/tmp/.X11-unix/X$display\$" /proc/net/unix; do display=$((display + 1)); done
        cmd=(xvfb-run -a -n "$display" -s "-screen 0 $screen" "${cmd[@]}")
    fi

    local rc=0
    run_child chroot "$ROOT" /usr/bin/env -i "${env[@]}" \
        sh -c 'mkdir -p "$HOME" && cd "$0" && exec "$@"' "$chdir" "${cmd[@]}" || rc=$?
    exit "$rc"
}

# ---------------------------------------------------------------- other subcommands
cmd_clean() {
    need_root
    exec 9>"$ROOT.lock"
    flock 9
    exec 8>"$ROOT.run.lock"
    flock 8
    CUR_ROOT="$ROOT" kill_leftovers
    umount_stale "$ROOT"
    safe_rm "$ROOT.partial"
    safe_rm "$ROOT"
    log "removed $ROOT"
}

cmd_info() {
    is_ready || die "no ready chroot in $ROOT (run: $0 ensure)"
    cat "$ROOT/$MARKER"
}

main() {
    local sub="${1:-}"
    [ $# -gt 0 ] && shift
    case "$sub" in
        ensure) cmd_ensure ;;
        run) cmd_run "$@" ;;
        path) echo "$ROOT" ;;
        info) cmd_info ;;
        clean) cmd_clean ;;
        __build) inner_build "$@" ;;
        __run) inner_run "$@" ;;
        -h|--help|help) sed -n '2,10s/^# \{0,1\}//p' "$SCRIPT" ;;
        *) sed -n '2,10s/^# \{0,1\}//p' "$SCRIPT" >&2; exit 2 ;;
    esac
}

main "$@"
