"""Side-by-side figures of a replay as a video file (OpenCV's writer)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..files import FileRefused, check_output_place, entry_problem

#: Containers and the codec each is written with.
CODECS = {".mp4": "mp4v", ".avi": "MJPG"}


def check_video_path(path: Path) -> None:
    """Refuse an output the writer cannot make, before any work: an unknown extension, an
    existing entry that is no regular file (a FIFO would block the writer, a dangling link),
    or a folder that cannot be made or written (missing parents are made when it opens)."""
    path = Path(path)
    if path.suffix.lower() not in CODECS:
        raise InputError(f"video {path}: unsupported extension {path.suffix or '(none)'}; use {', '.join(CODECS)}")
    if os.path.lexists(path):
        problem = entry_problem(path)
        if problem is not None:
            raise InputError(f"video {path} {problem}")
    try:
        check_output_place(path, "video")
    except FileRefused as exc:
        raise InputError(f"video {path} {exc.reason}") from None


def figure_writer(seg, sink: VideoSink) -> Callable[[object, tuple, bool], None]:
    """An ``on_frame`` callback for the replays: each frame's side-by-side figure (RGB and
    thermal as the network saw them, the prediction, the legend) into ``sink``."""
    from ..eval.figure import side_by_side, stamp_untrained

    def on_frame(result, frames, registered: bool) -> None:
        figure = side_by_side(seg.prepare(*frames, registered=registered), result)
        sink.add(stamp_untrained(figure) if seg.info.untrained else figure)

    return on_frame


class VideoSink:
    """Frames of any size in, one video out: the first frame fixes the size; later frames
    are placed on a white canvas of that size (cut where larger). Even sizes, as codecs need."""

    def __init__(self, path: Path, fps: float) -> None:
        check_video_path(path)
        if not (fps > 0 and np.isfinite(fps)):
            raise InputError(f"video frame rate must be a positive number, got {fps!r}")
        self.path, self.fps = path, fps
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def add(self, rgb: NDArray[np.uint8]) -> None:
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = rgb.shape[:2]
            self._size = (h + h % 2, w + w % 2)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*CODECS[self.path.suffix.lower()]),
                                           self.fps, (self._size[1], self._size[0]))
            if not self._writer.isOpened():
                raise InputError(f"cannot open a video writer for {self.path}")
        h, w = self._size
        canvas = np.full((h, w, 3), 255, np.uint8)
        sh, sw = min(h, rgb.shape[0]), min(w, rgb.shape[1])
        canvas[:sh, :sw] = rgb[:sh, :sw]
        self._writer.write(np.ascontiguousarray(canvas[..., ::-1]))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def discard(self) -> None:
        """Close and remove the video: the run that wrote it did not complete."""
        opened = self._writer is not None
        self.close()
        if opened:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> VideoSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
