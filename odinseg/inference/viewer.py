"""viewer.html: one self-contained page that shows a segmented point cloud.

The points are embedded in the page as base64 typed arrays (positions quantised to uint16
over the bounding box, instance ids and class indices as uint16, colours as uint8), so the
page needs no network and no server: open the file in any browser. It draws with WebGL and
falls back to a 2D canvas (software z-buffer) where WebGL is unavailable. Controls: drag to
orbit, right-drag or shift-drag to pan, wheel to zoom, double-click to reset; colour by
instance, class or RGB; per-instance / per-class toggles in the legend.

The page also reads settings from its URL fragment, e.g. ``viewer.html#mode=class&hide=3,5``:
``mode`` (instance | class | rgb), ``hide`` (instance ids), ``hideclass`` (label ids),
``size`` (point size factor), ``renderer`` (webgl | 2d), ``none=0`` (hide unassigned points).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import torch

from odinseg.inference.palette import UNASSIGNED_COLOR, class_color, instance_colors
from odinseg.inference.results import SceneInstances

# Larger clouds are randomly subsampled (fixed seed) to keep the page a few MB.
MAX_VIEWER_POINTS = 400_000
QUANT_LEVELS = 65535


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def viewer_data(result: SceneInstances, *, min_score: float = 0.0,
                max_points: int = MAX_VIEWER_POINTS, point_size: float = 0.02) -> dict:
    """The data embedded in the page: metadata plus base64 little-endian arrays
    ``pos`` (uint16 [N*3], quantised over the box), ``inst`` (uint16 [N], instance id, 0 none),
    ``cls`` (uint16 [N], index into ``classes``) and ``rgb`` (uint8 [N*3]) when known.

    point_size: the world-space size (metres) drawn for each point (the target voxel size).
    """
    if result.num_points == 0:
        raise ValueError("viewer: the result has no points to show")
    xyz = _numpy(result.points).astype(np.float64)
    point_instance = _numpy(result.point_instance(min_score))
    semantic = _numpy(result.semantic).astype(np.int64)
    colors = None if result.colors is None else _numpy(result.colors).astype(np.uint8)
    # the legend's counts: every point (not only those drawn), each to its best instance
    counts = _numpy(result.assigned_counts(min_score))
    if xyz.shape[0] > max_points:
        keep = np.sort(np.random.default_rng(0).choice(xyz.shape[0], max_points, replace=False))
        xyz, point_instance, semantic = xyz[keep], point_instance[keep], semantic[keep]
        colors = None if colors is None else colors[keep]
    low, high = xyz.min(0), xyz.max(0)
    span = np.maximum(high - low, 1e-6)
    quantised = np.round((xyz - low) / span * QUANT_LEVELS).astype("<u2")

    palette = instance_colors(result.num_instances)
    names = result.label_names()
    scores = _numpy(result.scores)
    label_ids = _numpy(result.label_ids)
    instances = [{"id": k + 1, "label": names[k], "label_id": int(label_ids[k]),
                  "score": round(float(scores[k]), 4), "color": [int(c) for c in palette[k]],
                  "points": int(counts[k])}
                 for k in range(result.num_instances) if counts[k] > 0]
    class_ids, class_index, class_counts = np.unique(semantic, return_inverse=True, return_counts=True)
    classes = [{"label_id": int(i),
                "label": result.classes.name_of(int(i)) if int(i) in result.classes.ids
                else ("unlabelled" if i == 0 else str(int(i))),
                "color": list(UNASSIGNED_COLOR if i == 0 else class_color(int(i))),
                "points": int(c)} for i, c in zip(class_ids, class_counts)]
    return {
        "scene_id": result.scene_id,
        "num_points": int(result.num_points),
        "num_shown": int(xyz.shape[0]),
        "bbox_min": [float(v) for v in low],
        "bbox_span": [float(v) for v in span],
        "point_size": float(point_size),
        "min_score": float(min_score),
        "unassigned_color": list(UNASSIGNED_COLOR),
        "instances": instances,
        "classes": classes,
        "pos": _b64(quantised.reshape(-1)),
        "inst": _b64((point_instance + 1).astype("<u2")),
        "cls": _b64(class_index.reshape(-1).astype("<u2")),
        "rgb": None if colors is None else _b64(colors.reshape(-1)),
    }


def render_viewer(data: dict, title: str = "odinseg viewer") -> str:
    """The HTML page for :func:`viewer_data`'s output."""
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    title = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return _TEMPLATE.replace("__TITLE__", title).replace("__DATA__", payload)


