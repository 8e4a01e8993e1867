#!/usr/bin/env bash
# The GPU run, sized to a lease: stages in priority order, each given its share of what is left
# of the budget, cut at that share, or skipped (and saying why) when too little is left.
#
#   benches/gpu.sh [--budget SECONDS] [--small] [--no-build]
#
# --budget: the whole run's wall-clock time, the build included (default 420). A stage gets
#   `left × its weight / the weight of the stages still to run`, so time a stage does not use
#   goes to the ones after it.
# --small: every stage on the small built-in policy instead of the 7B one (to try the script on
#   a software adapter; CI runs it on lavapipe with --budget 120).
# --no-build: use the tacfilm binary as it is ($TACFILM, default target/release/tacfilm); the
#   bench stages are skipped when their binaries are not built.
#
# Stages: build; adapter info and the first-run self-check verdicts; parity at real shapes; the
# 7B policy step per fusion mode; `linear` per kernel variant (register-tiled and cooperative
# matrices) with the card's peaks; `linear` at the model's shapes; 7B weights in bf16, q8 and q4
# (memory, action error); one 7B LoRA training step and its memory.
#
# $OUT (default benches/out/) gets each stage's outputs, `results.json` (rewritten after every
# stage, so a run cut off still leaves a complete, parseable file: budget, card, per stage its
# status done|failed|timed_out|skipped, limit, seconds, exit code, reason, files) and
# `summary.md` to paste into benches/RESULTS.md with the card, driver and date.
set -uo pipefail
cd "$(dirname "$0")/.."
budget=420 small=0 build=1
while [ $# -gt 0 ]; do
  case "$1" in
    --budget) budget="$2"; shift 2 ;;
    --small) small=1; shift ;;
    --no-build) build=0; shift ;;
    *) echo "gpu.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
case "$budget" in ''|*[!0-9]*) echo "gpu.sh: --budget takes whole seconds" >&2; exit 2 ;; esac
out="${OUT:-benches/out}"
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
export TACFILM_CACHE_DIR="${TACFILM_CACHE_DIR:-$out/cache}"
bin="${TACFILM:-./target/release/tacfilm}"
start=$(date +%s)
deadline=$((start + budget))
if [ "$small" = 1 ]; then config=small-tacfilm; else config=openvla-7b-sparsh; fi
gpu_name="$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)"
: > "$out/stages.tsv"
log() { echo "== $(date +%T) $*" | tee -a "$out/summary.log"; }

# results.json from stages.tsv (name, weight, limit, seconds, status, exit code, reason, files).
write_results() {
  python3 - "$out" "$budget" "$start" "$config" "${gpu_name:-}" "$1" <<'PY'
import json, sys, time
out, budget, start, config, card, complete = sys.argv[1:]
stages = []
for line in open(f"{out}/stages.tsv"):
    n, w, lim, sec, st, rc, why, files = line.rstrip("\n").split("\t")
    stages.append({"name": n, "weight": int(w), "limit_s": int(lim), "seconds": float(sec),
                   "status": st, "exit_code": None if rc == "" else int(rc),
                   "reason": why or None, "files": [f for f in files.split(",") if f]})
doc = {"budget_s": int(budget), "elapsed_s": round(time.time() - int(start), 1),
       "config": config, "card": card or None, "complete": complete == "1", "stages": stages}
tmp = f"{out}/results.json.tmp"
with open(tmp, "w") as f:
    json.dump(doc, f, indent=1)
import os
os.replace(tmp, f"{out}/results.json")
PY
}

