#!/usr/bin/env python3
"""Check a `tacfilm export --format lerobot` dataset with lerobot's own reader.

Loads DS with `lerobot.datasets.lerobot_dataset.LeRobotDataset` (root=DS, offline) and compares
every frame with the episode logs it was exported from, read independently of tacfilm with the
`mcap` package:

- the steps: the logged actions the safety layer did not hold, in step order;
- `action` (float32 of the logged action) and `observation.state` (EE position, axis-angle of
  O_T_EE's rotation, +-gripper_width/2, computed here from `/observation`);
- every `observation.images.<camera>`: the newest `/camera/<camera>` frame at or before the
  step, decoded, pixel for pixel (lerobot gives floats in [0, 1]; x255 must give the bytes back);
- `observation.images.tactile` / `tactile_prev`: the two `/tactile` frames `/tactile/pair` names
  for the step (by sequence number), pixel for pixel;
- `timestamp` (seconds from the episode's first step), `task` (the prompt) and the episode's
  `outcome` against `/episode/label`.

Needs `pip install lerobot mcap` (lerobot 0.4.x reads codebase_version v3.0). Usage:

    python tools/check_lerobot.py DS LOG_DIR_OR_FILES... [--json]

LOG_DIR is the folder `tacfilm export` was given (its `discarded/` is left out, files in sorted
order, as export orders them). Prints one line per episode and a summary; exit status 1 on any
mismatch.
"""

import argparse
import base64
import io
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np
from mcap.reader import make_reader
from PIL import Image


def log_files(paths):
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(
                f for f in sorted(p.rglob("*.mcap")) if "discarded" not in f.relative_to(p).parts
            )
        else:
            out.append(p)
    return out


def read_log(path):
    """Messages of the topics the check needs: topic -> [(log_time, json)]."""
    want = {"/observation", "/action", "/tactile", "/tactile/pair", "/episode/label", "/episode"}
    out = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            t = channel.topic
            if t in want or t.startswith("/camera/"):
                out.setdefault(t, []).append((message.log_time, json.loads(message.data)))
    return out


def decode(msg):
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(msg["data"]))).convert("RGB"))


def proprio(o):
    m = np.array(o["ee_pose"], dtype=np.float64).reshape(4, 4).T  # column-major O_T_EE
    r, t = m[:3, :3], m[:3, 3]
    ang = math.acos(max(-1.0, min(1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0)))
    if abs(ang) < 1e-9:
        aa = [0.0, 0.0, 0.0]
    else:
        k = ang / (2.0 * max(math.sin(ang), 1e-9))
        aa = [(r[2, 1] - r[1, 2]) * k, (r[0, 2] - r[2, 0]) * k, (r[1, 0] - r[0, 1]) * k]
    g = o["gripper_width"]
    return np.array([t[0], t[1], t[2], *aa, g / 2.0, -g / 2.0], dtype=np.float64).astype(np.float32)


