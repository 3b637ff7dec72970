#!/usr/bin/env bash
# GPU check (issue 14): the CUDA tests and the CUDA benchmarks, one summary table.
#
#     bash benchmarks/gpu_check.sh              # from the repo root; outputs in a mktemp dir
#     OUT=/some/dir bash benchmarks/gpu_check.sh
#
# Steps, each under coreutils `timeout` (worst case 7.5 min in all, ~3 min expected on one H100):
#   1. a CUDA device must exist (else one line on stderr and exit 2, nothing else runs);
#   2. the CUDA tests of tests/*.py (their `skipif(not torch.cuda.is_available(), ...)`
#      node ids), `pytest -q`;
#   3. benchmarks/env_throughput.py --device cuda at 1024, 4096 and 16384 envs;
#   4. benchmarks/train_speed.py --device cuda for ACCEL and TRACED (maze recipe).
# A failed step (error or timeout) does not stop the others; it is marked in the table
# and the script exits 1. Environment knobs: PYTHON (python), GPU_CHECK_UPDATES (4),
# GPU_CHECK_WARMUP (1), GPU_CHECK_SECONDS (1: env_throughput's --seconds).

set -u

PY=${PYTHON:-python}

# --- 1. CUDA first, before anything else ---------------------------------------------
timeout -k 5 30 "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 3)" \
    </dev/null >/dev/null 2>&1
rc=$?
if [ "$rc" -ne 0 ]; then
    case $rc in
        3) why="torch.cuda.is_available() is False" ;;
        124|137) why="the check timed out after 30 s" ;;
        *) why="the check failed with exit status $rc (is torch installed for '$PY'?)" ;;
    esac
    echo "gpu_check: FAILED: no CUDA device found via python -c \"import torch; torch.cuda.is_available()\" ($why); nothing else was run" >&2
    exit 2
fi

cd "$(dirname "$0")/.." || exit 2
export PYTHONUNBUFFERED=1  # a step killed by its timeout still leaves its output so far

if [ -n "${OUT:-}" ]; then
    OUT_DIR=$OUT
    mkdir -p "$OUT_DIR" || exit 2
else
    OUT_DIR=$(mktemp -d -t gpu_check.XXXXXX) || exit 2
fi
UPDATES=${GPU_CHECK_UPDATES:-4}
WARMUP=${GPU_CHECK_WARMUP:-1}
SECONDS_PER=${GPU_CHECK_SECONDS:-1}
echo "gpu_check: outputs in $OUT_DIR"

# --- the machine ----------------------------------------------------------------------
gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -n 1)
[ -n "$gpu" ] || gpu="(nvidia-smi not available)"
torch_info=$(timeout -k 5 30 "$PY" -c "import torch; print(f'torch {torch.__version__} (CUDA {torch.version.cuda})'); print(f'{torch.cuda.get_device_name(0)}, {torch.cuda.device_count()} device(s)')" 2>&1)
cuda_name=$(echo "$torch_info" | tail -n 1)
torch_info=$(echo "$torch_info" | head -n 1)
machine="GPU: $gpu; $torch_info, $cuda_name; $(nproc) CPU cores; $(uname -m); $(date -u '+%Y-%m-%d %H:%M UTC')"
echo "machine: $machine"

ROWS=()      # "check|setting|result" lines of the summary table
FAILED=0
STEP_RC=0    # of the last run_step
STEP_LOG=""  # of the last run_step
STEP_STATUS=""  # of the last run_step: "ok (12 s)", "FAILED: timeout after 40 s", "FAILED: error (exit 1, 3 s)"

# run_step NAME LIMIT_S CMD...: runs CMD under `timeout`, its output to the terminal and to
# $OUT_DIR/NAME.log; sets STEP_RC, STEP_LOG, STEP_STATUS; counts a failure in FAILED.
run_step() {
    local name=$1 limit=$2
    shift 2
    STEP_LOG="$OUT_DIR/$name.log"
    echo
    echo "===== $name (timeout ${limit}s): $*"
    local t0 t1 took
    t0=$(date +%s)
    timeout -k 5 "$limit" "$@" </dev/null 2>&1 | tee "$STEP_LOG"
    STEP_RC=${PIPESTATUS[0]}
    t1=$(date +%s)
    took=$((t1 - t0))
    if [ "$STEP_RC" -eq 0 ]; then
        STEP_STATUS="ok (${took} s)"
    elif { [ "$STEP_RC" -eq 124 ] || [ "$STEP_RC" -eq 137 ]; } && [ "$took" -ge $((limit - 1)) ]; then
        STEP_STATUS="FAILED: timeout after ${limit} s"
        FAILED=$((FAILED + 1))
    else
        STEP_STATUS="FAILED: error (exit $STEP_RC, ${took} s)"
        FAILED=$((FAILED + 1))
    fi
    echo "===== $name: $STEP_STATUS"
}

ROWS+=("CUDA device|\`torch.cuda.is_available()\`|ok: $cuda_name")

