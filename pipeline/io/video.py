"""Reading the frames of an endoscope video file or of a folder of images.

Shared by the frames stage (keyframe selection) and the nav stage (the video's frame count).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.log import get_logger

log = get_logger(__name__)

VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".wmv", ".webm"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


class FrameSource:
    """Random-ish access to the frames of a video file or an image folder (BGR uint8)."""

    def __init__(self, source: Path, name_format: str = "{index:05d}"):
        source = Path(source)
        if not source.exists():
            raise InputError(f"source {source} not found; pass a video file or a folder of images")
        self.source = source
        self.is_video = source.is_file()
        if self.is_video:
            if source.suffix.lower() not in VIDEO_SUFFIXES:
                raise InputError(
                    f"source {source}: unknown video type {source.suffix!r}; use one of "
                    f"{', '.join(sorted(VIDEO_SUFFIXES))} or a folder of images"
                )
            cap = cv2.VideoCapture(str(source))
            if not cap.isOpened():
                raise InputError(f"cannot open video {source}; is it a valid, complete file?")
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            self.paths: list[Path] = []
            self._count_hint = n
            try:
                self.names_fmt = name_format
                name_format.format(index=0)
            except (KeyError, IndexError, ValueError) as exc:
                raise InputError(f"frames.name_format {name_format!r} must use only {{index}}") from exc
        else:
            imgs = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
            # a mask image kept beside the frames (e.g. ``undistorted_mask.bmp``) is not a frame
            skipped = [p.name for p in imgs if "mask" in p.stem.lower()]
            if skipped:
                log.info("ignoring %s in %s (mask images, not frames)", ", ".join(skipped), source)
            self.paths = [p for p in imgs if "mask" not in p.stem.lower()]
            stems = [p.stem for p in self.paths]
            dup = sorted({s for s in stems if stems.count(s) > 1})
            if dup:
                raise InputError(f"folder {source} holds several images named {dup[0]}.*; keep one file per frame")
            if not self.paths:
                raise InputError(
                    f"folder {source} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))}); "
                    "pass a video file or a folder of frames"
                )

    @property
    def frame_count(self) -> int:
        """Number of frames: the video container's count (0 when it does not say), or of images."""
        return int(self._count_hint) if self.is_video else len(self.paths)

    def name(self, index: int) -> str:
        if self.is_video:
            return self.names_fmt.format(index=index)
        return self.paths[index].stem

    def iterate(self, wanted: set[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(index, bgr)`` for all frames (or only those in ``wanted``), in order."""
        if not self.is_video:
            for i, p in enumerate(self.paths):
                if wanted is not None and i not in wanted:
                    continue
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if img is None:
                    raise InputError(f"cannot read image {p}; is it a valid image file?")
                yield i, img
            return
        cap = cv2.VideoCapture(str(self.source))
        try:
            last = max(wanted) if wanted else None
            i = 0
            while True:
                if wanted is not None and i not in wanted:
                    if last is not None and i > last:
                        break
                    if not cap.grab():
                        break
                    i += 1
                    continue
                ok, img = cap.read()
                if not ok:
                    break
                yield i, img
                i += 1
        finally:
            cap.release()
