"""OpenCV, imported once with its own logging silenced (no FFmpeg chatter on stderr)."""

import contextlib
import os
import threading

os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_VIDEOIO_DEBUG", "0")

import cv2  # noqa: E402

try:
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
except AttributeError:  # older builds without the logging utilities
    pass

__all__ = ["cv2", "single_threaded"]


_lock = threading.Lock()
_users = [0, 0]  # blocks inside `single_threaded`, and the thread count they replaced


@contextlib.contextmanager
def single_threaded():
    """Run OpenCV on one thread inside the block (process-wide; restored by the last one out).

    Converting frames while the filter computes, OpenCV's own thread pool only competes
    with XLA's for the same cores: one 640x480 RGB->RGBA conversion measured 0.20 ms on one
    thread against 0.52 ms on the default pool of this 2-core machine. Blocks may overlap
    (several sequences tracked on several threads); the setting is restored once all leave.
    """
    with _lock:
        if _users[0] == 0:
            _users[1] = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _users[0] += 1
    try:
        yield
    finally:
        with _lock:
            _users[0] -= 1
            if _users[0] == 0:
                cv2.setNumThreads(_users[1])
