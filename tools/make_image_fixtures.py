#!/usr/bin/env python3
"""Fixtures for tests/images.rs: the camera path (model.md §6) as PIL computes it.

Each case is a procedural RGB frame (integer arithmetic only, so `tests/images.rs` builds the
same pixels) at a real camera size or an odd one, put through
- `jpeg`: PIL's JPEG encode at quality 95 and decode (libjpeg-turbo, its defaults), and
- `camera`: that, then `Image.resize((S, S), Image.LANCZOS)`, for S = 224 and 28,
and written as PNG under tests/fixtures/images/; also camera JPEGs as a device sends them
(`logged_*.jpg`: 4:2:0, 4:4:4, 4:2:2, progressive) with PIL's decode of each (`.png`), which
every reader of a logged frame must reproduce. Needs numpy and Pillow built on
libjpeg-turbo (every Pillow wheel is); run from the project root:

    python3 tools/make_image_fixtures.py
"""

import io
import sys
from pathlib import Path

import numpy as np
from PIL import Image, features

OUT = Path(__file__).resolve().parents[1] / "tests/fixtures/images"

# (width, height): camera sizes a lab streams, the sim camera's, a portrait frame (PIL then
# runs its vertical pass first), and odd ones for the edges.
SIZES = [(64, 64), (320, 240), (640, 480), (1280, 720), (240, 320), (63, 47), (17, 9), (4, 3),
         (225, 224)]
TARGETS = [224, 28]
JPEG_ONLY = [(64, 64), (63, 47), (17, 9), (4, 3), (33, 18)]
# name: (width, height, PIL save options)
LOGGED = {
    "logged_160x120_q90": (160, 120, dict(quality=90)),
    "logged_63x47_q75_444": (63, 47, dict(quality=75, subsampling=0)),
    "logged_63x47_q85_422": (63, 47, dict(quality=85, subsampling=1)),
    "logged_160x120_progressive": (160, 120, dict(quality=80, progressive=True)),
}


def frame(w, h):
    """A smooth gradient, an XOR texture, a hard-edged disk and hashed noise: every part of
    the codec and the filter gets exercised, with integer arithmetic only."""
    y, x = np.mgrid[0:h, 0:w].astype(np.int64)
    out = np.zeros((h, w, 3), np.int64)
    for c in range(3):
        grad = (x * 255 // max(w - 1, 1) + y * 128 // max(h - 1, 1) + 60 * c) % 256
        xor = ((x * (3 + c)) ^ (y * (5 - c))) & 255
        v = np.where(x < w // 2, grad, xor)
        cx, cy, r = w * 2 // 3, h // 3, max(min(w, h) // 5, 1)
        v = np.where((x - cx) ** 2 + (y - cy) ** 2 < r * r, 250 - 200 * (c == 1), v)
        hsh = (x * 73856093 ^ y * 19349663 ^ (c + 1) * 83492791) & 0xFFFFFFFF
        v = v + ((hsh >> 8) % 41) - 20
        out[..., c] = np.clip(v, 0, 255)
    return out.astype(np.uint8)


def jpeg(rgb):
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    return Image.open(io.BytesIO(buf.getvalue())).convert("RGB")


def main():
    if not features.check_feature("libjpeg_turbo"):
        sys.exit("this Pillow is not built on libjpeg-turbo: its JPEG pixels are not the contract's")
    OUT.mkdir(parents=True, exist_ok=True)
    for w, h in JPEG_ONLY:
        jpeg(frame(w, h)).save(OUT / f"jpeg_{w}x{h}.png")
    for w, h in SIZES:
        j = jpeg(frame(w, h))
        for s in TARGETS:
            j.resize((s, s), Image.LANCZOS).save(OUT / f"camera_{w}x{h}_to_{s}.png")
    for name, (w, h, opts) in LOGGED.items():
        Image.fromarray(frame(w, h)).save(OUT / f"{name}.jpg", format="JPEG", **opts)
        Image.open(OUT / f"{name}.jpg").convert("RGB").save(OUT / f"{name}.png")
    print(f"wrote {len(list(OUT.glob('*.*')))} files to {OUT}")


if __name__ == "__main__":
    main()
