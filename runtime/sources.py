"""Frame sources of ``sortcal run``: each yields ``(t_s, encoder, u, v, radius_px, height,
cls, frame)`` per frame and has ``class_names``.

- STREAM.csv — :class:`runtime.run.StreamSource` (tested);
- a directory of images with ``frames.csv`` (``image, encoder[, t_s]``) — lumps found by
  :mod:`perception` (OpenCV, extra ``perception``);
- a video file or ``camera:N`` — OpenCV ``VideoCapture``; the encoder reading of each frame from
  ``--encoder-csv`` (``frame, encoder[, t_s]``), since a camera alone has no encoder.
"""
from __future__ import annotations

import logging
import os
import time

from calib.errors import InputError

log = logging.getLogger(__name__)


def open_source(spec: str, cal, fps: float = 7.0, encoder_csv=None):
    if spec.startswith("camera:") or (os.path.isfile(spec) and not spec.lower().endswith(".csv")):
        return VideoSource(spec, cal, fps, encoder_csv)
    if os.path.isdir(spec):
        return ImageDirSource(spec, cal, fps)
    from runtime.replay import check_encoder_range, read_stream
    from runtime.run import StreamSource
    stream = read_stream(spec)
    check_encoder_range(stream, int(cal.encoder_bits), bool(cal.encoder_signed))
    return StreamSource(stream, fps)


def _read_frames_csv(path, cal=None):
    """Rows (image or frame, encoder, t_s or None) of FRAMES.csv; a reading outside the
    calibration's counter or a time that is not a finite number names its row."""
    import math
    from pathlib import Path

    from calib.number_text import parse_float, parse_int
    from calib.session import decode_csv, encoder_range, read_bytes
    lo, hi = (None, None)
    if cal is not None:
        lo, hi = encoder_range(int(cal.encoder_bits), bool(cal.encoder_signed))
    table = decode_csv(read_bytes(Path(path)), str(path))    # UTF-8 (BOM), quotes, named errors
    if not table:
        raise InputError("empty file (a header is required)", source=str(path))
    header = [h.strip() for h in table[0]]
    out = []
    for i, fields in enumerate(table[1:], start=1):
        if not any(f.strip() for f in fields):
            continue
        row = dict(zip(header, (f.strip() for f in fields), strict=False))
        try:
            enc = parse_int(row["encoder"])
        except (KeyError, ValueError, OverflowError):
            raise InputError("needs image (or frame), an integer encoder and optional t_s",
                             source=str(path), row=i, field="encoder") from None
        try:
            t = parse_float(row["t_s"]) if row.get("t_s") not in (None, "") else None
        except ValueError:
            raise InputError(f"expected a number of seconds, got {row['t_s']!r}",
                             source=str(path), row=i, field="t_s") from None
        out.append((row.get("image") or row.get("frame"), enc, t))
        if lo is not None and not lo <= enc < hi:
            raise InputError(f"reading {enc} is outside the calibration's {cal.encoder_bits}-bit "
                             f"counter [{lo}, {hi})", source=str(path), row=i, field="encoder")
        if t is not None and not math.isfinite(t):
            raise InputError(f"t_s must be a finite number, got {t}", source=str(path), row=i,
                             field="t_s")
    if not out:
        raise InputError("no frames: a header only", source=str(path))
    return out


def _expected_size(cal):
    """(width, height) the calibration's camera was calibrated for, or None."""
    camera = getattr(cal, "camera", None)
    return tuple(int(v) for v in camera.image_size) if camera is not None else None


def _check_size(size, cal, where: str):
    want = _expected_size(cal)
    if want is not None and tuple(size) != want:
        raise InputError(f"the image is {size[0]}×{size[1]} px but the calibration's camera is "
                         f"{want[0]}×{want[1]} px: positions would be wrong", source=where,
                         field="image size")


