#!/usr/bin/env bash
# Stages prebuilt release binaries plus exactly the shared libraries they load
# from the PyTorch wheel into deploy/docker/stage/<variant>/, the build context
# of deploy/docker/Dockerfile.
#
# Why: images cannot compile Rust (no toolchain can be pulled into Docker here),
# so the Dockerfile only copies files. The binaries link libtorch from the
# project venv (.venv-torch, PyTorch 2.15.0 wheel) through an absolute rpath to
# the build machine's torch/lib; this script
#   - copies bin/<name> for each binary and strips its debug info (function
#     names stay, for backtraces);
#   - computes the libraries with `ldd` and copies only those that resolve into
#     the venv's torch/lib or nvidia/*/lib, flat, into lib/ (system libraries
#     such as libc and libstdc++ come from the Debian 12 base image), and
#     strips their symbol tables (libtorch_cpu.so: 448 -> 357 MB);
#   - rewrites the binaries' rpath to $ORIGIN/../lib with patchelf (an old-style
#     DT_RPATH, as the build scripts use, so that it also applies to the
#     libraries' own dependencies and dlopen calls), so no LD_LIBRARY_PATH is
#     needed in the image;
#   - checks with ldd that the staged binaries resolve every library inside the
#     staging folder or the system, and none in the venv.
#
# Variants (--variant):
#   cpu   (default) what ldd reports. With the CUDA build of the wheel that is
#         still libtorch_cpu + libc10 + libgomp + libcudart + libcupti
#         (libtorch_cpu itself links the last two, ~7 MB): 351 MiB in all.
#   cuda  for `learner --device cuda`: additionally libtorch_cuda and its ldd
#         closure (cuBLAS, cuDNN, NCCL, cuFFT, cuSPARSE, ...: 3.4 GiB), plus
#         the libraries that libtorch/cuDNN/NVRTC dlopen at run time, which ldd
#         cannot see. Requires a binary that really links libtorch_cuda: tch's
#         build leaves it out when the linker's --as-needed drops it (then
#         `--device cuda` cannot work), and this script fails loudly if so.
#         Builds on a machine with an NVIDIA driver link it by themselves;
#         elsewhere build with `BIMRL_LINK_CUDA=1 cargo build --release -p learner`
#         (common/build_rpath.rs).
#
# Usage: deploy/docker/stage.sh [--variant cpu|cuda] [--bin NAME|PATH]...
#                               [--out DIR] [--no-strip]
#   --bin NAME   stage $CARGO_TARGET_DIR/release/NAME (repeatable; a value
#                containing '/' is taken as a path). Default: learner and
#                actor for cpu, learner alone for cuda.
#   --out DIR    staging folder (default deploy/docker/stage/<variant>; it is
#                emptied first)
#   --no-strip   keep debug info in the binaries and symbol tables in the libs
# Needs: patchelf and binutils (installed from Debian's packages if missing),
# and the project venv (scripts/setup.sh).
set -euo pipefail

say() { printf '[stage] %s\n' "$*"; }
die() { printf '[stage] error: %s\n' "$*" >&2; exit 1; }

docker_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo_root=$(cd "$docker_dir/../.." && pwd)
# LIBTORCH (torch/ in the venv's site-packages) and CARGO_TARGET_DIR.
# shellcheck source=scripts/env.sh
source "$repo_root/scripts/env.sh"

variant=cpu
bins=()
out_dir=""
strip=1
while (($#)); do
    case $1 in
        --variant) variant=${2:?--variant needs cpu or cuda}; shift ;;
        --bin) bins+=("${2:?--bin needs a name or path}"); shift ;;
        --out) out_dir=${2:?--out needs a folder}; shift ;;
        --no-strip) strip=0 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument: $1 (see --help)" ;;
    esac
    shift
