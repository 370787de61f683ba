#!/usr/bin/env bash
# Builds the local base image `bimrl/debian-base:bookworm`: a Debian 12
# (bookworm) root file system made by `debootstrap --variant=minbase` and slimmed
# the way the official `debian:bookworm-slim` is, then loaded with
# `docker import`.
#
# Why: this machine, its CI and the developers' machines reach Debian's apt
# mirrors but no container registry, so `FROM debian:bookworm-slim` cannot be
# pulled. deploy/docker/Dockerfile takes its base as a build argument and works
# unchanged on top of this image:
#   docker build --build-arg BASE_IMAGE=bimrl/debian-base:bookworm ...
#
# Idempotent: does nothing when the tag already exists, unless --force.
# Everything is built in one temporary folder that is removed on exit, even on
# failure (after unmounting anything debootstrap left mounted in it).
#
# Usage: deploy/base-image/build-base.sh [--force] [--tag NAME:TAG]
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian),
#              DEBIAN_SECURITY_MIRROR (default http://deb.debian.org/debian-security).
set -euo pipefail

say() { printf '[build-base] %s\n' "$*"; }
die() { printf '[build-base] error: %s\n' "$*" >&2; exit 1; }

tag=bimrl/debian-base:bookworm
force=0
while (($#)); do
    case $1 in
        --force) force=1 ;;
        --tag) tag=${2:?--tag needs a value}; shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument: $1 (see --help)" ;;
    esac
    shift
done

suite=bookworm
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
security_mirror=${DEBIAN_SECURITY_MIRROR:-http://deb.debian.org/debian-security}

[[ $(id -u) == 0 ]] || die "debootstrap and chroot need root"
command -v docker >/dev/null || die "docker not found"
docker info >/dev/null 2>&1 || die "the Docker daemon is not reachable"

if ((force == 0)) && docker image inspect "$tag" >/dev/null 2>&1; then
    say "$tag already exists (use --force to rebuild)"
    exit 0
fi

if ! command -v debootstrap >/dev/null; then
    say "installing debootstrap from Debian's packages"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null \
        || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null; }
fi

start=$(date +%s)
# /var/tmp rather than /tmp: the root file system is a few hundred MB before
# slimming, and /tmp may be a small tmpfs.
workdir=$(mktemp -d /var/tmp/bimrl-base.XXXXXX)
rootfs=$workdir/rootfs

cleanup() {
    # debootstrap and our chroot steps mount proc/sys/dev under the root file
    # system; unmount them (deepest first) before deleting, and never let rm
    # cross into another file system.
    if [[ -d $rootfs ]]; then
        awk -v root="$rootfs" 'index($2, root) == 1 { print $2 }' /proc/mounts | sort -r \
            | while read -r mount_point; do umount -l "$mount_point" || true; done
    fi
    rm -rf --one-file-system "$workdir"
}
trap cleanup EXIT

say "debootstrap --variant=minbase $suite from $mirror into $rootfs"
debootstrap --variant=minbase --arch=amd64 "$suite" "$rootfs" "$mirror" >"$workdir/debootstrap.log" 2>&1 \
    || { tail -n 30 "$workdir/debootstrap.log" >&2; die "debootstrap failed"; }

# Apt sources as the official image has them (deb822 format), so that images
# built on this base can `apt-get update && apt-get install` like on Debian's.
rm -f "$rootfs/etc/apt/sources.list"
cat >"$rootfs/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $mirror
Suites: $suite $suite-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $security_mirror
Suites: $suite-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF

# The slim variant's dpkg and apt settings (as in debuerreotype's "slimify" and
# the official images): no docs, man pages or translations are ever unpacked,
# downloaded .debs are deleted, and services never start during installs.
cat >"$rootfs/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
# Slim image: keep only the copyright files of /usr/share/doc.
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/lintian/overrides/*
path-exclude /usr/share/locale/*
path-exclude /usr/share/man/*
EOF
cat >"$rootfs/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
cat >"$rootfs/etc/apt/apt.conf.d/docker-no-languages" <<'EOF'
Acquire::Languages "none";
EOF
cat >"$rootfs/etc/apt/apt.conf.d/docker-gzip-indexes" <<'EOF'
Acquire::GzipIndexes "true";
EOF
cat >"$rootfs/etc/apt/apt.conf.d/docker-autoremove-suggests" <<'EOF'
Apt::AutoRemove::SuggestsImportant "false";
EOF
printf '#!/bin/sh\n# Containers have no init system: never start services from maintainer scripts.\nexit 101\n' \
    >"$rootfs/usr/sbin/policy-rc.d"
chmod 755 "$rootfs/usr/sbin/policy-rc.d"

# Security and point-release updates: debootstrap installs only the suite
# itself, the official image also carries bookworm-security.
say "applying $suite-updates and $suite-security inside the chroot"
cp /etc/resolv.conf "$rootfs/etc/resolv.conf"
mount -t proc proc "$rootfs/proc"
chroot "$rootfs" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin DEBIAN_FRONTEND=noninteractive \
    sh -c 'apt-get update -qq && apt-get -y -qq -o Dpkg::Options::=--force-confold dist-upgrade && apt-get clean' \
    >"$workdir/upgrade.log" 2>&1 || { tail -n 30 "$workdir/upgrade.log" >&2; die "apt upgrade in the chroot failed"; }
umount "$rootfs/proc"

# Remove what the exclusions above would have kept out, plus caches, logs and
# per-host files that Docker provides at run time.
find "$rootfs/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
find "$rootfs/usr/share/doc" -mindepth 1 -type d -empty -delete
rm -rf "$rootfs"/usr/share/{groff,info,linda,lintian/overrides,locale,man}/*
rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* "$rootfs"/var/cache/debconf/*-old \
    "$rootfs"/var/log/apt/* "$rootfs"/var/log/{dpkg,alternatives,bootstrap}.log \
    "$rootfs"/var/lib/dpkg/*-old "$rootfs"/tmp/* "$rootfs"/var/tmp/* "$rootfs"/debootstrap
rm -f "$rootfs/etc/resolv.conf" "$rootfs/etc/hostname"
: >"$rootfs/etc/machine-id"

say "importing as $tag"
created=$(date -u +%Y-%m-%dT%H:%M:%SZ)
# /proc, /sys and /dev are provided by the container runtime: keep the empty
# folders, not what debootstrap put in /dev.
tar --numeric-owner --xattrs -C "$rootfs" \
    --exclude=./proc/* --exclude=./sys/* --exclude=./dev/* -cf - . \
    | docker import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["bash"]' \
        --change "LABEL org.opencontainers.image.title=bimrl-debian-base org.opencontainers.image.description=\"Debian $suite minbase, slimmed, built by deploy/base-image/build-base.sh\" org.opencontainers.image.created=$created" \
        - "$tag" >/dev/null

size_bytes=$(docker image inspect --format '{{.Size}}' "$tag")
say "built $tag: $((size_bytes / 1000 / 1000)) MB in $(($(date +%s) - start)) s"