class _Detecting:
    """Shared by the image sources: detections of one image as Sorter.frame columns."""

    class_names = ("coal", "gangue")

    _classifier = None

    def _detect(self, image):
        import numpy as np
        from perception.classify import default_classifier
        from perception.lumps import detect_lumps
        if image.ndim == 3:
            import cv2
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self._classifier is None:
            self._classifier = default_classifier()
        dets = detect_lumps(image, classifier=self._classifier)
        cls = [self.class_names.index(d.cls) if getattr(d, "cls", None) in self.class_names else -1
               for d in dets]
        col = lambda name: np.array([getattr(d, name) for d in dets], dtype=float)  # noqa: E731
        h = np.full(len(dets), self.height_mm)
        return col("u"), col("v"), col("extent_px"), h, np.array(cls, dtype=np.int64)


class ImageDirSource(_Detecting):
    def __init__(self, directory, cal, fps, height_mm: float = 50.0):
        self.dir, self.fps, self.height_mm = directory, float(fps), float(height_mm)
        self.cal = cal
        self.frames = _read_frames_csv(os.path.join(directory, "frames.csv"), cal)
        self.size = _expected_size(cal)
        self._check_first_image()

    def _check_first_image(self):
        """The first readable image's size against the camera's, before the line starts."""
        import cv2
        for name, _, _ in self.frames:
            img = cv2.imread(os.path.join(self.dir, name), cv2.IMREAD_GRAYSCALE)
            if img is not None:
                _check_size((img.shape[1], img.shape[0]), self.cal, os.path.join(self.dir, name))
                return

    def __iter__(self):
        import cv2
        for k, (name, enc, t) in enumerate(self.frames):
            img = cv2.imread(os.path.join(self.dir, name), cv2.IMREAD_GRAYSCALE)
            if img is None:
                log.warning("cannot read image %s: frame skipped", name)
                continue
            if self.size is not None and (img.shape[1], img.shape[0]) != self.size:
                log.warning("image %s is %d×%d px, not the camera's: frame skipped", name,
                            img.shape[1], img.shape[0])
                continue
            yield (t if t is not None else k / self.fps, enc, *self._detect(img), k)


class VideoSource(_Detecting):
    """A video file or ``camera:N`` through OpenCV; opened (and checked) on construction, so a
    missing camera or an unreadable video is an input error before the line starts. Tested with
    an MJPG video; untested against a real camera (none on the build machine)."""

    def __init__(self, spec, cal, fps, encoder_csv, height_mm: float = 50.0):
        if encoder_csv is None:
            what = "a camera" if spec.startswith("camera:") else "taken for a video (not a .csv)"
            raise InputError(f"{what}: a camera or video needs --encoder-csv (frame, "
                             "encoder[, t_s])", source=spec, field="--encoder-csv")
        self.spec, self.fps, self.height_mm = spec, float(fps), float(height_mm)
        self.encoders = _read_frames_csv(encoder_csv, cal)
        self.live = spec.startswith("camera:")
        self._cap = _open_capture(spec, self.live)
        self.cal = cal
        import cv2
        w, h = (int(self._cap.get(p)) for p in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT))
        if w > 0 and h > 0:
            try:
                _check_size((w, h), cal, spec)
            except InputError:
                self._cap.release()
                raise

    def __iter__(self):
        cap, t0 = self._cap, time.monotonic()
        try:
            for k, (_, enc, t) in enumerate(self.encoders):
                ok, img = cap.read()
                if not ok:
                    log.info("%s: no more frames after %d", self.spec, k)
                    return
                t = t if t is not None else (time.monotonic() - t0 if self.live else k / self.fps)
                yield (t, enc, *self._detect(img), k)
        finally:
            cap.release()


def _open_capture(spec, live):
    import cv2
    if live:
        index = spec.split(":", 1)[1]
        if not index.isdigit():
            raise InputError(f"camera index must be a number, got {index!r}", field="--source")
        cap = cv2.VideoCapture(int(index))
    else:
        cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        cap.release()
        what = "no camera at that index" if live else "OpenCV cannot open it as a video"
        raise InputError(what, source=spec, field="--source")
    return cap
