#!/usr/bin/env python3
"""The two trainers against each other: `tacfilm train` (Rust) and `tacfilm_torch.train`
(PyTorch, python/). Opt-in, not part of CI; run through tools/check_torch_trainer.sh.

  grads   for every training fixture (tests/fixtures/train/<case>): one synthetic episode in
          the layout `tacfilm record` writes, one step with --no-shuffle --no-image-aug from the
          fixture's base (its adapters, so both start from the same weights) by both trainers:
          the --dump-batch files must agree (images to the bit) and the --dump-grads files
          to a relative error <= 1e-4 per tensor (max |Δ| / max |ref|); also the PyTorch
          gradients on the fixture's own batch against its float64 ones.
  preprocess  real-size DIGIT frames through the Sparsh and T3 input paths, against the
          upstream torchvision ops (tests/fixtures/tactile/preprocess), to the bit.
  aug     the augmented batch (random crop + colour jitter, shuffled order, same seed) of
          both trainers, pixel for pixel.
  cross   3 steps by each trainer; each output is loaded by the other trainer (one more step
          from it as a base) and by `tacfilm infer`, whose actions must equal the PyTorch
          policy's on the same observation (and the two trainers' outputs each other's).
  ddp     on a fresh policy of every mode (film pre- and post-attention, concat pooled,
          cross-attention; two images) trained 3 steps so its adapters are not zero, on two
          sim episodes of `tacfilm run` exported as LeRobot: one step of torchrun (gloo, CPU)
          with 2 ranks × 2, 2 × 1 and 2 × 1 × --grad-accum 2, one process × 4 and × 2 ×
          --grad-accum 2, against `tacfilm train` on the same samples: every gradient within
          1e-4 of its tensor's norm, the batches equal byte for byte.
  features  --checkpointing and --grad-accum keep the gradients, --resume continues exactly,
          --merge runs in `tacfilm infer` as the adapters do.
  lerobot sim episodes (`tacfilm record`) exported by `tacfilm export --format lerobot` and
          read through LeRobotDataset give the batch their MCAP logs give; a 2-process torchrun
          trains on the dataset, and `tacfilm run` drives the sim arm with its output.

    tools/check_torch_trainer.sh [grads] [preprocess] [aug] [cross] [ddp] [features] [lerobot]
    (default: all)

Environment: TACFILM (the binary, default target/release/tacfilm), PYTHON (a Python with
torch, timm, transformers, peft, safetensors, tokenizers, mcap), TORCHRUN, CASES (fixture
names, comma-separated), LEROBOT_SITE (site-packages of an environment with lerobot, when
PYTHON has none). Prints one JSON line per check and exits non-zero when one fails.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from tacfilm_torch import data as D  # noqa: E402
from tacfilm_torch.policy import Config, Policy  # noqa: E402

TACFILM = os.environ.get("TACFILM", str(ROOT / "target/release/tacfilm"))
PYTHON = os.environ.get("PYTHON", sys.executable)
TORCHRUN = os.environ.get("TORCHRUN", str(Path(PYTHON).parent / "torchrun"))
FIX = ROOT / "tests/fixtures/train"
# `<case>@fresh`: the fixture's base without its adapters, so both trainers draw fresh factors
# from the same seed (the LoRA init is compared too); `<case>@full`: that base with --full;
# `tactile/<case>`: a policy of tests/fixtures/tactile/ with its released encoder (T3, Sparsh
# DINO / MAE / I-JEPA) converted by `tacfilm convert-tactile`, fresh adapters.
CASES = os.environ.get("CASES", "none,film_pre,film_hidden,concat_pooled,concat_patches,"
                                "cross_attn,film_pre_bf16,film_pre@fresh,film_pre@full,"
                                "tactile/t3_film,tactile/sparsh_dino_film,"
                                "tactile/sparsh_mae_concat,tactile/sparsh_ijepa_cross_attn"
                      ).split(",")
STEP_NS = 100_000_000
TOL = 1e-4
FAILED = []


def report(check, **kw):
    ok = kw.pop("ok")
    print(json.dumps({"check": check, "ok": ok, **kw}), flush=True)
    if not ok:
        FAILED.append(check)


def png(arr):
    b = io.BytesIO()
    Image.fromarray(arr.astype(np.uint8)).save(b, format="PNG")
    return b.getvalue()


def write_episode(path, cfg, steps=7, seed=0, prompt="insert the peg"):
    """A demonstration in `tacfilm record`'s layout (src/log/writer.rs): both cameras at the
    towers' size, touch at the encoder's size with its background, observations, actions of
    the policy's dimension, step 3 held by the safety layer."""
    from mcap.writer import CompressionType, Writer
    rng = np.random.default_rng(seed)
    S = cfg.img_size
    St = cfg.tactile["img_size"] if cfg.tactile else 16
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="check_torch_trainer")
        meta = {"task": "peg_insertion", "method": "teleop", "prompt": prompt,
                "checkpoint": "", "checkpoint_hash": "", "robot": "sim", "hz": "10",
                "started_unix_ns": "0"}
        w.add_metadata("episode", meta)
        schemas, chans = {}, {}

        def ch(topic, schema):
            if topic not in chans:
                if schema not in schemas:
                    schemas[schema] = w.register_schema(schema, "jsonschema", b"{}")
                chans[topic] = w.register_channel(topic, "json", schemas[schema])
            return chans[topic]

        seqs = {}

        def msg(topic, schema, t, obj):
            seqs[topic] = seqs.get(topic, 0) + 1
            w.add_message(ch(topic, schema), t, json.dumps(obj).encode(), t, seqs[topic])

        def image(topic, t, arr, frame="cam"):
            import base64
            msg(topic, "foxglove.CompressedImage", t,
                {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": frame,
                 "format": "png", "data": base64.b64encode(png(arr)).decode()})

        m = dict(meta, hz=10.0, started_unix_ns=0, extra={})
        msg("/episode", "tacfilm.EpisodeMeta", 0, m)
        image("/tactile/background", 0, np.full((St, St, 3), 40), "digit")
        for s in range(steps):
            t = 1000 + s * STEP_NS
            image("/camera/third_person", t, rng.integers(0, 256, (S, S, 3)))
            image("/camera/wrist", t, rng.integers(0, 256, (S, S, 3)), "wrist")
            image("/tactile", t, np.clip(40 + rng.integers(-30, 60, (St, St, 3)), 0, 255),
                  "digit")
            ang = 0.05 * s
            c, si = np.cos(ang), np.sin(ang)
            pose = [c, si, 0, 0, -si, c, 0, 0, 0, 0, 1, 0, 0.4 + 0.01 * s, -0.02 * s,
                    0.3 + 0.005 * s, 1.0]
            msg("/observation", "tacfilm.Observation", t, {
                "step": s, "q": [0.1] * 7, "dq": [0.0] * 7, "ee_pose": pose,
                "wrench": [0.5, 0, 1, 0, 0, 0], "gripper_width": 0.08 - 0.004 * s,
                "gripper_closed": False})
            a = [float(np.sin(s * 0.7 + k) * 0.01 * (k + 1)) for k in range(cfg.action_dim - 1)]
            a.append(1.0 if s > steps // 2 else 0.0)
            msg("/action", "tacfilm.Action", t + 1000, {
                "step": s, "chunk": s // 4, "index_in_chunk": s % 4, "action": a,
                "target_pose": pose, "gripper": 0.0, "held": s == 3})
        msg("/episode/label", "tacfilm.Label", 1000 + steps * STEP_NS,
            {"success": True, "direct": True, "note": ""})
        w.finish()


def run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n"
                           f"{r.stderr[-3000:]}")
    return r.stdout