# The stages to run, in priority order, with their weights (their share of the budget).
stages=(build:250 info:20 parity:60 bench:70 variants:50 kernels:20 quant:40 train:50)
weight_left=0
for s in "${stages[@]}"; do weight_left=$((weight_left + ${s#*:})); done
built=1

# stage NAME WEIGHT MIN_SECONDS FILES -- COMMAND...: runs COMMAND under its share, records it.
stage() {
  local name=$1 weight=$2 min=$3 files=$4; shift 5
  local now left limit t0 rc status reason=""
  # Two seconds of the budget stay for the bookkeeping after the last stage. A stage gets at
  # least its minimum while the budget holds it: the earlier stages come first.
  now=$(date +%s); left=$((deadline - now - 2))
  limit=$(( left > 0 ? left * weight / weight_left : 0 ))
  [ "$limit" -lt "$min" ] && limit=$(( min < left ? min : left ))
  weight_left=$((weight_left - weight))
  if [ "$built" = 0 ] && [ "$name" != build ]; then
    status=skipped reason="not built"; rc=""; limit=0
    printf '%s\t%s\t%s\t0\t%s\t\t%s\t\n' "$name" "$weight" "$limit" "$status" "$reason" >> "$out/stages.tsv"
    log "$name: skipped ($reason)"; write_results 0; return
  fi
  if [ "$limit" -lt "$min" ]; then
    reason="$limit s of its share left ($left s of the budget), it needs at least $min s"
    printf '%s\t%s\t%s\t0\tskipped\t\t%s\t\n' "$name" "$weight" "$limit" "$reason" >> "$out/stages.tsv"
    log "$name: skipped ($reason)"; write_results 0; return
  fi
  log "$name (up to $limit s)"
  t0=$(date +%s.%N)
  # A stage runs in its own bash (timeout runs programs, not functions) and process group, so
  # the cut reaches everything it started.
  timeout --kill-after=5 "$limit" bash -c "$*" >> "$out/$name.log" 2>&1; rc=$?
  local secs; secs=$(python3 -c "import time; print(round(time.time() - $t0, 1))")
  case $rc in
    0) status=done ;;
    124|137) status=timed_out reason="cut at its share of $limit s" ;;
    77) status=skipped reason="$(tail -1 "$out/$name.log")" ;;
    *) status=failed reason="exit code $rc (see $name.log)" ;;
  esac
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$name" "$weight" "$limit" "$secs" "$status" "$rc" \
    "$reason" "$files" >> "$out/stages.tsv"
  log "$name: $status in $secs s${reason:+ ($reason)}"
  write_results 0
}

