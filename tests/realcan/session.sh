#!/usr/bin/env bash
# The workload of the real-CAN tests: everything that has to run on the real Linux CAN
# stack, done in one go because each VM boot is expensive. Runs inside the VM that
# tools/realcan/vm-run.sh boots, or natively on a host that has vcan0 and vcan1
# (pytest --realcan-native). The analysis is done by the tests afterwards, on the host, from
# what this leaves in OUT:
#
#   candump.log                candump -L any over both buses during the socketcan run,
#                              between a start and an end marker frame on each bus
#   socketcan/, loopback/      the two `dcmg up` run folders (same gains, same scenario)
#   filters/rcvlist_*          the kernel's receive lists while the socketcan run ticks
#   missing.{out,err}          `dcmg up` on a socketcan channel that does not exist
#   deploy/                    two nodes booted without gains, `dcmg deploy` to them (ISO-TP
#                              and UDS with security access: a wrong secret, then the right
#                              one) and `dcmg nodes`; flash<N>.json is what each node stored
#   compose/                   the project folder the host prepared, after the compose
#                              services' own commands ran in it (tests/realcan/compose_run.py)
#   steps.tsv                  step, exit status, wall seconds, start and end (epoch s)
#
#   session.sh OUT GAINS SCENARIO
set -uo pipefail

OUT="$1" GAINS="$2" SCENARIO="$3"
# The marker frames that bracket the capture: an ID the DBC does not define, so they can
# never be mistaken for the microgrid's own traffic. The tests strip exactly these.
MARK_ID=7FF
START_DATA=4443414E53545254 # "DCANSTRT"
END_DATA=4443414E454E4420   # "DCANEND "
WAIT_S=600                  # a bounded deadline for every wait: Python starts slowly here
# Both runs without the rerun recording and the plot: neither is compared, and under
# emulation the nodes' recordings and matplotlib cost about a minute per run.
UP_OPTS=(--gains "$GAINS" --scenario "$SCENARIO" --no-recording --no-plot)

# numba's kernels were compiled on the host for a generic x86-64 into this folder; the
# same CPU name here makes them valid, so no process compiles under emulation.
export NUMBA_CACHE_DIR="$OUT/numba" NUMBA_CPU_NAME=generic
export MPLBACKEND=Agg MPLCONFIGDIR="$OUT/mpl" # the guest's home is read-only
export DCMG_NO_VIEWER=1

# Progress goes to fd 3, the session's own output, even while a step's output is redirected.
say() { printf 'realcan session: %s\n' "$*" >&3; }

timed() {
    # timed NAME COMMAND...: runs COMMAND, appends "NAME status seconds start end" to
    # steps.tsv (start and end as epoch seconds, the clock candump's timestamps use).
    local name="$1" start=$SECONDS began status
    shift
    say "step $name: $*"
    began=$(date +%s.%N)
    "$@"
    status=$?
    printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$status" "$((SECONDS - start))" "$began" "$(date +%s.%N)" \
        >>"$OUT/steps.tsv"
    say "step $name: status $status after $((SECONDS - start)) s"
    return "$status"
}

wait_for() {
    # wait_for WHAT COMMAND...: polls COMMAND until it succeeds, at most WAIT_S seconds,
    # every POLL_S seconds (each poll costs a process start, slow under emulation).
    local what="$1" deadline=$((SECONDS + WAIT_S))
    shift
    until "$@"; do
        if [ "$SECONDS" -ge "$deadline" ]; then
            say "gave up waiting for $what after ${WAIT_S}s"
            return 1
        fi
        sleep "${POLL_S:-0.2}"
    done
}

marker_seen() {
    # marker_seen DATA: the marker frame is in candump.log on both buses.
    grep -q "vcan0 $MARK_ID#$1" "$OUT/candump.log" && grep -q "vcan1 $MARK_ID#$1" "$OUT/candump.log"
}

send_markers() {
    cansend vcan0 "$MARK_ID#$1" && cansend vcan1 "$MARK_ID#$1"
}

start_capture() {
    # Line-buffered, so a marker is in the file as soon as candump has read it; a large
    # receive buffer and -d, so a capture that could not keep up says so (DROPCOUNT lines).
    stdbuf -oL candump -L -d -r 8388608 any >"$OUT/candump.log" 2>"$OUT/candump.err" 3>&- &
    CANDUMP_PID=$!
    # A marker that came back proves the capture is listening on both buses.
    wait_for "candump to listen on vcan0 and vcan1" bash -c \
        "cansend vcan0 $MARK_ID#$START_DATA; cansend vcan1 $MARK_ID#$START_DATA; sleep 0.5; \
         grep -q 'vcan0 $MARK_ID#$START_DATA' '$OUT/candump.log' && \
         grep -q 'vcan1 $MARK_ID#$START_DATA' '$OUT/candump.log'"
}

stop_capture() {
    # Frames are queued to candump in bus order, so once the end markers are in the file
    # every frame of the run is too; only then is candump stopped.
    send_markers "$END_DATA"
    wait_for "candump to read the end markers" marker_seen "$END_DATA"
    local status=$?
    kill -TERM "$CANDUMP_PID" && wait "$CANDUMP_PID"
    return "$status"
}