def env():
    e = dict(os.environ, PYTHONPATH=str(ROOT / "python"), OMP_NUM_THREADS="1")
    return e


def rust_train(base, ep, out, *extra):
    return run([TACFILM, "train", str(base), "--data", str(ep), "--out", str(out),
                "--device", "cpu", "-q", *map(str, extra)])


def torch_train(base, ep, out, *extra):
    return run([PYTHON, "-m", "tacfilm_torch.train", str(base), "--data", str(ep), "--out",
                str(out), "--device", "cpu", "--threads", "1", *map(str, extra)], env=env())


def rel(a, b):
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


# ---- checks -------------------------------------------------------------------------------

def check_grads(tmp):
    for case in CASES:
        name, _, variant = case.partition("@")
        base = FIX / name
        d = tmp / f"grads_{name.replace('/', '_')}_{variant}"
        d.mkdir()
        if name.startswith("tactile/"):
            variant = "converted"
            shutil.copytree(ROOT / "tests/fixtures" / name, d / "base")
            base = d / "base"
            _convert_tactile(base)
        if variant in ("fresh", "full"):
            shutil.copytree(base, d / "base")
            base = d / "base"
            for f in ("adapter_model.safetensors", "adapter_config.json"):
                (base / f).unlink()
        cfg = Config(base)
        ep = d / "demo.mcap"
        write_episode(ep, cfg, seed=zlib.crc32(case.encode()) % 1000)
        flags = ["--no-shuffle", "--no-image-aug", "--lora-rank", "4", "--batch", "5",
                 "--steps", "1"] + (["--full"] if variant == "full" else [])
        rust_train(base, ep, d / "rs", *flags, "--dump-batch", d / "rs_batch.safetensors",
                   "--dump-grads", d / "rs_grads.safetensors")
        torch_train(base, ep, d / "py", *flags, "--dump-batch", d / "py_batch.safetensors",
                    "--dump-grads", d / "py_grads.safetensors")
        rb, pb = load_file(d / "rs_batch.safetensors"), load_file(d / "py_batch.safetensors")
        batch_diff = {}
        for k in rb:
            if rb[k].dtype in (torch.uint8, torch.int64):
                batch_diff[k] = int((rb[k].long() - pb[k].long()).abs().max())
            else:
                batch_diff[k] = float((rb[k] - pb[k]).abs().max())
        rg, pg = load_file(d / "rs_grads.safetensors"), load_file(d / "py_grads.safetensors")
        names_ok = set(rg) == set(pg)
        worst_k, worst = None, 0.0
        for k in rg:
            if k.endswith("attn.k_proj.bias"):     # softmax ignores a key bias: ~0 gradient
                continue
            e = rel(pg[k], rg[k])
            if e > worst:
                worst_k, worst = k, e
        # The L1 loss's gradient is sign(residual): how close the nearest residual is to 0.
        pol = Policy.load(base)
        model = pol.add_lora(4) if variant != "full" else pol
        stats = json.loads((d / "py" / "dataset_statistics.json").read_text())
        st = next(iter(stats.values()))
        with torch.no_grad():
            prop = (torch.from_numpy(np.stack([D.normalize(st["proprio"], p.numpy())
                                               for p in pb["proprio"]]))
                    if "proprio" in pb else None)
            pred = model(pb["images"], pb.get("tactile"), prop, pb["prompt_ids"])
            resid = float((pred - pb["targets"]).abs().min())
        # PyTorch on the fixture's own batch against the float64 reference.
        if variant:
            ok = (names_ok and batch_diff.get("images", 0) == 0 and worst <= TOL)
            report("grads", case=case, ok=ok, tensors=len(rg), names_equal=names_ok,
                   max_rel_torch_vs_rust=worst, worst_tensor=worst_k, min_abs_residual=resid,
                   batch_max_abs_diff=batch_diff)
            continue
        fx = load_file(base / "train.safetensors")
        fb = {k[6:]: v for k, v in fx.items() if k.startswith("batch.")}
        pol2 = Policy.load(base)
        m2 = pol2.add_lora(4)
        fst = json.loads((base / "dataset_statistics.json").read_text())
        fst = next(iter(fst.values()))
        prop = (torch.from_numpy(np.stack([D.normalize(fst["proprio"], p.numpy())
                                           for p in fb["proprio"]])) if "proprio" in fb else None)
        loss = (m2(fb["images"], fb.get("tactile"), prop, fb["prompt_ids"])
                - fb["targets"]).abs().mean()
        loss.backward()
        g64 = {k[5:]: v for k, v in fx.items() if k.startswith("grad.")}
        mine = pol2.trainable()
        f64_worst = max(rel(mine[k].grad, g64[k]) for k in g64
                        if not k.endswith("attn.k_proj.bias"))
        ok = (names_ok and batch_diff.get("images", 0) == 0
              and batch_diff.get("prompt_ids", 0) == 0
              and all(v < 1e-6 for k, v in batch_diff.items() if k not in ("images",
                                                                           "prompt_ids"))
              and worst <= TOL and f64_worst <= TOL)
        report("grads", case=case, ok=ok, tensors=len(rg), names_equal=names_ok,
               max_rel_torch_vs_rust=worst, worst_tensor=worst_k, min_abs_residual=resid,
               batch_max_abs_diff=batch_diff, max_rel_torch_vs_float64_fixture=f64_worst)


