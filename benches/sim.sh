#!/usr/bin/env bash
# The paper's experiment in MuJoCo, end to end, with the commands a user runs on the real arm:
# scripted demonstrations on the in-hand task (record: the peg's pose in the grasp drawn per
# episode, which the cameras cannot resolve and the DIGIT shows), a small vision-only base
# trained from scratch (init, train --full), the small tactile encoder pretrained on the demos'
# DIGIT frames and its gates checked (pretrain-tactile), one policy per method fine-tuned from
# that base with the paper's recipe (train: LoRA on the backbone, fusion and head trained
# fully), seeded lockstep rollouts per task (run), the in-hand-free control (inhand_mm=0), the
# camera ablation (run --perturb dim=0.8 / drop=0.5), the touch ablations (replay and run
# --touch none|shuffled) and the metrics (eval: Wilson intervals, McNemar's paired tests, touch
# use slopes, FiLM variance, plots) written as a table to DIR/SIM_RESULTS.md.
#
#   benches/sim.sh [--quick] [--out DIR] [--seeds "0 1 2"] [--tasks "round-1mm square-1mm"]
#                  [--demos N] [--base-steps N] [--ft-steps N] [--pretrain-steps N]
#                  [--rollouts N] [--rollout-seconds S] [--ablation-methods "none film-all"]
#                  [--ablation-tasks "round-1mm"] [--config tiny-tacfilm] [--batch N]
#                  [--demo-seconds S] [--size NAME] [--results FILE]
#                  [--methods "none film-all ..."] [--jitter-mm F] [--inhand-mm F]
#                  [--inhand-deg G] [--perturbs "dim=0.8 drop=0.5"] [--ablation-rollouts N]
#                  [--pretrain-objective supervised|mae|contact] [--tactile mujoco|mujoco:grasp]
#                  [--touch-tasks "round-1mm"] [--touch-rollouts N] [--control-rollouts N]
#                  [--replay-episodes N] [--touch-methods "film-all concat"] [--jobs N]
#                  [--force]
#
#   --quick        a couple of demos, a few steps, one rollout per method: checks that every
#                  stage works (not that anything learns); a few minutes on 2 cores
#   --out DIR      where everything goes (default: bench-sim/); DIR/SIM_RESULTS.md is the table
#   --results F    also copy the table there (e.g. benches/SIM_RESULTS.md)
#   --size NAME    what the table calls this size
#   A run is resumable: stages whose outputs exist in DIR are skipped (a rollout whose log
#   exists too), so a larger --rollouts adds rollouts to the same policies.
#   --seeds        training seeds; each method is fine-tuned and rolled out once per seed
#   --tasks        MuJoCo scenes (round|square)-(2|1|0.5)mm; each is also the logged task name
#   --rollouts N   seeded rollouts per task, method and seed (rollout seeds 1000.., the same set
#                  for every method and training seed, so every comparison is paired)
#   --methods      the methods to fine-tune and roll out (default: all seven)
#   --inhand-mm F  the peg's offset in the grasp, ± F mm along the fingers' plane and the
#                  approach axis, drawn per episode (default 3: twice the task's capture range,
#                  sim/mujoco/README.md)
#   --inhand-deg G its rotation about the pads' normal, ± G degrees (default 5)
#   --jitter-mm F  the hole's random offset, ± F mm per axis (default 1), demos and rollouts alike
#   --perturbs     the camera ablation's perturbations (default: "dim=0.8 drop=0.5")
#   --ablation-methods, --ablation-tasks, --ablation-rollouts  who the camera ablation runs on
#                  (default: none film-all concat, the first task, --rollouts)
#   --touch-tasks, --touch-rollouts  the closed-loop touch ablation (run --touch none and
#                  --touch shuffled, every touch method): tasks (default: all) and rollouts
#                  (default: --rollouts)
#   --control-rollouts N  rollouts per method of the control (inhand_mm=0, where touch has
#                  nothing to add), on the first task (default: --rollouts; 0 skips it)
#   --touch-methods  the touch methods the touch ablations (replay and closed loop) run on
#                  (default: every method but none)
#   --replay-episodes N  held-out demos per task (seeds 500..) that every touch policy of the
#                  first seed replays with --touch none and --touch shuffled (default 4)
#   --pretrain-objective   the tactile encoder's pretraining: supervised (the default: the
#                  wrench and in-hand pose from the pooled z), mae or contact
#   --tactile SPEC the simulated DIGIT: mujoco (frames less the bare gel, the default) or
#                  mujoco:grasp (less the settled grasp: the ablation that removes the in-hand pose)
#   --jobs N       rollouts, replays and recordings run N at a time (default: the cores)
#   --force        go on when the tactile encoder misses its gates (the table says so)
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
seeds="0 1 2"
tasks="round-1mm round-0.5mm square-1mm square-0.5mm"
demos=40
base_steps=1000
ft_steps=300
pretrain_steps=4000
rollouts=24
rollout_seconds=15
demo_seconds=30
ablation_methods="none film-all concat"
ablation_tasks=""
config=tiny-tacfilm
batch=8
latency_ms=50
hz=10
methods="none film-all film-early film-middle film-late concat cross-attn"
jitter_mm=1
inhand_mm=3
inhand_deg=5
perturbs="dim=0.8 drop=0.5"
ablation_rollouts=""
pretrain_objective=supervised
tactile=mujoco
touch_tasks=""
touch_rollouts=""
control_rollouts=""
replay_episodes=4
jobs="$(nproc 2>/dev/null || echo 1)"
force=0
touch_methods_arg=""