def write_viewer(result: SceneInstances, path: str | Path, *, min_score: float = 0.0,
                 max_points: int = MAX_VIEWER_POINTS, point_size: float = 0.02) -> Path:
    """Write viewer.html for ``result`` (instances below ``min_score`` not shown)."""
    data = viewer_data(result, min_score=min_score, max_points=max_points, point_size=point_size)
    title = f"odinseg: {result.scene_id}" if result.scene_id else "odinseg viewer"
    path = Path(path)
    path.write_text(render_viewer(data, title), encoding="utf-8")
    return path


_TEMPLATE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; background: #1b1d22;
    font: 13px/1.35 system-ui, -apple-system, "Segoe UI", sans-serif; color: #e6e6e6; }
  #app { display: flex; height: 100%; }
  #panel { width: 260px; flex: none; box-sizing: border-box; padding: 10px 12px; overflow-y: auto;
    background: #26282e; border-right: 1px solid #3a3d45; }
  #panel h1 { font-size: 15px; margin: 0 0 4px; word-break: break-all; }
  #stats, #help { color: #a9adb6; font-size: 12px; margin-bottom: 8px; }
  #view { flex: 1; position: relative; min-width: 0; }
  #canvas { display: block; width: 100%; height: 100%; cursor: grab; }
  fieldset { border: 1px solid #3a3d45; margin: 0 0 8px; padding: 4px 8px; }
  legend { color: #a9adb6; font-size: 12px; }
  .row { display: flex; align-items: center; gap: 6px; padding: 1px 0; }
  .swatch { width: 14px; height: 14px; flex: none; border-radius: 2px; border: 1px solid #0006; }
  .name { flex: 1; overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }
  .count { color: #8d919a; font-size: 11px; }
  button { background: #3a3d45; color: #e6e6e6; border: 1px solid #4a4e58; border-radius: 3px;
    padding: 1px 8px; cursor: pointer; }
  body.nopanel #panel { display: none; }
</style>
</head>
<body>
<div id="app">
  <div id="panel">
    <h1 id="title"></h1>
    <div id="stats"></div>
    <fieldset><legend>colour by</legend>
      <label class="row"><input type="radio" name="mode" value="instance"> instance</label>
      <label class="row"><input type="radio" name="mode" value="class"> class</label>
      <label class="row" id="rgbrow"><input type="radio" name="mode" value="rgb"> RGB</label>
    </fieldset>
    <fieldset><legend>display</legend>
      <label class="row">point size <input id="size" type="range" min="0.25" max="4" step="0.25"></label>
      <label class="row"><input id="none" type="checkbox"> unassigned points</label>
    </fieldset>
    <fieldset><legend id="legendtitle"></legend>
      <div class="row"><button id="all">all</button><button id="nothing">none</button></div>
      <div id="legend"></div>
    </fieldset>
    <div id="help">drag: orbit &middot; right-drag or shift-drag: pan &middot; wheel: zoom &middot;
      double-click: reset view</div>
  </div>
  <div id="view"><canvas id="canvas"></canvas></div>
</div>
<script id="odinseg-data" type="application/json">__DATA__</script>
<script>
"use strict";
const DATA = JSON.parse(document.getElementById("odinseg-data").textContent);

function decode(text, Type) {
  const bin = atob(text), bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}
const POS = decode(DATA.pos, Uint16Array), INST = decode(DATA.inst, Uint16Array);
const CLS = decode(DATA.cls, Uint16Array), RGB = DATA.rgb ? decode(DATA.rgb, Uint8Array) : null;
const N = INST.length, LO = DATA.bbox_min, SPAN = DATA.bbox_span, Q = 65535;
const INSTANCE_BY_ID = new Map(DATA.instances.map(d => [d.id, d]));

// ---- state, from the URL fragment -------------------------------------------------------
const params = new URLSearchParams(location.hash.slice(1));
const ids = key => new Set((params.get(key) || "").split(",").filter(s => s !== "").map(Number));
const state = {
  mode: ["instance", "class", "rgb"].includes(params.get("mode")) ? params.get("mode") : "instance",
  size: Number(params.get("size")) || 1,
  showNone: params.get("none") !== "0",
  hiddenInstances: ids("hide"),
  hiddenClasses: ids("hideclass"),
};
if (state.mode === "rgb" && !RGB) state.mode = "instance";
if (params.get("panel") === "0") document.body.classList.add("nopanel");

// ---- colours -----------------------------------------------------------------------------
const colors = new Uint8Array(N * 4);  // RGBA per point; alpha 0 = hidden
function updateColors() {
  const none = DATA.unassigned_color;
  const classColors = DATA.classes.map(c => c.color);
  const classHidden = DATA.classes.map(c => state.hiddenClasses.has(c.label_id));
  for (let i = 0; i < N; i++) {
    const id = INST[i];
    let c, visible;
    if (state.mode === "class") {
      c = classColors[CLS[i]]; visible = !classHidden[CLS[i]];
    } else {
      visible = id === 0 ? state.showNone : !state.hiddenInstances.has(id);
      c = state.mode === "rgb" ? [RGB[3 * i], RGB[3 * i + 1], RGB[3 * i + 2]]
        : id === 0 ? none : INSTANCE_BY_ID.get(id).color;
    }
    colors.set([c[0], c[1], c[2], visible ? 255 : 0], 4 * i);
  }
}

// ---- camera (z up, orbit around a target) -------------------------------------------------
const center = [0, 1, 2].map(a => LO[a] + SPAN[a] / 2);
const radius = Math.max(0.5 * Math.hypot(SPAN[0], SPAN[1], SPAN[2]), 1e-3);
const FOV = 50 * Math.PI / 180;
const camera = {};
function resetCamera() {
  Object.assign(camera, { yaw: -Math.PI / 2 + 0.6, pitch: 0.75, distance: radius / Math.sin(FOV / 2) * 1.05,
    target: center.slice() });
}
function eye() {
  const cp = Math.cos(camera.pitch);
  return [camera.target[0] + camera.distance * cp * Math.cos(camera.yaw),
          camera.target[1] + camera.distance * cp * Math.sin(camera.yaw),
          camera.target[2] + camera.distance * Math.sin(camera.pitch)];
}
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const normalize = a => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
function viewMatrix() {  // column-major world -> camera
  const e = eye(), f = normalize(sub(camera.target, e));
  const s = normalize(cross(f, [0, 0, 1])), u = cross(s, f);
  return [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0,
          -dot(s, e), -dot(u, e), dot(f, e), 1];
}
function clipRange() {
  const near = Math.max(camera.distance - 2 * radius, camera.distance * 0.01);
  return [near, camera.distance + 2 * radius];
}
function projectionMatrix(aspect) {
  const [near, far] = clipRange(), f = 1 / Math.tan(FOV / 2);
  return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
          0, 0, 2 * far * near / (near - far), 0];
}
function multiply(a, b) {  // column-major a * b
  const out = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++)
    for (let k = 0; k < 4; k++) out[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return out;
}
// pixels per metre at unit distance: points keep their world size (the target voxel size)
const pointScale = height => height / (2 * Math.tan(FOV / 2)) * DATA.point_size;

// ---- renderers -----------------------------------------------------------------------------
const canvas = document.getElementById("canvas");
function resize() {
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(canvas.clientWidth * ratio));
  canvas.height = Math.max(1, Math.round(canvas.clientHeight * ratio));
}

function webglRenderer() {
  const gl = canvas.getContext("webgl", { antialias: false, preserveDrawingBuffer: true });
  if (!gl) return null;
  const vs = `attribute vec3 aPos; attribute vec4 aColor; uniform mat4 uMVP; uniform vec3 uLo, uSpan;
    uniform float uScale; varying vec4 vColor;
    void main() { gl_Position = uMVP * vec4(uLo + aPos * uSpan, 1.0);
      gl_PointSize = aColor.a < 0.5 ? 0.0 : clamp(uScale / gl_Position.w, 1.0, 64.0); vColor = aColor; }`;
  const fs = `precision mediump float; varying vec4 vColor;
    void main() { if (vColor.a < 0.5) discard; gl_FragColor = vec4(vColor.rgb, 1.0); }`;
  function shader(type, source) {
    const s = gl.createShader(type); gl.shaderSource(s, source); gl.compileShader(s);
    return gl.getShaderParameter(s, gl.COMPILE_STATUS) ? s : null;
  }
  const v = shader(gl.VERTEX_SHADER, vs), f = shader(gl.FRAGMENT_SHADER, fs);
  if (!v || !f) return null;
  const program = gl.createProgram();
  gl.attachShader(program, v); gl.attachShader(program, f); gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) return null;
  gl.useProgram(program);
  const posBuffer = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, posBuffer);
  gl.bufferData(gl.ARRAY_BUFFER, POS, gl.STATIC_DRAW);
  const aPos = gl.getAttribLocation(program, "aPos");
  gl.enableVertexAttribArray(aPos);
  gl.vertexAttribPointer(aPos, 3, gl.UNSIGNED_SHORT, true, 0, 0);
  const colorBuffer = gl.createBuffer();
  const aColor = gl.getAttribLocation(program, "aColor");
  gl.bindBuffer(gl.ARRAY_BUFFER, colorBuffer);
  gl.enableVertexAttribArray(aColor);
  gl.vertexAttribPointer(aColor, 4, gl.UNSIGNED_BYTE, true, 0, 0);
  const u = name => gl.getUniformLocation(program, name);
  gl.uniform3fv(u("uLo"), LO); gl.uniform3fv(u("uSpan"), SPAN);
  gl.enable(gl.DEPTH_TEST);
  return {
    name: "webgl",
    colors() { gl.bindBuffer(gl.ARRAY_BUFFER, colorBuffer); gl.bufferData(gl.ARRAY_BUFFER, colors, gl.DYNAMIC_DRAW); },
    draw(mvp) {
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(27 / 255, 29 / 255, 34 / 255, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.uniformMatrix4fv(u("uMVP"), false, new Float32Array(mvp));
      gl.uniform1f(u("uScale"), pointScale(canvas.height) * state.size);
      gl.drawArrays(gl.POINTS, 0, N);
    },
  };
}

function canvasRenderer() {  // software fallback: square splats with a z-buffer
  const ctx = canvas.getContext("2d");
  const world = new Float32Array(N * 3);
  for (let i = 0; i < N; i++) for (let a = 0; a < 3; a++) world[3 * i + a] = LO[a] + POS[3 * i + a] / Q * SPAN[a];
  return {
    name: "2d",
    colors() {},
    draw(m) {
      const W = canvas.width, H = canvas.height, image = ctx.createImageData(W, H), px = image.data;
      const zbuf = new Float32Array(W * H).fill(Infinity);
      for (let p = 0; p < W * H; p++) { px[4 * p] = 27; px[4 * p + 1] = 29; px[4 * p + 2] = 34; px[4 * p + 3] = 255; }
      const scale = pointScale(H) * state.size;
      for (let i = 0; i < N; i++) {
        if (colors[4 * i + 3] === 0) continue;
        const x = world[3 * i], y = world[3 * i + 1], z = world[3 * i + 2];
        const w = m[3] * x + m[7] * y + m[11] * z + m[15];
        if (w <= 1e-6) continue;
        const cx = (m[0] * x + m[4] * y + m[8] * z + m[12]) / w, cy = (m[1] * x + m[5] * y + m[9] * z + m[13]) / w;
        const cz = (m[2] * x + m[6] * y + m[10] * z + m[14]) / w;
        if (cz < -1 || cz > 1) continue;
        const s = Math.min(64, Math.max(1, Math.round(scale / w))), half = s >> 1;
        const u0 = Math.round((cx * 0.5 + 0.5) * W) - half, v0 = Math.round((0.5 - cy * 0.5) * H) - half;
        for (let v = Math.max(0, v0); v < Math.min(H, v0 + s); v++) {
          for (let uu = Math.max(0, u0); uu < Math.min(W, u0 + s); uu++) {
            const p = v * W + uu;
            if (cz < zbuf[p]) { zbuf[p] = cz; px[4 * p] = colors[4 * i]; px[4 * p + 1] = colors[4 * i + 1]; px[4 * p + 2] = colors[4 * i + 2]; }
          }
        }
      }
      ctx.putImageData(image, 0, 0);
    },
  };
}

resize();
const renderer = (params.get("renderer") !== "2d" && webglRenderer()) || canvasRenderer();
document.body.dataset.renderer = renderer.name;

function draw() {
  resize();
  const mvp = multiply(projectionMatrix(canvas.width / canvas.height), viewMatrix());
  renderer.draw(mvp);
}
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; draw(); });
}
function recolor() { updateColors(); renderer.colors(); redraw(); }

