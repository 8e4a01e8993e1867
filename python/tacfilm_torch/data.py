"""Training samples (training.md §2) from our MCAP episodes or a LeRobot dataset.

What `tacfilm train` does, restated: steps the safety layer held dropped, failures skipped
unless asked, per step the newest camera frames at or before the observation, the tactile pair
`frame_stride` sensor frames apart (or the pair the loop logged), proprio as `tacfilm run`
builds it, the chunk of actions clamped at the episode's end; statistics over every step,
`bounds_q99` normalisation; OFT's image augmentation; the sample order and augmentation draws
from the project's SplitMix64 stream, so one process with the same seed sees the batches
`tacfilm train` sees.

Our episodes are MCAP files whose messages are JSON (src/log/writer.rs): `/observation`,
`/action`, `/camera/third_person`, `/camera/wrist`, `/tactile`, `/tactile/background`,
`/tactile/pair` (foxglove.CompressedImage with base64 PNG/JPEG for the images), `/episode`,
`/episode/label`, and the `episode` metadata record.
"""

from __future__ import annotations

import base64
import bisect
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

M64 = (1 << 64) - 1


class SplitMix64:
    """src/rng.rs."""

    def __init__(self, seed):
        self.s = (seed ^ 0x9E3779B97F4A7C15) & M64

    def next_u64(self):
        self.s = (self.s + 0x9E3779B97F4A7C15) & M64
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)

    def uniform(self):
        """Uniform in [-1, 1), computed in f32 as the Rust generator does."""
        v = np.float32(self.next_u64() >> 40) / np.float32(1 << 24)
        return np.float32(v * np.float32(2.0) - np.float32(1.0))

    def below(self, n):
        return self.next_u64() % n


# ---- MCAP ---------------------------------------------------------------------------------

@dataclass
class LoggedImage:
    t_ns: int
    seq: int | None
    rgb: np.ndarray          # HWC u8


@dataclass
class RawEpisode:
    path: Path
    meta: dict = field(default_factory=dict)
    label: dict | None = None
    observations: list = field(default_factory=list)       # (t, record)
    actions: list = field(default_factory=list)            # (t, record)
    pairs: list = field(default_factory=list)              # (t, record)
    images: dict = field(default_factory=dict)             # topic -> [LoggedImage]


IMAGE_TOPICS = ("/camera/third_person", "/camera/wrist", "/tactile", "/tactile/background")


def _decode(msg):
    data = base64.b64decode(msg["data"])
    if data[:2] == b"\xff\xd8":
        require_libjpeg_turbo()
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def read_mcap(path, need_images=IMAGE_TOPICS):
    """One episode log. A truncated file (a run that was killed) gives what precedes the
    damage, as `tacfilm`'s reader does."""
    from mcap.reader import NonSeekingReader
    ep = RawEpisode(Path(path))
    episode_msg = None
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=False, record_size_limit=None)
        try:
            for meta in reader.iter_metadata():
                if meta.name == "episode":
                    ep.meta = dict(meta.metadata)
        except Exception:
            pass
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=False, record_size_limit=None)
        try:
            for _schema, channel, message in reader.iter_messages():
                topic, t = channel.topic, message.log_time
                if topic in ("/observation", "/action", "/tactile/pair", "/episode",
                             "/episode/label"):
                    rec = json.loads(message.data)
                    if topic == "/observation":
                        ep.observations.append((t, rec))
                    elif topic == "/action":
                        ep.actions.append((t, rec))
                    elif topic == "/tactile/pair":
                        ep.pairs.append((t, rec))
                    elif topic == "/episode":
                        episode_msg = rec
                    else:
                        ep.label = rec
                elif topic in need_images:
                    rec = json.loads(message.data)
                    ep.images.setdefault(topic, []).append(
                        LoggedImage(t, rec.get("sequence"), _decode(rec)))
        except Exception as e:                       # a damaged tail: keep what was read
            if not ep.actions:
                raise ValueError(f"{path}: unreadable MCAP ({e})") from e
    if not ep.meta and episode_msg is not None:
        ep.meta = {k: v for k, v in episode_msg.items() if isinstance(v, (str, int, float))}
    return ep


