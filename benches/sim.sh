#!/usr/bin/env bash
# The paper's experiment in MuJoCo, end to end, with the commands a user runs on the real arm:
# scripted demonstrations (record), a small vision-only base trained from scratch (init,
# train --full), the small tactile encoder pretrained on the demos' DIGIT frames
# (pretrain-tactile), one policy per method fine-tuned from that base with the paper's recipe
# (train: LoRA on the backbone, fusion and head trained fully), seeded lockstep rollouts per task
# (run), the camera ablation (run --perturb dim=0.8 / drop=0.5), and the metrics (eval, --plot)
# written as a table to DIR/SIM_RESULTS.md.
#
#   benches/sim.sh [--quick] [--out DIR] [--seeds "0 1"] [--tasks "round-2mm square-1mm"]
#                  [--demos N] [--base-steps N] [--ft-steps N] [--pretrain-steps N]
#                  [--rollouts N] [--rollout-seconds S] [--ablation-methods "none film-all"]
#                  [--ablation-tasks "round-2mm"] [--config tiny-tacfilm] [--batch N]
#                  [--demo-seconds S] [--size NAME] [--results FILE]
#                  [--methods "none film-all ..."] [--jitter-mm F]
#                  [--perturbs "dim=0.8 drop=0.5"] [--ablation-rollouts N]
#                  [--pretrain-objective mae|contact] [--tactile mujoco|mujoco:gel]
#
#   --quick        a couple of demos, a few steps, one rollout per method: checks that every
#                  stage works (not that anything learns); about 2-3 minutes on 2 cores
#   --out DIR      where everything goes (default: bench-sim/); DIR/SIM_RESULTS.md is the table
#   --results F    also copy the table there (e.g. benches/SIM_RESULTS.md)
#   --size NAME    what the table calls this size
#   A run is resumable: stages whose outputs exist in DIR are skipped (a rollout whose log
#   exists too), so a larger --rollouts adds rollouts to the same policies.
#   --seeds        training seeds; each method is fine-tuned and rolled out once per seed
#   --tasks        MuJoCo scenes (round|square)-(2|1|0.5)mm; each is also the logged task name
#   --rollouts N   seeded rollouts per task, method and seed (rollout seeds 1000.., the same set
#                  for every method and training seed)
#   --methods      the methods to fine-tune and roll out (default: all seven)
#   --jitter-mm F  the base's random offset, ± F mm per axis (default: the scene's 5 mm), for
#                  demos and rollouts alike
#   --perturbs     the camera ablation's perturbations (default: "dim=0.8 drop=0.5")
#   --ablation-rollouts N  rollouts per task, method and seed under each (default: --rollouts)
#   --pretrain-objective   the tactile encoder's pretraining: masked autoencoding (mae, the
#                  default) or per-patch contact regression (contact)
#   --tactile SPEC the simulated DIGIT: mujoco (frames less the settled grasp, as a real DIGIT
#                  whose background is taken with the peg in hand) or mujoco:gel (less the bare
#                  gel, the held peg's imprint in every frame)
#
# The binary is $TACFILM (default: target/release/tacfilm, built if missing; a copy of it keeps
# a long run apart from builds in the tree). Rollouts run the
# policy on the CPU (faer) in lockstep with a fixed latency, so each follows from its seed.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"

size=default
out=bench-sim
results=""
seeds="0 1"
tasks="round-2mm round-1mm round-0.5mm square-2mm square-1mm square-0.5mm"
demos=4
base_steps=200
ft_steps=100
pretrain_steps=300
rollouts=2
rollout_seconds=15
demo_seconds=30
ablation_methods="none film-all"
ablation_tasks=""
config=tiny-tacfilm
batch=8
latency_ms=50
hz=10
methods="none film-all film-early film-middle film-late concat cross-attn"
jitter_mm=""
perturbs="dim=0.8 drop=0.5"
ablation_rollouts=""
pretrain_objective=mae
tactile=mujoco

args=("$@")
# --quick first, so that flags after it override its sizes.
for a in "$@"; do
    if [ "$a" = "--quick" ]; then
        size=quick
        seeds="0"
        tasks="round-2mm"
        demos=2
        base_steps=2
        ft_steps=2
        pretrain_steps=5
        rollouts=1
        rollout_seconds=2
        demo_seconds=12
        ablation_methods="none film-all"
        batch=4
    fi