// ---- panel -------------------------------------------------------------------------------
function el(tag, props, children) {
  const e = document.createElement(tag);
  Object.assign(e, props || {});
  (children || []).forEach(c => e.appendChild(c));
  return e;
}
const css = c => `rgb(${c[0]},${c[1]},${c[2]})`;
function buildLegend() {
  const box = document.getElementById("legend");
  box.textContent = "";
  const byClass = state.mode === "class";
  document.getElementById("legendtitle").textContent = byClass
    ? `classes (${DATA.classes.length})` : `instances (${DATA.instances.length}, score >= ${DATA.min_score})`;
  const items = byClass ? DATA.classes : DATA.instances;
  const hidden = byClass ? state.hiddenClasses : state.hiddenInstances;
  for (const item of items) {
    const key = byClass ? item.label_id : item.id;
    const check = el("input", { type: "checkbox", checked: !hidden.has(key) });
    check.addEventListener("change", () => { check.checked ? hidden.delete(key) : hidden.add(key); recolor(); });
    const text = byClass ? item.label : `${item.id} ${item.label} ${item.score.toFixed(2)}`;
    const swatch = el("span", { className: "swatch" });
    swatch.style.background = css(item.color);
    box.appendChild(el("label", { className: "row", title: text }, [check, swatch,
      el("span", { className: "name", textContent: text }),
      el("span", { className: "count", textContent: String(item.points) })]));
  }
}
function setAll(visible) {
  const byClass = state.mode === "class";
  const hidden = byClass ? state.hiddenClasses : state.hiddenInstances;
  hidden.clear();
  if (!visible) (byClass ? DATA.classes.map(c => c.label_id) : DATA.instances.map(d => d.id)).forEach(k => hidden.add(k));
  buildLegend(); recolor();
}
document.getElementById("title").textContent = DATA.scene_id || "odinseg";
document.getElementById("stats").textContent =
  `${DATA.num_shown.toLocaleString()} of ${DATA.num_points.toLocaleString()} points, ` +
  `${DATA.instances.length} instances, renderer: ${renderer.name === "webgl" ? "WebGL" : "2D canvas"}`;