def episode_files(paths):
    """Every `.mcap` under the given files and directories, sorted within each directory."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            def walk(d):
                for e in sorted(d.iterdir()):
                    if e.is_dir():
                        walk(e)
                    elif e.suffix == ".mcap":
                        out.append(e)
            walk(p)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such episode file or directory")
    if not out:
        raise ValueError(f"no episodes: {', '.join(map(str, paths))} holds no .mcap log")
    return out


# ---- preprocessing (model.md §3, §6) --------------------------------------------------------

def require_libjpeg_turbo():
    """The runtime decodes and round-trips JPEG as libjpeg-turbo does (tests/images.rs pins it
    to PIL's bytes); a PIL on another libjpeg gives other pixels, so it is refused."""
    from PIL import features

    if not features.check_feature("libjpeg_turbo"):
        raise RuntimeError(
            "this Pillow is not built on libjpeg-turbo: its JPEG pixels differ from "
            "`tacfilm train`'s (every Pillow wheel from PyPI is; a distribution's may not be)")


def camera_image(rgb, size):
    """model.md §6: an image already `size²` is untouched; any other gets OFT's JPEG (quality
    95) round trip and an antialiased Lanczos resize. PIL's codec (libjpeg-turbo) and filter:
    the runtime computes the same bytes (tests/images.rs)."""
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    require_libjpeg_turbo()
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    img = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    return np.asarray(img.resize((size, size), Image.LANCZOS))


def subtract_background(frame, bg):
    """`d = floor(clip((I − bg)/255 + 0.5, 0, 1)·255)` in f64, kept 8-bit (Sparsh)."""
    if frame.shape != bg.shape:
        raise ValueError(f"tactile frame is {frame.shape} but the background is {bg.shape}")
    v = np.clip((frame.astype(np.float64) - bg.astype(np.float64)) / 255.0 + 0.5, 0.0, 1.0)
    return (v * 255.0).astype(np.uint8)


def tactile_frame(frame, size):
    """A landscape frame rotated 90° clockwise, then PIL's bilinear resize (antialiased) to
    `size²` unless already that size."""
    f = np.rot90(frame, k=-1) if frame.shape[1] > frame.shape[0] else frame
    if f.shape[0] == size and f.shape[1] == size:
        return np.ascontiguousarray(f)
    return np.asarray(Image.fromarray(np.ascontiguousarray(f)).resize((size, size),
                                                                      Image.BILINEAR))


def tactile_input(cur, prev, bg, size):
    """[6, size, size] f32 in [0, 1]: the current frame's channels, then the earlier one's."""
    out = []
    for f in (cur, prev):
        if bg is not None:
            f = subtract_background(f, bg)
        f = tactile_frame(f, size)
        out.append(np.transpose(f, (2, 0, 1)).astype(np.float32) / np.float32(255.0))
    return np.concatenate(out, axis=0)


def t3_input(frame, size, mean, std):
    """T3's input [3, S, S] (model.md §3): the shorter side resized to ⌊S·256/224⌋ (PIL
    bilinear, antialiased), the centre S² crop (torchvision's rounding), `/255`, then
    `(x − mean)/std` in f32. A frame already S² is taken as it is."""
    h, w = frame.shape[:2]
    if (h, w) != (size, size):
        short = size * 256 // 224
        nw, nh = (short, short * h // w) if w <= h else (short * w // h, short)
        f = np.asarray(Image.fromarray(frame).resize((nw, nh), Image.BILINEAR))
        top, left = int(round((nh - size) / 2.0)), int(round((nw - size) / 2.0))
        frame = f[top:top + size, left:left + size]
    x = np.transpose(frame, (2, 0, 1)).astype(np.float32) / np.float32(255.0)
    m = np.asarray(mean, np.float32)[:, None, None]
    s = np.asarray(std, np.float32)[:, None, None]
    return ((x - m) / s).astype(np.float32)


def encoder_input(tc, cur, prev, bg):
    """The tactile encoder's input for its kind: Sparsh's frame pair, or T3's one frame."""
    if tc.get("kind") == "t3":
        return t3_input(cur, tc["img_size"], tc.get("img_mean", [0.485, 0.456, 0.406]),
                        tc.get("img_std", [0.229, 0.224, 0.225]))
    return tactile_input(cur, prev, bg, tc["img_size"])


def quat_from_rotation(r):
    """src/io/mod.rs `quat_from_rotation`: Shepperd's method, unit `[w, x, y, z]`."""
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > max(r[0][0], r[1][1], r[2][2]):
        s = math.sqrt(max(1.0 + tr, 0.0)) * 2.0
        q = [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    elif r[0][0] >= r[1][1] and r[0][0] >= r[2][2]:
        s = math.sqrt(max(1.0 + r[0][0] - r[1][1] - r[2][2], 0.0)) * 2.0
        q = [(r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
    elif r[1][1] >= r[2][2]:
        s = math.sqrt(max(1.0 - r[0][0] + r[1][1] - r[2][2], 0.0)) * 2.0
        q = [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s]
    else:
        s = math.sqrt(max(1.0 - r[0][0] - r[1][1] + r[2][2], 0.0)) * 2.0
        q = [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s]
    n = math.sqrt(sum(v * v for v in q))
    return [v / n for v in q]


def rotation_log(r):
    """src/io/mod.rs `rotation_log` (scipy's `as_rotvec`): axis × angle, angle in [0, π]."""
    q = quat_from_rotation(r)
    if q[0] < 0.0:
        q = [-v for v in q]
    n = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    angle = 2.0 * math.atan2(n, q[0])
    if angle < 1e-3:
        k = 2.0 + angle * angle / 12.0 + 7.0 * angle ** 4 / 2880.0
    else:
        k = angle / n
    return [q[1] * k, q[2] * k, q[3] * k]


def proprio_from_state(obs, dim):
    """src/control/mod.rs `proprio_from_state`: translation, axis-angle, ±gripper/2."""
    p = obs["ee_pose"]
    t = [p[12], p[13], p[14]]
    r = [[p[0], p[4], p[8]], [p[1], p[5], p[9]], [p[2], p[6], p[10]]]
    aa = rotation_log(r)
    w = obs["gripper_width"]
    v = t + aa + [w / 2.0, -w / 2.0]
    v = (v + [0.0] * dim)[:dim]
    return np.asarray(v, dtype=np.float64).astype(np.float32)


# ---- episodes to samples --------------------------------------------------------------------

@dataclass
class Episode:
    path: str
    prompt: str
    task: str
    images: list            # per step: [HWC u8 per camera]
    tactile: list           # per step: [C, S, S] f32 or None
    proprio: list           # per step: raw f32 [P]
    actions: list           # per step: raw f32 [A]


def _pairing_of(times):
    gaps = sorted(b - a for a, b in zip(times, times[1:]))
    if not gaps:
        return "control_rate"
    return "sensor_stream" if gaps[len(gaps) // 2] < 1.5e9 / 60.0 else "control_rate"


def episode_samples(raw: RawEpisode, cfg):
    """One episode's steps for the policy `cfg` (a `policy.Config`)."""
    steps = []
    for _t, a in raw.actions:
        if a.get("held") or not a.get("action"):
            continue
        obs = next(((t, o) for t, o in raw.observations if o["step"] == a["step"]), None)
        if obs is None:
            continue
        steps.append((obs[0], obs[1], a["action"]))
    steps.sort(key=lambda s: s[1]["step"])
    if not steps:
        raise ValueError(f"{raw.path}: no executed actions (an episode without actions)")
    for _, o, a in steps:
        if len(a) != cfg.action_dim:
            raise ValueError(f"{raw.path}: step {o['step']} has an action of {len(a)} values; "
                             f"the policy's action dim is {cfg.action_dim}")
    size = cfg.img_size
    cams = [raw.images.get("/camera/third_person", [])]
    if not cams[0]:
        raise ValueError(f"{raw.path}: no /camera/third_person images (a missing camera)")
    if cfg.num_images > 1:
        cams.append(raw.images.get("/camera/wrist", []))
        if not cams[1]:
            raise ValueError(f"{raw.path}: the policy takes a wrist camera; the log has no "
                             "/camera/wrist images")
    prepared = [dict() for _ in cams]
    images = []
    for t, _, _ in steps:
        per = []
        for c, frames in enumerate(cams):
            i = max(bisect.bisect_right([f.t_ns for f in frames], t) - 1, 0)
            if i not in prepared[c]:
                prepared[c][i] = camera_image(frames[i].rgb, size)
            per.append(prepared[c][i])
        images.append(per)
    tactile = [None] * len(steps)
    if cfg.uses_touch:
        frames = raw.images.get("/tactile", [])
        if not frames:
            raise ValueError(f"{raw.path}: the policy uses touch; the log has no /tactile images")
        bgs = raw.images.get("/tactile/background", [])
        bg = bgs[0].rgb if bgs else None
        tc = cfg.tactile
        stride = tc["frame_stride"]
        times = [f.t_ns for f in frames]
        pairs = {p["step"]: (p["seq"], p["prev_seq"]) for _, p in raw.pairs}
        by_seq = {f.seq: f for f in frames if f.seq is not None}
        if pairs:
            # Steps without a logged pair pair by the stream (TactileLog::pair).
            source = "sensor_stream" if all(f.seq is not None for f in frames) else "control_rate"
        else:
            source = _pairing_of(times)
        for k, (t, o, _) in enumerate(steps):
            if o["step"] in pairs:
                s, ps = pairs[o["step"]]
                if s not in by_seq or ps not in by_seq:
                    raise ValueError(f"{raw.path}: step {o['step']}'s tactile frame is not in "
                                     "/tactile (a missing frame)")
                cur, prev = by_seq[s].rgb, by_seq[ps].rgb
            else:
                i = max(bisect.bisect_right(times, t) - 1, 0)
                if source == "control_rate":
                    back = int(stride / 60.0 * 1e9)
                    j = max(bisect.bisect_right(times, max(times[i] - back, 0)) - 1, 0)
                else:
                    j = max(i - stride, 0)
                cur, prev = frames[i].rgb, frames[j].rgb
            tactile[k] = encoder_input(tc, cur, prev, bg)
    proprio = [proprio_from_state(o, cfg.proprio_dim) for _, o, _ in steps]
    actions = [np.asarray(a, dtype=np.float64).astype(np.float32) for _, _, a in steps]
    return Episode(str(raw.path), raw.meta.get("prompt", ""), raw.meta.get("task", ""),
                   images, tactile, proprio, actions)


def load_mcap_episodes(paths, cfg, include_failures=False):
    """(episodes, skipped) from MCAP files and directories."""
    eps, skipped = [], []
    for f in episode_files(paths):
        raw = read_mcap(f)
        if raw.label is not None and not raw.label.get("success", False) and not include_failures:
            skipped.append((str(f), "labelled failure"))
            continue
        eps.append(episode_samples(raw, cfg))
    if not eps:
        raise ValueError("no episodes to train on: all were skipped as failures "
                         "(--include-failures takes them)")
    return eps, skipped


# ---- statistics and normalisation (training.md §2) ---------------------------------------

def _quantile(sorted_col, q):
    pos = q * (len(sorted_col) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(sorted_col) - 1)
    return sorted_col[lo] + (sorted_col[hi] - sorted_col[lo]) * (pos - lo)


def stats_of(rows, gripper_last):
    """OFT's statistics over rows of f32 values (in f64, stored f32)."""
    x = np.asarray(rows, dtype=np.float32).astype(np.float64)
    n, d = x.shape
    s = {k: [] for k in ("mean", "std", "max", "min", "q01", "q99")}
    for i in range(d):
        col = x[:, i]
        mean = float(np.cumsum(col)[-1]) / n
        var = float(np.cumsum((col - mean) ** 2)[-1]) / n
        srt = np.sort(col)
        for k, v in (("mean", mean), ("std", math.sqrt(var)), ("max", srt[-1]), ("min", srt[0]),
                     ("q01", _quantile(srt, 0.01)), ("q99", _quantile(srt, 0.99))):
            s[k].append(float(np.float32(v)))
    s["mask"] = [not (gripper_last and i + 1 == d) for i in range(d)]
    return s


def normalize(s, x):
    """`where(mask, clip(2(x − q01)/(q99 − q01 + 1e-8) − 1, −1, 1), x)`, 0 where min == max;
    in f32 as the Rust trainer computes it."""
    x = np.asarray(x, dtype=np.float32)
    q01, q99 = np.asarray(s["q01"], np.float32), np.asarray(s["q99"], np.float32)
    y = np.float32(2.0) * (x - q01) / (q99 - q01 + np.float32(1e-8)) - np.float32(1.0)
    y = np.where(np.asarray(s["mask"]), np.clip(y, np.float32(-1), np.float32(1)), x)
    same = np.asarray(s["min"], np.float32) == np.asarray(s["max"], np.float32)
    return np.where(same, np.float32(0.0), y).astype(np.float32)


def statistics(episodes, proprio_dim):
    acts = [a for e in episodes for a in e.actions]
    props = [p for e in episodes for p in e.proprio]
    return stats_of(acts, True), (stats_of(props, False) if proprio_dim > 0 else None)


def statistics_json(action, proprio, samples, episodes):
    v = {"action": action, "num_transitions": samples, "num_trajectories": episodes}
    if proprio is not None:
        v["proprio"] = proprio
    return v


# ---- augmentation (training.md §2, src/train/data.rs) ----------------------------------------

CROP_SIDE = math.sqrt(0.9)


def aug_draw(rng):
    def u(lo, hi):
        return lo + (hi - lo) * (float(rng.uniform()) + 1.0) / 2.0
    return dict(crop_y=u(0.0, 1.0 - CROP_SIDE), crop_x=u(0.0, 1.0 - CROP_SIDE),
                brightness=u(-0.2, 0.2), contrast=u(0.8, 1.2), saturation=u(0.8, 1.2),
                hue=u(-0.05, 0.05))


def _rem1(x, m):
    r = np.fmod(x, np.float32(m))
    return np.where(r < 0, r + np.float32(m), r).astype(np.float32)


def _rgb_to_hsv(r, g, b):
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    delta = mx - mn
    safe = np.where(delta > 0, delta, np.float32(1))
    s = np.where(mx > 0, delta / np.where(mx > 0, mx, np.float32(1)), np.float32(0))
    hr = _rem1((g - b) / safe / np.float32(6.0), 1.0)
    hg = ((b - r) / safe + np.float32(2.0)) / np.float32(6.0)
    hb = ((r - g) / safe + np.float32(4.0)) / np.float32(6.0)
    h = np.where(delta <= 0, np.float32(0), np.where(mx == r, hr, np.where(mx == g, hg, hb)))
    return h.astype(np.float32), s.astype(np.float32), mx


def _hsv_to_rgb(h, s, v):
    h6 = _rem1(h * np.float32(6.0), 6.0)
    i = np.floor(h6)
    f = h6 - i
    one = np.float32(1.0)
    p, q, t = v * (one - s), v * (one - s * f), v * (one - s * (one - f))
    i = i.astype(np.int64)
    sel = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = []
    for ch in range(3):
        c = sel[5][ch].copy()
        for k in range(5):
            c = np.where(i == k, sel[k][ch], c)
        out.append(c.astype(np.float32))
    return out


def augment(rgb, size, d):
    """OFT's augmentation of one `size²` RGB image (src/train/data.rs `augment`)."""
    src = rgb.astype(np.float32) / np.float32(255.0)
    y1, x1 = d["crop_y"], d["crop_x"]
    y2, x2 = y1 + CROP_SIDE, x1 + CROP_SIDE
    s1 = float(size - 1)
    step = 1.0 / s1 if size > 1 else 0.0
    o = np.arange(size, dtype=np.float64)
    iy = np.clip(y1 * s1 + o * (y2 - y1) * s1 * step, 0.0, s1)
    ix = np.clip(x1 * s1 + o * (x2 - x1) * s1 * step, 0.0, s1)
    ty = np.floor(iy).astype(np.int64)
    fy = (iy - np.floor(iy)).astype(np.float32)[:, None, None]
    by = np.minimum(ty + 1, size - 1)
    lx = np.floor(ix).astype(np.int64)
    fx = (ix - np.floor(ix)).astype(np.float32)[None, :, None]
    rx = np.minimum(lx + 1, size - 1)
    p = lambda ys, xs: src[ys][:, xs]
    top = p(ty, lx) + (p(ty, rx) - p(ty, lx)) * fx
    bot = p(by, lx) + (p(by, rx) - p(by, lx)) * fx
    img = np.clip(top + (bot - top) * fy, np.float32(0), np.float32(1)).astype(np.float32)
    img = np.clip(img + np.float32(d["brightness"]), np.float32(0), np.float32(1))
    for c in range(3):
        ch = img[..., c].astype(np.float64)
        mean = float(np.cumsum(ch.reshape(-1))[-1]) / (size * size)
        img[..., c] = np.clip(((ch - mean) * d["contrast"] + mean).astype(np.float32),
                              np.float32(0), np.float32(1))
    h, s, v = _rgb_to_hsv(img[..., 0], img[..., 1], img[..., 2])
    s = np.clip(s * np.float32(d["saturation"]), np.float32(0), np.float32(1))
    img = np.stack([np.clip(c, np.float32(0), np.float32(1)) for c in _hsv_to_rgb(h, s, v)], -1)
    h, s, v = _rgb_to_hsv(img[..., 0], img[..., 1], img[..., 2])
    h = _rem1(h + np.float32(d["hue"]), 1.0)
    img = np.stack([np.clip(c, np.float32(0), np.float32(1)) for c in _hsv_to_rgb(h, s, v)], -1)
    return np.clip(np.floor(img * np.float32(255.5)), 0, 255).astype(np.uint8)


# ---- batches ---------------------------------------------------------------------------------

class Sampler:
    """`tacfilm train`'s sample order and augmentation seeds. Micro-batch `m` of process
    `rank` of `world` is the run's global micro-batch `m·world + rank`, so one process sees
    exactly the batches `tacfilm train` sees."""

    def __init__(self, episodes, cfg, tokenizer_dir, action_stats, proprio_stats, batch,
                 seed=7, shuffle=True, image_aug=True, rank=0, world=1):
        self.eps, self.cfg = episodes, cfg
        self.order = [(e, t) for e, ep in enumerate(episodes) for t in range(len(ep.actions))]
        self.action_stats, self.proprio_stats = action_stats, proprio_stats
        self.batch, self.seed, self.shuffle, self.image_aug = batch, seed, shuffle, image_aug
        self.rank, self.world = rank, world
        self._perm = {}
        tok = PromptTokenizer(Path(tokenizer_dir) / "tokenizer.json")
        self.prompts = [tok.ids(e.prompt) for e in episodes]

    def _perm_of(self, epoch):
        if epoch not in self._perm:
            n = len(self.order)
            perm = list(range(n))
            rng = SplitMix64((self.seed ^ ((epoch * 0x9E37) & M64)) & M64)
            for k in range(n - 1, 0, -1):
                r = rng.below(k + 1)
                perm[k], perm[r] = perm[r], perm[k]
            self._perm = {epoch: perm}
        return self._perm[epoch]

    def indices(self, m):
        n, b = len(self.order), self.batch
        out = []
        for i in range(b):
            g = m * b + i
            epoch, j = divmod(g, n)
            out.append(self.order[self._perm_of(epoch)[j]] if self.shuffle else self.order[j])
        return out

    def batch_at(self, m_local):
        """Micro-batch `m_local` of this process, as tensors (training.md §4's names)."""
        m = m_local * self.world + self.rank
        cfg = self.cfg
        K, size = cfg.chunk, cfg.img_size
        imgs, tac, praw, pn, tg, ids = [], [], [], [], [], []
        for i, (e, t) in enumerate(self.indices(m)):
            ep = self.eps[e]
            rng = SplitMix64((self.seed ^ (((m * 1_000_003 + i) & M64) * 0xA5A5 & M64)) & M64)
            imgs.append(np.stack([augment(im, size, aug_draw(rng)) if self.image_aug else im
                                  for im in ep.images[t]]))
            tac.append(ep.tactile[t])
            praw.append(ep.proprio[t])
            if self.proprio_stats is not None:
                pn.append(normalize(self.proprio_stats, ep.proprio[t]))
            last = len(ep.actions) - 1
            tg.append(np.stack([normalize(self.action_stats, ep.actions[min(t + j, last)])
                                for j in range(K)]))
            ids.append(self.prompts[e])
        L = max(map(len, ids))
        out = {"images": torch.from_numpy(np.stack(imgs)),
               "targets": torch.from_numpy(np.stack(tg)),
               "prompt_ids": torch.tensor([p + [-1] * (L - len(p)) for p in ids],
                                          dtype=torch.int64)}
        if cfg.uses_touch:
            out["tactile"] = torch.from_numpy(np.stack(tac))
        if cfg.proprio_dim > 0:
            out["proprio"] = torch.from_numpy(np.stack(praw))
            if pn:
                out["proprio_norm"] = torch.from_numpy(np.stack(pn))
        return out


class PromptTokenizer:
    """model.md §5's prompt, tokenized with BOS, `▁` appended when the last id is not it."""

    def __init__(self, path):
        from tokenizers import Tokenizer
        self.tok = Tokenizer.from_file(str(path))
        self.blank = self.tok.token_to_id("\u2581")
        if self.blank is None:
            raise ValueError(f"{path}: the vocabulary has no `\u2581` token")

    def ids(self, instruction):
        prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
        ids = self.tok.encode(prompt, add_special_tokens=True).ids
        if not ids or ids[-1] != self.blank:
            ids.append(self.blank)
        return ids


# ---- LeRobot ---------------------------------------------------------------------------------

def load_lerobot_episodes(root, cfg, include_failures=False):
    """A LeRobot dataset (v3.0, as `tacfilm export --format lerobot` writes it) read through
    lerobot's own `LeRobotDataset`, into the samples `tacfilm train --data DS` makes of it
    (src/dataset/lerobot/): cameras `observation.images.third_person` then `.wrist` (else the
    other image features in name order), the tactile pair `observation.images.tactile` /
    `.tactile_prev` with the episode's `tacfilm/tactile_background`, proprio the first
    `proprio_dim` values of `observation.state` (zero-padded), `action`; the prompt from the
    episode's `tacfilm/meta`, else its task; episodes whose outcome is a failure skipped."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset  # older layout
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root)
    feats = info["features"]
    images = [k for k, f in feats.items() if f["dtype"] in ("image", "video")
              and k.startswith("observation.images.")]
    cams = [k for k in images if not k.startswith("observation.images.tactile")]
    rank = {"observation.images.third_person": 0, "observation.images.wrist": 1}
    cams.sort(key=lambda k: (rank.get(k, 2), k))
    if len(cams) < cfg.num_images:
        raise ValueError(f"{root}: the policy takes {cfg.num_images} camera(s); the dataset "
                         f"has {len(cams)} ({', '.join(cams) or 'none'})")
    cams = cams[:cfg.num_images]
    if "action" not in feats or feats["action"]["shape"][-1] != cfg.action_dim:
        raise ValueError(f"{root}: action is {feats.get('action')}; the policy's action dim "
                         f"is {cfg.action_dim}")
    tk, tpk = "observation.images.tactile", "observation.images.tactile_prev"
    if cfg.uses_touch and not (tk in feats and tpk in feats):
        raise ValueError(f"{root}: the policy uses touch; the dataset has no {tk} and {tpk}")
    sk = "observation.state" if "observation.state" in feats else None
    if cfg.proprio_dim > 0 and sk is None:
        raise ValueError(f"{root}: the policy takes proprio; the dataset has no "
                         "observation.state")

    def to_u8(x):
        t = torch.as_tensor(x)
        if t.dtype.is_floating_point:
            t = (t * 255.0).round().clamp(0, 255).to(torch.uint8)
        return t.permute(1, 2, 0).contiguous().numpy()        # CHW -> HWC

    rows = ds.meta.episodes
    col = lambda name: rows[name] if name in rows.column_names else [None] * len(rows)
    eps, skipped = [], []
    for e, lo, hi, success, direct, outcome, meta, tasks, bg in zip(
            col("episode_index"), col("dataset_from_index"), col("dataset_to_index"),
            col("outcome/success"), col("outcome/direct"), col("outcome"), col("tacfilm/meta"),
            col("tasks"), col("tacfilm/tactile_background")):
        fail = (not success and not direct) if success is not None else (
            outcome in ("fail", "failure"))
        if fail and not include_failures:
            skipped.append((f"{root}/episode_{e:06d}", "labelled failure"))
            continue
        m = json.loads(meta) if meta else {}
        first = (tasks or [""])[0]
        ep = Episode(f"{root}/episode_{e:06d}", m.get("prompt") or first, m.get("task") or first,
                     [], [], [], [])
        bg_rgb = (np.asarray(Image.open(io.BytesIO(bg)).convert("RGB"))
                  if (bg and cfg.uses_touch) else None)
        last = {}
        for i in range(lo, hi):
            it = ds[i]
            per = []
            for k in cams:
                u8 = to_u8(it[k])
                key = u8.tobytes()
                if last.get(k, (None,))[0] != key:
                    last[k] = (key, camera_image(u8, cfg.img_size))
                per.append(last[k][1])
            ep.images.append(per)
            ep.tactile.append(encoder_input(cfg.tactile, to_u8(it[tk]), to_u8(it[tpk]), bg_rgb)
                              if cfg.uses_touch else None)
            st = (np.asarray(it[sk], dtype=np.float64).astype(np.float32) if sk
                  else np.zeros(0, np.float32))
            ep.proprio.append(np.concatenate([st, np.zeros(max(0, cfg.proprio_dim - len(st)),
                                                           np.float32)])[:cfg.proprio_dim])
            ep.actions.append(np.asarray(it["action"], dtype=np.float64).astype(np.float32))
        eps.append(ep)
    if not eps:
        raise ValueError(f"{root}: no episodes to train on: all were skipped as failures "
                         "(--include-failures takes them)")
    return eps, skipped


def load_episodes(paths, cfg, include_failures=False):
    """`--data`: MCAP files / directories of them, or one LeRobot dataset root."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and (paths[0] / "meta" / "info.json").exists():
        return load_lerobot_episodes(paths[0], cfg, include_failures)
    return load_mcap_episodes(paths, cfg, include_failures)
