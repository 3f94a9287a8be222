"""Live input: a capture streams frame by frame from a generator that never materialises the
scan, through ``stream_frames`` into the streaming map, in memory bounded by the mapped area
(an analytic room walked round 125 times, an oracle segmenter; tests/_stream_fixtures.py);
``segment --stream`` reads a capture the same way."""

from __future__ import annotations

import gc
import sys
import tracemalloc
import weakref
from pathlib import Path

import numpy as np
import pytest

from odinseg.data.formats import Frame
from odinseg.inference.streaming import StreamingConfig, stream_frames

sys.path.insert(0, str(Path(__file__).parent))
import _stream_fixtures as room  # noqa: E402

HW = (24, 32)
NUM_FRAMES = 5000
CHECKPOINT = 500
FRAMES_PER_LOOP = 40


def live_frames(num_frames: int, alive: list | None = None, on_frame=None):
    """Frames made on the fly and never kept: the camera walks the room's 40-pose loop again
    and again (each loop position's depth rendered once, then copied into each new frame) with
    fresh random colour; ``alive`` collects weak references to the depth arrays of every 10th
    frame, ``on_frame(i)`` runs before frame i is made."""
    K = room.intrinsics(HW)
    rng = np.random.default_rng(0)
    loop = room.trajectory(FRAMES_PER_LOOP, FRAMES_PER_LOOP)
    rendered: dict[int, np.ndarray] = {}
    for i in range(num_frames):
        if on_frame is not None:
            on_frame(i)
        position = i % FRAMES_PER_LOOP
        if position not in rendered:
            rendered[position] = room.render(loop[position], HW).astype(np.float32)
        frame = Frame(rgb=rng.integers(0, 256, (*HW, 3), dtype=np.uint8), depth=rendered[position].copy(),
                      intrinsics=K, cam_to_world=loop[position], frame_id=i)
        if alive is not None and i % 10 == 0:
            alive.append(weakref.ref(frame.depth))
        yield frame


@pytest.mark.slow
def test_5000_frames_stream_in_bounded_memory():
    config = StreamingConfig(window=6, update_every=2)
    alive: list[weakref.ref] = []  # only weak references: the test itself holds no frame
    traced: dict[str, int] = {}

    def on_frame(i):
        if i == CHECKPOINT:
            tracemalloc.start()
            traced["start"] = tracemalloc.get_traced_memory()[0]

    try:
        segmenter = room.OracleSegmenter()
        result, stream = stream_frames(live_frames(NUM_FRAMES, alive, on_frame), segmenter, config)
        gc.collect()
        traced["end"] = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert stream.num_frames == NUM_FRAMES and len(alive) == NUM_FRAMES // 10
    # no list of frames anywhere: at most the window's keyframes still hold their depth
    assert sum(ref() is not None for ref in alive) <= config.window
    # numpy and Python memory allocated after frame 500 and still held (the test's weak
    # references included): holding the frames would be 4500 x 5.4 kB = 24 MB
    assert traced["end"] - traced["start"] < 256_000
    # the map's tensors: the same after 5000 frames as after the first 500 (the room is covered
    # in the first loop; later frames make no keyframe)
    _, early = stream_frames(live_frames(CHECKPOINT), room.OracleSegmenter(), config)
    assert (len(stream.map), stream.num_keyframes, stream.state_bytes()) == \
        (len(early.map), early.num_keyframes, early.state_bytes())
    assert result.num_instances == len(room.OBJECTS)


def test_segment_stream_never_stacks_the_capture(tmp_path, monkeypatch, capsys):
    """``segment --stream`` takes the reader's frames one at a time: stacking a Scene is
    made to fail, and the run still completes on the five real 640x480 frames."""
    import json
    import warnings

    import odinseg.data.formats.common as common
    from odinseg.cli import main

    def refuse(*args, **kwargs):
        raise AssertionError("--stream stacked the whole capture")

    monkeypatch.setattr(common, "stack_frames", refuse)
    capture = Path(__file__).parent / "fixtures" / "captures" / "open3d_redwood_livingroom1"
    shipped = Path(__file__).parents[1] / "odinseg" / "resources" / "odin_tiny_synthetic"
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the PrimeSenseDefault note
        assert main(["segment", str(capture), "--stream", "--checkpoint", str(shipped), "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "from 640x480" in printed and "5 frames accepted" in printed
        times = next(line for line in printed.splitlines() if line.startswith("time per frame: median "))
        assert "(all 5 frames)" in times and times.endswith("keyframes per second of frame time")
        predictions = json.loads((out / "predictions.json").read_text())
        assert predictions["num_instances"] > 0
        assert main(["segment", str(capture), "--stream", "--align-up", "--checkpoint", str(shipped),
                     "--out", str(tmp_path / "aligned")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("odinseg segment: error: --align-up: not with --stream") and "\n" not in error
    assert not (tmp_path / "aligned").exists()