def to_u8(x):
    """lerobot's image tensor (C, H, W) float in [0, 1] back to (H, W, C) bytes."""
    a = x.numpy() if hasattr(x, "numpy") else np.asarray(x)
    return np.rint(np.transpose(a, (1, 2, 0)) * 255.0).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ds")
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/" + Path(a.ds).name, root=a.ds)
    files = log_files(a.logs)
    eps = ds.meta.episodes
    problems = []
    report = {"dataset": str(a.ds), "lerobot_frames": len(ds), "episodes": []}
    if len(files) != ds.meta.total_episodes:
        problems.append(f"{len(files)} logs, {ds.meta.total_episodes} episodes in the dataset")
    cams = [k for k in ds.meta.camera_keys if not k.startswith("observation.images.tactile")]
    worst = {"state": 0.0, "action": 0.0, "timestamp": 0.0}
    compared = {"frames": 0, "images": 0, "tactile_pairs": 0}
    for e, path in enumerate(files[: ds.meta.total_episodes]):
        msgs = read_log(path)
        obs = {m["step"]: (t, m) for t, m in msgs.get("/observation", [])}
        steps = sorted(
            {m["step"]: (obs[m["step"]][0], obs[m["step"]][1], m["action"])
             for _, m in msgs.get("/action", [])
             if not m["held"] and m["action"] and m["step"] in obs}.items()
        )
        ep = eps[e]
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        bad = []
        if hi - lo != len(steps):
            bad.append(f"{hi - lo} frames in the dataset, {len(steps)} executed steps in the log")
        frames = {c: msgs.get("/camera/" + c[len("observation.images."):], []) for c in cams}
        tactile = {m.get("sequence"): m for _, m in msgs.get("/tactile", [])}
        pairs = {m["step"]: m for _, m in msgs.get("/tactile/pair", [])}
        meta = dict(msgs["/episode"][0][1]) if msgs.get("/episode") else {}
        t0 = steps[0][1][0] if steps else 0
        for i, (step, (t, o, act)) in enumerate(steps[: hi - lo]):
            item = ds[lo + i]
            compared["frames"] += 1
            if item["episode_index"].item() != e or item["frame_index"].item() != i:
                bad.append(f"frame {i}: episode/frame index {item['episode_index']}/{item['frame_index']}")
            d = float(np.max(np.abs(item["action"].numpy() - np.array(act, dtype=np.float32))))
            worst["action"] = max(worst["action"], d)
            if d != 0.0:
                bad.append(f"step {step}: action differs by {d:g}")
            d = float(np.max(np.abs(item["observation.state"].numpy() - proprio(o))))
            worst["state"] = max(worst["state"], d)
            if d > 1e-6:
                bad.append(f"step {step}: observation.state differs by {d:g}")
            d = abs(item["timestamp"].item() - (t - t0) / 1e9)
            worst["timestamp"] = max(worst["timestamp"], d)
            if d > 1e-6:
                bad.append(f"step {step}: timestamp differs by {d:g} s")
            want_task = meta.get("prompt") or meta.get("task", "")
            if item["task"] != want_task:
                bad.append(f"step {step}: task {item['task']!r}, log prompt {want_task!r}")
            for c in cams:
                fr = frames[c]
                j = max(0, sum(1 for ft, _ in fr if ft <= t) - 1)
                if not fr:
                    bad.append(f"{c}: no frames in the log")
                    continue
                compared["images"] += 1
                if not np.array_equal(to_u8(item[c]), decode(fr[j][1])):
                    bad.append(f"step {step}: {c} differs from the logged frame")
            if "observation.images.tactile" in item:
                p = pairs.get(step)
                if p is None:
                    bad.append(f"step {step}: no /tactile/pair in the log")
                else:
                    compared["tactile_pairs"] += 1
                    for key, seq in (("observation.images.tactile", p["seq"]),
                                     ("observation.images.tactile_prev", p["prev_seq"])):
                        if not np.array_equal(to_u8(item[key]), decode(tactile[seq])):
                            bad.append(f"step {step}: {key} differs from /tactile frame {seq}")
        labels = msgs.get("/episode/label", [])
        if labels:
            l = labels[-1][1]
            want = "direct" if l["direct"] else ("success" if l["success"] else "fail")
        else:
            want = None
        if ep.get("outcome") != want:
            bad.append(f"outcome {ep.get('outcome')!r}, log label {want!r}")
        report["episodes"].append(
            {"episode": e, "log": str(path), "frames": hi - lo, "outcome": ep.get("outcome"),
             "problems": bad})
        if not a.json:
            print(f"episode {e} ({path.name}): {hi - lo} frames, outcome {ep.get('outcome')}: "
                  + ("ok" if not bad else f"{len(bad)} problem(s): {bad[0]}"))
        problems.extend(f"{path}: {b}" for b in bad)
    report.update(compared)
    report["worst_abs_diff"] = worst
    report["problems"] = problems
    if a.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"lerobot {__import__('lerobot').__version__} read {len(ds)} frames of "
            f"{ds.meta.total_episodes} episodes (codebase_version {ds.meta.info['codebase_version']}); "
            f"compared {compared['frames']} frames, {compared['images']} camera images, "
            f"{compared['tactile_pairs']} tactile pairs; worst |diff|: state {worst['state']:.3g}, "
            f"action {worst['action']:.3g}, timestamp {worst['timestamp']:.3g} s; "
            f"{len(problems)} problem(s)"
        )
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
