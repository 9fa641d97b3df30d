"""`bfm preview SEQ`: a contact sheet PNG and an MP4 so a person can look at a sequence.

Each tile row: left image, instance overlay, optical flow (Middlebury colour wheel), depth.
Written to ``SEQ/preview/contact_sheet.png`` and ``SEQ/preview/preview.mp4``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sim import format as fmt
from sim.viz import depth_to_rgb, flow_to_rgb, label, overlay_instances


def panel(seq: fmt.Sequence, i: int, scale: float = 0.5) -> np.ndarray:
    rgb = seq.rgb(i)
    inst = seq.instance(i)
    depth = seq.depth_m(i)
    if i < seq.n - 1 and "cam0/flow" in seq.modalities:
        fl = flow_to_rgb(seq.flow(i), valid=seq.flow_valid(i))
    else:
        fl = np.zeros_like(rgb)
    tiles = [
        label(rgb, f"frame {i}"),
        label(overlay_instances(rgb, inst), f"instances {len(np.unique(inst)) - 1}"),
        label(fl, "flow t->t+1"),
        label(depth_to_rgb(depth), "depth"),
    ]
    row = np.hstack(tiles)
    if scale != 1.0:
        row = cv2.resize(row, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return row


def preview(
    seq_dir: str | Path, rows: int = 6, fps: float | None = None, video: bool = True
) -> tuple[Path, Path | None]:
    seq = fmt.Sequence(seq_dir)
    out = Path(seq_dir) / "preview"
    out.mkdir(exist_ok=True)
    idx = np.unique(np.linspace(0, seq.n - 1, min(rows, seq.n)).astype(int))
    sheet = np.vstack([panel(seq, int(i)) for i in idx])
    sheet_path = out / "contact_sheet.png"
    fmt.write_png(sheet_path, sheet, compression=3)
    if not video:
        return sheet_path, None
    video_path = out / "preview.mp4"
    first = panel(seq, 0)
    h, w = first.shape[:2]
    h2, w2 = h - h % 2, w - w % 2
    writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), fps or seq.meta.camera_hz, (w2, h2))
    if not writer.isOpened():
        raise OSError(f"cannot open an MP4 writer for {video_path} (OpenCV built without a video backend)")
    try:
        for i in range(seq.n):
            writer.write(np.ascontiguousarray((first if i == 0 else panel(seq, i))[:h2, :w2, ::-1]))
    finally:
        writer.release()
    return sheet_path, video_path