args=("$@")
# --quick first, so that flags after it override its sizes.
for a in "$@"; do
    if [ "$a" = "--quick" ]; then
        size=quick
        seeds="0"
        tasks="round-1mm"
        demos=2
        base_steps=2
        ft_steps=2
        pretrain_steps=5
        rollouts=1
        rollout_seconds=2
        demo_seconds=12
        ablation_methods="none film-all"
        replay_episodes=2
        touch_methods_arg="film-all"
        batch=4
        # Two demos cannot hold an episode out for the gates' probes.
        force=1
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
        --inhand-mm) inhand_mm="$2"; shift 2 ;;
        --inhand-deg) inhand_deg="$2"; shift 2 ;;
        --perturbs) perturbs="$2"; shift 2 ;;
        --ablation-rollouts) ablation_rollouts="$2"; shift 2 ;;
        --pretrain-objective) pretrain_objective="$2"; shift 2 ;;
        --tactile) tactile="$2"; shift 2 ;;
        --touch-tasks) touch_tasks="$2"; shift 2 ;;
        --touch-rollouts) touch_rollouts="$2"; shift 2 ;;
        --control-rollouts) control_rollouts="$2"; shift 2 ;;
        --replay-episodes) replay_episodes="$2"; shift 2 ;;
        --touch-methods) touch_methods_arg="$2"; shift 2 ;;
        --jobs) jobs="$2"; shift 2 ;;
        --force) force=1; shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "sim.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
[ -n "$ablation_tasks" ] || ablation_tasks="${tasks%% *}"
[ -n "$ablation_rollouts" ] || ablation_rollouts="$rollouts"
[ -n "$touch_tasks" ] || touch_tasks="$tasks"
[ -n "$touch_rollouts" ] || touch_rollouts="$rollouts"
[ -n "$control_rollouts" ] || control_rollouts="$rollouts"
[ "$jobs" -ge 1 ] 2>/dev/null || jobs=1
control_task="${tasks%% *}"
touch_methods=""
for m in ${touch_methods_arg:-$methods}; do [ "$m" = none ] || touch_methods="$touch_methods $m"; done
touch_methods="${touch_methods# }"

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
# Appended to, so a resumed run keeps the time its earlier stages took (the table sums them).
touch "$cmds" "$times"
echo "# run started $(date -u +%FT%TZ)" >>"$cmds"
start_all=$(date +%s)
mkdir -p "$out/logs"
rm -f "$out/.failed"

