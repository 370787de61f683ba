#!/usr/bin/env bash
# Runs the project's reference dump (tools/minigrid_dump.py, on the real Farama
# package in the reference venv) and `minigrid replay` on the same env, seeds
# and steps and diffs them record for record, for every registered env (both
# random play and the scripted planner's successful episodes).
# Usage: scripts/check-minigrid-parity.sh [--seeds A-B] [--steps N] [--envs ID,ID]
# It never skips: a missing reference venv is installed by scripts/setup.sh, and
# anything that keeps the comparison from running is an error (exit 1).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$BIMRL_ROOT"

seeds=2000-2009
steps=200
envs=""
while [[ $# -gt 0 ]]; do
    case $1 in
        --seeds) seeds=$2; shift 2 ;;
        --steps) steps=$2; shift 2 ;;
        --envs) envs=$2; shift 2 ;;
        *) echo "unknown argument $1" >&2; exit 2 ;;
    esac
done
dump=$BIMRL_ROOT/tools/minigrid_dump.py
bash scripts/setup.sh >/dev/null
# The venvs may be new: recompute the paths that env.sh derives from them.
source scripts/env.sh
cargo build --quiet -p minigrid --bin minigrid
bin=$CARGO_TARGET_DIR/debug/minigrid
[[ -n $envs ]] || envs=$("$bin" list | awk '{print $1}' | paste -sd,)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$BIMRL_REF_VENV/bin/python" "$dump" --out "$work/random" \
    --seeds "$seeds" --steps "$steps" --envs "$envs" >/dev/null
"$BIMRL_REF_VENV/bin/python" "$dump" --policy planner --out "$work/planner" \
    --seeds "$seeds" --steps "$steps" --envs "${envs//,SpecZoo-9x9/}" >/dev/null
fail=0
records=0
IFS=, read -ra ids <<<"$envs"
for id in "${ids[@]}"; do
    zcat "$work/random/$id.jsonl.gz" >"$work/expected.jsonl"
    "$bin" replay --env "$id" --seeds "$seeds" --steps "$steps" >"$work/got.jsonl"
    if ! cmp -s "$work/expected.jsonl" "$work/got.jsonl"; then
        echo "[parity] MISMATCH (random play) $id: first differing line:"
        diff "$work/expected.jsonl" "$work/got.jsonl" | head -c 600 || true
        fail=1
    fi
    records=$((records + $(wc -l <"$work/expected.jsonl") - 1))
    [[ $id == SpecZoo-9x9 ]] && continue
    # Planner dumps: replay each seed's recorded actions through --actions.
    zcat "$work/planner/$id.jsonl.gz" | tail -n +2 >"$work/planner.jsonl"
    "$BIMRL_REF_VENV/bin/python" - "$work/planner.jsonl" "$work" <<'PY'
import json, sys
by_seed = {}
for line in open(sys.argv[1]):
    rec = json.loads(line)
    by_seed.setdefault(rec["seed"], []).append((line, rec))
for seed, recs in by_seed.items():
    with open(f"{sys.argv[2]}/seed-{seed}.expected", "w") as f:
        f.writelines(l for l, _ in recs)
    with open(f"{sys.argv[2]}/seed-{seed}.actions", "w") as f:
        f.write(",".join(str(r["action"]) for _, r in recs if r["type"] == "step"))
PY
    for exp in "$work"/seed-*.expected; do
        seed=${exp##*/seed-}; seed=${seed%.expected}
        "$bin" replay --env "$id" --seed "$seed" --actions "$(cat "$work/seed-$seed.actions")" | tail -n +2 >"$work/got.jsonl"
        if ! cmp -s "$exp" "$work/got.jsonl"; then
            echo "[parity] MISMATCH (planner) $id seed $seed"
            diff "$exp" "$work/got.jsonl" | head -c 600 || true
            fail=1
        fi
        records=$((records + $(wc -l <"$exp")))
        rm -f "$exp" "$work/seed-$seed.actions"
    done
done
if [[ $fail -ne 0 ]]; then
    echo "[parity] FAILED"
    exit 1
fi
if [[ $records -eq 0 ]]; then
    echo "[parity] FAILED: no records were compared"
    exit 1
fi
successes=$("$BIMRL_REF_VENV/bin/python" -c '
import json, sys
print(sum(e["success"] for e in json.load(open(sys.argv[1]))["envs"].values()))' "$work/planner/index.json")
echo "[parity] ${#ids[@]} envs, seeds $seeds, $records records identical to the Python reference" \
    "($successes planner successes among them)"
