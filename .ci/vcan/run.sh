#!/usr/bin/env bash
# Run a command in this checkout against a real vcan0: inside a qemu VM (software emulation, no
# network device) booted from the image of build-image.sh, or natively where this host has vcan0.
#
# usage:
#   .ci/vcan/run.sh [options] -- COMMAND [ARG...]   run COMMAND in the checkout
#   .ci/vcan/run.sh [options] -c 'BASH STRING'      the same, as a bash command string
#   .ci/vcan/run.sh --shell                          interactive bash in the VM (make vcan-shell)
# options:
#   --mode vm|native|auto  vm: boot the VM (default, or $VCAN_MODE); native: run here, needs vcan0
#                          up on this host; auto: native where vcan0 is up here, else the VM
#   --timeout SEC          give up after SEC seconds, qemu killed (default $VCAN_TIMEOUT, else 600)
#   -e NAME=VALUE          one more environment variable for the command (repeatable)
# The command runs in the checkout with .venv/bin first on PATH, PYTHONDONTWRITEBYTECODE=1, DDS on
# loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_DOMAIN_ID kept or drawn) and ROS logs,
# HOME and TMPDIR in memory. In the VM the host's / is read-only: write only under /tmp.
# Exit status: the command's; 124 on timeout; 125 if the guest failed to set up or to report.
# Each run keeps its files in out/vcan/runs/<id>/ (out/vcan/runs/last): io/log (the command's
# output), io/rc, console.log (the whole serial console, boot included).
set -euo pipefail
# shellcheck source=.ci/vcan/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

mode="${VCAN_MODE:-vm}"
timeout_s="${VCAN_TIMEOUT:-600}"
shell=0
extra_env=()
cmd=()
usage() { print_header "$0"; exit "${1:-0}"; }
while (( $# )); do
  case "$1" in
    --mode) mode="${2:?--mode needs vm, native or auto}"; shift 2 ;;
    --timeout) timeout_s="${2:?--timeout needs seconds}"; shift 2 ;;
    -e) [[ ${2:-} == [A-Za-z_]*=* ]] || die "-e needs NAME=VALUE"; extra_env+=("$2"); shift 2 ;;
    --shell) shell=1; shift ;;
    -c) cmd=(bash -c "${2:?-c needs a command string}"); shift 2; (( $# == 0 )) || die "nothing may follow -c STRING" ;;
    --) shift; cmd=("$@"); break ;;
    -h|--help) usage 0 ;;
    *) say "unknown argument: $1"; usage 2 >&2 ;;
  esac