# Runs a command, logging it (with $T shown as `tacfilm`) to commands.txt and its output to
# DIR/logs/ (stdout to $X_STDOUT instead when set). Safe to run from parallel jobs.
x() {
    local shown="${*//$T/tacfilm}"
    local log="$out/logs/cmd_$(date +%s%N)_${BASHPID}.out"
    echo "$shown" >>"$cmds"
    local status=0
    if [ -n "${X_STDOUT:-}" ]; then
        "$@" >"$X_STDOUT" 2>>"$log" || status=$?
    else
        "$@" >>"$log" 2>&1 || status=$?
    fi
    if [ "$status" != 0 ]; then
        echo "sim.sh: failed ($status): $shown (output: $log)" >&2
        tail -20 "$log" >&2
        touch "$out/.failed"
        exit 1
    fi
}
# `par FN ARGS...`: FN in the background, at most $jobs at once; `par_wait` waits for them all
# and stops the run if any failed.
par() {
    if [ "$jobs" -le 1 ]; then "$@"; return; fi
    while [ "$(jobs -rp | wc -l)" -ge "$jobs" ]; do wait -n 2>/dev/null || true; done
    "$@" &
}
par_wait() {
    wait || true
    if [ -e "$out/.failed" ]; then echo "sim.sh: a job failed; see above" >&2; exit 1; fi
}
stage_t0=0
stage() { stage_t0=$(date +%s); echo "== $1" >&2; echo "# == $1" >>"$cmds"; }
stage_end() { printf '%s\t%s\n' "$1" "$(( $(date +%s) - stage_t0 ))" >>"$times"; }

cams=(--camera mujoco --wrist-camera mujoco:wrist --tactile "$tactile")
# The scene's robot spec: the in-hand range (the second argument overrides --inhand-mm) and the
# hole's jitter.
robot_of() {
    local q="inhand_mm=${2:-$inhand_mm}&inhand_deg=$inhand_deg"
    [ -n "$jitter_mm" ] && q="$q&jitter_mm=$jitter_mm"
    echo "mujoco:$1?$q"
}
force_flag=()
[ "$force" = 1 ] && force_flag=(--force)

# 1. Scripted demonstrations, per task (seeds 0..demos-1 for the poses), and the held-out
#    episodes the touch policies replay (seeds 500..).
record_task() { # task first-seed episodes dir
    if [ ! -f "$4/done" ]; then
        rm -rf "$4"
        x "$T" record --robot "$(robot_of "$1")" --lockstep --latency-ms "$latency_ms" --seed "$2" \
            "${cams[@]}" --operator scripted --episodes "$3" --out "$4" \
            --task "$1" --hz "$hz" --max-seconds "$demo_seconds"
        touch "$4/done"
    fi
}
stage "record: $demos scripted demos per task, $replay_episodes held out"
for task in $tasks; do
    par record_task "$task" 0 "$demos" "$out/demos/$task"
    if [ "$replay_episodes" -gt 0 ]; then
        par record_task "$task" 500 "$replay_episodes" "$out/heldout/$task"
    fi
done
par_wait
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

# 3. The small tactile encoder pretrained on the demos' DIGIT frames (--pretrain-objective);
#    pretrain-tactile fails when a gate misses, which stops the run unless --force.
stage "pretrain-tactile: $pretrain_steps steps ($pretrain_objective)"
if [ ! -f "$out/pretrain.json" ]; then
    rm -f "$out/tactile_encoder.safetensors"
    demo_dirs=()
    for task in $tasks; do demo_dirs+=("$out/demos/$task"); done
    X_STDOUT="$out/pretrain.json.tmp" x "$T" pretrain-tactile --data "${demo_dirs[@]}" \
        --config "$config" --out "$out/tactile_encoder.safetensors" --steps "$pretrain_steps" \
        --seed 7 --objective "$pretrain_objective" "${force_flag[@]}" --json
    mv "$out/pretrain.json.tmp" "$out/pretrain.json"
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
                --tactile-encoder "$out/tactile_encoder.safetensors" --seed 0 --out "$start" \
                "${force_flag[@]}"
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