done
set -- "${args[@]}"
while [ $# -gt 0 ]; do
    case "$1" in
        --quick) shift ;;
        --out) out="$2"; shift 2 ;;
        --results) results="$2"; shift 2 ;;
        --seeds) seeds="$2"; shift 2 ;;
        --tasks) tasks="$2"; shift 2 ;;
        --demos) demos="$2"; shift 2 ;;
        --base-steps) base_steps="$2"; shift 2 ;;
        --ft-steps) ft_steps="$2"; shift 2 ;;
        --pretrain-steps) pretrain_steps="$2"; shift 2 ;;
        --rollouts) rollouts="$2"; shift 2 ;;
        --rollout-seconds) rollout_seconds="$2"; shift 2 ;;
        --demo-seconds) demo_seconds="$2"; shift 2 ;;
        --ablation-methods) ablation_methods="$2"; shift 2 ;;
        --ablation-tasks) ablation_tasks="$2"; shift 2 ;;
        --config) config="$2"; shift 2 ;;
        --batch) batch="$2"; shift 2 ;;
        --size) size="$2"; shift 2 ;;
        --methods) methods="$2"; shift 2 ;;
        --jitter-mm) jitter_mm="$2"; shift 2 ;;
        --perturbs) perturbs="$2"; shift 2 ;;
        --ablation-rollouts) ablation_rollouts="$2"; shift 2 ;;
        --pretrain-objective) pretrain_objective="$2"; shift 2 ;;
        --tactile) tactile="$2"; shift 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "sim.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
[ -n "$ablation_tasks" ] || ablation_tasks="${tasks%% *}"
[ -n "$ablation_rollouts" ] || ablation_rollouts="$rollouts"

T="${TACFILM:-$repo/target/release/tacfilm}"
if [ ! -x "$T" ]; then
    (cd "$repo" && cargo build --release --bin tacfilm)
fi
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/tacfilm-xdg-$(id -u)"
    mkdir -p "$XDG_RUNTIME_DIR"; chmod 700 "$XDG_RUNTIME_DIR"
fi
bash "$repo/tools/mujoco-sim.sh" --install-only >&2

mkdir -p "$out"
out="$(cd "$out" && pwd)"
cmds="$out/commands.txt"
times="$out/stage_times.tsv"
: >"$cmds"
: >"$times"
start_all=$(date +%s)

# Runs a command, logging it (with $T shown as `tacfilm`) to commands.txt and its output to
# DIR/logs/.
n_cmd=0
x() {
    n_cmd=$((n_cmd + 1))
    local shown="${*//$T/tacfilm}"
    echo "$shown" >>"$cmds"
    "$@" >>"$out/logs/cmd_$(printf %04d $n_cmd).out" 2>&1 || {
        echo "sim.sh: failed: $shown (output: $out/logs/cmd_$(printf %04d $n_cmd).out)" >&2
        tail -20 "$out/logs/cmd_$(printf %04d $n_cmd).out" >&2
        exit 1
    }
}
stage_t0=0
stage() { stage_t0=$(date +%s); echo "== $1" >&2; echo "# == $1" >>"$cmds"; }
stage_end() { printf '%s\t%s\n' "$1" "$(( $(date +%s) - stage_t0 ))" >>"$times"; }
mkdir -p "$out/logs"

cams=(--camera mujoco --wrist-camera mujoco:wrist --tactile "$tactile")
# The scene's robot spec, with the base's jitter when one is given.
robot_of() {
    if [ -n "$jitter_mm" ]; then echo "mujoco:$1?jitter_mm=$jitter_mm"; else echo "mujoco:$1"; fi
}

# 1. Scripted demonstrations, per task (seeds 0..demos-1 for the base's pose).
stage "record: $demos scripted demos per task"
for task in $tasks; do
    if [ ! -f "$out/demos/$task/done" ]; then
        rm -rf "$out/demos/$task"
        x "$T" record --robot "$(robot_of "$task")" --lockstep --latency-ms "$latency_ms" --seed 0 \
            "${cams[@]}" --operator scripted --episodes "$demos" --out "$out/demos/$task" \
            --task "$task" --hz "$hz" --max-seconds "$demo_seconds"
        touch "$out/demos/$task/done"
    fi
done
stage_end record

# 2. A small vision-only base, every weight trained, on the demos.
stage "base: init $config, train --full $base_steps steps"
if [ ! -f "$out/base/tacfilm.json" ]; then
    rm -rf "$out/base-init" "$out/base"
    x "$T" init --config "$config" --fusion none --num-images 2 --seed 0 --out "$out/base-init"
    x "$T" train "$out/base-init" --full --data "$out/demos" --out "$out/base" \
        --steps "$base_steps" --batch "$batch" --seed 0 --device cpu --json
fi
stage_end base

# 3. The small tactile encoder pretrained on the demos' DIGIT frames (--pretrain-objective).
stage "pretrain-tactile: $pretrain_steps steps ($pretrain_objective)"
if [ ! -f "$out/tactile_encoder.safetensors" ]; then
    demo_dirs=()
    for task in $tasks; do demo_dirs+=("$out/demos/$task"); done
    x "$T" pretrain-tactile --data "${demo_dirs[@]}" --config "$config" \
        --out "$out/tactile_encoder.safetensors" --steps "$pretrain_steps" --seed 7 \
        --objective "$pretrain_objective" --json
fi
stage_end pretrain

fusion_of() {
    case "$1" in
        none) echo none ;;
        film-all) echo film ;;
        *) echo "$1" ;;
    esac
}