snapshot_filters() {
    # The acceptance filters the nodes and the plant programmed, as the kernel holds them,
    # taken once the plant ticks (its first PlantSync frame), which it does only after
    # every node has reported; plant.json appears only when the run is over.
    local run="$OUT/socketcan"
    # Start-up under emulation can take far longer than WAIT_S; run_socketcan ends this
    # watcher when `dcmg up` is over, so the long deadline never holds the session up.
    WAIT_S=$((WAIT_S * 10)) POLL_S=2 wait_for "the plant's first PlantSync frame" \
        grep -q 'vcan0 080#' "$OUT/candump.log" || return 1
    mkdir -p "$OUT/filters"
    [ -e "$run/plant.json" ] && echo "plant.json existed already" >"$OUT/filters/late"
    for f in /proc/net/can/rcvlist_*; do
        cat "$f" >"$OUT/filters/$(basename "$f")"
    done
    say "kernel receive lists saved"
}

run_socketcan() {
    start_capture || return 1
    snapshot_filters &
    local snap=$!
    # DCMG_REALCAN_IMPORTTIME=1: every process of this run logs its imports (python
    # -X importtime) into its own log in the run folder (socketcan.err for `dcmg up`).
    PYTHONPROFILEIMPORTTIME="${DCMG_REALCAN_IMPORTTIME:-}" timed socketcan dcmg up "${UP_OPTS[@]}" --interface socketcan \
        --channel vcan1 --hil-channel vcan0 --out "$OUT/socketcan" \
        >"$OUT/socketcan.out" 2>"$OUT/socketcan.err"
    local status=$?
    kill "$snap" 2>/dev/null
    wait "$snap" || say "no snapshot of the kernel's receive lists"
    stop_capture || return 1
    return "$status"
}

booted_or_dead() {
    # booted_or_dead N PID: node N's boot line is out, or the node is gone (then the wait
    # ends at once instead of polling out its deadline).
    grep -q WAITING_FOR_GAINS "$OUT/deploy/node$1.out" || ! kill -0 "$2" 2>/dev/null
}

run_deploy() {
    # Nodes with an empty flash on the real stack; everything the tester does goes through
    # the kernel's vcan1, ISO-TP in user space over python-can's socketcan bus.
    local dir="$OUT/deploy" bus=(--interface socketcan --channel vcan1) pids=() i status=0
    mkdir -p "$dir"
    for i in 1 2; do
        dcmg node --id "$i" --gains "$dir/flash$i.json" --secret-file "$OUT/secret" "${bus[@]}" \
            --hil-channel vcan0 >"$dir/node$i.out" 2>"$dir/node$i.err" 3>&- &
        pids+=($!)
    done
    for i in 1 2; do
        wait_for "node $i to wait for gains" booted_or_dead "$i" "${pids[$((i - 1))]}"
        grep -q WAITING_FOR_GAINS "$dir/node$i.out" \
            || { say "node $i did not boot: $(tail -n 3 "$dir/node$i.err")"; status=1; }
    done
    # Expected to fail: a wrong secret is refused by security access (NRC 0x35), nothing stored.
    timed deploy-wrong-secret dcmg deploy "$GAINS/node2.json" --secret-file "$OUT/wrong-secret" "${bus[@]}" \
        >"$dir/wrong.out" 2>"$dir/wrong.err"
    timed deploy dcmg deploy "$GAINS" --node 1 --node 2 --secret-file "$OUT/secret" "${bus[@]}" \
        >"$dir/deploy.out" 2>"$dir/deploy.err" || status=1
    timed nodes dcmg nodes --listen 2 --secret-file "$OUT/secret" "${bus[@]}" \
        >"$dir/nodes.out" 2>"$dir/nodes.err" || status=1
    kill -TERM "${pids[@]}" 2>/dev/null
    for i in "${!pids[@]}"; do
        wait "${pids[$i]}"
        printf '%s\n' "$?" >"$dir/node$((i + 1)).status"
    done
    return "$status"
}

stop_leftovers() {
    # Whatever this session started in the background and is still running (a capture or
    # nodes left by a failed step): ended, so no process outlives the session.
    local left
    left=$(jobs -pr)
    [ -z "$left" ] || kill -TERM $left 2>/dev/null
}

main() {
    exec 3>&1
    trap stop_leftovers EXIT
    mkdir -p "$OUT" "$MPLCONFIGDIR" || exit 1
    : >"$OUT/steps.tsv"
    touch "$OUT/session-start"
    local start=$SECONDS failed=0 began
    began=$(date +%s.%N)
    run_socketcan || failed=1
    timed loopback dcmg up "${UP_OPTS[@]}" --out "$OUT/loopback" \
        >"$OUT/loopback.out" 2>"$OUT/loopback.err" || failed=1
    # Expected to fail: the tests check it fails the right way (error: and status 2).
    timed missing-channel dcmg up "${UP_OPTS[@]}" --interface socketcan \
        --channel vcan9 --hil-channel vcan0 --out "$OUT/missing" >"$OUT/missing.out" 2>"$OUT/missing.err"
    run_deploy || failed=1
    timed compose python -m tests.realcan.compose_run "$OUT/compose" >"$OUT/compose.out" 2>"$OUT/compose.err" \
        || failed=1
    printf '%s\t%s\t%s\t%s\t%s\n' total "$failed" "$((SECONDS - start))" "$began" "$(date +%s.%N)" \
        >>"$OUT/steps.tsv"
    # Anything numba wrote here was compiled under emulation: the host's warm-up missed it.
    say "numba cache files written in this session: $(find "$OUT/numba" -newer "$OUT/session-start" -type f 2>/dev/null | wc -l)"
    say "done after $((SECONDS - start)) s"
    return "$failed"
}

main "$@"