def _convert_tactile(base):
    tc = json.loads((base / "tacfilm.json").read_text())["tactile_encoder"]
    rel_dir = base / "released"
    common = ["--num-heads", str(tc["num_heads"]), "--out", str(base), "-q"]
    if tc["kind"] == "t3":
        run([TACFILM, "convert-tactile", "--kind", "t3", "--encoder",
             str(rel_dir / "encoders/digit.pth"), "--trunk", str(rel_dir / "trunk.pth"),
             "--img-mean", ",".join(map(str, tc["img_mean"])),
             "--img-std", ",".join(map(str, tc["img_std"])), *common])
    else:
        ckpt = next(p for p in sorted(rel_dir.iterdir()) if p.is_file())
        run([TACFILM, "convert-tactile", "--kind", "sparsh", "--ckpt", str(ckpt),
             "--img-size", str(tc["img_size"]), *common])


def check_preprocess(tmp):
    """Real-size DIGIT frames (320×240) through the trainer's tactile preprocessing against
    the upstream Sparsh / T3 code paths (tests/fixtures/tactile/preprocess)."""
    d = ROOT / "tests/fixtures/tactile/preprocess"
    e = load_file(d / "expected.safetensors")
    rd = lambda f: np.asarray(Image.open(d / f).convert("RGB"))
    fr, pv, bg = rd("frame.png"), rd("frame_prev.png"), rd("bg.png")
    st = json.loads((d / "expected.json").read_text())["t3_stats"]
    out = {}
    for S in (224, 32):
        u8 = torch.from_numpy(np.round(D.tactile_input(fr, pv, bg, S) * 255))
        out[f"sparsh_{S}_u8"] = float((u8 - e[f"sparsh_{S}_u8"].double()).abs().max())
        t3 = D.t3_input(fr, S, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
        out[f"t3_{S}"] = float((torch.from_numpy(t3) - e[f"t3_{S}"]).abs().max())
    t3s = D.t3_input(fr, 32, st["img_mean"], st["img_std"])
    out["t3_stats_32"] = float((torch.from_numpy(t3s) - e["t3_stats_32"]).abs().max())
    report("preprocess", ok=all(v == 0 for v in out.values()), max_abs_diff=out)


def check_aug(tmp):
    case = "film_pre"
    base = FIX / case
    cfg = Config(base)
    d = tmp / "aug"
    d.mkdir()
    ep = d / "demo.mcap"
    write_episode(ep, cfg, steps=9, seed=5)
    flags = ["--lora-rank", "4", "--batch", "4", "--steps", "1", "--seed", "11"]
    rust_train(base, ep, d / "rs", *flags, "--dump-batch", d / "rs.safetensors")
    torch_train(base, ep, d / "py", *flags, "--dump-batch", d / "py.safetensors")
    rb, pb = load_file(d / "rs.safetensors"), load_file(d / "py.safetensors")
    diff = (rb["images"].int() - pb["images"].int()).abs()
    tgt = float((rb["targets"] - pb["targets"]).abs().max())
    ok = int(diff.max()) <= 1 and tgt < 1e-6
    report("aug", ok=ok, pixels=diff.numel(), pixels_differing=int((diff > 0).sum()),
           max_pixel_diff=int(diff.max()), targets_max_abs_diff=tgt)


def infer_rust(ckpt, obs):
    out = run([TACFILM, "infer", str(ckpt), "--device", "cpu", "--json", "-q",
               "--prompt", obs["prompt"], *sum((["--image", str(p)] for p in obs["images"]), []),
               *(["--tactile", str(obs["tactile"]), "--tactile-prev", str(obs["tactile_prev"]),
                  "--tactile-bg", str(obs["bg"])] if obs.get("tactile") else []),
               "--proprio", ",".join(f"{v:.9g}" for v in obs["proprio"])])
    j = json.loads(out)
    for k in ("actions", "chunk", "action_chunk"):
        if k in j:
            return torch.tensor(j[k], dtype=torch.float64)
    raise KeyError(f"no action chunk in tacfilm infer's JSON: {sorted(j)}")


def infer_torch(ckpt, obs):
    """The PyTorch policy loaded from `ckpt` on the observation, un-normalised (model.md §5)."""
    pol = Policy.load(ckpt)
    model = pol.add_lora(4) if (Path(ckpt) / "adapter_model.safetensors").exists() else pol
    cfg = pol.cfg
    stats = json.loads((Path(ckpt) / "dataset_statistics.json").read_text())[cfg.unnorm_key]
    imgs = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in obs["images"]])[None]
    tac = None
    if obs.get("tactile"):
        rd = lambda p: np.asarray(Image.open(p).convert("RGB"))
        tac = torch.from_numpy(D.tactile_input(rd(obs["tactile"]), rd(obs["tactile_prev"]),
                                               rd(obs["bg"]), cfg.tactile["img_size"]))[None]
    s = stats["proprio"]
    p = np.asarray(obs["proprio"], np.float32)
    lo, hi = np.asarray(s["q01"], np.float32), np.asarray(s["q99"], np.float32)
    # model.md §5 (the runtime's normalize_proprio): no zeroing where min == max, unlike
    # training.md §2's normalisation of the training samples.
    pn = np.clip(np.where(s["mask"], 2 * (p - lo) / (hi - lo + np.float32(1e-8)) - 1, p),
                 -1, 1).astype(np.float32)
    ids = torch.tensor([D.PromptTokenizer(Path(ckpt) / "tokenizer.json").ids(obs["prompt"])])
    with torch.no_grad():
        x = model(torch.from_numpy(imgs), tac, torch.from_numpy(pn)[None], ids)[0].double()
    a = stats["action"]
    q01, q99 = torch.tensor(a["q01"]).double(), torch.tensor(a["q99"]).double()
    un = 0.5 * (x + 1) * (q99 - q01 + 1e-8) + q01
    # An unmasked dim that never varied (min == max: training made its target 0) gives its
    # constant back (src/checkpoint/config.rs `Bounds::unnormalize`).
    mn, mx = torch.tensor(a["min"]).double(), torch.tensor(a["max"]).double()
    raw = torch.where(mn == mx, mn, x)
    return torch.where(torch.tensor(a["mask"]), un, raw)