# Stage bodies. Each writes its files into $out and appends its part of summary.md; exit code
# 77 means "skipped", its last output line saying why.
do_build() {
  if [ "$build" = 0 ]; then
    [ -x "$bin" ] || { echo "no $bin and --no-build"; return 1; }
    echo "--no-build: using $bin as it is"; return 0
  fi
  cargo build --release --bin tacfilm --bench kernels --bench linear_variants
}
do_info() {
  {
    echo "# GPU run $(date -u +%Y-%m-%d) ($config, budget $budget s)"
    echo; echo '```'
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>/dev/null || echo "no nvidia-smi"
    "$bin" info | head -8
    echo '```'
  } > "$out/summary.md"
  "$bin" info --json > "$out/info.json" || return 1
  # The first GPU step runs the self-check (every kernel at small shapes, with guard bytes) and
  # the linear tuning; their verdicts land in the cache, copied here.
  "$bin" infer --random-weights tiny-tacfilm --device gpu --json > "$out/first-step.json" || return 1
  cp "$TACFILM_CACHE_DIR"/*.json "$out/" 2>/dev/null || true
  { echo; echo "## Self-check and tuning verdicts"; echo;
    for f in "$TACFILM_CACHE_DIR"/*.json; do [ -f "$f" ] && echo "- $(basename "$f")"; done; } >> "$out/summary.md"
}
do_parity() {
  local args=(--json); [ "$small" = 1 ] || args+=(--real-shapes)
  "$bin" parity "${args[@]}" > "$out/parity.json"; local rc=$?
  python3 - "$out/parity.json" >> "$out/summary.md" <<'PY' || true
import json, sys
r = json.load(open(sys.argv[1]))
print(f"\n## Parity: {'all passed' if r['passed'] else 'FAILURES'} ({len(r['cases'])} cases)\n")
worst = {}
for c in r["cases"]:
    k = (c["op"], c["dtype"])
    w = worst.setdefault(k, [0.0, 0.0, True])
    w[0] = max(w[0], c["nmse"] if c["nmse"] == c["nmse"] else float("inf"))
    w[1] = max(w[1], c["max_abs"] if c["max_abs"] == c["max_abs"] else float("inf"))
    w[2] = w[2] and c["pass"]
print("| op | dtype | worst nmse | worst max_abs | pass |\n|---|---|---:|---:|---|")
for (op, dt), (n, m, p) in sorted(worst.items()):
    print(f"| {op} | {dt} | {n:.2e} | {m:.2e} | {p} |")
PY
  return $rc
}
do_bench() {
  # Each mode is stepped in alternation with a resident vision-only policy: at 7B, two policies
  # (~31 GB of bf16 weights) are on the card at once.
  "$bin" bench --config "$config" --no-cpu --reps "$([ "$small" = 1 ] && echo 1 || echo 5)" --json \
    --markdown "$out/bench.md" > "$out/bench.json"; local rc=$?
  { echo; echo "## Policy step, $config (random weights, 2 images + proprio)"; echo;
    cat "$out/bench.md" 2>/dev/null; } >> "$out/summary.md"
  return $rc
}
bench_binary() {
  # The built bench executable (cargo bench would build it, out of the stage's share).
  ls -t target/release/deps/"$1"-* 2>/dev/null | grep -v '\.d$' | head -1
}
do_variants() {
  local exe; exe=$(bench_binary linear_variants)
  [ -n "$exe" ] || { echo "the linear_variants bench is not built"; return 77; }
  # Peaks in TFLOP/s, dense, boost clock: H100 SXM5 / H200 SXM: FP32 66.9, FP16 (non-tensor)
  # 133.8, FP16 tensor with FP32 accumulate 989.4 (NVIDIA H100/H200 datasheets and the Hopper
  # whitepaper, whose 1979 is with 2:4 sparsity; 528 tensor cores x 1024 FLOP/clock x 1.83 GHz,
  # see glennklockwood.com/garden/peak-FLOPS); H100 PCIe: 51.2, 102.4, 756.5; H100 NVL: 60,
  # 120, 835.5 (same sources). An unknown card gets no peaks: its percentage columns say n/a.
  local peaks=""
  case "$gpu_name" in
    *H100*PCIe*) peaks="51.2 102.4 756.5" ;;
    *H100*NVL*) peaks="60 120 835.5" ;;
    *H100*|*H200*) peaks="66.9 133.8 989.4" ;;
  esac
  read -r TACFILM_PEAK_F32 TACFILM_PEAK_F16 TACFILM_PEAK_TENSOR_F16 <<< "$peaks"
  export TACFILM_PEAK_F32 TACFILM_PEAK_F16 TACFILM_PEAK_TENSOR_F16
  local args=(--bench); [ "$small" = 1 ] && args+=(--quick)
  TACFILM_BENCH_JSON="$out/linear-variants.json" "$exe" "${args[@]}" > "$out/linear-variants.md"
  local rc=$?
  { echo; echo "## linear per kernel variant (${gpu_name:-unknown card}; peaks: ${peaks:-none})";
    echo; cat "$out/linear-variants.md"; } >> "$out/summary.md"
  return $rc
}
do_kernels() {
  local exe; exe=$(bench_binary kernels)
  [ -n "$exe" ] || { echo "the kernels bench is not built"; return 77; }
  local args=(--bench); if [ "$small" = 1 ]; then args+=(--quick); else args+=(--real); fi
  TACFILM_BENCH_JSON="$out/kernels.json" "$exe" "${args[@]}" > "$out/kernels.md"; local rc=$?
  { echo; echo "## Kernels"; echo; cat "$out/kernels.md"; } >> "$out/summary.md"
  return $rc
}
do_quant() {
  # One step per weight format (random bf16 weights, quantized at load with PRESET:q8|q4 as
  # `tacfilm quantize` would), its device memory, and the normalised action error of each
  # format against bf16 on the same observation.
  local fmt name mon
  for fmt in bf16 q8 q4; do
    name=$config; [ "$fmt" = bf16 ] || name="$name:$fmt"
    ( while sleep 0.5; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits 2>/dev/null; done ) \
      > "$out/infer-$fmt-mem.txt" & mon=$!
    "$bin" infer --random-weights "$name" --device gpu --prompt "insert the peg" --json \
      > "$out/infer-$fmt.json"; local rc=$?
    kill $mon 2>/dev/null
    [ $rc = 0 ] || return $rc
  done
  python3 - "$out" >> "$out/summary.md" <<'PY' || true
import json, sys, math
out = sys.argv[1]
def load(f):
    with open(f"{out}/infer-{f}.json") as fh:
        return [v for row in json.load(fh)["normalized_actions"] for v in row]
def peak(f):
    try:
        return max(int(l) for l in open(f"{out}/infer-{f}-mem.txt") if l.strip())
    except Exception:
        return None
print("\n## Policy step per weight format (random weights, one observation)\n")
print("| weights | peak GPU memory (MiB) | max-abs normalised action error vs bf16 | rms error / rms action |")
print("|---|---:|---:|---:|")
ref = load("bf16")
rms = math.sqrt(sum(v * v for v in ref) / len(ref)) or 1.0
for f in ["bf16", "q8", "q4"]:
    a = load(f)
    d = [x - y for x, y in zip(a, ref)]
    e = math.sqrt(sum(v * v for v in d) / len(d))
    print(f"| {f} | {peak(f)} | {max(abs(v) for v in d):.2e} | {e / rms:.2e} |")
PY
}
do_train() {
  # One LoRA training step (batch 1, film_all): forward/backward/AdamW split, next to its counted
  # memory (the counter's peak is what the step holds; nvidia-smi's is the driver's view).
  "$bin" bench --train --count-only --config "$config" --mode film_all --json \
    > "$out/train-count.json" || return 1
  ( while sleep 1; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits 2>/dev/null; done ) \
    > "$out/train-mem.txt" & local mon=$!
  "$bin" bench --train --config "$config" --mode film_all --no-cpu --reps "$([ "$small" = 1 ] && echo 1 || echo 2)" \
    --json > "$out/train.json"; local rc=$?
  kill $mon 2>/dev/null
  { echo; echo "## Training step, $config film_all (LoRA r=32, batch 1)"; echo;
    echo '```'; cat "$out/train.json"; echo '```';
    echo "peak GPU memory (nvidia-smi, MiB): $(sort -n "$out/train-mem.txt" | tail -1)"; } >> "$out/summary.md"
  return $rc
}

export out bin config small build budget gpu_name TACFILM_CACHE_DIR
export -f do_build do_info do_parity do_bench bench_binary do_variants do_kernels do_quant do_train
write_results 0
stage build 250 20 "" -- do_build
if [ "$(tail -1 "$out/stages.tsv" | cut -f5)" != done ]; then built=0; fi
stage info 20 10 "info.json,first-step.json" -- do_info
stage parity 60 20 "parity.json" -- do_parity
stage bench 70 20 "bench.json,bench.md" -- do_bench
stage variants 50 15 "linear-variants.json,linear-variants.md" -- do_variants
stage kernels 20 10 "kernels.json,kernels.md" -- do_kernels
stage quant 40 15 "infer-bf16.json,infer-q8.json,infer-q4.json" -- do_quant
stage train 50 20 "train-count.json,train.json" -- do_train
write_results 1
log "done in $(( $(date +%s) - start )) s of $budget"
