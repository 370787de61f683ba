#!/usr/bin/env bash
# End-to-end test of deploy/compose.yaml on this machine's Docker engine:
#   1. builds the local base image if missing, stages the release binaries
#      (docker/stage.sh, only when they are newer than the staging), builds
#      the three images (learner, actor, prometheus) through compose with a
#      test-only tag; checks the Prometheus config and rules with the image's
#      promtool (`check config`, `check rules`, and the rule unit tests in
#      prometheus/rules-test.yaml);
#   2. starts the learner + 2 actors + Prometheus with a tiny config (rl2 on
#      MiniGrid-Empty-5x5-v0, 4 tasks per update) and waits until
#      bimrl_policy_version >= 3 on the metrics endpoint (127.0.0.1 only);
#      then asks Prometheus's HTTP API (127.0.0.1 only): the learner target is
#      up at the test's scrape interval, bimrl_frames_total rises between two
#      queries, every recording rule of k8s/base/prometheus-rules.yaml yields
#      a finite value (frames/s > 0),
#      every rule evaluates without error and no alert fires;
#   3. kills one actor container: bimrl_actors_connected must drop to 1 while
#      the version keeps rising; starts it again: the gauge must return to 2;
#   4. stops the learner (SIGTERM -> final checkpoint, exit 0): Prometheus
#      must see its target down; starts it again: it must log that it resumed
#      and report a version >= the one before, with both actors reconnected
#      and the target up again;
#   5. tears everything down (`down -v`, test images, temp files) from an EXIT
#      trap, so also on failure or timeout.
# The only traffic leaving the machine is the prometheus image's build, which
# installs Debian's `prometheus` package from the Debian mirrors (as
# base-image/build-base.sh does); everything else goes to the containers and
# 127.0.0.1. Exits 0 with a SKIP line when no Docker engine is reachable.
#
# Usage: deploy/test-compose.sh [--keep]     (--keep: leave containers, volume
#                                              and images for inspection)
# Environment: TEST_TIMEOUT (overall seconds, default 600), WAIT_TIMEOUT (per
#              wait, default 120), SCRAPE_INTERVAL (Prometheus's scrape and
#              rule-evaluation interval, default 2s), BIMRL_BASE_IMAGE (default
#              bimrl/debian-base:bookworm, built by base-image/build-base.sh).
# Needs: the release binaries (cargo build --release -p learner -p actor),
#        docker, `docker compose` or docker-compose 1.29, curl.
set -euo pipefail

deploy_dir=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo_root=$(cd "$deploy_dir/.." && pwd)
started_at=$(date +%s)
total_timeout=${TEST_TIMEOUT:-600}
wait_timeout=${WAIT_TIMEOUT:-120}
keep=0
[[ ${1:-} == --keep ]] && keep=1

say() { printf '[test-compose %3ds] %s\n' "$(($(date +%s) - started_at))" "$*"; }
pass() { say "PASS: $*"; }
fail() {
    say "FAIL: $*"
    exit 1
}

# --- preconditions ----------------------------------------------------------
if ! command -v docker >/dev/null || ! docker info >/dev/null 2>&1; then
    say "SKIP: no reachable Docker engine (docker info failed); nothing tested"
    exit 0
fi
if docker compose version >/dev/null 2>&1; then
    compose_cmd=(docker compose)
elif command -v docker-compose >/dev/null; then
    compose_cmd=(docker-compose)
else
    say "SKIP: neither 'docker compose' nor docker-compose is installed; nothing tested"
    exit 0
fi
command -v curl >/dev/null || fail "curl is needed to read the metrics endpoint and Prometheus's API"
command -v python3 >/dev/null || fail "python3 is needed to pick free ports and read Prometheus's JSON"
# shellcheck source=/dev/null
source "$repo_root/scripts/env.sh"
for bin in learner actor; do
    [[ -x $CARGO_TARGET_DIR/release/$bin ]] ||
        fail "$CARGO_TARGET_DIR/release/$bin missing: cargo build --release -p learner -p actor"
done

# --- test identity: nothing here collides with a real compose project -------
id="ct$$"
project="bimrl-$id"
tmp=$(mktemp -d /tmp/bimrl-compose-test.XXXXXX)
chmod 755 "$tmp"
# Two free ports at once, so that they differ.
read -r metrics_port prometheus_port < <(python3 -c '
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))')
scrape_interval=${SCRAPE_INTERVAL:-2s}

