"""Depth and colour on the wire: what each format costs the client to encode, the service to decode,
and the network to carry, per crop size. It picks the client's defaults ``depth_format`` and
``rgb_format``.

Usage:
    nice -n 15 python bench/decode_bench.py                       # the demo test split's first frame
    python bench/decode_bench.py --data data/demo --split test --repeats 200 --json runs/decode_bench.json

For each crop size (default 100x100, 200x200 and the whole 640x480 frame), cut around the first
object of a real test frame (noise-free rendered depth and colour, ``clean``) and the same crop with
sensor-like noise (depth σ 1.5 mm and 2 % dropouts, colour σ 2 grey levels, ``noisy``: it
compresses worse, as a camera's does), it times (median of --repeats calls, after a warm-up):

- service decode: ``dclpose.runtime.frames.decode_depth_part``, the function the service runs, on a
  16-bit PNG ('scaled'), a raw uint16 .npy ('scaled') and a float32 .npy in metres ('m'), and
  ``decode_rgb_part`` on a colour PNG and a raw uint8 (H, W, 3) .npy;
- client encode: ``dclpose.core.imageio.encode_depth`` / ``encode_rgb`` (PNG, each installed codec:
  OpenCV's where it is installed, which the client uses, and Pillow's) and ``np.save`` (.npy);
- service body read: Starlette's multipart parser (what ``request.form()`` runs in the service) on a
  body holding the part, so the larger uncompressed formats are charged for their extra bytes;
- bytes on the wire, and what they take at 1 Gbit/s and 100 Mbit/s (bytes x 8 / rate; no protocol
  overhead, which is the same for every format);

and for context the same crop's mask PNG decode (the rest of what the service decodes).
Single process, single thread; the numbers are only as steady as the machine (say how loaded it was).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dclpose.core.imageio import available_codecs, encode_depth, encode_mask, encode_rgb
from dclpose.runtime.frames import decode_depth_part, decode_mask_part, decode_rgb_part

ROOT = Path(__file__).resolve().parents[1]
MAX_PIXELS = 4096 * 3072
DEFAULT_SIZES = ("100x100", "200x200", "640x480")


def timed_ms(fn, repeats: int) -> float:
    """Returns the median milliseconds of fn() over repeats calls, after 3 untimed ones."""
    for _ in range(3):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


_LOOP = asyncio.new_event_loop()


def multipart_body(data: bytes) -> tuple[str, bytes]:
    """Returns (content type, body) of a multipart form with a small JSON part and ``data`` as a file."""
    import httpx

    req = httpx.Request(
        "POST",
        "http://127.0.0.1/v1/pose",
        files={"request": (None, "{}", "application/json"), "depth": ("depth", data, "application/octet-stream")},
    )
    return req.headers["content-type"], req.read()


def read_form(ctype: str, body: bytes) -> int:
    """Parses the body as the service does (Starlette's Request.form) and returns the part's length."""
    from starlette.requests import Request

    async def go() -> int:
        sent = False

        async def receive():
            nonlocal sent
            if sent:
                return {"type": "http.disconnect"}
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        headers = [(b"content-type", ctype.encode()), (b"content-length", str(len(body)).encode())]
        form = await Request({"type": "http", "method": "POST", "headers": headers}, receive).form(
            max_part_size=4 * 1024 * 1024
        )
        try:
            return len(await form["depth"].read())
        finally:
            await form.close()

    return _LOOP.run_until_complete(go())


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def load_frame(data: Path, split: str):
    """Returns (rgb, depth uint16, depth_scale_mm, mask of the first object) of the split's first frame,
    or a synthetic 640x480 frame when the split is missing."""
    scene_dir = data / split / "000000"
    if scene_dir.is_dir():
        from dclpose.core.bop.scene import BopScene

        scene = BopScene(scene_dir)
        im = scene.im_ids()[0]
        return (
            scene.rgb(im),
            scene.depth_raw(im),
            scene.camera(im).depth_scale_mm,
            scene.mask_visib(im, 0),
            str(scene_dir),
        )
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    depth = (6000 + 3 * yy + xx).astype(np.uint16)
    mask = (yy - 240) ** 2 + (xx - 320) ** 2 < 40**2
    depth[mask] -= 800
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    return rgb, depth, 0.1, mask, "synthetic (no split found)"


def noisy(depth: np.ndarray, scale_mm: float, seed: int = 0) -> np.ndarray:
    """Sensor-like depth: Gaussian noise of 1.5 mm on the valid pixels and 2 % dropouts."""
    rng = np.random.default_rng(seed)
    valid = depth > 0
    noise = rng.normal(0.0, 1.5 / scale_mm, depth.shape)
    out = np.where(valid, np.clip(depth + noise, 1, 65535), 0).astype(np.uint16)
    out[rng.random(depth.shape) < 0.02] = 0
    return out


def crop_around(mask: np.ndarray, w: int, h: int) -> tuple[slice, slice]:
    H, W = mask.shape
    w, h = min(w, W), min(h, H)
    r, c = np.nonzero(mask)
    rc, cc = (int(r.mean()), int(c.mean())) if len(r) else (H // 2, W // 2)
    r0 = int(np.clip(rc - h // 2, 0, H - h))
    c0 = int(np.clip(cc - w // 2, 0, W - w))
    return slice(r0, r0 + h), slice(c0, c0 + w)


def noisy_rgb(rgb: np.ndarray, seed: int = 0) -> np.ndarray:
    """Camera-like colour: Gaussian noise of 2 grey levels (a rendered crop compresses far better than
    a camera's)."""
    rng = np.random.default_rng(seed)
    return np.clip(rgb + rng.normal(0.0, 2.0, rgb.shape), 0, 255).astype(np.uint8)


def _row(size: str, px: int, content: str, name: str, data: bytes, enc: str, dec_ms: float, read_ms) -> dict:
    return {
        "size": size,
        "pixels": px,
        "content": content,
        "format": name,
        "client_encode_ms": enc,
        "service_decode_ms": round(dec_ms, 4),
        "service_read_ms": None if read_ms is None else round(read_ms, 4),
        "bytes": len(data),
        "wire_ms_1gbit": round(len(data) * 8 / 1e9 * 1e3, 3),
        "wire_ms_100mbit": round(len(data) * 8 / 1e8 * 1e3, 3),
    }


def _read_ms(data: bytes, repeats: int) -> float:
    ctype, body = multipart_body(data)
    assert read_form(ctype, body) == len(data)
    return timed_ms(lambda: read_form(ctype, body), repeats)


def measure(rgb, depth, scale_mm, mask, size: str, content: str, repeats: int) -> list[dict]:
    w, h = (int(x) for x in size.split("x"))
    cut = crop_around(mask, w, h)
    d = np.ascontiguousarray(depth[cut])
    c = np.ascontiguousarray(rgb[cut])
    if content == "noisy":
        d, c = noisy(d, scale_mm), noisy_rgb(c)
    metres = (d.astype(np.float32) * np.float32(scale_mm / 1000.0)).astype(np.float32)
    px, shape = d.size, f"{d.shape[1]}x{d.shape[0]}"
    rows = []
    codecs = [k for k in ("cv2", "pillow") if k in available_codecs()]

    def encodes(fn) -> str:  # each installed PNG codec; the client uses OpenCV's where it is installed
        return " / ".join(f"{timed_ms(lambda k=k: fn(codec=k), repeats):.3f} ({k})" for k in codecs)

    depth_formats = [
        ("16-bit PNG", "scaled", encode_depth(d), encodes(lambda codec: encode_depth(d, codec=codec))),
        ("uint16 .npy", "scaled", npy(d), f"{timed_ms(lambda: npy(d), repeats):.3f}"),
        ("float32 .npy", "m", npy(metres), f"{timed_ms(lambda: npy(metres), repeats):.3f}"),
    ]
    for name, unit, data, enc in depth_formats:
        assert decode_depth_part(data, unit, MAX_PIXELS).shape == d.shape
        dec = timed_ms(lambda data=data, unit=unit: decode_depth_part(data, unit, MAX_PIXELS), repeats)
        rows.append(_row(shape, px, content, name, data, enc, dec, _read_ms(data, repeats)))
    rgb_formats = [
        ("rgb PNG", encode_rgb(c), encodes(lambda codec: encode_rgb(c, codec=codec))),
        ("rgb uint8 .npy", npy(c), f"{timed_ms(lambda: npy(c), repeats):.3f}"),
    ]
    for name, data, enc in rgb_formats:
        assert np.array_equal(decode_rgb_part(data, MAX_PIXELS), c)  # both lossless
        dec = timed_ms(lambda data=data: decode_rgb_part(data, MAX_PIXELS), repeats)
        rows.append(_row(shape, px, content, name, data, enc, dec, _read_ms(data, repeats)))
    if content == "clean":  # the mask of the same crop, for scale
        mask_png = encode_mask(np.ascontiguousarray(mask[cut]))
        dec = timed_ms(lambda: decode_mask_part(mask_png, MAX_PIXELS, "mask"), repeats)
        rows.append(_row(shape, px, content, "mask PNG (context)", mask_png, "", dec, None))
    return rows


def md_table(rows: list[dict]) -> str:
    head = [
        "crop",
        "content",
        "format",
        "client encode (ms)",
        "service decode (ms)",
        "service body read (ms)",
        "bytes",
        "wire at 1 Gbit/s (ms)",
        "wire at 100 Mbit/s (ms)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * 6) + "|"]
    for r in rows:
        dec, read = r["service_decode_ms"], r["service_read_ms"]
        lines.append(
            f"| {r['size']} | {r['content']} | {r['format']} | {r['client_encode_ms']} | {dec:.3f} | "
            f"{'' if read is None else f'{read:.3f}'} | {r['bytes']:,} | {r['wire_ms_1gbit']:.3f} | "
            f"{r['wire_ms_100mbit']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "demo", help="BOP dataset root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--sizes", nargs="+", default=list(DEFAULT_SIZES), help="crop sizes WxH")
    ap.add_argument("--repeats", type=int, default=100, help="timed calls per cell (at most 10000)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    if not 1 <= args.repeats <= 10000:
        ap.error("--repeats must be in 1..10000")
    rgb, depth, scale, mask, source = load_frame(args.data, args.split)
    rows = []
    for size in args.sizes:
        for content in ("clean", "noisy"):
            rows += measure(rgb, depth, scale, mask, size, content, args.repeats)
    load = os.getloadavg()
    head = (
        f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}, {platform.node()} "
        f"({len(os.sched_getaffinity(0))} CPUs, Python {platform.python_version()}, numpy {np.__version__}), "
        f"load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}; frame: {source}; median of "
        f"{args.repeats} calls; command: `python bench/decode_bench.py {' '.join(argv or sys.argv[1:])}`"
    )
    print(head + "\n\n" + md_table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"header": head, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
