#!/usr/bin/env bash
# A real multi-host run on one machine: network namespaces as hosts, veth pairs as cables.
#
#   site A (bridge br-a, 10.77.1.0/24)       WAN (10.77.0.0/30)       site B (bridge br-b, 10.77.2.0/24)
#   router-a 10.77.1.1  ── 10.77.0.1 ─────────────────── 10.77.0.2 ──  router-b 10.77.2.1
#   learner  10.77.1.10                                                 worker w2 10.77.2.12
#   worker w1 10.77.1.11
#
# Hosts of site B reach site A only through the two Zenoh routers (no IP forwarding anywhere).
# Everything runs secured (mTLS + user/password + ACL, one identity per worker) with certificates
# and configs from deploy/make-certs.sh (which renders deploy/zenoh/ through install-configs.sh). Then:
#   1. an undisturbed run;
#   2. the same run again, cutting w2's cable mid-run (ip link set ... down), checking the learner
#      sees w2 leave, bringing the cable back and checking that w2 rejoins and runs rollouts again;
#   3. both curves must equal each other and the in-process reference (`pi2 run`), bit for bit.
# The namespaces (named pi2mh<PID>-*) are the only network state created, and they are deleted on
# any exit. Needs root, iproute2 and openssl. Environment: PI2 (the pi2 command), KEEP=1 keeps the
# work directory, UPDATES/ROLLOUTS/DELAY tune the run.
set -euo pipefail

HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(dirname "$HERE")"
PI2="${PI2:-$ROOT/.venv/bin/pi2}"
TASK="${TASK:-viapoint-kin-10}"
UPDATES="${UPDATES:-50}"
ROLLOUTS="${ROLLOUTS:-10}"
SEED="${SEED:-7}"
DELAY="${DELAY:-0.15}"      # extra seconds per assignment on each worker, so the run lasts long enough
LEASE_MS="${LEASE_MS:-2000}" # Zenoh link lease for this test (production configs: 10000)
DEADLINE="${DEADLINE:-2}"    # learner's smallest per-assignment deadline, s
T="pi2mh$$"
NS=("$T-sw" "$T-ra" "$T-rb" "$T-lr" "$T-w1" "$T-w2")
PIDS=()
WORK="$(mktemp -d /tmp/pi2-multihost.XXXXXX)"

say() { printf '[multihost %s] %s\n' "$(date +%T)" "$*"; }
die() { say "FAIL: $*"; exit 1; }

