"""Figures on their own Agg canvas, PNG output (also without zlib), and the colours every plot shares."""
from __future__ import annotations

import functools
import io
import os
import struct
import zlib
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


KEPT_COLOUR = "#1a9850"
PRUNED_COLOUR = "#bdbdbd"
INLIER_COLOUR = "#1a9850"
OUTLIER_COLOUR = "#d73027"
RUN_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
CONDITION_STYLES = ("-", "--", ":", "-.")
GT_INLIER_PX = 4.0
PLOT_FILES = {"cumulative": "plot_cumulative_errors.png", "thresholds": "plot_thresholds.png",
              "gallery": "plot_worst_queries.png"}


def new_figure(width: float, height: float) -> Figure:
    """A Figure on its own Agg canvas (no pyplot registry, nothing to close)."""
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


@functools.lru_cache(maxsize=1)
def zlib_works() -> bool:
    """Whether zlib can compress in this process, tried in a forked child.

    pycolmap's wheel carries its own zlib: imported before Python's zlib module, it takes over the system
    libz's internal calls and ``deflateEnd`` then aborts the process (``free(): invalid pointer``).
    """
    if not hasattr(os, "fork"):
        return True
    pid = os.fork()
    if pid == 0:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            c = zlib.compressobj()
            data = c.compress(b"zlib" * 4096) + c.flush()
            del c
            zlib.decompress(data)
            os._exit(0)
        except BaseException:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    return os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_uncompressed(rgb: np.ndarray) -> bytes:
    """An RGB uint8 image as a PNG whose deflate stream has only stored blocks (no zlib compressor needed)."""
    rgb = np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], 1).tobytes()
    stream = bytearray(b"\x78\x01")
    step = 65535
    for i in range(0, max(len(raw), 1), step):
        block = raw[i:i + step]
        stream += bytes([1 if i + step >= len(raw) else 0]) + struct.pack("<HH", len(block), len(block) ^ 0xFFFF)
        stream += block
    stream += struct.pack(">I", zlib.adler32(raw) & 0xFFFFFFFF)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", bytes(stream))
            + _png_chunk(b"IEND", b""))


def figure_png(fig: Figure, dpi: int = 100) -> bytes:
    """PNG bytes of a figure; uncompressed when zlib is unusable in this process (see ``zlib_works``)."""
    if zlib_works():
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        return buf.getvalue()
    fig.set_dpi(dpi)
    fig.canvas.draw()
    return png_uncompressed(np.asarray(fig.canvas.buffer_rgba()))


def save_figure(fig: Figure, path: Path, dpi: int = 100) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(figure_png(fig, dpi))
    return path


def show(fig: Figure, dpi: int = 80) -> None:
    """Display a figure in a notebook as a PNG output, whatever matplotlib backend the kernel uses."""
    from IPython.display import Image, display
    display(Image(figure_png(fig, dpi)))


def read_image(path: Path) -> np.ndarray:
    """RGB uint8 image; raises FileNotFoundError naming the file."""
    import cv2
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: cannot read image")
    return image[:, :, ::-1].copy()


def as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return np.repeat(image[..., None], 3, -1) if image.ndim == 2 else image
