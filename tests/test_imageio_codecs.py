"""dclpose.core.imageio's two codecs (Pillow, OpenCV) on the same bytes.

PNGs of every kind are written here by hand (zlib + chunks, optionally Adam7-interlaced), so each
one has a known array: Pillow must decode it to that array without OpenCV, and OpenCV (where it is
installed) to the very same array. Encoders may write different bytes but must round-trip.
"""

import struct
import zlib

import numpy as np
import pytest

from dclpose.core import imageio

HAS_CV2 = "cv2" in imageio.available_codecs()
needs_cv2 = pytest.mark.skipif(not HAS_CV2, reason="OpenCV is not installed (the `cv` extra)")
ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _pack_rows(samples: np.ndarray, bit_depth: int) -> list[bytes]:
    """Rows of (h, w * channels) samples as PNG scanline bytes (big-endian, bits packed)."""
    if bit_depth == 16:
        return [r.astype(">u2").tobytes() for r in samples]
    if bit_depth == 8:
        return [r.astype(np.uint8).tobytes() for r in samples]
    bits = np.unpackbits(samples.astype(np.uint8)[..., None], axis=-1)[..., 8 - bit_depth :]
    return [np.packbits(r.reshape(-1)).tobytes() for r in bits]


def make_png(samples: np.ndarray, bit_depth: int, colour_type: int, plte=None, trns=None, interlace=False) -> bytes:
    """A PNG of samples (h, w) or (h, w, c) in file order, filter 0 on every row."""
    s = samples if samples.ndim == 3 else samples[..., None]
    h, w, c = s.shape
    if interlace:
        raw = b""
        for x0, y0, dx, dy in ADAM7:
            sub = s[y0::dy, x0::dx]
            if sub.size:
                raw += b"".join(b"\0" + r for r in _pack_rows(sub.reshape(sub.shape[0], -1), bit_depth))
    else:
        raw = b"".join(b"\0" + r for r in _pack_rows(s.reshape(h, w * c), bit_depth))
    out = b"\x89PNG\r\n\x1a\n" + _chunk(
        b"IHDR", struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, int(interlace))
    )
    if plte is not None:
        out += _chunk(b"PLTE", np.asarray(plte, np.uint8).tobytes())
    if trns is not None:
        out += _chunk(b"tRNS", trns)
    return out + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")