export BIMRL_BASE_IMAGE=${BIMRL_BASE_IMAGE:-bimrl/debian-base:bookworm}
export BIMRL_IMAGE_TAG=$id
export BIMRL_ENV_FILE=$tmp/compose.env
export BIMRL_CONFIG=$tmp/bimrl-test.toml
export BIMRL_METRICS_PORT=$metrics_port
export BIMRL_NUM_ENVS=4
export BIMRL_ACTOR_THREADS=1
export BIMRL_HEALTH_INTERVAL=2s
export BIMRL_PROMETHEUS_PORT=$prometheus_port
export BIMRL_SCRAPE_INTERVAL=$scrape_interval
compose() { "${compose_cmd[@]}" -p "$project" -f "$deploy_dir/compose.yaml" "$@"; }

printf 'BIMRL_AUTH_TOKEN=%s\n' "$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')" >"$BIMRL_ENV_FILE"
chmod 600 "$BIMRL_ENV_FILE"
# Tiny and fast: a policy version every few seconds on 2 cores; no evaluation
# to speak of; a budget far beyond the test so the learner never finishes.
cat >"$BIMRL_CONFIG" <<'EOF'
[run]
variant = "rl2"
env_id = "MiniGrid-Empty-5x5-v0"
total_frames = 1_000_000_000
[sampler]
num_envs = 4
tasks_per_update = 4
update_budget = "tasks"
[eval]
every_updates = 1_000_000
tasks = 1
EOF
chmod 644 "$BIMRL_CONFIG"

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    [[ -n ${watchdog:-} ]] && kill "$watchdog" 2>/dev/null
    if ((rc != 0)); then
        say "--- last log lines (learner, actors) ---"
        compose logs --no-color --tail=30 2>&1 | sed 's/^/    /' || true
    fi
    if ((keep)); then
        say "--keep: left project $project (compose -p $project -f deploy/compose.yaml down -v --rmi all), files in $tmp"
    else
        say "tearing down project $project"
        compose down -v --remove-orphans --rmi all >/dev/null 2>&1 ||
            say "warning: compose down failed; check: docker ps -a --filter label=com.docker.compose.project=$project"
        # Whatever compose left (an image it did not know about, the network).
        docker image rm "bimrl/learner:$id" "bimrl/actor:$id" "bimrl/prometheus:$id" >/dev/null 2>&1 || true
        docker network rm "${project}_default" >/dev/null 2>&1 || true
        docker volume rm "${project}_learner-run" "${project}_prometheus-data" >/dev/null 2>&1 || true
        rm -rf "$tmp"
    fi
    if ((rc == 0)); then
        say "PASS: all checks ($(($(date +%s) - started_at)) s)"
    else
        say "FAIL: exit status $rc after $(($(date +%s) - started_at)) s"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'say "interrupted"; exit 130' INT
trap 'say "FAIL: overall timeout of ${total_timeout}s reached"; exit 124' TERM
# Overall bound: the watchdog TERMs this script (the trap then cleans up).
(
    trap 'kill "$sleeper" 2>/dev/null; exit 0' TERM
    sleep "$total_timeout" &
    sleeper=$!
    wait "$sleeper" && kill -TERM $$
) 2>/dev/null &
watchdog=$!

# --- helpers ----------------------------------------------------------------
metrics() { curl -sf --max-time 3 "http://127.0.0.1:$metrics_port/metrics"; }
# Value of an unlabelled metric, or empty when the endpoint does not answer.
# (awk reads to the end and curl's failures are swallowed: with pipefail an
# early exit or a down endpoint would otherwise abort the script.)
metric() { { metrics 2>/dev/null || true; } | awk -v m="$1" '$1 == m && !seen { printf "%d\n", $2; seen = 1 }'; }
learner_logs() { compose logs --no-color learner 2>&1 || true; }
# wait_for WHAT TIMEOUT COMMAND...: polls COMMAND every second.
wait_for() {
    local what=$1 limit=$2 t0
    shift 2
    t0=$(date +%s)
    say "waiting (up to ${limit}s) for: $what"
    until "$@"; do
        (($(date +%s) - t0 < limit)) || fail "timed out after ${limit}s waiting for: $what"
        sleep 1
    done
    say "  ... after $(($(date +%s) - t0))s: $what"
}
version_at_least() { local v; v=$(metric bimrl_policy_version); [[ -n $v ]] && ((v >= $1)); }
actors_equal() { local a; a=$(metric bimrl_actors_connected); [[ -n $a ]] && ((a == $1)); }
healthy() { [[ $(docker inspect -f '{{.State.Health.Status}}' "$1" 2>/dev/null) == healthy ]]; }
container_running() { [[ $(docker inspect -f '{{.State.Running}}' "$1" 2>/dev/null) == true ]]; }
container_gone() { [[ $(docker inspect -f '{{.State.Running}}' "$1" 2>/dev/null) != true ]]; }