# 4. One policy per method and seed, from the base, with the paper's recipe.
stage "fine-tune: $(echo $methods | wc -w) methods × seeds {$seeds}, $ft_steps steps each"
for m in $methods; do
    f=$(fusion_of "$m")
    start="$out/base"
    if [ "$f" != none ]; then
        start="$out/init/$m"
        if [ ! -f "$start/tacfilm.json" ]; then
            rm -rf "$start"; mkdir -p "$out/init"
            x "$T" init --from "$out/base" --fusion "$f" \
                --tactile-encoder "$out/tactile_encoder.safetensors" --seed 0 --out "$start"
        fi
    fi
    for s in $seeds; do
        dst="$out/policies/seed$s/$m"
        if [ ! -f "$dst/tacfilm.json" ]; then
            rm -rf "$dst"; mkdir -p "$(dirname "$dst")"
            x "$T" train "$start" --data "$out/demos" --out "$dst" --steps "$ft_steps" \
                --batch "$batch" --seed "$s" --device cpu --json
        fi
    done
done
stage_end finetune

# 5. Seeded lockstep rollouts: the same base poses (seeds 1000..) for every method and seed.
rollout() { # policy method task seed k dir [perturb]
    local log="$6/ep_$(printf %03d "$5").mcap"
    [ -f "$log" ] && return 0
    mkdir -p "$6"
    local extra=()
    [ -n "${7:-}" ] && extra=(--perturb "$7")
    x "$T" run "$1" --device cpu --robot "$(robot_of "$3")" --lockstep --latency-ms "$latency_ms" \
        --seed $((1000 + $5)) "${cams[@]}" --task "$3" --method "$2" --hz "$hz" \
        --max-seconds "$rollout_seconds" --log "$log" "${extra[@]}"
}
stage "rollouts: $rollouts per task × $(echo $tasks | wc -w) tasks × methods × seeds"
for s in $seeds; do
    for m in $methods; do
        for task in $tasks; do
            for k in $(seq 0 $((rollouts - 1))); do
                rollout "$out/policies/seed$s/$m" "$m" "$task" "$s" "$k" \
                    "$out/rollouts/seed$s/$m/$task"
            done
        done
    done
done
stage_end rollouts

stage "camera ablation: ${ablation_methods} on ${ablation_tasks}"
for p in $perturbs; do
    for s in $seeds; do
        for m in $ablation_methods; do
            for task in $ablation_tasks; do
                for k in $(seq 0 $((ablation_rollouts - 1))); do
                    rollout "$out/policies/seed$s/$m" "$m" "$task" "$s" "$k" \
                        "$out/ablation/$p/seed$s/$m/$task" "$p"
                done
            done
        done
    done
done
stage_end ablation

# 6. Metrics: eval over all seeds (the table), per seed (the spread), the ablation, plots.
stage "eval"
mkdir -p "$out/eval"
"$T" eval "$out/demos" --json >"$out/eval/demos.json" 2>/dev/null
echo "tacfilm eval $out/demos --json" >>"$cmds"
x "$T" eval "$out/rollouts" --plot "$out/eval/rollouts.png" --csv "$out/eval/rollouts.csv"
"$T" eval "$out/rollouts" --json >"$out/eval/rollouts.json" 2>/dev/null
echo "tacfilm eval $out/rollouts --json" >>"$cmds"
for s in $seeds; do
    "$T" eval "$out/rollouts/seed$s" --json >"$out/eval/rollouts_seed$s.json" 2>/dev/null
    echo "tacfilm eval $out/rollouts/seed$s --json" >>"$cmds"
done
for p in $perturbs; do
    x "$T" eval "$out/ablation/$p" --plot "$out/eval/ablation_$p.png"
    "$T" eval "$out/ablation/$p" --json >"$out/eval/ablation_$p.json" 2>/dev/null
    echo "tacfilm eval $out/ablation/$p --json" >>"$cmds"
done
stage_end eval
total=$(( $(date +%s) - start_all ))

# 7. The table.
python3 "$here/sim_table.py" --out "$out" --size "$size" --seeds "$seeds" --tasks "$tasks" \
    --methods "$methods" --perturbs "$perturbs" --total-s "$total" \
    --config "config=$config demos_per_task=$demos base_steps=$base_steps ft_steps=$ft_steps pretrain_steps=$pretrain_steps pretrain_objective=$pretrain_objective tactile=$tactile batch=$batch rollouts_per_task=$rollouts rollout_seconds=$rollout_seconds demo_seconds=$demo_seconds hz=$hz latency_ms=$latency_ms jitter_mm=${jitter_mm:-5} ablation_methods=[$ablation_methods] ablation_tasks=[$ablation_tasks] perturbs=[$perturbs] ablation_rollouts=$ablation_rollouts" \
    >"$out/SIM_RESULTS.md"
if [ -n "$results" ]; then cp "$out/SIM_RESULTS.md" "$results"; fi
echo "sim.sh: done in ${total} s; table: $out/SIM_RESULTS.md" >&2