def check_cross(tmp):
    case = "film_pre"
    base = FIX / case
    cfg = Config(base)
    d = tmp / "cross"
    d.mkdir()
    ep = d / "demo.mcap"
    write_episode(ep, cfg, seed=3)
    flags = ["--no-shuffle", "--no-image-aug", "--lora-rank", "4", "--batch", "3",
             "--steps", "3"]
    rust_train(base, ep, d / "rs", *flags)
    torch_train(base, ep, d / "py", *flags)
    # Each continues from the other's output.
    more = ["--no-shuffle", "--no-image-aug", "--lora-rank", "4", "--batch", "3", "--steps", "1"]
    rust_train(d / "py", ep, d / "rs_from_py", *more)
    torch_train(d / "rs", ep, d / "py_from_rs", *more)
    rng = np.random.default_rng(9)
    S, St = cfg.img_size, cfg.tactile["img_size"]
    obs = {"prompt": "insert the peg", "images": [], "proprio": [0.43, -0.05, 0.31, 0, 0, 0.1,
                                                               0.03, -0.03, 0][:cfg.proprio_dim]}
    for i in range(cfg.num_images):
        p = d / f"img{i}.png"
        p.write_bytes(png(rng.integers(0, 256, (S, S, 3))))
        obs["images"].append(p)
    for k in ("tactile", "tactile_prev", "bg"):
        p = d / f"{k}.png"
        p.write_bytes(png(np.full((St, St, 3), 40) if k == "bg"
                          else np.clip(40 + rng.integers(-30, 60, (St, St, 3)), 0, 255)))
        obs[k] = p
    res = {}
    for name in ("rs", "py", "rs_from_py", "py_from_rs"):
        r, t = infer_rust(d / name, obs), infer_torch(d / name, obs)
        res[name] = (r, t)
    scale = max(float(v.abs().max()) for pair in res.values() for v in pair)
    diffs = {f"infer_vs_torch[{n}]": float((r - t).abs().max()) for n, (r, t) in res.items()}
    diffs["rust_out_vs_torch_out(3 steps)"] = float((res["rs"][1] - res["py"][1]).abs().max())
    w_rs = load_file(d / "rs" / "adapter_model.safetensors")
    w_py = load_file(d / "py" / "adapter_model.safetensors")
    wdiff = max(float((w_rs[k] - w_py[k]).abs().max()) for k in w_rs)
    ok = (set(w_rs) == set(w_py)
          and all(v <= 1e-4 * max(scale, 1.0) for k, v in diffs.items() if "infer_vs" in k))
    report("cross", ok=ok, action_scale=scale, max_abs_diff=diffs,
           adapters_after_3_steps_max_abs_diff=wdiff,
           files_rs=sorted(p.name for p in (d / "rs").iterdir()),
           files_py=sorted(p.name for p in (d / "py").iterdir()))