# --- Prometheus's HTTP API (127.0.0.1:$prometheus_port) -----------------------
# Each helper prints nothing when Prometheus does not answer (never aborts).
prom_get() { curl -sf --max-time 3 "http://127.0.0.1:$prometheus_port/api/v1/$1" "${@:2}" 2>/dev/null || true; }
# prom_json PYTHON_EXPR: evaluates the expression on the decoded answer `d`
# read from stdin and prints its value; prints nothing on any error.
prom_json() { python3 -c "import json, math, sys; d = json.load(sys.stdin); print($1)" 2>/dev/null || true; }
# The first sample of an instant query (e.g. "123" or "NaN"), or nothing.
prom_value() {
    prom_get query -G --data-urlencode "query=$1" |
        prom_json 'd["data"]["result"][0]["value"][1] if d["data"]["result"] else ""'
}
# "<health> <scrape interval>" of the bimrl-learner target, e.g. "up 2s".
learner_target() {
    prom_get targets | prom_json '" ".join(next((t["health"], t["discoveredLabels"]["__scrape_interval__"])
        for t in d["data"]["activeTargets"] if t["labels"]["job"] == "bimrl-learner"))'
}
target_health_is() { [[ $(learner_target) == "$1 "* ]]; }
frames_above() { local f; f=$(prom_value bimrl_frames_total); [[ $f =~ ^[0-9]+$ ]] && ((f > $1)); }
# A recording rule's newest value is a finite number (> 0 with "positive").
recorded() {
    local v
    v=$(prom_value "$1")
    [[ -n $v ]] && python3 -c 'import math, sys; v = float(sys.argv[1]); sys.exit(0 if math.isfinite(v) and (v > 0 or sys.argv[2] != "positive") else 1)' "$v" "${2:-}"
}

say "engine: $(docker version -f '{{.Server.Version}}'), compose: ${compose_cmd[*]} ($("${compose_cmd[@]}" version --short 2>/dev/null || echo '?')), project $project, metrics on 127.0.0.1:$metrics_port, Prometheus on 127.0.0.1:$prometheus_port (scrape every $scrape_interval)"

# --- 1. images --------------------------------------------------------------
if [[ $BIMRL_BASE_IMAGE == bimrl/debian-base:* ]] && ! docker image inspect "$BIMRL_BASE_IMAGE" >/dev/null 2>&1; then
    say "building the base image $BIMRL_BASE_IMAGE"
    "$deploy_dir/base-image/build-base.sh" --tag "$BIMRL_BASE_IMAGE"
fi
stage=$deploy_dir/docker/stage/cpu
if [[ ! -f $stage/STAGE_INFO || $CARGO_TARGET_DIR/release/learner -nt $stage/STAGE_INFO ||
    $CARGO_TARGET_DIR/release/actor -nt $stage/STAGE_INFO ]]; then
    say "staging binaries and libraries (docker/stage.sh)"
    "$deploy_dir/docker/stage.sh" | sed 's/^/    /'
else
    say "staging in $stage is newer than the binaries; reusing it"