done
[[ $variant == cpu || $variant == cuda ]] || die "--variant must be cpu or cuda, not $variant"
# Actors never use a GPU, so the CUDA staging holds only the learner.
if ((${#bins[@]} == 0)); then
    if [[ $variant == cuda ]]; then bins=(learner); else bins=(learner actor); fi
fi
out_dir=${out_dir:-$docker_dir/stage/$variant}

for tool in patchelf strip ldd readelf; do
    if ! command -v "$tool" >/dev/null; then
        say "installing patchelf and binutils from Debian's packages"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq patchelf binutils >/dev/null \
            || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq patchelf binutils >/dev/null; }
        break
    fi
done

[[ -f $LIBTORCH/lib/libtorch_cpu.so ]] || die "no libtorch in $LIBTORCH: run scripts/setup.sh first"
# Libraries under this folder are the wheel's (torch/lib, nvidia/*/lib) and
# get staged; everything else ldd finds must be in the base image.
site_packages=$(realpath "$LIBTORCH/..")

bin_paths=()
for bin in "${bins[@]}"; do
    [[ $bin == */* ]] || bin=$CARGO_TARGET_DIR/release/$bin
    [[ -x $bin ]] || die "$bin does not exist: build it first (cargo build --release)"
    bin_paths+=("$(realpath "$bin")")
done

# Every wheel library folder, as the flat lib/ of the image will offer them:
# for ldd on the wheel's own libraries, some of which find their siblings only
# through relative rpaths into folders this layout does not have.
wheel_lib_path=$(find "$site_packages/torch/lib" "$site_packages"/nvidia/*/lib -maxdepth 0 -type d 2>/dev/null | paste -sd:)

# The NVIDIA driver's own libraries (libcuda, libnvidia-*): some cuDNN
# libraries link libcuda directly. They must match the host's kernel driver,
# so the NVIDIA container runtime mounts them into GPU containers; they are
# never staged, and their absence here is expected.
driver_libs='^[[:space:]]*(libcuda\.so|libnvidia-)'

# Lines of an ldd listing that did not resolve, driver libraries aside.
unresolved() { grep 'not found' <<<"$1" | grep -Ev "$driver_libs" || true; }

# Prints "NAME PATH" for every library that `ldd FILE...` resolves into the
# wheel; dies on any library that does not resolve at all.
wheel_deps() {
    local listing missing
    listing=$(LD_LIBRARY_PATH=$wheel_lib_path ldd "$@") || die "ldd failed on $*"
    missing=$(unresolved "$listing")
    if [[ -n $missing ]]; then
        echo "$missing" >&2
        die "unresolved libraries for $*"
    fi
    awk '$2 == "=>" && $3 ~ /^\// { print $1, $3 }' <<<"$listing" | while read -r name path; do
        path=$(realpath "$path")
        if [[ $path == "$site_packages"/* ]]; then echo "$name $path"; fi
    done | sort -u
}

# The set of libraries to stage, as "NAME PATH" lines.
deps=$(wheel_deps "${bin_paths[@]}")

if [[ $variant == cuda ]]; then
    for bin in "${bin_paths[@]}"; do
        # The binary must load libtorch_cuda at start-up, because nothing
        # dlopens it later: libtorch has a CUDA backend only if libtorch_cuda
        # registered itself while loading.
        if ! readelf -d "$bin" | grep -q 'NEEDED.*\[libtorch_cuda\.so\]'; then
            die "$bin does not link libtorch_cuda.so (the linker dropped it as unused), so --device cuda cannot work.
    Link it unconditionally, e.g. in the crate's build.rs:
        println!(\"cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed\");
    (tch-rs issue #980 describes the same symptom)."
        fi
    done
    # Loaded with dlopen, invisible to ldd: cuDNN 9's sub-libraries, NVRTC's
    # builtins, libtorch's lazily loaded CUDA linear algebra and NVRTC shim.
    # Their own dependencies are resolved with ldd below.
    shopt -s nullglob
    dlopened=(
        "$site_packages"/torch/lib/libtorch_cuda_linalg.so
        "$site_packages"/torch/lib/libcaffe2_nvrtc.so
        "$site_packages"/nvidia/cudnn/lib/libcudnn_*.so.*
        "$site_packages"/nvidia/cu*/lib/libnvrtc-builtins.so.*
    )
    shopt -u nullglob
    for lib in "${dlopened[@]}"; do
        deps+=$'\n'"$(basename "$lib") $(realpath "$lib")"
    done
    deps+=$'\n'$(wheel_deps "${dlopened[@]}")
    deps=$(sort -u <<<"$deps" | sed '/^$/d')
fi

say "staging ${#bin_paths[@]} binaries and $(wc -l <<<"$deps") libraries ($variant) into $out_dir"
rm -rf "$out_dir"
mkdir -p "$out_dir/bin" "$out_dir/lib"

while read -r name path; do
    cp -L "$path" "$out_dir/lib/$name"
    chmod 0644 "$out_dir/lib/$name"
    # Symbol tables only: the dynamic symbols that linking and dladdr use stay.
    if ((strip)); then strip --strip-unneeded "$out_dir/lib/$name"; fi
    printf '%s\t%s\t%s\n' "$name" "$(stat -c %s "$out_dir/lib/$name")" "${path#"$site_packages"/}"
done <<<"$deps" >"$out_dir/libs.tsv"

for bin in "${bin_paths[@]}"; do
    target=$out_dir/bin/$(basename "$bin")
    cp "$bin" "$target"
    chmod 0755 "$target"
    if ((strip)); then strip --strip-debug "$target"; fi
    # shellcheck disable=SC2016 # $ORIGIN is for the dynamic loader, not the shell
    patchelf --force-rpath --set-rpath '$ORIGIN/../lib' "$target"
done

# Check: with no LD_LIBRARY_PATH, the binaries resolve every wheel library
# inside the staging folder and nothing in the venv. The staged libraries are
# checked too, as a dlopen from a binary would see them (the binary's rpath
# is the lib/ folder), which covers the dlopened ones ldd never sees.
check_resolved() {  # WHAT LDD-LISTING
    local missing
    missing=$(unresolved "$2")
    if [[ -n $missing ]]; then
        echo "$missing" >&2
        die "$1 has unresolved libraries after staging"
    fi
    if grep -qF "$site_packages" <<<"$2"; then
        die "$1 still loads libraries from $site_packages"
    fi
}
# Names of the libraries in an ldd listing that resolve outside lib/.
outside_stage() {
    awk '$2 == "=>" && $3 ~ /^\// { print $1, $3 }' <<<"$1" | while read -r name path; do
        if [[ $(realpath "$path") != "$out_dir"/lib/* ]]; then echo "$name"; fi
    done
}
system_libs=""
for target in "$out_dir"/bin/*; do
    listing=$(env -u LD_LIBRARY_PATH ldd "$target")
    check_resolved "$target" "$listing"
    system_libs+=$(outside_stage "$listing")$'\n'
    say "$(basename "$target"): rpath $(patchelf --print-rpath "$target")"
done
for lib in "$out_dir"/lib/*; do
    listing=$(LD_LIBRARY_PATH=$out_dir/lib ldd "$lib")
    check_resolved "$lib" "$listing"
    system_libs+=$(outside_stage "$listing")$'\n'
done
# What the base image must provide; in Debian 12 these come from libc6,
# libstdc++6, libgcc-s1 (and zlib1g for cuDNN), all in every bookworm image.
say "from the base image: $(sort -u <<<"$system_libs" | sed '/^$/d' | tr '\n' ' ')"

{
    echo "variant=$variant"
    echo "torch=$BIMRL_TORCH_VERSION"
    echo "staged_at=$(date -u +%Y-%m-%dT%H:%M:%SZ)"
    for bin in "${bin_paths[@]}"; do echo "bin=$bin"; done
} >"$out_dir/STAGE_INFO"

say "libraries: $(du -sh "$out_dir/lib" | cut -f1), binaries: $(du -sh "$out_dir/bin" | cut -f1) (list: $out_dir/libs.tsv)"
say "next: docker build -f deploy/docker/Dockerfile --target learner -t bimrl/learner:TAG $out_dir"
