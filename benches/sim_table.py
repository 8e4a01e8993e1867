#!/usr/bin/env python3
"""Writes benches/sim.sh's SIM_RESULTS.md (on stdout) from what the run left in OUT: the
`tacfilm eval --json` files in OUT/eval/ (rows with Wilson intervals, McNemar's paired tests,
touch use slopes, FiLM variance), the tactile encoder's gates (OUT/pretrain.json), the touch
replays (OUT/replay/**.json), the config, wall time per stage and the commands."""
import argparse
import glob
import json
import math
import os
import statistics

p = argparse.ArgumentParser()
p.add_argument("--out", required=True)
p.add_argument("--size", required=True)
p.add_argument("--seeds", required=True)
p.add_argument("--tasks", required=True)
p.add_argument("--methods", required=True)
p.add_argument("--perturbs", default="dim=0.8 drop=0.5")
p.add_argument("--control-task", default="")
p.add_argument("--touch-methods", default=None)
p.add_argument("--config", required=True)
p.add_argument("--total-s", required=True)
a = p.parse_args()
ev = os.path.join(a.out, "eval")
seeds = a.seeds.split()
tasks = a.tasks.split()
methods = a.methods.split()
touch_methods = (a.touch_methods.split() if a.touch_methods is not None
                 else [m for m in methods if m != "none"])
vision_pairs = [(m, "none") for m in methods if m != "none"]


def load_report(name):
    """An `eval --json` file: {rows, paired, touch_slopes, film_variance} (a bare list of rows
    from an older tacfilm is read as rows alone)."""
    path = os.path.join(ev, name)
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return {"rows": [], "paired": [], "touch_slopes": [], "film_variance": []}
    with open(path) as f:
        r = json.load(f)
    if isinstance(r, list):
        r = {"rows": r}
    for k in ("rows", "paired", "touch_slopes", "film_variance"):
        r.setdefault(k, [])
    return r


def by_key(rows):
    return {(r["task"], r["method"]): r for r in rows}


def fmt(x, d=1):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{d}f}"


def ci(r, key):
    lo, hi = r.get(key, [None, None])
    if lo is None or (isinstance(lo, float) and math.isnan(lo)):
        return ""
    return f" [{lo:.0f}, {hi:.0f}]"


def spread(vals):
    if not vals:
        return "–"
    if len(vals) == 1:
        return f"{vals[0]:.0f} (one seed)"
    return f"{statistics.mean(vals):.0f} ± {statistics.stdev(vals):.0f} ({', '.join(f'{v:.0f}' for v in vals)})"


def table(rows, per_seed=None, row_methods=None):
    lines = [
        "| Task | Method | Rollouts | Success (%) [95 % CI] | Direct (%) [95 % CI] | Avg. Max Force (N) | Avg. Time (s) |"
        + (" Success per seed (%): mean ± sd (values) |" if per_seed is not None else ""),
        "|---|---|---:|---:|---:|---:|---:|" + ("---|" if per_seed is not None else ""),
    ]
    for t in tasks:
        for m in row_methods or methods:
            r = rows.get((t, m))
            if r is None:
                continue
            line = (
                f"| {t} | {m} | {r['episodes']} | {fmt(r['success_pct'], 0)}{ci(r, 'success_ci95')} | "
                f"{fmt(r['direct_pct'], 0)}{ci(r, 'direct_ci95')} | "
                f"{fmt(r['max_force_mean'], 2)} ± {fmt(r['max_force_std'], 2)} | "
                f"{fmt(r['time_mean_s'], 2)} ± {fmt(r['time_std_s'], 2)} |"
            )
            if per_seed is not None:
                vals = [ps[(t, m)]["success_pct"] for ps in per_seed if (t, m) in ps]
                line += f" {spread(vals)} |"
            lines.append(line)
    return "\n".join(lines)


def overall(rows, per_seed):
    lines = [
        "| Method | Rollouts | Success (%) | Direct (%) | Success per seed (%) |",
        "|---|---:|---:|---:|---|",
    ]
    for m in methods:
        rs = [r for (t, mm), r in rows.items() if mm == m and r["episodes"]]
        if not rs:
            continue
        n = sum(r["episodes"] for r in rs)
        succ = sum(r["success_pct"] * r["episodes"] for r in rs) / n
        direct = sum(r["direct_pct"] * r["episodes"] for r in rs) / n
        vals = []
        for ps in per_seed:
            q = [r for (t, mm), r in ps.items() if mm == m and r["episodes"]]
            k = sum(r["episodes"] for r in q)
            if k:
                vals.append(sum(r["success_pct"] * r["episodes"] for r in q) / k)
        lines.append(f"| {m} | {n} | {succ:.0f} | {direct:.0f} | {spread(vals)} |")
    return "\n".join(lines)