# 5. Seeded lockstep rollouts: the same poses (seeds 1000..) for every method and seed.
rollout() { # policy method task k dir [inhand_mm] [run flags...]
    local log="$5/ep_$(printf %03d "$4").mcap"
    [ -f "$log" ] && return 0
    mkdir -p "$5"
    local policy="$1" method="$2" task="$3" k="$4" inhand="${6:-}"
    shift 6 2>/dev/null || shift $#
    # Written under another name and moved when complete, so a resumed run redoes a rollout
    # that was cut off rather than counting half of one.
    rm -f "$log.part"
    x "$T" run "$policy" --device cpu --robot "$(robot_of "$task" "$inhand")" --lockstep \
        --latency-ms "$latency_ms" --seed $((1000 + k)) "${cams[@]}" --task "$task" \
        --method "$method" --hz "$hz" --max-seconds "$rollout_seconds" --log "$log.part" "$@"
    mv "$log.part" "$log"
}
stage "rollouts: $rollouts per task × $(echo $tasks | wc -w) tasks × methods × seeds"
for s in $seeds; do
    for m in $methods; do
        for task in $tasks; do
            for k in $(seq 0 $((rollouts - 1))); do
                par rollout "$out/policies/seed$s/$m" "$m" "$task" "$k" \
                    "$out/rollouts/seed$s/$m/$task"
            done
        done
    done
done
par_wait
stage_end rollouts

stage "control: inhand_mm=0 on $control_task, $control_rollouts rollouts per method and seed"
if [ "$control_rollouts" -gt 0 ]; then
    for s in $seeds; do
        for m in $methods; do
            for k in $(seq 0 $((control_rollouts - 1))); do
                par rollout "$out/policies/seed$s/$m" "$m" "$control_task" "$k" \
                    "$out/control/seed$s/$m/$control_task" 0
            done
        done
    done
fi
par_wait
stage_end control

stage "camera ablation: ${ablation_methods} on ${ablation_tasks}"
for p in $perturbs; do
    for s in $seeds; do
        for m in $ablation_methods; do
            for task in $ablation_tasks; do
                for k in $(seq 0 $((ablation_rollouts - 1))); do
                    par rollout "$out/policies/seed$s/$m" "$m" "$task" "$k" \
                        "$out/ablation/$p/seed$s/$m/$task" "" --perturb "$p"
                done
            done
        done
    done
done
par_wait
stage_end ablation

