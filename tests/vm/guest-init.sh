# shellcheck shell=sh
# rig vcan VM, stage 2: PID 1 after the initramfs switch_roots into the host's root (9p).
# Started by tests/vm/run_vcan.py's stage 1 as `busybox sh tests/vm/guest-init.sh`, with
# rigrun=<run folder> from the kernel command line; that folder's env.sh says the rest.
# It inserts the CAN modules from the unpacked kernel tree, brings up lo and vcan0 (MTU 72:
# CAN FD), runs the command in $RIG_VM_RUN/cmd from the repo folder, writes its exit status
# to $RIG_VM_RUN/status and powers the VM off. Errors print "RIG-VM: FATAL: ..." and power off.
set -u
. "$rigrun/env.sh"
bb=$RIG_VM_BUSYBOX

say() { echo "RIG-VM: $*"; }
off() {
  $bb sync
  echo o > /proc/sysrq-trigger
  $bb sleep 10
  $bb poweroff -f
}
fatal() {
  say "FATAL: $*"
  off
}

# /run and /tmp get tmpfs of the guest's own, except where the repo or cache lives under one
# (then the host's folder stays visible, and TMPDIR points to /run/tmp).
for d in $RIG_VM_TMPFS; do
  $bb mount -t tmpfs -o mode=1777 tmpfs "$d" || fatal "cannot mount a tmpfs on $d"
done
case " $RIG_VM_TMPFS " in
  *" /run "*) $bb chmod 0755 /run; $bb mkdir -p -m 1777 /run/tmp ;;
esac
$bb mkdir -p /dev/shm /dev/pts
$bb mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fatal "cannot mount /dev/shm"
$bb mount -t devpts devpts /dev/pts || fatal "cannot mount /dev/pts"
$bb hostname rig-vm
$bb ip link set lo up || fatal "cannot bring up lo"

for ko in $RIG_VM_CAN_PATHS; do
  [ -r "$ko" ] || fatal "kernel module $ko is missing (remove the cache folder to rebuild it)"
  $bb insmod "$ko" || fatal "insmod $ko failed"
done
$bb ip link add dev vcan0 type vcan || fatal "ip link add dev vcan0 type vcan failed"
$bb ip link set vcan0 mtu 72 || fatal "ip link set vcan0 mtu 72 failed (no CAN FD)"
$bb ip link set up vcan0 || fatal "ip link set up vcan0 failed"

say "up: kernel $($bb uname -r), modules $RIG_VM_CAN_MODULES, vcan0 mtu $($bb cat /sys/class/net/vcan0/mtu), RIG_VCAN_RATE_SCALE=$RIG_VCAN_RATE_SCALE"
cd "$RIG_REPO" || fatal "no repo folder $RIG_REPO"
eval "set -- $RIG_VM_GUEST_ENV"
$bb env -i "$@" $bb sh "$RIG_VM_RUN/cmd" </dev/null
rc=$?
echo "$rc" > "$RIG_VM_RUN/status.tmp" && $bb mv "$RIG_VM_RUN/status.tmp" "$RIG_VM_RUN/status" \
  || fatal "cannot write $RIG_VM_RUN/status"
say "command exited with status $rc; powering off"
off
