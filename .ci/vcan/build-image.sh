#!/usr/bin/env bash
# Build, or reuse from the cache, the VM image of the vcan harness:
#   out/vcan/image/vmlinuz         a Debian kernel (the linux-image-*-amd64 package, not installed:
#                                  fetched with apt-get download, unpacked with dpkg-deb -x)
#   out/vcan/image/initramfs.cpio  busybox + that kernel's virtio/9p/CAN modules + .ci/vcan/init
# The downloaded .deb stays in out/vcan/dl/, so a changed init rebuilds without the network.
#
# usage: .ci/vcan/build-image.sh [--force]
#   VCAN_KERNEL_PKG=linux-image-6.1.0-58-amd64  pins the kernel package (default: what the
#                                               linux-image-amd64 metapackage depends on)
set -euo pipefail
# shellcheck source=.ci/vcan/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

force=0
case "${1:-}" in
  --force) force=1 ;;
  "") ;;
  -h|--help) print_header "$0"; exit 0 ;;
  *) die "unknown argument: $1 (usage: build-image.sh [--force])" ;;
esac

ensure_vm_deps
mkdir -p "$VCAN_OUT/dl"
exec 9>"$VCAN_OUT/.build.lock"
flock 9   # one build at a time; a second caller waits, then finds the image up to date

BUSYBOX="$(busybox_static)"
# Everything the image is made from except the kernel: a change to any of it rebuilds the image.
recipe=$(cat "$VCAN_DIR/build-image.sh" "$VCAN_DIR/lib.sh" "$VCAN_DIR/init" "$BUSYBOX" \
         | sha256sum | cut -c1-16)

stamp_get() { sed -n "s/^$1=//p" "$VCAN_IMAGE/stamp" 2>/dev/null; }
if (( ! force )) && [[ -s $VCAN_IMAGE/vmlinuz && -s $VCAN_IMAGE/initramfs.cpio ]] \
   && [[ $(stamp_get recipe) == "$recipe" ]] \
   && [[ -z ${VCAN_KERNEL_PKG:-} || $(stamp_get kernel_pkg) == "$VCAN_KERNEL_PKG" ]]; then
  say "image up to date: $(stamp_get kernel_pkg) $(stamp_get kernel_version) ($VCAN_IMAGE)"
  exit 0
fi

# --- the kernel package ------------------------------------------------------------------------
cached_deb() { compgen -G "$VCAN_OUT/dl/${1}_*_amd64.deb" | sort -V | tail -n 1; }
pkg="${VCAN_KERNEL_PKG:-}"
if [[ -z $pkg ]]; then
  pkg=$(resolve_kernel_pkg) || { apt_update_once; pkg=$(resolve_kernel_pkg) || true; }
  [[ -n $pkg ]] || die "no linux-image-*-amd64 package known to apt (set VCAN_KERNEL_PKG)"
fi
deb=$(cached_deb "$pkg" || true)
if [[ -z $deb ]]; then
  command -v apt-get >/dev/null || die "apt-get not found: put ${pkg}_*_amd64.deb into $VCAN_OUT/dl/"
  say "downloading $pkg"
  # As root, apt drops to the _apt user for downloads, who may not write here: stay root.
  apt_dl=(apt-get download -q)
  is_root && apt_dl+=(-o APT::Sandbox::User=root)
  if ! (cd "$VCAN_OUT/dl" && "${apt_dl[@]}" "$pkg" >/dev/null 2>&1); then
    apt_update_once   # a stale package list names a version the mirror no longer has
    (cd "$VCAN_OUT/dl" && "${apt_dl[@]}" "$pkg" >/dev/null) || die "apt-get download $pkg failed"
  fi
  deb=$(cached_deb "$pkg") || die "apt-get download $pkg left no .deb in $VCAN_OUT/dl"
fi
say "building image from $(basename "$deb")"

tmp="$VCAN_OUT/build.tmp"
rm -rf "$tmp"
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/kernel" "$tmp/root" "$tmp/image"
dpkg-deb -x "$deb" "$tmp/kernel"