def png_cases():
    """name -> (PNG bytes, the array imageio must decode them to: OpenCV's, in RGB order)."""
    rng = np.random.default_rng(7)
    H, W = 11, 13  # odd sizes: partial Adam7 blocks and bit packing
    cases = {}
    rgb8 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rgba8 = rng.integers(0, 256, (H, W, 4), dtype=np.uint8)
    grey8 = rng.integers(0, 256, (H, W), dtype=np.uint8)
    grey16 = rng.integers(0, 65536, (H, W), dtype=np.uint16)
    rgb16 = rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    rgb16[:, :2] = rng.integers(0, 256, (H, 2, 3))  # low byte only: lost if the high byte were all
    rgba16 = rng.integers(0, 65536, (H, W, 4), dtype=np.uint16)
    la8 = rng.integers(0, 256, (H, W, 2), dtype=np.uint8)
    la16 = rng.integers(0, 65536, (H, W, 2), dtype=np.uint16)
    for il in (False, True):
        sfx = "_interlaced" if il else ""
        cases["rgb8" + sfx] = (make_png(rgb8, 8, 2, interlace=il), rgb8)
        cases["rgba8" + sfx] = (make_png(rgba8, 8, 6, interlace=il), rgba8)
        cases["grey8" + sfx] = (make_png(grey8, 8, 0, interlace=il), grey8)
        cases["grey16" + sfx] = (make_png(grey16, 16, 0, interlace=il), grey16)
        cases["rgb16" + sfx] = (make_png(rgb16, 16, 2, interlace=il), rgb16)
        cases["rgba16" + sfx] = (make_png(rgba16, 16, 6, interlace=il), rgba16)
        cases["grey_alpha8" + sfx] = (make_png(la8, 8, 4, interlace=il), la8[..., [0, 0, 0, 1]])
        cases["grey_alpha16" + sfx] = (make_png(la16, 16, 4, interlace=il), la16[..., [0, 0, 0, 1]])
    for bits in (1, 2, 4):
        g = rng.integers(0, 2**bits, (H, W), dtype=np.uint8)
        cases[f"grey{bits}"] = (make_png(g, bits, 0), (g * (255 // (2**bits - 1))).astype(np.uint8))
        pal = rng.integers(0, 256, (2**bits, 3), dtype=np.uint8)
        cases[f"palette{bits}"] = (make_png(g, bits, 3, plte=pal), pal[g])
    idx = rng.integers(0, 16, (H, W), dtype=np.uint8)
    pal = rng.integers(0, 256, (16, 3), dtype=np.uint8)
    cases["palette8"] = (make_png(idx, 8, 3, plte=pal), pal[idx])
    alpha = np.r_[np.arange(0, 200, 20), np.full(6, 255)].astype(np.uint8)  # tRNS shorter than PLTE
    cases["palette8_trns"] = (
        make_png(idx, 8, 3, plte=pal, trns=alpha[:10].tobytes()),
        np.concatenate([pal[idx], alpha[idx][..., None]], axis=-1),
    )
    cases["grey8_trns"] = (make_png(grey8, 8, 0, trns=struct.pack(">H", int(grey8[0, 0]))), grey8)
    cases["grey16_trns"] = (make_png(grey16, 16, 0, trns=struct.pack(">H", int(grey16[0, 0]))), grey16)
    key8 = rgb8[0, 0]
    a8 = np.where((rgb8 == key8).all(-1), 0, 255).astype(np.uint8)
    cases["rgb8_trns"] = (
        make_png(rgb8, 8, 2, trns=struct.pack(">HHH", *map(int, key8))),
        np.concatenate([rgb8, a8[..., None]], axis=-1),
    )
    key16 = rgb16[0, 0]
    a16 = np.where((rgb16 == key16).all(-1), 0, 65535).astype(np.uint16)
    cases["rgb16_trns"] = (
        make_png(rgb16, 16, 2, trns=struct.pack(">HHH", *map(int, key16))),
        np.concatenate([rgb16, a16[..., None]], axis=-1),
    )
    return cases


CASES = png_cases()
CODECS = ["pillow", pytest.param("cv2", marks=needs_cv2)]


def assert_same(a: np.ndarray, b: np.ndarray):
    assert a.dtype == b.dtype and a.shape == b.shape, (a.dtype, a.shape, b.dtype, b.shape)
    np.testing.assert_array_equal(a, b)


def outcome(fn, data, codec):
    """The array fn gives, or the text of its ValueError."""
    try:
        return fn(data, codec=codec)
    except ValueError as e:
        return str(e)


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("name", sorted(CASES))
def test_png_decodes_to_the_known_array(name, codec):
    data, expected = CASES[name]
    got = imageio._codec(codec, "decode").decode(data)
    assert_same(got, expected)
    assert got.flags.writeable and got.flags.c_contiguous


@needs_cv2
@pytest.mark.parametrize("name", sorted(CASES))
def test_both_codecs_give_the_same_rgb_depth_mask_or_error(name):
    data, _ = CASES[name]
    for fn in (imageio.decode_rgb, imageio.decode_depth, imageio.decode_mask):
        a, b = outcome(fn, data, "pillow"), outcome(fn, data, "cv2")
        if isinstance(a, str) or isinstance(b, str):
            assert a == b, (fn.__name__, a, b)
        else:
            assert_same(a, b)


def test_kinds_and_errors_without_opencv():
    rgb16 = CASES["rgb16"][0]
    with pytest.raises(ValueError, match="expected an 8-bit colour image, got dtype uint16"):
        imageio.decode_rgb(rgb16, codec="pillow")
    with pytest.raises(ValueError, match="must have one channel"):
        imageio.decode_depth(rgb16, codec="pillow")
    with pytest.raises(ValueError, match="must be 16-bit unsigned, got dtype uint8"):
        imageio.decode_depth(CASES["grey8"][0], codec="pillow")
    assert_same(imageio.decode_mask(rgb16, codec="pillow"), (CASES["rgb16"][1] > 0).any(axis=-1))
    assert_same(imageio.decode_rgb(CASES["grey_alpha8"][0], codec="pillow"), CASES["grey_alpha8"][1][..., :3])
    with pytest.raises(ValueError, match="unknown image codec"):
        imageio.decode_rgb(rgb16, codec="gdal")


def corrupt_cases():
    png = CASES["rgb8"][0]
    idat = png.index(b"IDAT")
    broken = bytearray(png)
    broken[idat + 8 : idat + 24] = bytes(16)  # zeroed deflate stream
    return {
        "garbage": b"not an image",
        "png_magic_only": png[:8],
        "png_header_only": png[:60],
        "png_truncated": png[: len(png) // 2],
        "png_broken_stream": bytes(broken),
        "jpeg_magic_only": b"\xff\xd8\xff\xe0" + bytes(20),
    }


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("name", sorted(corrupt_cases()))
def test_corrupt_bytes_raise_value_error(name, codec):
    data = corrupt_cases()[name]
    for fn in (imageio.decode_rgb, imageio.decode_depth, imageio.decode_mask):
        with pytest.raises(ValueError, match="could not decode image bytes"):
            fn(data, codec=codec)
    with pytest.raises(ValueError, match="no image bytes"):
        imageio.decode_rgb(b"", codec=codec)


@pytest.mark.parametrize("enc", CODECS)
@pytest.mark.parametrize("dec", CODECS)
def test_encoders_round_trip_through_either_decoder(enc, dec):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (17, 23), dtype=np.uint16)
    mask = rng.random((17, 23)) > 0.5
    assert_same(imageio.decode_rgb(imageio.encode_rgb(rgb, codec=enc), codec=dec), rgb)
    assert_same(imageio.decode_depth(imageio.encode_depth(depth, codec=enc), codec=dec), depth)
    assert_same(imageio.decode_mask(imageio.encode_mask(mask, codec=enc), codec=dec), mask)
    jpg = imageio.decode_rgb(imageio.encode_rgb(rgb, ".jpg", jpg_quality=90, codec=enc), codec=dec)
    assert jpg.shape == rgb.shape and jpg.dtype == np.uint8  # lossy: shape and kind only
    with pytest.raises(ValueError):
        imageio.encode_rgb(rgb, ".nope", codec=enc)


@needs_cv2
def test_jpeg_decodes_alike_in_both():
    """JPEG may differ by decoder build; both use libjpeg-turbo here and agree within 1 level."""
    y, x = np.mgrid[0:120, 0:160]
    rgb = np.stack([x * 1.5, y * 2.0, (x + y) % 256], -1).astype(np.uint8)
    for enc in ("pillow", "cv2"):
        for q in (75, 95):
            data = imageio.encode_rgb(rgb, ".jpg", jpg_quality=q, codec=enc)
            a, b = imageio.decode_rgb(data, codec="pillow"), imageio.decode_rgb(data, codec="cv2")
            assert a.shape == b.shape == rgb.shape
            assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


@pytest.mark.parametrize("enc", CODECS)
@pytest.mark.parametrize("dec", CODECS)
def test_files_round_trip_and_errors(tmp_path, enc, dec):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (9, 8, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (9, 8), dtype=np.uint16)
    mask = rng.random((9, 8)) > 0.3
    imageio.write_rgb(tmp_path / "a.png", rgb, codec=enc)
    imageio.write_depth(tmp_path / "d.png", depth, codec=enc)
    imageio.write_mask(tmp_path / "m.png", mask, codec=enc)
    imageio.write_rgb(tmp_path / "a.jpg", rgb, jpg_quality=80, codec=enc)
    assert_same(imageio.read_rgb(tmp_path / "a.png", codec=dec), rgb)
    assert_same(imageio.read_depth(tmp_path / "d.png", codec=dec), depth)
    assert_same(imageio.read_mask(tmp_path / "m.png", codec=dec), mask)
    assert imageio.read_rgb(tmp_path / "a.jpg", codec=dec).shape == rgb.shape
    with pytest.raises(ValueError, match="16-bit"):
        imageio.read_depth(tmp_path / "m.png", codec=dec)
    with pytest.raises(ValueError, match="could not write image"):
        imageio.write_rgb(tmp_path / "a.nope", rgb, codec=enc)
    with pytest.raises(ValueError, match="could not write image"):
        imageio.write_rgb(tmp_path / "noext", rgb, codec=enc)
    with pytest.raises(FileNotFoundError):
        imageio.write_rgb(tmp_path / "missing" / "a.png", rgb, codec=enc)
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ValueError, match="empty.png"):
        imageio.read_rgb(tmp_path / "empty.png", codec=dec)


def test_defaults_decode_with_pillow_and_encode_with_opencv_when_installed():
    assert imageio._codec(None, "decode").name == "pillow"
    assert imageio._codec(None, "encode").name == ("cv2" if HAS_CV2 else "pillow")
