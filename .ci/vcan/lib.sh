# shellcheck shell=bash disable=SC2034  # sourced; the callers use these variables
# Shared by the vcan harness scripts (sourced, not run). Bash, with set -euo pipefail in the caller.
#
# Layout (all under $VCAN_OUT, default out/vcan/, ignored by git):
#   image/vmlinuz, image/initramfs.cpio, image/stamp   the cached VM image (make vcan-image)
#   runs/<id>/{io/cmd.sh,io/log,io/rc,console.log}     one run each; runs/last -> newest
#   build.tmp/                                         scratch while building, removed after

VCAN_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd -P)"
REPO="$(cd "$VCAN_DIR/../.." && pwd -P)"
VCAN_OUT="${VCAN_OUT:-$REPO/out/vcan}"
VCAN_IMAGE="$VCAN_OUT/image"
VCAN_IFACE="${VCAN_IFACE:-vcan0}"

# Modules the guest needs, by file name; their dependencies are added (and ordered) automatically
# from each module's own depends= field. virtio_pci: the PCI transport; 9pnet_virtio + 9p: the
# host's files; can-raw, can-bcm, vcan: SocketCAN (BCM is what python-can's send_periodic uses).
VCAN_MODULES=(virtio_pci 9pnet_virtio 9p can-raw can-bcm vcan)

say() { printf 'vcan: %s\n' "$*" >&2; }
die() { printf 'vcan: error: %s\n' "$*" >&2; exit 1; }

# The comment block at the top of a script, as its --help.
print_header() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$1"; }

is_root() { [[ $(id -u) -eq 0 ]]; }

# apt_logged ARGS...: apt-get ARGS, quiet unless it fails (then the end of its output is shown).
apt_logged() {
  mkdir -p "$VCAN_OUT"
  local log="$VCAN_OUT/apt.log"
  if DEBIAN_FRONTEND=noninteractive apt-get "$@" >"$log" 2>&1; then return 0; fi
  tail -n 20 "$log" >&2
  return 1
}

_apt_updated=0
apt_update_once() {
  (( _apt_updated )) && return 0
  say "apt-get update"
  apt_logged update -q || die "apt-get update failed"
  _apt_updated=1
}

# apt_install PKG... : install Debian packages (root only; otherwise say what to run).
apt_install() {
  if ! is_root; then
    die "missing Debian package(s): $* (run: sudo apt-get install --no-install-recommends $*)"
  fi
  command -v apt-get >/dev/null || die "missing: $* and no apt-get to install them with"
  apt_update_once
  say "apt-get install $*"
  apt_logged install -y -q --no-install-recommends "$@" || die "apt-get install $* failed"
}

# A statically linked busybox: the initramfs has no libc.
busybox_static() {
  local b out
  for b in /bin/busybox /usr/bin/busybox; do
    [[ -x $b ]] || continue
    out=$(LC_ALL=C ldd "$b" 2>&1 || true)
    [[ $out == *"not a dynamic executable"* || $out == *"statically linked"* ]] && { echo "$b"; return 0; }
  done
  return 1
}

# Host tools for building the image and booting the VM; installs what is missing.
ensure_vm_deps() {
  local missing=()
  command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
  busybox_static >/dev/null || missing+=(busybox-static)
  command -v dpkg-deb >/dev/null || missing+=(dpkg)
  command -v timeout >/dev/null || missing+=(coreutils)
  command -v flock >/dev/null || missing+=(util-linux)
  (( ${#missing[@]} == 0 )) || apt_install "${missing[@]}"
  command -v qemu-system-x86_64 >/dev/null || die "qemu-system-x86_64 still missing after install"
  busybox_static >/dev/null || die "no statically linked busybox after installing busybox-static"
}

# The kernel package to boot: $VCAN_KERNEL_PKG, else what the linux-image-amd64 metapackage depends
# on (e.g. linux-image-6.1.0-58-amd64), else the newest linux-image-*-amd64 apt knows about.
resolve_kernel_pkg() {
  if [[ -n ${VCAN_KERNEL_PKG:-} ]]; then echo "$VCAN_KERNEL_PKG"; return 0; fi
  command -v apt-cache >/dev/null || die "apt-cache not found: set VCAN_KERNEL_PKG and a .deb in $VCAN_OUT/dl/"
  local pkg
  pkg=$(apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9].*-amd64$/ { print $2; exit }')
  if [[ -z $pkg ]]; then
    pkg=$(apt-cache search --names-only '^linux-image-[0-9.]+-[0-9]+-amd64$' 2>/dev/null \
          | awk '{ print $1 }' | sort -V | tail -n 1)
  fi
  [[ -n $pkg ]] || return 1
  echo "$pkg"
}

# The state of $VCAN_IFACE on this host: up, down or absent (up: the VM is not needed).
host_vcan_state() {
  local flags="/sys/class/net/$VCAN_IFACE/flags"
  if [[ ! -r $flags ]]; then echo absent
  elif (( $(<"$flags") & 1 )); then echo up
  else echo down
  fi
}
