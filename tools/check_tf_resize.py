#!/usr/bin/env python3
"""The camera path (model.md §6) against TensorFlow's, which OFT's `resize_image_for_policy`
runs: `tf.image.encode_jpeg` (quality 95), `tf.io.decode_image`, `tf.image.resize(...,
"lanczos3", antialias=True)`, round, clip to 8 bit. The runtime's path is PIL's to the bit
(tests/images.rs), so PIL stands for it here. Opt-in (needs tensorflow-cpu, numpy, Pillow):

    pip install tensorflow-cpu numpy pillow && python3 tools/check_tf_resize.py

Prints one JSON line per frame size: how many samples agree exactly and within ±1/255 and the
largest difference, for the JPEG round trip (TensorFlow's default decode and its accurate
IDCT), the Lanczos resize alone on the same decoded frame, and OFT's whole path (224², 28²).
"""

import io
import json
import sys
from pathlib import Path

import numpy as np
import tensorflow as tf
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_image_fixtures import SIZES, frame  # noqa: E402


def pil_jpeg(rgb):
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    return Image.open(io.BytesIO(buf.getvalue())).convert("RGB")


def tf_jpeg(rgb, dct_method=""):
    """OFT's round trip; `dct_method=""` is `tf.io.decode_image`'s default (libjpeg-turbo's fast
    integer IDCT inside TensorFlow), "INTEGER_ACCURATE" the accurate one PIL uses."""
    enc = tf.image.encode_jpeg(tf.constant(rgb))
    return tf.io.decode_jpeg(enc, dct_method=dct_method)


def tf_resize(img, s):
    out = tf.image.resize(img, (s, s), method="lanczos3", antialias=True)
    return tf.cast(tf.clip_by_value(tf.round(out), 0, 255), tf.uint8).numpy()


def agreement(a, b):
    d = np.abs(a.astype(np.int32) - b.astype(np.int32))
    return {"exact_pct": round(100.0 * float((d == 0).mean()), 3),
            "within_1_pct": round(100.0 * float((d <= 1).mean()), 3), "max": int(d.max())}


def main():
    for w, h in SIZES:
        rgb = frame(w, h)
        pj = pil_jpeg(rgb)
        tj, tj_acc = tf_jpeg(rgb), tf_jpeg(rgb, "INTEGER_ACCURATE")
        row = {"frame": f"{w}x{h}",
               # TensorFlow's encoder and the accurate decoder: the same pixels as PIL's.
               "jpeg_tf_accurate_idct": agreement(np.asarray(pj), tj_acc.numpy()),
               # What OFT's resize_image_for_policy runs (decode_image's default IDCT).
               "jpeg_tf_default": agreement(np.asarray(pj), tj.numpy())}
        for s in (224, 28):
            ours = np.asarray(pj.resize((s, s), Image.LANCZOS))
            row[f"resize_only_to_{s}"] = agreement(ours, tf_resize(tf.constant(np.asarray(pj)), s))
            row[f"oft_path_to_{s}"] = agreement(ours, tf_resize(tj, s))
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