# The modes the two-rank check trains: (init --fusion, what to change in tacfilm.json).
DDP_MODES = {
    "film_pre": ("film", None),
    "film_post": ("film", {"placement": "post_attn"}),
    "concat_pooled": ("concat", None),
    "cross_attn": ("cross-attn", None),
}


def rel_norm(a, b):
    """|a − b| / |b| over the whole tensor (0 when both are zero)."""
    a, b = a.double(), b.double()
    d = float((a - b).norm())
    return d / float(b.norm()) if float(b.norm()) > 0 else d


def _zero_in_exact_arithmetic(name):
    """An attention key bias: softmax ignores a shift common to all of a query's scores, so its
    gradient is exactly zero and both trainers return rounding noise (compared by size only)."""
    return name.endswith("k_proj.bias")


def _grad_agreement(got, want):
    """The worst tensor of `got` against `want` by `rel_norm` (key biases left out, see
    `_zero_in_exact_arithmetic`), and whether the names agree."""
    worst = max(((rel_norm(got[k], want[k]), k) for k in want
                 if k in got and not _zero_in_exact_arithmetic(k)), default=(0.0, ""))
    return worst, set(got) == set(want)


def _sim_policy(tmp, name, fusion, edit):
    """A fresh tiny-tacfilm policy of this mode with two images, two 2 s episodes of it on the
    built-in sim arm (`tacfilm run`), three steps of `tacfilm train` on them (so the adapters
    and the fusion weights are not zero), and those episodes exported as a LeRobot dataset."""
    init = tmp / f"{name}_init"
    run([TACFILM, "init", "--config", "tiny-tacfilm", "--fusion", fusion, "--num-images", "2",
         "--seed", "11", "--out", str(init), "-q"])
    if edit:
        tj = json.loads((init / "tacfilm.json").read_text())
        tj["film"].update(edit)
        (init / "tacfilm.json").write_text(json.dumps(tj, indent=2))
    logs = tmp / f"{name}_logs"
    logs.mkdir()
    for i in range(2):
        run([TACFILM, "run", str(init), "--robot", "sim", "--camera", "synthetic", "--tactile",
             "synthetic", "--max-seconds", "2", "--log", str(logs / f"ep{i}.mcap"),
             "--no-realtime", "--device", "cpu", "--seed", str(i), "-q"])
    base = tmp / f"{name}_base"
    rust_train(init, logs, base, "--steps", "3", "--batch", "2", "--lora-rank", "4")
    ds = tmp / f"{name}_lerobot"
    run([TACFILM, "export", "--format", "lerobot", "--out", str(ds), str(logs), "-q"])
    return base, logs, ds