done
[[ $mode == vm || $mode == native || $mode == auto ]] || die "--mode must be vm, native or auto"
[[ $timeout_s =~ ^[0-9]+$ ]] || die "--timeout must be a number of seconds"
(( shell )) || (( ${#cmd[@]} )) || { say "no command given"; usage 2 >&2; }
state="$(host_vcan_state)"
if [[ $mode == auto ]]; then
  mode=vm
  if (( ! shell )) && [[ $state == up ]]; then mode=native; fi
  [[ $state != down ]] || say "$VCAN_IFACE is down on this host (sudo ip link set up $VCAN_IFACE): using the VM"
fi
if [[ $mode == native ]]; then
  (( ! shell )) || die "--shell is for the VM: here, $VCAN_IFACE is on this host already"
  [[ $state == up ]] || die "$VCAN_IFACE is $state on this host (sudo modprobe vcan && sudo ip link add dev $VCAN_IFACE type vcan; sudo ip link set up $VCAN_IFACE), or use --mode vm"
fi
[[ -x $REPO/.venv/bin/python ]] || say "warning: no $REPO/.venv yet (make install creates it)"

# --- the run's folder ----------------------------------------------------------------------------
mkdir -p "$VCAN_OUT/runs"
run="$(mktemp -d "$VCAN_OUT/runs/$(date +%Y%m%d-%H%M%S)-XXXX")"
io="$run/io"
mkdir -p "$io"
ln -sfn "$(basename "$run")" "$VCAN_OUT/runs/last"
# keep the 10 newest runs
find "$VCAN_OUT/runs" -mindepth 1 -maxdepth 1 -type d -printf '%f\n' | LC_ALL=C sort -r | tail -n +11 \
  | while read -r old; do rm -rf "${VCAN_OUT:?}/runs/$old"; done

# --- the command's environment --------------------------------------------------------------------
if [[ $mode == vm ]]; then
  tmp=/tmp; iodir=/tmp/vcan-io
  path="$REPO/.venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
  home=/tmp/vcan-home
else
  tmp="$run/tmp"; iodir="$io"
  path="$REPO/.venv/bin:$PATH"
  home="${HOME:-$tmp}"
  mkdir -p "$tmp"
fi
ament="$REPO/.venv"
for p in ${AMENT_PREFIX_PATH:+${AMENT_PREFIX_PATH//:/ }}; do [[ $p == "$ament" ]] || ament+=":$p"; done
envs=(
  PATH="$path" HOME="$home" TMPDIR="$tmp" LANG=C.UTF-8
  VIRTUAL_ENV="$REPO/.venv" AMENT_PREFIX_PATH="$ament"
  PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( RANDOM % 100 + 1 ))}"
  ROS_LOG_DIR="$tmp/ros_log" ROS_HOME="$tmp/ros_home"
  HYPOTHESIS_STORAGE_DIRECTORY="$tmp/hypothesis"
  VCAN_IFACE="$VCAN_IFACE" VCAN_MODE="$mode" VCAN_IO="$iodir" VCAN_REQUIRED=1
)
[[ -n ${CI:-} ]] && envs+=(CI="$CI")
if (( shell )); then
  envs+=(TERM="${TERM:-vt100}")
else
  envs+=(TERM=dumb)
fi
envs+=("${extra_env[@]}")
{
  echo "# written by .ci/vcan/run.sh"
  for kv in "${envs[@]}"; do printf 'export %s=%q\n' "${kv%%=*}" "${kv#*=}"; done
  echo "mkdir -p \"\$HOME\" \"\$ROS_LOG_DIR\" \"\$ROS_HOME\""
  printf 'cd %q || exit 125\n' "$REPO"
  if (( shell )); then
    echo "PS1='(vcan) \\w\\\$ '"
    printf 'echo "vcan shell: %s is up, .venv/bin is on PATH, logs and scratch go to /tmp"\n' "$VCAN_IFACE"
  fi
} >"$io/env.sh"
{
  echo "#!/bin/bash"
  printf 'source %q/env.sh\n' "$iodir"
  (( shell )) || { printf 'exec'; printf ' %q' "${cmd[@]}"; echo; }
} >"$io/cmd.sh"
echo "$VCAN_IFACE" >"$io/iface"
# The guest puts tmpfs on /tmp, /run, /var/tmp and /dev/shm; a checkout below one of them is
# carried over those mounts (init reads this file).
echo "$REPO" >"$io/checkout"

# --- native: vcan0 is on this host ---------------------------------------------------------------
if [[ $mode == native ]]; then
  say "running natively on this host's $VCAN_IFACE: ${cmd[*]}"
  set +e
  timeout -k 10 "$timeout_s" bash "$io/cmd.sh" </dev/null 2>&1 | tee "$io/log"
  rc=${PIPESTATUS[0]}
  set -e
  echo "$rc" >"$io/rc"
  (( rc != 124 )) || say "TIMEOUT: no result after ${timeout_s}s, command killed"
  say "exit $rc (log: $io/log)"
  exit "$rc"
fi

# --- the VM --------------------------------------------------------------------------------------
"$VCAN_DIR/build-image.sh"
q() { printf '%s' "${1//,/,,}"; }   # qemu option values double their commas
qemu=(qemu-system-x86_64
  -accel tcg -cpu max -m "${VCAN_MEM:-4096}" -smp "${VCAN_SMP:-2}"   # never KVM: it hangs here
  -no-reboot -nodefaults -nic none                                   # no network device at all
  -kernel "$VCAN_IMAGE/vmlinuz" -initrd "$VCAN_IMAGE/initramfs.cpio"
  -append "console=ttyS0 panic=-1 edd=off quiet"
  -virtfs "local,path=/,mount_tag=hostfs,security_model=passthrough,readonly=on,multidevs=remap"
  -virtfs "local,path=$(q "$io"),mount_tag=vcanio,security_model=none")

if (( shell )); then
  echo shell >"$io/mode"
  if [[ -t 0 ]]; then stty size >"$io/tty" 2>/dev/null || true; fi
  say "booting the VM (Ctrl-A x kills it; 'exit' in the shell powers it off)"
  # As -nographic would (which -nodefaults disables): console and qemu monitor on this terminal.
  "${qemu[@]}" -display none -chardev stdio,id=con,mux=on,signal=off -serial chardev:con \
    -mon chardev=con,mode=readline
  exit 0
fi

echo run >"$io/mode"
say "running in the VM (timeout ${timeout_s}s): ${cmd[*]}"
qemu+=(-display none -chardev "stdio,id=con,signal=on,logfile=$(q "$run/console.log")" -serial chardev:con)
timeout -k 10 "$timeout_s" "${qemu[@]}" </dev/null &
qpid=$!
trap 'kill -TERM "$qpid" 2>/dev/null; wait "$qpid" 2>/dev/null; say "interrupted: qemu stopped"; exit 130' INT TERM HUP
qrc=0
wait "$qpid" || qrc=$?
trap - INT TERM HUP

if (( qrc == 124 || qrc == 137 )); then
  say "TIMEOUT: no result after ${timeout_s}s, qemu killed (console: $run/console.log)"
  exit 124
fi
(( qrc == 0 )) || say "qemu exited with $qrc (console: $run/console.log)"
if [[ -s $io/setup-error ]]; then
  say "the guest failed to set up: $(<"$io/setup-error") (console: $run/console.log)"
  exit 125
fi
if [[ ! -s $io/rc ]]; then
  say "the guest reported no exit status (console: $run/console.log)"
  exit 125
fi
rc="$(<"$io/rc")"
say "exit $rc (log: $io/log)"
exit "$rc"
