#!/bin/busybox sh
# PID 1 of the UML guest started by hil/uml/__init__.py.
#
# The guest's root is the host's root over hostfs, read-only. This script loads the CAN
# modules, raises vcan0, builds an overlay root (host root read-only below, tmpfs above) so
# the command can write anywhere without touching the host, mounts the host folders that
# must receive results writable through hostfs, runs $RUN/cmd.sh chrooted with exactly the
# environment cmd.sh sets, leaves its exit status in $RUN/status and powers off.
# It is copied into the per-run folder $RUN, which hil/uml/__init__.py fills with config.sh
# (BB, IP, RMEM), modules.txt and rw_dirs.txt (one path a line) and cmd.sh.
RUN=${0%/*}
PATH=/usr/sbin:/usr/bin:/sbin:/bin
export PATH
BB=/bin/busybox

die() {
    echo "uprise-init: error: $*"
    echo "$*" > "$RUN/init-error"
    $BB sync
    $BB poweroff -f
    exit 1
}
step() { "$@" || die "failed: $*"; }

. "$RUN/config.sh" || die "cannot read $RUN/config.sh"

# The run folder first, so that errors can be reported back to the host.
step $BB mount -t hostfs -o "$RUN" none "$RUN"
step $BB mount -t proc proc /proc
step $BB mount -t sysfs sysfs /sys

while read -r m; do
    [ -n "$m" ] && step $BB insmod "$m"
done < "$RUN/modules.txt"
step $IP link add dev vcan0 type vcan
step $IP link set up vcan0
step $IP link set up lo
$BB hostname uprise-uml
# vcan has no flow control: deep socket queues keep bursts from being dropped.
echo "$RMEM" > /proc/sys/net/core/rmem_default
echo "$RMEM" > /proc/sys/net/core/rmem_max

# Overlay root: writes land in tmpfs, never on the host. /tmp is left to the overlay so
# host files there stay readable; what the guest writes there vanishes with it.
step $BB mount -t tmpfs -o mode=0755,size=75% tmpfs /mnt
step $BB mkdir -p /mnt/upper /mnt/work /mnt/root
step $BB mount -t overlay overlay -o lowerdir=/,upperdir=/mnt/upper,workdir=/mnt/work /mnt/root
R=/mnt/root
step $BB mount -t proc proc $R/proc
step $BB mount -t sysfs sysfs $R/sys
step $BB mount -t devtmpfs devtmpfs $R/dev
step $BB mkdir -p $R/dev/pts $R/dev/shm
# A private devpts with /dev/ptmx pointing into it: ptys for the HIL harness.
step $BB mount -t devpts -o newinstance,ptmxmode=0666,mode=0620 devpts $R/dev/pts
$BB rm -f $R/dev/ptmx && $BB ln -s pts/ptmx $R/dev/ptmx
step $BB mount -t tmpfs -o mode=1777 tmpfs $R/dev/shm
step $BB mount -t tmpfs -o mode=0755 tmpfs $R/run

# Host folders that receive results (sorted by the host: parents before children).
while read -r d; do
    [ -n "$d" ] || continue
    step $BB mkdir -p "$R$d"
    step $BB mount -t hostfs -o "$d" none "$R$d"
done < "$RUN/rw_dirs.txt"

: > "$RUN/ready"
$BB chroot $R $BB env -i /bin/sh "$RUN/cmd.sh"
echo $? > "$RUN/status"
$BB sync
$BB poweroff -f