def pval(p):
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "–"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def paired(report, task, x, y):
    """McNemar's comparison of rows x and y of task, oriented as (x only, y only)."""
    for c in report["paired"]:
        if c["task"] != task:
            continue
        if (c["a"], c["b"]) == (x, y):
            return c["n_pairs"], c["a_only"], c["b_only"], c["p_value"]
        if (c["a"], c["b"]) == (y, x):
            return c["n_pairs"], c["b_only"], c["a_only"], c["p_value"]
    return None


def paired_table(report, pairs, head_x, head_y):
    lines = [
        f"| Task | {head_x} | {head_y} | Pairs (same pose) | {head_x} only | {head_y} only | McNemar exact p |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    n = 0
    for t in tasks:
        for x, y in pairs:
            c = paired(report, t, x, y)
            if c is None:
                continue
            n += 1
            lines.append(f"| {t} | {x} | {y} | {c[0]} | {c[1]} | {c[2]} | {pval(c[3])} |")
    return "\n".join(lines) if n else "(no paired rollouts)"


def replay_summary():
    """Per (method, task, mode): the episodes' median action change in contact (mm), over the
    held-out episodes, and the rad equivalent."""
    out = {}
    for f in sorted(glob.glob(os.path.join(a.out, "replay", "seed*", "*", "*", "*.json"))):
        parts = f.split(os.sep)
        m, t = parts[-3], parts[-2]
        mode = "shuffled" if f.endswith("_shuffled.json") else "none"
        try:
            with open(f) as fh:
                r = json.load(fh)
        except (OSError, ValueError):
            continue
        out.setdefault((m, t, mode), []).append(r)
    return out


def med(v):
    v = [x for x in v if x is not None]
    return statistics.median(v) if v else None


rollouts = load_report("rollouts.json")
rows = by_key(rollouts["rows"])
per_seed = [by_key(load_report(f"rollouts_seed{s}.json")["rows"]) for s in seeds]
demos = by_key(load_report("demos.json")["rows"])
touch = load_report("touch.json")
control = load_report("control.json")
gates = None
pp = os.path.join(a.out, "pretrain.json")
if os.path.exists(pp):
    with open(pp) as f:
        pre = json.load(f)
    gates = pre.get("gates")
times = {}
order = []
tp = os.path.join(a.out, "stage_times.tsv")
if os.path.exists(tp):
    with open(tp) as f:
        for l in f:
            if not l.strip():
                continue
            name, s = l.rstrip("\n").split("\t")
            if name not in times:
                order.append(name)
                times[name] = 0
            times[name] += int(s)
with open(os.path.join(a.out, "commands.txt")) as f:
    cmds = f.read().replace(a.out, "$OUT")

print(f"# MuJoCo peg insertion: results of `benches/sim.sh` (size: {a.size})\n")
print("<!-- the numbers below are written by benches/sim_table.py from this run's eval files -->\n")
print("## Config\n")
print(f"- seeds (training; rollouts use pose seeds 1000.., the same for every method): {a.seeds}")
print(f"- tasks: {a.tasks}")
print(f"- {a.config}")
print(f"- total wall time of the last invocation: {a.total_s} s\n")

print("## The tactile encoder's gates (`pretrain-tactile`)\n")
if gates:
    print("| Gate | Value | Threshold |\n|---|---:|---:|")
    print(f"| in-hand offset probe, held-out R² | {fmt(gates.get('offset_r2'), 3)} | ≥ 0.9 |")
    print(f"| in-hand rotation probe, held-out R² | {fmt(gates.get('rot_r2'), 3)} | (reported) |")
    print(f"| wrench probe, held-out standardised error | {fmt(gates.get('wrench_err'), 3)} | ≤ 0.3 |")
    print(f"| z motion across the in-hand poses (of its norm) | {fmt(gates.get('z_motion'), 3)} | ≥ 0.1 |")
    print(f"| z motion in contact (of its norm) | {fmt(gates.get('z_contact_motion'), 3)} | (reported) |")
    print(f"\nHeld out: {gates.get('heldout_episodes')} episodes ({gates.get('heldout_frames')} frames), "
          f"fitted on {gates.get('train_episodes')}. "
          + ("**Passed.**" if gates.get("passed") else "**Missed**: " + "; ".join(gates.get("failures", []))))
    print()
else:
    print("(no pretrain.json)\n")

print("## Demonstrations (scripted expert)\n")
print("| Task | Demos | Success (%) | Direct (%) | Avg. Max Force (N) | Avg. Time (s) |")
print("|---|---:|---:|---:|---:|---:|")
for t in tasks:
    r = demos.get((t, "teleop"))
    if r:
        print(f"| {t} | {r['episodes']} | {fmt(r['success_pct'], 0)} | {fmt(r['direct_pct'], 0)} | "
              f"{fmt(r['max_force_mean'], 2)} ± {fmt(r['max_force_std'], 2)} | "
              f"{fmt(r['time_mean_s'], 2)} ± {fmt(r['time_std_s'], 2)} |")
print("\n## Closed-loop rollouts, per task and method (all seeds pooled)\n")
print(table(rows, per_seed))
print("\n## Per method, all tasks\n")
print(overall(rows, per_seed))
print("\n## Each method against vision-only (McNemar's exact test on the same poses)\n")
print(paired_table(rollouts, vision_pairs, "Method", "none"))

print("\n## Touch removed (closed loop, `run --touch none|shuffled`)\n")
trows = by_key(touch["rows"])
want = []
for m in touch_methods:
    want += [m, f"{m}+touch=none", f"{m}+touch=shuffled"]
print(table(trows, row_methods=want))
print()
pairs = []
for m in touch_methods:
    pairs += [(m, f"{m}+touch=none"), (m, f"{m}+touch=shuffled")]
print(paired_table(touch, pairs, "Own touch", "Ablated"))

print("\n## Touch removed (replay of held-out demos, `replay --every-step --touch none|shuffled`)\n")
rep = replay_summary()
if rep:
    print("| Method | Task | Touch | Episodes | Median Δ in contact (mm) | Median Δ (mm) | Mean Δ (mm) | Median Δ in contact (rad) |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for m in touch_methods:
        for t in tasks:
            for mode in ("none", "shuffled"):
                rs = rep.get((m, t, mode))
                if not rs:
                    continue
                print(f"| {m} | {t} | {mode} | {len(rs)} | "
                      f"{fmt(med([r.get('median_delta_mm_contact') for r in rs]), 3)} | "
                      f"{fmt(med([r.get('median_delta_mm') for r in rs]), 3)} | "
                      f"{fmt(med([r.get('mean_delta_mm') for r in rs]), 3)} | "
                      f"{fmt(med([r.get('median_delta_rad_contact') for r in rs]), 4)} |")
    print("\nEach value is the median over the held-out episodes of that episode's statistic over its "
          "steps; Δ is the largest distance between the tool poses the chunk with the episode's own "
          "touch and the chunk with the ablated touch command, over the chunk's K actions.")
else:
    print("(no replays)")

print("\n## Does the first correction follow the in-hand offset? (touch use slope)\n")
sl = [s for s in rollouts["touch_slopes"]]
if sl:
    print("| Task | Method | Episodes | Slope (≈ −1: aims the tip; ≈ 0: ignores it) | ± s.e. | r² |")
    print("|---|---|---:|---:|---:|---:|")
    for s in sl:
        print(f"| {s['task']} | {s['method']} | {s['n']} | {fmt(s['slope'], 2)} | {fmt(s['slope_se'], 2)} | {fmt(s['r2'], 2)} |")
else:
    print("(no episodes with in-hand keys)")

print("\n## FiLM γ/β across episodes against within an episode\n")
fv = rollouts["film_variance"]
if fv:
    print("| Task | Method | Episodes | γ between | γ within | β between | β within |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for v in fv:
        print(f"| {v['task']} | {v['method']} | {v['episodes']} | {v['gamma_between']:.3g} | "
              f"{v['gamma_within']:.3g} | {v['beta_between']:.3g} | {v['beta_within']:.3g} |")
else:
    print("(no FiLM records)")

print(f"\n## Control: no in-hand offset (inhand_mm=0, {a.control_task})\n")
crows = by_key(control["rows"])
if crows:
    print(table(crows))
    print()
    print(paired_table(control, vision_pairs, "Method", "none"))
else:
    print("(not run)")

print("\n## Camera ablation (closed loop, `run --perturb`)\n")
if not a.perturbs.split():
    print("(not run: `--perturbs \"\"`)\n")
for p_ in a.perturbs.split():
    print(f"### {p_}\n")
    print(table(by_key(load_report(f"ablation_{p_}.json")["rows"])))
    print()
print("Plots (`eval --plot`): `eval/rollouts.png`, `eval/rollouts-offset.png` (success against "
      "|in-hand offset|), `eval/touch.png`"
      + "".join(f", `eval/ablation_{p_}.png`" for p_ in a.perturbs.split()) + ".\n")
print("## Wall time per stage (summed over resumed invocations)\n")
print("| Stage | Seconds |\n|---|---:|")
for name in order:
    print(f"| {name} | {times[name]} |")
print("\n## Commands\n")
print("```sh")
print(cmds.rstrip())
print("```")
