# Sourced by the scripts that start a learner and actors on loopback (the
# benchmarks, the lag measurement): installs what is missing, builds the
# release binaries, and gives a scratch dir whose processes and files go
# away on exit. Defines: bin, work, pids, port_from.
bash scripts/setup.sh >/dev/null
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
cargo build --release --quiet -p learner -p actor
bin=$CARGO_TARGET_DIR/release
work=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT INT TERM

port_from() {  # waits for RUN_DIR/$2 and prints its port
    for _ in $(seq 1 240); do
        [[ -s $1/$2 ]] && { sed 's/.*://' "$1/$2"; return; }
        sleep 0.25
    done
    echo "no $2 in $1" >&2; exit 1
}