# --- 2. the CUDA tests ----------------------------------------------------------------
# node ids of the tests under `skipif(not torch.cuda.is_available(), ...)` (grep -rn cuda tests/*.py)
mapfile -t CUDA_TESTS < <(awk '
    FNR == 1 { armed = 0; cls = "" }
    /^class [A-Za-z_][A-Za-z0-9_]*/ { match($0, /^class [A-Za-z_][A-Za-z0-9_]*/); cls = substr($0, 7, RLENGTH - 6) }
    /skipif\(not torch\.cuda\.is_available\(\)/ { armed = 1; next }
    armed && /^[ \t]*(async )?def test_/ {
        match($0, /test_[A-Za-z0-9_]*/); t = substr($0, RSTART, RLENGTH)
        print FILENAME "::" ($0 ~ /^[ \t]/ && cls != "" ? cls "::" : "") t; armed = 0
    }' tests/*.py)
if [ "${#CUDA_TESTS[@]}" -eq 0 ]; then
    echo "===== pytest_cuda: no CUDA tests found in tests/*.py"
    ROWS+=("pytest CUDA tests|none found in tests/*.py|FAILED: no tests")
    FAILED=$((FAILED + 1))
else
    run_step pytest_cuda 75 "$PY" -m pytest -q -p no:cacheprovider "${CUDA_TESTS[@]}"
    summary=$(grep -E '^=*[ ]*[0-9]+ (passed|failed|error|errors|skipped|deselected)' "$STEP_LOG" | tail -n 1)
    count() { echo "$summary" | grep -oE "[0-9]+ $1" | head -n 1 | grep -oE '^[0-9]+' || echo 0; }
    passed=$(count passed); failed=$(count failed); errors=$(count 'error'); skipped=$(count skipped)
    counts="$passed passed, $failed failed, $errors errors, $skipped skipped of ${#CUDA_TESTS[@]}"
    status=$STEP_STATUS
    if [ "$STEP_RC" -eq 0 ] && [ "$skipped" -gt 0 ]; then  # a skipped CUDA test did not run
        status="FAILED: CUDA tests skipped"
        FAILED=$((FAILED + 1))
    fi
    ROWS+=("pytest CUDA tests|\`pytest -q\` ${#CUDA_TESTS[@]} node ids|$status: $counts")
fi

# --- 3. env throughput on cuda ----------------------------------------------------------
for n in 1024 4096 16384; do
    run_step "env_throughput_$n" 40 "$PY" benchmarks/env_throughput.py --device cuda --num-envs "$n" \
        --seconds "$SECONDS_PER" --repeats 3
    result=$STEP_STATUS
    if [ "$STEP_RC" -eq 0 ]; then
        # | MazeEnv                |     1024 |   2,061,953 |      100.9 |
        row=$(awk -F'|' -v n="$n" '$2 ~ /MazeEnv/ && $3 + 0 == n { gsub(/ /, "", $4); gsub(/ /, "", $5); print $4 " env steps/s (" $5 "x minigrid)" }' "$STEP_LOG" | head -n 1)
        result="$result: ${row:-output not parsed, see $STEP_LOG}"
    fi
    ROWS+=("env_throughput.py|cuda, $n envs, median of 3 x ${SECONDS_PER}s|$result")
done

# --- 4. training speed on cuda: ACCEL and TRACED, one process each ---------------------
for algo in accel traced; do
    limit=100
    [ "$algo" = traced ] && limit=120  # TRACED also starts its ATPL worker process
    run_step "train_speed_$algo" "$limit" "$PY" benchmarks/train_speed.py --device cuda --algos "$algo" \
        --updates "$UPDATES" --warmup "$WARMUP"
    result=$STEP_STATUS
    if [ "$STEP_RC" -eq 0 ]; then
        # | accel | 1.84 (1.00x) | 4,540 |
        row=$(awk -F'|' -v a="$algo" '{ x = $2; gsub(/ /, "", x) } x == a { split($3, s, " "); gsub(/ /, "", $4); print s[1] " s per PPO update, " $4 " env steps/s" }' "$STEP_LOG" | head -n 1)
        result="$result: ${row:-output not parsed, see $STEP_LOG}"
    fi
    ROWS+=("train_speed.py|cuda, $algo, maze paper config, $UPDATES updates after $WARMUP|$result")
done

# --- 5. the summary -----------------------------------------------------------------------
{
    echo "## GPU check"
    echo
    echo "machine: $machine"
    echo
    echo "| check | setting | result |"
    echo "|---|---|---|"
    for r in "${ROWS[@]}"; do
        IFS='|' read -r c s v <<<"$r"
        echo "| $c | $s | $v |"
    done
    echo
    if [ "$FAILED" -eq 0 ]; then
        echo "all steps passed; logs in $OUT_DIR"
    else
        echo "$FAILED step(s) FAILED; logs in $OUT_DIR"
    fi
} >"$OUT_DIR/summary.md"
echo
cat "$OUT_DIR/summary.md"
[ "$FAILED" -eq 0 ] || exit 1
exit 0