if (!RGB) document.getElementById("rgbrow").style.display = "none";
for (const radio of document.querySelectorAll("input[name=mode]")) {
  radio.checked = radio.value === state.mode;
  radio.addEventListener("change", () => { state.mode = radio.value; buildLegend(); recolor(); });
}
const sizeInput = document.getElementById("size");
sizeInput.value = state.size;
sizeInput.addEventListener("input", () => { state.size = Number(sizeInput.value); redraw(); });
const noneInput = document.getElementById("none");
noneInput.checked = state.showNone;
noneInput.addEventListener("change", () => { state.showNone = noneInput.checked; recolor(); });
document.getElementById("all").addEventListener("click", () => setAll(true));
document.getElementById("nothing").addEventListener("click", () => setAll(false));

// ---- orbit controls -------------------------------------------------------------------------
let drag = null;
canvas.addEventListener("contextmenu", e => e.preventDefault());
canvas.addEventListener("pointerdown", e => {
  drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointermove", e => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const f = normalize(sub(camera.target, eye())), s = normalize(cross(f, [0, 0, 1])), u = cross(s, f);
    const k = 2 * camera.distance * Math.tan(FOV / 2) / canvas.clientHeight;
    for (let a = 0; a < 3; a++) camera.target[a] += k * (-dx * s[a] + dy * u[a]);
  } else {
    camera.yaw -= dx * 0.008;
    camera.pitch = Math.max(-1.55, Math.min(1.55, camera.pitch + dy * 0.008));
  }
  redraw();
});
canvas.addEventListener("wheel", e => {
  e.preventDefault();
  camera.distance = Math.max(radius * 0.02, camera.distance * Math.exp(e.deltaY * 0.0015));
  redraw();
}, { passive: false });
canvas.addEventListener("dblclick", () => { resetCamera(); redraw(); });
window.addEventListener("resize", redraw);

resetCamera();
buildLegend();
updateColors();
renderer.colors();
draw();
</script>
</body>
</html>
"""