# 6. Touch ablations: replays of held-out demos without touch or with another episode's, and
#    closed-loop runs of every touch policy with its touch replaced the same ways.
replay_one() { # policy episode mode source json
    [ -f "$5" ] && return 0
    local extra=()
    [ "$3" = shuffled ] && extra=(--touch-source "$4")
    X_STDOUT="$5.tmp" x "$T" replay "$2" "$1" --device cpu --every-step --touch "$3" \
        "${extra[@]}" --json
    mv "$5.tmp" "$5"
}
stage "touch ablation (replay): ${touch_methods:-no touch method} on $replay_episodes held-out demos per task"
s0="${seeds%% *}"
if [ "$replay_episodes" -gt 0 ]; then
    for m in $touch_methods; do
        for task in $tasks; do
            eps=("$out/heldout/$task"/*.mcap)
            n=${#eps[@]}
            for i in $(seq 0 $((n - 1))); do
                d="$out/replay/seed$s0/$m/$task"
                mkdir -p "$d"
                b="$(basename "${eps[$i]}" .mcap)"
                par replay_one "$out/policies/seed$s0/$m" "${eps[$i]}" none "" "$d/${b}_none.json"
                if [ "$n" -gt 1 ]; then
                    par replay_one "$out/policies/seed$s0/$m" "${eps[$i]}" shuffled \
                        "${eps[$(( (i + 1) % n ))]}" "$d/${b}_shuffled.json"
                fi
            done
        done
    done
fi
par_wait
stage_end replay

stage "touch ablation (closed loop): run --touch none|shuffled, ${touch_methods:-no touch method}"
for s in $seeds; do
    for m in $touch_methods; do
        for task in $touch_tasks; do
            for k in $(seq 0 $((touch_rollouts - 1))); do
                par rollout "$out/policies/seed$s/$m" "$m" "$task" "$k" \
                    "$out/touch/none/seed$s/$m/$task" "" --touch none
                if [ -d "$out/heldout/$task" ]; then
                    par rollout "$out/policies/seed$s/$m" "$m" "$task" "$k" \
                        "$out/touch/shuffled/seed$s/$m/$task" "" --touch shuffled \
                        --touch-source "$out/heldout/$task"
                fi
            done
        done
    done
done
par_wait
stage_end touch

# 7. Metrics: eval over all seeds (the table, with the touch ablations beside for the paired
#    tests), per seed (the spread), the control, the camera ablation, plots.
stage "eval"
mkdir -p "$out/eval"
ev() { # json-file paths...
    local f="$1"; shift
    "$T" eval "$@" --json >"$f" 2>/dev/null
    echo "tacfilm eval ${*//$out/\$OUT} --json" >>"$cmds"
}
ev "$out/eval/demos.json" "$out/demos"
x "$T" eval "$out/rollouts" --plot "$out/eval/rollouts.png" --csv "$out/eval/rollouts.csv"
ev "$out/eval/rollouts.json" "$out/rollouts"
for s in $seeds; do
    ev "$out/eval/rollouts_seed$s.json" "$out/rollouts/seed$s"
done
if [ -d "$out/touch" ]; then
    x "$T" eval "$out/rollouts" "$out/touch" --plot "$out/eval/touch.png"
    ev "$out/eval/touch.json" "$out/rollouts" "$out/touch"
fi
if [ -d "$out/control" ]; then
    ev "$out/eval/control.json" "$out/control"
fi
for p in $perturbs; do
    x "$T" eval "$out/ablation/$p" --plot "$out/eval/ablation_$p.png"
    ev "$out/eval/ablation_$p.json" "$out/ablation/$p"
done
stage_end eval
total=$(( $(date +%s) - start_all ))

# 8. The table.
python3 "$here/sim_table.py" --out "$out" --size "$size" --seeds "$seeds" --tasks "$tasks" \
    --methods "$methods" --touch-methods "$touch_methods" --perturbs "$perturbs" \
    --total-s "$total" --control-task "$control_task" \
    --config "config=$config demos_per_task=$demos base_steps=$base_steps ft_steps=$ft_steps pretrain_steps=$pretrain_steps pretrain_objective=$pretrain_objective tactile=$tactile inhand_mm=$inhand_mm inhand_deg=$inhand_deg jitter_mm=$jitter_mm batch=$batch rollouts_per_task=$rollouts rollout_seconds=$rollout_seconds demo_seconds=$demo_seconds hz=$hz latency_ms=$latency_ms ablation_methods=[$ablation_methods] ablation_tasks=[$ablation_tasks] perturbs=[$perturbs] ablation_rollouts=$ablation_rollouts touch_tasks=[$touch_tasks] touch_rollouts=$touch_rollouts control_rollouts=$control_rollouts replay_episodes=$replay_episodes jobs=$jobs force=$force" \
    >"$out/SIM_RESULTS.md"
if [ -n "$results" ]; then cp "$out/SIM_RESULTS.md" "$results"; fi
echo "sim.sh: done in ${total} s; table: $out/SIM_RESULTS.md" >&2