def check_ddp(tmp):
    """One step of `torchrun` with 2 ranks against one process and against `tacfilm train` on
    the same samples, for every mode: 2 ranks × 2 vs 1 × 4 vs `tacfilm train --batch 4`; 2
    ranks × 1 vs `--batch 2`; 2 ranks × 1 × `--grad-accum 2` and 1 × 2 × `--grad-accum 2` vs
    `--batch 4`. `tacfilm train` reads the LeRobot export; the PyTorch trainer reads it through
    LeRobotDataset when lerobot is importable (else the MCAP logs, which `tacfilm train` reads
    to the same batch bit for bit). Gradients within TOL of each tensor's norm; the dumped
    batches (images included, camera frames resized from the sim's 64²) equal byte for byte."""
    launcher = _lerobot_launcher(tmp)
    modes = [m for m in os.environ.get("DDP_MODES", ",".join(DDP_MODES)).split(",") if m]
    for name in modes:
        fusion, edit = DDP_MODES[name]
        d = tmp / f"ddp_{name}"
        d.mkdir()
        base, logs, ds = _sim_policy(d, name, fusion, edit)
        torch_data = ds if launcher else logs
        flags = ["--steps", "1", "--no-shuffle", "--no-image-aug", "--lr", "1e-4",
                 "--lora-rank", "4", "--seed", "3", "--device", "cpu"]
        tflags = flags + ["--threads", "1"]
        module = [str(launcher)] if launcher else ["-m", "tacfilm_torch.train"]

        def rust(tag, *extra):
            rust_train(base, ds, d / f"r_{tag}", *flags[:-2], *extra,
                       "--dump-grads", d / f"g_r_{tag}.safetensors",
                       "--dump-batch", d / f"b_r_{tag}.safetensors")
            return load_file(d / f"g_r_{tag}.safetensors")

        def torch_one(tag, *extra):
            run([PYTHON, *module, str(base), "--data", str(torch_data), "--out",
                 str(d / f"t_{tag}"), *tflags, *map(str, extra),
                 "--dump-grads", str(d / f"g_t_{tag}.safetensors"),
                 "--dump-batch", str(d / f"b_t_{tag}.safetensors")], env=env())
            return load_file(d / f"g_t_{tag}.safetensors")

        def torch_two(tag, *extra):
            launch = ([str(launcher)] if launcher else ["-m", "tacfilm_torch.train"])
            run([TORCHRUN, "--standalone", "--nproc_per_node", "2", *launch, str(base),
                 "--data", str(torch_data), "--out", str(d / f"t2_{tag}"), *tflags,
                 *map(str, extra), "--dump-grads", str(d / f"g_t2_{tag}.safetensors"),
                 "--dump-batch", str(d / f"b_t2_{tag}.safetensors")], env=env())
            return load_file(d / f"g_t2_{tag}.safetensors")

        r4, r2 = rust("b4", "--batch", "4"), rust("b2", "--batch", "2")
        t4 = torch_one("b4", "--batch", "4")
        pairs = {
            "2x2_vs_1x4": (torch_two("2x2", "--batch", "2"), t4),
            "2x2_vs_rust_batch4": (load_file(d / "g_t2_2x2.safetensors"), r4),
            "1x4_vs_rust_batch4": (t4, r4),
            "2x1_vs_rust_batch2": (torch_two("2x1", "--batch", "1"), r2),
            "2x1_accum2_vs_rust_batch4": (torch_two("2x1a2", "--batch", "1", "--grad-accum",
                                                    "2"), r4),
            "1x2_accum2_vs_rust_batch4": (torch_one("1x2a2", "--batch", "2", "--grad-accum",
                                                    "2"), r4),
        }
        worst, ok = {}, True
        for k, (got, want) in pairs.items():
            (w, t), names = _grad_agreement(got, want)
            worst[k] = {"rel_norm": w, "tensor": t, "names_equal": names}
            ok &= names and w <= TOL
        key_bias = max((float(g[k].abs().max()) for g in (r4, t4) for k in g
                        if _zero_in_exact_arithmetic(k)), default=0.0)
        b_t, b_r = load_file(d / "b_t_b4.safetensors"), load_file(d / "b_r_b4.safetensors")
        batch_diff = {k: float((b_t[k].double() - b_r[k].double()).abs().max()) for k in b_r}
        b_2 = load_file(d / "b_t2_2x2.safetensors")
        rank0_first_half = all(torch.equal(b_2[k], b_t[k][:2]) for k in b_2)
        ok &= all(v == 0 for v in batch_diff.values()) and set(b_t) == set(b_r)
        ok &= rank0_first_half
        report("ddp", case=name, ok=ok, data="lerobot" if launcher else "mcap (no lerobot)",
               tensors=len(r4), worst=worst, batch_max_abs_diff_torch_vs_rust=batch_diff,
               key_bias_grad_max_abs=key_bias,
               rank0_batch_is_first_half=rank0_first_half)