fi
say "building bimrl/learner:$id and bimrl/actor:$id on $BIMRL_BASE_IMAGE"
compose build >"$tmp/build.log" 2>&1 || { tail -30 "$tmp/build.log"; fail "compose build"; }
pass "images built (bimrl/prometheus:$id: $(grep -o 'prometheus, version [^ ]*' "$tmp/build.log" | head -1))"
compose config -q || fail "compose config"
# promtool inside the image: the config as compose mounts it (it loads the
# rules file too), the rules file, and the rules' unit tests.
promtool_run() { docker run --rm --network none -v "$deploy_dir:/deploy:ro" --entrypoint promtool "bimrl/prometheus:$id" "$@"; }
compose run --rm --no-deps --entrypoint promtool prometheus \
    check config /etc/bimrl/prometheus/prometheus.yml >"$tmp/promtool.log" 2>&1 ||
    { cat "$tmp/promtool.log"; fail "promtool check config (compose's mounts)"; }
promtool_run check rules /deploy/k8s/base/prometheus-rules.yaml >>"$tmp/promtool.log" 2>&1 ||
    { cat "$tmp/promtool.log"; fail "promtool check rules k8s/base/prometheus-rules.yaml"; }
promtool_run test rules /deploy/prometheus/rules-test.yaml >>"$tmp/promtool.log" 2>&1 ||
    { cat "$tmp/promtool.log"; fail "promtool test rules prometheus/rules-test.yaml"; }
pass "promtool: config valid, $(grep -o '[0-9]* rules found' "$tmp/promtool.log" | tail -1), rule unit tests pass"

# --- 2. up: learner + 2 actors ----------------------------------------------
compose up -d --scale actor=2 >"$tmp/up.log" 2>&1 || { cat "$tmp/up.log"; fail "compose up"; }
learner_cid=$(compose ps -q learner)
[[ -n $learner_cid ]] || fail "no learner container"
wait_for "learner healthy (its --health-check probe)" "$wait_timeout" \
    healthy "$learner_cid"
