"""viewer.html: self-contained, its embedded data decodes to the result, and headless Chromium
draws the expected colours (WebGL via SwiftShader, and the 2D-canvas fallback).

Chromium comes from Debian's ``chromium`` package; the session fixture installs it with
apt-get when it is missing and skips (with the reason) only when that is impossible.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image

from odinseg.data.classes import scannet20
from odinseg.inference.palette import UNASSIGNED_COLOR, class_color, instance_colors
from odinseg.inference.results import SceneInstances
from odinseg.inference.viewer import QUANT_LEVELS, write_viewer

WINDOW = (900, 600)
PANEL_WIDTH = 260  # the legend panel on the left; the canvas is everything right of it
BACKGROUND = (27, 29, 34)
LABELS = (5, 7, 3)  # chair, table, cabinet


def _find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _install_chromium() -> str:
    """Try ``apt-get install chromium``; returns why it failed ('' on success)."""
    if shutil.which("apt-get") is None:
        return "no apt-get on this machine"
    if os.geteuid() != 0:
        return "not root, cannot apt-get install"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for command in (["apt-get", "update", "-q"], ["apt-get", "install", "-y", "-q", "chromium"]):
        try:
            done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=1200)
        except (OSError, subprocess.TimeoutExpired) as error:
            return f"{' '.join(command)}: {error}"
        if done.returncode != 0:
            return f"{' '.join(command)} exited {done.returncode}: {done.stderr.strip()[-300:]}"
    return ""


@pytest.fixture(scope="session")
def chromium() -> str:
    path = _find_chromium()
    if path is None:
        reason = _install_chromium()
        path = _find_chromium()
        if path is None:
            pytest.skip(f"headless Chromium unavailable ({reason or 'installed but not on PATH'})")
    return path


def _chromium_args(chromium: str, profile) -> list[str]:
    return [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
            f"--user-data-dir={profile}", f"--window-size={WINDOW[0]},{WINDOW[1]}"]


def screenshot(chromium: str, url: str, tmp_path, name: str) -> np.ndarray:
    """[H,W,3] uint8 screenshot of ``url``."""
    out = tmp_path / f"{name}.png"
    args = _chromium_args(chromium, tmp_path / f"profile-{name}") + [f"--screenshot={out}", url]
    subprocess.run(args, capture_output=True, timeout=120, check=False)
    assert out.exists(), f"chromium wrote no screenshot for {url}"
    return np.asarray(Image.open(out).convert("RGB"))


def dump_dom(chromium: str, url: str, tmp_path, name: str) -> str:
    args = _chromium_args(chromium, tmp_path / f"profile-dom-{name}") + ["--dump-dom", url]
    return subprocess.run(args, capture_output=True, text=True, timeout=120).stdout


def toy_result() -> SceneInstances:
    """A 4 m floor grid (unassigned) with three boxes of points, one instance each."""
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(0, 4, 0.04), np.arange(0, 4, 0.04)), -1).reshape(-1, 2)
    floor = np.c_[grid, np.zeros(len(grid))]
    corners = [(0.4, 0.4), (2.0, 0.8), (2.8, 2.6)]
    boxes = [rng.uniform(0, 1, (4000, 3)) * [0.7, 0.7, 0.9] + [x, y, 0.0] for x, y in corners]
    points = torch.from_numpy(np.concatenate([floor, *boxes]).astype(np.float32))
    masks = torch.zeros(3, points.shape[0], dtype=torch.bool)
    semantic = torch.full((points.shape[0],), 2, dtype=torch.int64)  # floor
    for k in range(3):
        rows = slice(len(floor) + 4000 * k, len(floor) + 4000 * (k + 1))
        masks[k, rows] = True
        semantic[rows] = LABELS[k]
    colors = torch.from_numpy(rng.integers(0, 256, (points.shape[0], 3), dtype=np.uint8))
    return SceneInstances(points=points, masks=masks, label_ids=torch.tensor(LABELS),
                          scores=torch.tensor([0.9, 0.8, 0.7]), semantic=semantic,
                          classes=scannet20(), colors=colors, scene_id="scene_toy")


def count_color(image: np.ndarray, rgb, tolerance: int = 2) -> int:
    canvas = image[:, PANEL_WIDTH + 2:].astype(np.int16)
    return int((np.abs(canvas - np.asarray(rgb, dtype=np.int16)).max(-1) <= tolerance).sum())


def decode(text: str, dtype) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=dtype)


def embedded_data(html: str) -> dict:
    match = re.search(r'<script id="odinseg-data" type="application/json">(.*?)</script>', html, re.S)
    assert match, "viewer has no embedded data block"
    return json.loads(match.group(1))


def test_page_is_self_contained_and_data_round_trips(tmp_path):
    result = dataclasses.replace(toy_result(), scene_id="scene</script><b>&x")
    path = write_viewer(result, tmp_path / "viewer.html")
    html = path.read_text(encoding="utf-8")
    for needle in ("http://", "https://", "<link", " src=", "@import", "url("):
        assert needle not in html, f"viewer references an external resource: {needle!r}"
    data = embedded_data(html)
    assert data["scene_id"] == "scene</script><b>&x"  # escaped, the page stays intact
    assert data["num_points"] == data["num_shown"] == result.num_points
    xyz = result.points.numpy().astype(np.float64)
    low, span = np.asarray(data["bbox_min"]), np.asarray(data["bbox_span"])
    positions = decode(data["pos"], "<u2").reshape(-1, 3) / QUANT_LEVELS * span + low
    np.testing.assert_allclose(positions, xyz, atol=float(span.max()) / QUANT_LEVELS)
    np.testing.assert_array_equal(decode(data["inst"], "<u2"), result.point_instance().numpy() + 1)
    class_table = np.asarray([c["label_id"] for c in data["classes"]])
    np.testing.assert_array_equal(class_table[decode(data["cls"], "<u2")], result.semantic.numpy())
    np.testing.assert_array_equal(decode(data["rgb"], "u1").reshape(-1, 3), result.colors.numpy())
    assert [d["label"] for d in data["instances"]] == ["chair", "table", "cabinet"]
    assert [d["color"] for d in data["instances"]] == instance_colors(3).tolist()


def test_min_score_and_subsampling(tmp_path):
    result = toy_result()
    html = write_viewer(result, tmp_path / "v.html", min_score=0.75, max_points=5000).read_text()
    data = embedded_data(html)
    assert [d["id"] for d in data["instances"]] == [1, 2]
    assert data["num_shown"] == 5000 and data["num_points"] == result.num_points
    inst = decode(data["inst"], "<u2")
    assert inst.shape == (5000,) and set(np.unique(inst)) <= {0, 1, 2}


def test_chromium_draws_instance_colours_with_webgl(chromium, tmp_path):
    path = write_viewer(toy_result(), tmp_path / "viewer.html")
    url = path.as_uri()
    assert 'data-renderer="webgl"' in dump_dom(chromium, url, tmp_path, "webgl")
    image = screenshot(chromium, url, tmp_path, "instances")
    canvas = image[:, PANEL_WIDTH + 2:]
    background = (np.abs(canvas.astype(np.int16) - BACKGROUND).max(-1) <= 2).mean()
    assert background < 0.97, "the canvas is blank"
    for rgb in instance_colors(3):
        assert count_color(image, rgb) > 200, f"instance colour {rgb} not drawn"
    assert count_color(image, UNASSIGNED_COLOR) > 200, "unassigned floor points not drawn"
    for label in LABELS:
        assert count_color(image, class_color(label)) < 20, "class colours in instance mode"


@pytest.mark.parametrize("fragment, renderer", [("mode=class", "webgl"),
                                                ("mode=class&renderer=2d", "2d")])
def test_chromium_class_mode(chromium, tmp_path, fragment, renderer):
    url = write_viewer(toy_result(), tmp_path / "viewer.html").as_uri() + "#" + fragment
    assert f'data-renderer="{renderer}"' in dump_dom(chromium, url, tmp_path, renderer)
    image = screenshot(chromium, url, tmp_path, renderer)
    for label in (*LABELS, 2):
        assert count_color(image, class_color(label)) > 200, f"class {label} colour not drawn"
    for rgb in instance_colors(3):
        assert count_color(image, rgb) < 20, "instance colours in class mode"


def test_chromium_toggles_hide_points(chromium, tmp_path):
    url = write_viewer(toy_result(), tmp_path / "viewer.html").as_uri() + "#hide=2&none=0&renderer=2d"
    image = screenshot(chromium, url, tmp_path, "toggles")
    colors = instance_colors(3)
    assert count_color(image, colors[0]) > 200 and count_color(image, colors[2]) > 200
    assert count_color(image, colors[1]) == 0, "hidden instance 2 still drawn"
    assert count_color(image, UNASSIGNED_COLOR) == 0, "hidden unassigned points still drawn"