def check_features(tmp):
    """The PyTorch trainer's own options: --checkpointing and --grad-accum leave the
    gradients as they are, --resume continues exactly, --merge writes shards that
    `tacfilm infer` runs as the unmerged adapters."""
    base = FIX / "film_pre"
    cfg = Config(base)
    d = tmp / "features"
    d.mkdir()
    ep = d / "demo.mcap"
    write_episode(ep, cfg, steps=9, seed=6)
    f = ["--lora-rank", "4", "--no-image-aug", "--seed", "5"]
    g = lambda n: load_file(d / f"{n}.safetensors")
    torch_train(base, ep, d / "a", *f, "--batch", "4", "--steps", "1", "--dump-grads",
                d / "plain.safetensors")
    torch_train(base, ep, d / "b", *f, "--batch", "4", "--steps", "1", "--checkpointing",
                "--dump-grads", d / "ckpt.safetensors")
    torch_train(base, ep, d / "c", *f, "--batch", "2", "--grad-accum", "2", "--steps", "1",
                "--dump-grads", d / "accum.safetensors")
    plain, ckpt, accum = g("plain"), g("ckpt"), g("accum")
    ckpt_diff = max(rel(ckpt[k], plain[k]) for k in plain if plain[k].abs().max() > 0)
    accum_diff = max(rel(accum[k], plain[k]) for k in plain
                     if not k.endswith("k_proj.bias") and plain[k].abs().max() > 0)
    torch_train(base, ep, d / "r", *f, "--batch", "3", "--steps", "2")
    torch_train(base, ep, d / "r", *f, "--batch", "3", "--steps", "4", "--resume")
    torch_train(base, ep, d / "s", *f, "--batch", "3", "--steps", "4")
    ra, sa = (load_file(d / x / "adapter_model.safetensors") for x in ("r", "s"))
    resume_diff = max(float((ra[k] - sa[k]).abs().max()) for k in sa)
    log_rows = len((d / "r" / "train_log.csv").read_text().strip().splitlines()) - 1
    torch_train(base, ep, d / "m", *f, "--batch", "3", "--steps", "4", "--merge")
    rng = np.random.default_rng(2)
    S, St = cfg.img_size, cfg.tactile["img_size"]
    obs = {"prompt": "insert the peg", "images": [], "proprio": [0.42, -0.04, 0.31, 0.0, 0.0]}
    for i in range(cfg.num_images):
        p = d / f"img{i}.png"
        p.write_bytes(png(rng.integers(0, 256, (S, S, 3))))
        obs["images"].append(p)
    for k in ("tactile", "tactile_prev", "bg"):
        p = d / f"{k}.png"
        p.write_bytes(png(np.full((St, St, 3), 40) if k == "bg"
                          else np.clip(40 + rng.integers(-30, 60, (St, St, 3)), 0, 255)))
        obs[k] = p
    merged, unmerged = infer_rust(d / "m", obs), infer_rust(d / "s", obs)
    merge_diff = float((merged - unmerged).abs().max())
    refused = subprocess.run([TACFILM, "train", str(base), "--data", str(ep), "--out",
                              str(d / "r"), "--device", "cpu", "--resume", "--steps", "6",
                              "--lora-rank", "4"], capture_output=True, text=True)
    ok = (ckpt_diff == 0.0 and accum_diff < 1e-5 and resume_diff == 0.0 and log_rows == 4
          and merge_diff < 1e-4 and refused.returncode != 0
          and not (d / "m" / "adapter_model.safetensors").exists())
    report("features", ok=ok, checkpointing_grad_max_rel=ckpt_diff,
           grad_accum_2x2_vs_4_max_rel=accum_diff, resume_2_then_4_vs_4_max_abs=resume_diff,
           merge_vs_adapters_infer_max_abs=merge_diff,
           rust_resume_of_torch_state=refused.stderr.strip().splitlines()[-1:])


def _lerobot_launcher(tmp):
    """A script that runs tacfilm_torch.train with lerobot importable: from PYTHON itself, or
    from LEROBOT_SITE (another environment's site-packages, appended after PYTHON's own so its
    torch stays the one used)."""
    site_dir = os.environ.get("LEROBOT_SITE", "")
    p = tmp / "train_with_lerobot.py"
    p.write_text("import site, sys, runpy\n"
                 + (f"site.addsitedir({site_dir!r})\n" if site_dir else "")
                 + "runpy.run_module('tacfilm_torch.train', run_name='__main__', "
                   "alter_sys=True)\n")
    probe = subprocess.run([PYTHON, "-c", "import runpy,site\n"
                            + (f"site.addsitedir({site_dir!r})\n" if site_dir else "")
                            + "import lerobot.datasets.lerobot_dataset"],
                           capture_output=True, text=True, env=env())
    return p if probe.returncode == 0 else None