probe=$(docker exec "$learner_cid" /opt/bimrl/bin/learner --health-check http://127.0.0.1:50051) || true
[[ $probe == SERVING ]] || fail "learner --health-check inside the container does not print SERVING"
pass "learner healthy; probe prints SERVING"
wait_for "bimrl_actors_connected == 2" "$wait_timeout" actors_equal 2
wait_for "bimrl_policy_version >= 3" "$wait_timeout" version_at_least 3
pass "training: version $(metric bimrl_policy_version) with 2 actors"

# --- 2b. Prometheus scrapes the learner and evaluates the rules --------------
prometheus_cid=$(compose ps -q prometheus)
[[ -n $prometheus_cid ]] || fail "no prometheus container"
wait_for "prometheus healthy (/-/ready)" "$wait_timeout" healthy "$prometheus_cid"
docker exec "$prometheus_cid" promtool check config /tmp/prometheus.yml >"$tmp/promtool-rendered.log" 2>&1 ||
    { cat "$tmp/promtool-rendered.log"; fail "promtool check config of the config rendered with BIMRL_SCRAPE_INTERVAL"; }
wait_for "Prometheus target bimrl-learner up" "$wait_timeout" target_health_is up
[[ $(learner_target) == "up $scrape_interval" ]] ||
    fail "learner target is '$(learner_target)', expected 'up $scrape_interval' (BIMRL_SCRAPE_INTERVAL)"
pass "Prometheus scrapes learner:9090 every $scrape_interval (target up)"
wait_for "bimrl_frames_total in Prometheus" "$wait_timeout" frames_above -1
frames_first=$(prom_value bimrl_frames_total)
wait_for "bimrl_frames_total in Prometheus above $frames_first" "$wait_timeout" frames_above "$frames_first"
pass "bimrl_frames_total rises in Prometheus: $frames_first -> $(prom_value bimrl_frames_total)"
# Every rule of the one rules file (names read from it, so a new rule is
# checked too).
rules_file=$deploy_dir/k8s/base/prometheus-rules.yaml
mapfile -t records < <(sed -nE 's/^ *- record: *([^ ]+) *$/\1/p' "$rules_file")
n_expected=$(grep -cE '^ *- (record|alert):' "$rules_file")
((${#records[@]} > 0)) || fail "no recording rules found in $rules_file"
wait_for "instance:bimrl_frames:rate1m > 0" "$wait_timeout" recorded instance:bimrl_frames:rate1m positive
for rule in "${records[@]}"; do
    wait_for "$rule finite" "$wait_timeout" recorded "$rule"
done
rules_json=$(prom_get rules)
rule_report=$(prom_json '" ".join(r["name"] + "=" + r["health"] + ("/" + r["state"] if r["type"] == "alerting" else "")
    for g in d["data"]["groups"] for r in g["rules"])' <<<"$rules_json")
n_ok=$(prom_json 'sum(r["health"] == "ok" for g in d["data"]["groups"] for r in g["rules"])' <<<"$rules_json")
n_rules=$(prom_json 'sum(len(g["rules"]) for g in d["data"]["groups"])' <<<"$rules_json")
if [[ -z $n_rules ]] || ((n_rules != n_expected || n_ok != n_expected)); then
    fail "expected $n_expected rules, all health ok; got: ${rule_report:-no answer from /api/v1/rules}"
fi
firing=$(prom_get alerts | prom_json '" ".join(a["labels"]["alertname"] for a in d["data"]["alerts"] if a["state"] == "firing")')
[[ -z $firing ]] || fail "alerts firing on a healthy cluster: $firing"
pass "rules: fps $(prom_value instance:bimrl_frames:rate1m | cut -c1-6)/s, policy lag mean $(prom_value instance:bimrl_policy_lag:mean5m | cut -c1-5) p90 $(prom_value instance:bimrl_policy_lag:p90_5m | cut -c1-5), stale share $(prom_value instance:bimrl_trajectories_stale:ratio5m | cut -c1-5); all $n_rules rules ok, no alert firing"

# --- 3. lose an actor, get it back ------------------------------------------
mapfile -t actors < <(compose ps -q actor)
((${#actors[@]} == 2)) || fail "expected 2 actor containers, found ${#actors[@]}"
victim=${actors[0]}
say "killing actor container ${victim:0:12}"
docker kill "$victim" >/dev/null
wait_for "killed actor container stopped" 30 container_gone "$victim"
wait_for "bimrl_actors_connected == 1" "$wait_timeout" actors_equal 1
v=$(metric bimrl_policy_version)
wait_for "bimrl_policy_version >= $((v + 2)) with one actor" "$wait_timeout" version_at_least $((v + 2))
pass "training continues with one actor (version $(metric bimrl_policy_version), actors_connected 1)"
docker start "$victim" >/dev/null
wait_for "actor container running again" 30 container_running "$victim"
wait_for "bimrl_actors_connected == 2 (rejoined)" "$wait_timeout" actors_equal 2
pass "killed actor rejoined"

# --- 4. learner stop / start: resume from the checkpoint --------------------
v_before=$(metric bimrl_policy_version)
say "stopping the learner at version >= $v_before (SIGTERM -> final checkpoint)"
compose stop learner >/dev/null 2>&1
exit_code=$(docker inspect -f '{{.State.ExitCode}}' "$learner_cid")
((exit_code == 0)) || fail "learner exited with $exit_code after SIGTERM (expected 0 after checkpointing)"
grep -q 'checkpoint written' <<<"$(learner_logs)" ||
    fail "no checkpoint line in the learner's log after SIGTERM"
pass "learner stopped cleanly (exit 0)"
wait_for "Prometheus target bimrl-learner down while the learner is stopped" "$wait_timeout" target_health_is down
compose start learner >/dev/null 2>&1
wait_for "learner healthy again" "$wait_timeout" \
    healthy "$learner_cid"
grep -q 'resumed' <<<"$(learner_logs)" ||
    fail "the restarted learner did not log that it resumed"
wait_for "bimrl_policy_version >= $v_before after the restart" "$wait_timeout" version_at_least "$v_before"
wait_for "bimrl_actors_connected == 2 after the restart" "$wait_timeout" actors_equal 2
wait_for "bimrl_policy_version > $v_before (training on)" "$wait_timeout" version_at_least $((v_before + 1))
wait_for "Prometheus target bimrl-learner up again" "$wait_timeout" target_health_is up
pass "learner resumed: $(grep -o 'resumed from [^ ]* (update [0-9]*, [0-9]* frames)' <<<"$(learner_logs)" | tail -1); version now $(metric bimrl_policy_version)"

# --- report -----------------------------------------------------------------
for image in "bimrl/learner:$id" "bimrl/actor:$id" "bimrl/prometheus:$id" "$BIMRL_BASE_IMAGE"; do
    say "image $image: $(docker image inspect -f '{{.Size}}' "$image" | awk '{ printf "%.0f MB", $1 / 1e6 }')"
done