kdirs=("$tmp"/kernel/lib/modules/*/)
if (( ${#kdirs[@]} != 1 )) || [[ ! -d ${kdirs[0]} ]]; then
  die "$(basename "$deb"): expected one lib/modules/<version>/"
fi
moddir="${kdirs[0]%/}"
kver="$(basename "$moddir")"
[[ -f $tmp/kernel/boot/vmlinuz-$kver ]] || die "$(basename "$deb") has no boot/vmlinuz-$kver"

# --- modules: the wanted ones and their dependencies, dependencies first ------------------------
mkdir -p "$tmp/root/lib/modules"
declare -A seen=()
order=()
decompress_to() {  # decompress_to SRC DST: modules may ship compressed (.ko.xz/.gz/.zst)
  case "$1" in
    *.ko)     cp "$1" "$2" ;;
    *.ko.xz)  if command -v xz >/dev/null; then xz -dc "$1" >"$2"; else "$BUSYBOX" xzcat "$1" >"$2"; fi ;;
    *.ko.gz)  "$BUSYBOX" zcat "$1" >"$2" ;;
    *.ko.zst) command -v zstd >/dev/null || die "$(basename "$1") is zstd-compressed: apt-get install zstd"
              zstd -q -dc "$1" >"$2" ;;
    *) die "unknown module format: $1" ;;
  esac
}
add_module() {
  local m="$1" f dep deps
  [[ -n ${seen[$m]:-} ]] && return 0
  seen[$m]=1
  f=$(find "$moddir/kernel" \( -name "$m.ko*" -o -name "${m//-/_}.ko*" -o -name "${m//_/-}.ko*" \) \
        -print -quit)
  if [[ -z $f ]]; then
    grep -qE "/(${m//-/_}|${m//_/-})\.ko$" "$moddir/modules.builtin" 2>/dev/null && return 0  # built in
    die "kernel $kver has no module $m"
  fi
  decompress_to "$f" "$tmp/root/lib/modules/$m.ko"
  deps=$(tr '\0' '\n' <"$tmp/root/lib/modules/$m.ko" | sed -n 's/^depends=//p' | head -n 1)
  for dep in ${deps//,/ }; do add_module "$dep"; done
  order+=("$m")
}
for m in "${VCAN_MODULES[@]}"; do add_module "$m"; done
printf '%s\n' "${order[@]}" >"$tmp/root/lib/modules/load.list"
say "modules (load order): ${order[*]}"

# --- the initramfs -------------------------------------------------------------------------------
mkdir -p "$tmp/root"/{bin,dev,proc,sys,tmp,host,io,etc}
cp "$BUSYBOX" "$tmp/root/bin/busybox"
for applet in $("$BUSYBOX" --list); do
  [[ $applet == busybox ]] || ln -sf busybox "$tmp/root/bin/$applet"
done
install -m 0755 "$VCAN_DIR/init" "$tmp/root/init"
printf 'kernel_pkg=%s\nkernel_version=%s\n' "$pkg" "$kver" >"$tmp/root/etc/vcan-image"
(cd "$tmp/root" && find . -mindepth 1 | LC_ALL=C sort | "$BUSYBOX" cpio -o -H newc 2>/dev/null) \
  >"$tmp/image/initramfs.cpio"
cp "$tmp/kernel/boot/vmlinuz-$kver" "$tmp/image/vmlinuz"
{
  echo "recipe=$recipe"
  echo "kernel_pkg=$pkg"
  echo "kernel_deb=$(basename "$deb")"
  echo "kernel_version=$kver"
  echo "modules=${order[*]}"
} >"$tmp/image/stamp"

rm -rf "$VCAN_IMAGE"
mv "$tmp/image" "$VCAN_IMAGE"
say "image ready: $pkg $kver, initramfs $(du -h "$VCAN_IMAGE/initramfs.cpio" | cut -f1) ($VCAN_IMAGE)"