def check_lerobot(tmp):
    """Sim episodes from `tacfilm record`, exported with `tacfilm export --format lerobot`,
    read through LeRobotDataset: the batch equals the one from the same episodes' MCAP logs
    (cameras up to the JPEG decoder) and `tacfilm train --data DS`'s (cameras up to the
    resize's JPEG codec and Lanczos filter, PIL's against the image crate's); a 2-process
    torchrun trains on it, and `tacfilm run` drives the sim arm with what it wrote."""
    d = tmp / "lerobot"
    d.mkdir()
    launcher = _lerobot_launcher(d)
    if launcher is None:
        report("lerobot", ok=False, error="lerobot is not importable (install it, or set "
                                          "LEROBOT_SITE to its site-packages)")
        return
    run([TACFILM, "record", "--teleop", "scripted", "--robot", "sim", "--camera", "synthetic",
         "--wrist-camera", "synthetic", "--tactile", "synthetic", "--episodes", "2", "--out",
         str(d / "rec"), "--task", "peg_insertion", "--prompt", "insert the peg",
         "--max-seconds", "1.5", "--label", "success", "-q"], stdin=subprocess.DEVNULL)
    run([TACFILM, "export", str(d / "rec"), "--format", "lerobot", "--out", str(d / "ds"),
         "-q"])
    # The fixture's base with the sim arm's 7-d actions (a fresh action head).
    base = d / "base"
    shutil.copytree(FIX / "film_pre", base)
    for f in base.glob("action_head--*"):
        f.unlink()
    (base / "train.safetensors").unlink()
    tj = json.loads((base / "tacfilm.json").read_text())
    tj["action_dim"] = 7
    (base / "tacfilm.json").write_text(json.dumps(tj, indent=2))
    a7 = {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [-1.0] * 7, "max": [1.0] * 7,
          "q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}
    for f in ("dataset_statistics.json", "config.json"):
        j = json.loads((base / f).read_text())
        for entry in (j if f != "config.json" else j["norm_stats"]).values():
            entry["action"] = a7
        (base / f).write_text(json.dumps(j, indent=2))
    from safetensors.torch import save_file
    from tacfilm_torch.modules import L1RegressionActionHead
    torch.manual_seed(0)
    head = L1RegressionActionHead(Config(base).llm_dim, 7)       # PyTorch's default init
    save_file({k: v.contiguous() for k, v in head.state_dict().items()},
              base / "action_head--0_checkpoint.safetensors")
    flags = ["--no-shuffle", "--no-image-aug", "--lora-rank", "4", "--batch", "6",
             "--steps", "1", "--device", "cpu", "--threads", "1"]
    rust_train(base, d / "ds", d / "rs", *flags[:-4], "--dump-batch", d / "rs.safetensors")
    py = lambda data, out, *x: run([PYTHON, str(launcher), str(base), "--data", str(data),
                                    "--out", str(out), *map(str, x)], env=env())
    py(d / "ds", d / "py_ds", *flags, "--dump-batch", d / "py_ds.safetensors")
    py(d / "rec", d / "py_mcap", *flags, "--dump-batch", d / "py_mcap.safetensors")
    rb, lb, mb = (load_file(d / f"{n}.safetensors") for n in ("rs", "py_ds", "py_mcap"))
    lr_vs_mcap = {k: float((lb[k].double() - mb[k].double()).abs().max()) for k in mb}
    lr_vs_rust = {k: float((lb[k].double() - rb[k].double()).abs().max()) for k in rb}
    px = (lb["images"].int() - rb["images"].int()).abs()
    out = run([TORCHRUN, "--standalone", "--nproc_per_node", "2", str(launcher), str(base),
               "--data", str(d / "ds"), "--out", str(d / "ddp"), "--lora-rank", "4",
               "--batch", "2", "--steps", "3", "--device", "cpu", "--threads", "1",
               "--dump-weights", str(d / "w")], env=env())
    r0, r1 = load_file(d / "w/rank0.safetensors"), load_file(d / "w/rank1.safetensors")
    identical = all(torch.equal(r0[k], r1[k]) for k in r0)
    loop = run([TACFILM, "run", str(d / "ddp"), "--robot", "sim", "--camera", "synthetic",
                "--wrist-camera", "synthetic", "--tactile", "synthetic", "--log",
                str(d / "run.mcap"), "--max-seconds", "1.5", "--device", "cpu", "--json", "-q"])
    summary = json.loads(loop[loop.index("{"):])
    # One decode and one resize for every reader (docs/datasets.md): the images are equal.
    ok = (all(v == 0 for v in lr_vs_mcap.values())
          and all(lr_vs_rust[k] < 1e-6 for k in lr_vs_rust if k != "images")
          and lr_vs_rust["images"] == 0
          and identical and (d / "run.mcap").exists())
    report("lerobot", ok=ok, frames=int(json.loads((d / "ds/meta/info.json").read_text())
                                        ["total_frames"]),
           lerobot_vs_mcap_batch_max_abs_diff=lr_vs_mcap,
           camera_pixels_differing_from_mcap=int(((lb["images"].int() - mb["images"].int())
                                                  .abs() > 0).sum()),
           lerobot_vs_rust_batch_max_abs_diff=lr_vs_rust,
           camera_pixels_differing_from_rust=f"{int((px > 0).sum())}/{px.numel()} "
                                             f"(max {int(px.max())}: JPEG + Lanczos resize "
                                             "of 64² frames, PIL against the runtime)",
           ddp_ranks_bitwise_identical=identical, torchrun=out.strip().splitlines()[-1:],
           run_summary={k: summary.get(k) for k in list(summary)[:8]})


def _initial(base, names):
    pol = Policy.load(base)
    pol.add_lora(4)
    return {k: p.detach() for k, p in pol.trainable().items() if k in names}


def main():
    which = sys.argv[1:] or ["grads", "preprocess", "aug", "cross", "ddp", "features",
                             "lerobot"]
    with tempfile.TemporaryDirectory(prefix="check_torch_trainer_") as t:
        tmp = Path(t)
        for w in which:
            try:
                {"grads": check_grads, "preprocess": check_preprocess, "aug": check_aug, "cross": check_cross,
                 "ddp": check_ddp, "features": check_features,
                 "lerobot": check_lerobot}[w](tmp)
            except Exception as e:                  # one check's failure, the others still run
                report(w, ok=False, error=f"{type(e).__name__}: {e}"[:3000])
    if FAILED:
        print(f"FAILED: {', '.join(FAILED)}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