cleanup() {
    local rc=$?
    for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    for _ in $(seq 50); do
        local alive=0
        for p in "${PIDS[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
        [[ $alive == 0 ]] && break
        sleep 0.1
    done
    for p in "${PIDS[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
    for n in "${NS[@]}"; do
        if ip netns list 2>/dev/null | grep -qw "$n"; then
            for p in $(ip netns pids "$n" 2>/dev/null); do kill -KILL "$p" 2>/dev/null || true; done
            ip netns del "$n" 2>/dev/null || true
        fi
    done
    if [[ "${KEEP:-0}" == 1 || $rc != 0 ]]; then
        say "logs and run directories kept in $WORK"
    else
        rm -rf "$WORK"
    fi
    exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# --- preflight ------------------------------------------------------------------------------------
[[ $(id -u) == 0 ]] || { echo "test-multihost: needs root (ip netns)"; exit 77; }
command -v ip >/dev/null && command -v openssl >/dev/null || { echo "test-multihost: needs iproute2 and openssl"; exit 77; }
[[ -x "$PI2" ]] || { echo "test-multihost: $PI2 not found (make install, or set PI2=)"; exit 77; }
ip netns add "$T-probe" 2>/dev/null || { echo "test-multihost: 'ip netns add' is not permitted here"; exit 77; }
ip netns del "$T-probe"
for c in router worker learner run; do
    "$PI2" "$c" --help >/dev/null 2>&1 || { echo "test-multihost: '$PI2 $c' is missing"; exit 77; }
done

# --- hosts and cables -----------------------------------------------------------------------------
say "namespaces ${NS[*]}; work directory $WORK"
for n in "${NS[@]}"; do ip netns add "$n"; ip -n "$n" link set lo up; done
SW="$T-sw"
for br in br-a br-b; do ip -n "$SW" link add "$br" type bridge; ip -n "$SW" link set "$br" up; done
# cable HOST BRIDGE ADDR: a veth from the switch namespace's bridge to eth0 of HOST
cable() {
    local host="$1" br="$2" addr="$3" end="${1##*-}-${2##*-}"
    ip -n "$SW" link add "$end" type veth peer name eth0 netns "$host"
    ip -n "$SW" link set "$end" master "$br" up
    ip -n "$host" addr add "$addr" dev eth0
    ip -n "$host" link set eth0 up
}
cable "$T-ra" br-a 10.77.1.1/24
cable "$T-lr" br-a 10.77.1.10/24
cable "$T-w1" br-a 10.77.1.11/24
cable "$T-rb" br-b 10.77.2.1/24
cable "$T-w2" br-b 10.77.2.12/24
# the WAN: one veth straight between the two routers
ip -n "$T-ra" link add wan type veth peer name wan netns "$T-rb"
ip -n "$T-ra" addr add 10.77.0.1/30 dev wan; ip -n "$T-ra" link set wan up
ip -n "$T-rb" addr add 10.77.0.2/30 dev wan; ip -n "$T-rb" link set wan up
reach() { # reach NS ADDR: a TCP SYN to a closed port gets "refused" iff ADDR is reachable (no ping here)
    ip netns exec "$1" python3 -c 'import socket, sys
try:
    socket.create_connection((sys.argv[1], 9), timeout=1)
except ConnectionRefusedError:
    sys.exit(0)
except OSError:
    sys.exit(1)' "$2"
}
reach "$T-w2" 10.77.2.1 || die "w2 cannot reach router-b"
reach "$T-w2" 10.77.1.1 && die "w2 reaches site A without a router"
reach "$T-rb" 10.77.0.1 || die "router-b cannot reach router-a"

# --- certificates and configs (exactly what an operator does, see deploy/README.md) ------------------
# one directory per role; the hosts share this file system, so the configs name the files where they are
C="$WORK/certs"
"$HERE/make-certs.sh" "$C" --install-dir "$C" --workers w1,w2 IP:10.77.1.1 IP:10.77.2.1 IP:10.77.0.1 IP:10.77.0.2 >/dev/null
sed -i "s/lease: 10000/lease: $LEASE_MS/" "$C/router/router.json5" "$C/learner/learner.json5" "$C"/workers/*/worker.json5
grep -q "lease: $LEASE_MS" "$C/workers/w2/worker.json5" || die "could not set the lease in the rendered configs"

bg() { # bg NAME NS CMD... : start CMD in namespace NS, log to WORK/NAME.log
    local name="$1" ns="$2"; shift 2
    ip netns exec "$ns" "$@" >"$WORK/$name.log" 2>&1 &
    PIDS+=("$!")
}
wait_log() { # wait_log FILE PATTERN COUNT TIMEOUT
    local t0=$SECONDS
    until [[ $(grep -c -- "$2" "$1" 2>/dev/null || true) -ge $3 ]]; do
        (( SECONDS - t0 < $4 )) || return 1
        sleep 0.1
    done
}

bg router-a "$T-ra" "$PI2" router --config "$C/router/router.json5" --listen tls/10.77.1.1:7447 --listen tls/10.77.0.1:7447
bg router-b "$T-rb" "$PI2" router --config "$C/router/router.json5" --listen tls/10.77.2.1:7447 --connect tls/10.77.0.1:7447
wait_log "$WORK/router-a.log" "listening" 1 20 || die "router-a did not start: $(tail -3 "$WORK/router-a.log")"
wait_log "$WORK/router-b.log" "listening" 1 20 || die "router-b did not start: $(tail -3 "$WORK/router-b.log")"
bg w1 "$T-w1" "$PI2" worker --config "$C/workers/w1/worker.json5" --connect tls/10.77.1.1:7447 --id w1 --tasks "$TASK" --delay "$DELAY"
W1_PID=${PIDS[-1]}  # `ip netns exec` execs the worker: this is its pid
bg w2 "$T-w2" "$PI2" worker --config "$C/workers/w2/worker.json5" --connect tls/10.77.2.1:7447 --id w2 --tasks "$TASK" --delay "$DELAY"

RUN=(--task "$TASK" --updates "$UPDATES" --rollouts "$ROLLOUTS" --seed "$SEED")
learn() { # learn NAME: a learner on the learner host, in the background
    bg "learner-$1" "$T-lr" "$PI2" learner --config "$C/learner/learner.json5" --connect tls/10.77.1.1:7447 \
        "${RUN[@]}" --out "$WORK/$1" --run-id "mh-$1" --deadline "$DEADLINE" --no-progress
    LEARNER=$!
}
wait_learner() {
    wait "$LEARNER" || die "learner $1 failed: $(tail -5 "$WORK/learner-$1.log")"
}
costs() { awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == "cost") c = i; next } { print $c }' "$1"; }

# --- 1. undisturbed --------------------------------------------------------------------------------
t0=$SECONDS
learn calm
wait_log "$WORK/learner-calm.log" "worker w2 joined" 1 30 || die "w2 (site B) never reached the learner (site A)"
wait_learner calm
say "undisturbed run: $UPDATES updates in $((SECONDS - t0)) s; workers: $(tail -n +2 "$WORK/calm/rollouts.csv" | cut -d, -f3 | sort | uniq -c | tr -s ' \n' ' ')"
cut -d, -f3 "$WORK/calm/rollouts.csv" | grep -qx w2 || die "w2 ran no rollouts in the undisturbed run"

# --- 2. cut w2's cable mid-run, bring it back ---------------------------------------------------------
t0=$SECONDS
learn cut
wait_log "$WORK/learner-cut.log" "worker w2 joined" 1 30 || die "w2 did not join the second run"
t1=$SECONDS
until [[ -f "$WORK/cut/curve.csv" && $(wc -l <"$WORK/cut/curve.csv") -gt $((UPDATES / 5)) ]]; do
    kill -0 "$LEARNER" 2>/dev/null || die "learner cut ended early: $(tail -5 "$WORK/learner-cut.log")"
    (( SECONDS - t1 < 60 )) || die "learner cut made no progress in 60 s"
    sleep 0.1
done
ip -n "$T-w2" link set eth0 down
t_cut=$(date +%s.%N)
say "cut w2's link at update $(($(wc -l <"$WORK/cut/curve.csv") - 2))"
wait_log "$WORK/learner-cut.log" "worker w2 left" 1 20 || die "the learner never noticed w2 leave"
t_left=$(date +%s.%N)
sleep 1
# w1 holds still from here until w2 is back, so the run cannot end before w2 rejoins and works again
# (on a loaded machine the reconnect takes longer than the rest of the run); a ticket w1 holds meanwhile
# passes its deadline and goes to w2 — the curve is the same either way
kill -STOP "$W1_PID"
ip -n "$T-w2" link set eth0 up
t_up=$(date +%s.%N)
say "w2 declared gone after $(echo "$t_left - $t_cut" | bc) s; link back up at update $(($(wc -l <"$WORK/cut/curve.csv") - 2))"
wait_log "$WORK/learner-cut.log" "worker w2 joined" 2 30 || { kill -CONT "$W1_PID"; die "w2 did not rejoin after its link came back"; }
t_join=$(date +%s.%N)
kill -CONT "$W1_PID"
say "w2 rejoined $(echo "$t_join - $t_up" | bc) s after the link came back"
wait_learner cut
say "disturbed run: $UPDATES updates in $((SECONDS - t0)) s; $(grep -o '[0-9]* rollouts reassigned, dropped.*' "$WORK/learner-cut.log" | tail -1)"
# w2 did real work after it came back (rollouts.csv start times are wall-clock seconds)
n_after=$(awk -F, -v t="$t_join" 'NR > 1 && $3 == "w2" && $4 + 0 > t + 0 { n++ } END { print n + 0 }' "$WORK/cut/rollouts.csv")
[[ $n_after -gt 0 ]] || die "w2 rejoined but ran no rollouts afterwards"
say "w2 ran $n_after rollouts after rejoining"

# --- 3. the curves -----------------------------------------------------------------------------------
"$PI2" run "${RUN[@]}" --out "$WORK/inprocess" >"$WORK/inprocess.log" 2>&1 || die "pi2 run failed"
costs "$WORK/calm/curve.csv" >"$WORK/calm.costs"
costs "$WORK/cut/curve.csv" >"$WORK/cut.costs"
costs "$WORK/inprocess/curve.csv" >"$WORK/inprocess.costs"
[[ $(wc -l <"$WORK/calm.costs") == $((UPDATES + 1)) ]] || die "undisturbed curve has $(wc -l <"$WORK/calm.costs") rows"
cmp -s "$WORK/calm.costs" "$WORK/cut.costs" || die "the disturbed curve differs from the undisturbed one"
cmp -s "$WORK/calm.costs" "$WORK/inprocess.costs" || die "the distributed curve differs from the in-process one"
say "PASS: curves identical (undisturbed = link cut = in-process, $((UPDATES + 1)) costs, final $(tail -1 "$WORK/calm.costs"))"
