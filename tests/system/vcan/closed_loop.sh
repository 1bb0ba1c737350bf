#!/bin/sh
# Inside the vcan guest: the ECU and the bench as two processes on vcan0, can-utils'
# candump recording, and two malformed frames injected with cansend.
#   closed_loop.sh PYTHON DBC ECU_CONFIG SCENARIO BAD_CRC_FRAME WRONG_DLC_FRAME
# PYTHON is the interpreter that runs the tests (tval installed in its environment).
# Writes into $TVAL_VCAN_OUT: candump.log, ecu.json, ecu.err, run/ (the bench's folder),
# bench.err, injected.txt (the cansend times).
set -u
PY=$1 DBC=$2 CFG=$3 SCEN=$4 BAD_CRC=$5 BAD_DLC=$6
OUT=$TVAL_VCAN_OUT
candump -L vcan0 > "$OUT/candump.log" &
CANDUMP=$!
"$PY" -m tval_ecu --interface socketcan --channel vcan0 --dbc "$DBC" --config "$CFG" \
    > "$OUT/ecu.json" 2> "$OUT/ecu.err" &
ECU=$!
# Wait until candump has seen a frame with ID $1 (from $2), at most 600 s (the ECU
# compiles its kernels under emulation first: about 3 minutes, 2x either way).
wait_for() {
    i=0
    until grep -q " $1#" "$OUT/candump.log" 2>/dev/null; do
        i=$((i + 1)); [ $i -gt 1200 ] && { echo "no $2 frame after 600 s" >&2; exit 3; }
        sleep 0.5
    done
}
# The bench starts once the ECU is on the bus (its TVAL_STATUS, ID 101).
wait_for 101 ECU
"$PY" -m sim_bench.cli run --scenario "$SCEN" --dbc "$DBC" --ecu external --realtime \
    --interface socketcan --channel vcan0 --out "$OUT/run" --no-plots --quiet \
    2> "$OUT/bench.err" &
BENCH=$!
# Inject once the bench's wheel speeds (ID 1A0) are on the bus, and 2 s into its run.
wait_for 1A0 bench
sleep 2
cansend vcan0 "$BAD_CRC" && echo "bad_crc $(date +%s.%N)" >> "$OUT/injected.txt"
sleep 0.5
cansend vcan0 "$BAD_DLC" && echo "wrong_dlc $(date +%s.%N)" >> "$OUT/injected.txt"
wait $BENCH
BENCH_RC=$?
sleep 1
kill -TERM $ECU
wait $ECU
ECU_RC=$?
sleep 0.5
kill -TERM $CANDUMP
wait $CANDUMP 2>/dev/null
echo "bench exit $BENCH_RC, ecu exit $ECU_RC"
[ $BENCH_RC -eq 0 ] && [ $ECU_RC -eq 0 ]
