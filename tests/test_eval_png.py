"""btc_prep.png: the encoder against an independent decoder (chunk walk, CRC, zlib, filter bytes), drawing
helpers against hand-counted pixels, and the PR-curve figure."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from btc_model.evaluation import evaluate
from btc_model.evaluation.pr_plot import render_pr_curves, write_pr_png
from btc_prep import png
from btc_prep.kitti import Labels


def _decode(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + length
    assert [k for k, _ in chunks][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    width, height, depth, color, comp, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, color, comp, filt, interlace) == (8, 2, 0, 0, 0)
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    rows = np.frombuffer(raw, np.uint8).reshape(height, 1 + 3 * width)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(height, width, 3)


def test_encode_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
    np.testing.assert_array_equal(_decode(png.encode_png(image)), image)
    path = tmp_path / "x.png"
    png.write_png(path, image)
    np.testing.assert_array_equal(_decode(path.read_bytes()), image)
    assert [p.name for p in tmp_path.iterdir()] == ["x.png"]  # no temp file left behind
    with pytest.raises(ValueError, match="uint8"):
        png.encode_png(image.astype(np.float32))
    with pytest.raises(ValueError, match="empty"):
        png.encode_png(np.zeros((0, 4, 3), np.uint8))


def test_drawing_helpers():
    img = png.new_image(10, 12, (0, 0, 0))
    png.draw_line(img, 1, 2, 8, 2, (255, 0, 0))  # horizontal: pixels x = 1..8 on row 2
    red = np.all(img == (255, 0, 0), axis=2)
    assert red.sum() == 8 and red[2, 1:9].all()
    png.draw_line(img, 0, 0, 9, 9, (0, 255, 0))  # diagonal: exactly (k, k)
    green = np.all(img == (0, 255, 0), axis=2)
    assert green.sum() == 10 and all(green[k, k] for k in range(10))
    png.fill_rect(img, 10, 8, 30, 30, (0, 0, 255))  # clipped to the image
    blue = np.all(img == (0, 0, 255), axis=2)
    assert blue[8:, 10:].all() and blue.sum() == 2 * 2
    pts = png.new_image(5, 5, (0, 0, 0))
    png.draw_points(pts, [2, -3], [2, 1], (9, 9, 9), radius=1)  # one 3x3 dot; the other is off-image
    assert np.all(pts[1:4, 1:4] == 9) and np.count_nonzero(pts[..., 0]) == 9


def test_text_glyphs():
    img = png.new_image(7, 11, (0, 0, 0))
    png.draw_text(img, 0, 0, "l1", (255, 255, 255))  # lower case drawn as upper case: L then 1
    on = img[..., 0] > 0
    assert on[:, 0].all() and on[6, :5].all() and on[:6, 1:5].sum() == 0  # L: left column and bottom row
    assert on[:, 8].all()  # 1: centre column of the second glyph (x offset 6 + 2)
    assert png.text_width("abc", scale=2) == 36
    with pytest.raises(ValueError, match="glyph"):
        png.draw_text(img, 0, 0, "~", (1, 1, 1))


def test_pr_figure(tmp_path):
    box = dict(truncated=np.zeros(1), occluded=np.zeros(1, np.int64), alpha=np.zeros(1),
               bbox=np.array([[100.0, 100, 200, 180]]), dimensions=np.array([[1.5, 1.6, 3.9]]),
               location=np.array([[0.0, 1.6, 20]]), rotation_y=np.zeros(1))
    gt = [Labels(names=["Car"], **box)]
    pred = [Labels(names=["Car"], score=np.ones(1), **box)]
    result = evaluate(gt, pred, classes=("Car", "Cyclist"))
    image = render_pr_curves(result)
    assert image.shape[0] > 2 * 170 and image.shape[1] > 4 * 220
    green = np.all(image == (0, 150, 0), axis=2)
    assert green.any()  # the easy Car curve is drawn
    write_pr_png(tmp_path / "pr.png", result)
    np.testing.assert_array_equal(_decode((tmp_path / "pr.png").read_bytes()), image)
