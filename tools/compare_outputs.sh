#!/usr/bin/env bash
# Are two builds of tacfilm the same program? Runs both on the same inputs and compares what
# they write byte for byte: `infer`'s chunk (CPU and the software adapter), `train`'s gradients,
# batch and checkpoint, `export`'s LeRobot dataset and `import`'s logs of it, `dataset
# info|check`, `replay`'s report, `init`'s checkpoint and `parity --json` (every case's errors).
# A refactor that is only a move must leave every one of them identical.
#
#   bash tools/compare_outputs.sh BEFORE_BINARY AFTER_BINARY [WORKDIR]
#
# The episode logs both read are recorded once, by BEFORE, on the built-in simulated arm (a
# log carries wall-clock stamps, so two recordings are never the same bytes). Prints one line
# per comparison and exits 1 if any differ. Set SKIP_GPU=1 where no adapter (not even lavapipe)
# is installed.
set -euo pipefail

before=$(realpath "$1")
after=$(realpath "$2")
work=${3:-$(mktemp -d)}
mkdir -p "$work"
cd "$(dirname "$0")/.."
root=$(pwd)
fixtures=(film_pre_all film_post_mlp concat_pooled concat_patches cross_attn none_1img film_pre_all_bf16)

# Two episodes of the built-in arm, with touch, on the tiny random policy.
logs="$work/logs"
if [ ! -d "$logs" ]; then
    mkdir -p "$logs"
    for s in 1 2; do
        "$before" -q run --random-weights tiny-tacfilm --device cpu --robot sim --no-realtime \
            --max-seconds 1.5 --seed "$s" --task peg --label success \
            --log "$logs/ep$s.mcap" > /dev/null
    done
fi

observation_args='
import json, sys
ck = sys.argv[1]
e = json.load(open(f"{ck}/expected.json"))
instruction = e["prompt"].removeprefix("In: What action should the robot take to ")
print("--prompt"); print(instruction.removesuffix("?\nOut:"))
for i in e["images"]:
    print("--image"); print(f"{ck}/{i}")
for flag, key in (("--tactile", "tactile"), ("--tactile-prev", "tactile_prev")):
    if e.get(key):
        print(flag); print(f"{ck}/{e[key]}")
if e.get("proprio"):
    print("--proprio"); print(",".join(repr(v) for v in e["proprio"]))
'

# Fresh tiny policies (the sim's 7-dim actions) to train from, made once by BEFORE.
bases="$work/bases"
if [ ! -d "$bases" ]; then
    for f in film concat cross-attn; do
        "$before" -q init --config tiny-tacfilm --fusion "$f" --seed 5 --out "$bases/$f" \
            > /dev/null
    done
fi

# Everything one binary writes, under $work/NAME. Each build tunes and checks its kernels
# afresh in its own cache folder (sharing one would let AFTER reuse BEFORE's verdicts).
outputs() {
    local bin=$1 out=$work/$2
    rm -rf "$out" "$work/cache-$2"
    mkdir -p "$out"
    export TACFILM_CACHE_DIR=$work/cache-$2
    for f in "${fixtures[@]}"; do
        local ck=$root/tests/fixtures/$f
        [ -d "$ck" ] || continue
        # The fixture's own observation (expected.json), one argument per line.
        local inputs=()
        mapfile -t inputs < <(python3 -c "$observation_args" "$ck")
        "$bin" -q infer "$ck" "${inputs[@]}" --device cpu --json > "$out/infer-$f-cpu.json"
        if [ "${SKIP_GPU:-0}" != 1 ]; then
            "$bin" -q infer "$ck" "${inputs[@]}" --device gpu --adapter software --json \
                > "$out/infer-$f-gpu.json"
        fi
    done
    for f in film concat cross-attn; do
        "$bin" -q train "$bases/$f" --data "$logs" --out "$out/train-$f" \
            --device cpu --steps 2 --batch 2 --lora-rank 4 --seed 7 \
            --dump-batch "$out/batch-$f.safetensors" --dump-grads "$out/grads-$f.safetensors" \
            --json > "$out/train-$f.json"
        "$bin" -q replay "$logs/ep1.mcap" "$out/train-$f" --device cpu --touch none --json \
            > "$out/replay-$f.json"
    done
    "$bin" -q export "$logs" --format lerobot --out "$out/lerobot" --json > "$out/export.json"
    "$bin" -q import "$out/lerobot" --out "$out/imported" --json > "$out/import.json"
    "$bin" -q dataset check "$logs" --json > "$out/dataset-check.json"
    "$bin" -q dataset info "$logs" --json > "$out/dataset-info.json"
    "$bin" -q init --config tiny-tacfilm --fusion film --seed 3 --out "$out/init" --json \
        > "$out/init.json"
    if [ "${SKIP_GPU:-0}" != 1 ]; then
        # Every kernel against the CPU reference: the cases, their inputs and their errors.
        "$bin" -q parity --adapter software --json > "$out/parity.json"
    fi
}

outputs "$before" before
outputs "$after" after

# Timings and the output folder's own name are the only things allowed to differ: in JSON the
# fields named in TIMINGS (any depth), in train_log.csv its last column (samples_per_s). The
# normalised copies are written to files first, so a normaliser that fails fails the run
# instead of comparing two empty streams.
normalise() {
    python3 - "$1" "$2" "$work" <<'PY'
import csv, io, json, sys
src, dst, work = sys.argv[1:4]
TIMINGS = {"first_step_ms", "load_ms", "step_ms", "samples_per_s", "seconds", "gpu_ms"}
text = open(src).read()
for side in ("before", "after"):
    text = text.replace(f"{work}/{side}", "OUT")
if src.endswith(".json"):
    def mask(o):
        if isinstance(o, dict):
            return {k: ("T" if k in TIMINGS else mask(v)) for k, v in o.items()}
        if isinstance(o, list):
            return [mask(v) for v in o]
        return o
    text = json.dumps(mask(json.loads(text)), indent=1)
else:
    rows = list(csv.reader(io.StringIO(text)))
    text = "\n".join(",".join(r[:-1]) for r in rows)
open(dst, "w").write(text)
PY
}

status=0
cd "$work/before"
while IFS= read -r f; do
    if [ ! -f "$work/after/$f" ]; then
        echo "missing after: $f"
        status=1
    elif [[ $f == *.json || $f == *train_log.csv ]]; then
        normalise "$f" "$work/norm-before"
        normalise "$work/after/$f" "$work/norm-after"
        if ! cmp -s "$work/norm-before" "$work/norm-after"; then
            echo "DIFFERS: $f"
            status=1
        else
            echo "same (timings and paths aside): $f"
        fi
    elif ! cmp -s "$f" "$work/after/$f"; then
        echo "DIFFERS: $f"
        status=1
    else
        echo "same: $f"
    fi
done < <(find . -type f | sort)
cd "$work/after"
while IFS= read -r f; do
    [ -f "$work/before/$f" ] || { echo "only after: $f"; status=1; }
done < <(find . -type f | sort)
exit $status
