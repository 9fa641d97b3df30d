"""Stereo depth by semi-global matching (OpenCV StereoSGBM) on the rectified pair.

depth = fx * baseline / disparity (planar z, metres); 0 where there is no valid disparity. The
default parameters were tuned on generated sequences (`python -m eval.tune_priors SEQ...`,
numbers in the README), not guessed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SGMParams:
    num_disparities: int = 96  # multiple of 16; at fx ~381 px and b = 0.4 m the nearest depth is ~1.6 m
    block_size: int = 3
    uniqueness: int = 15
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    mode: str = "sgbm3way"  # sgbm | sgbm3way | hh
    min_disparity_px: float = 0.5  # below this the depth is too uncertain to report
    # SGBM leaves the leftmost num_disparities columns without a disparity (it searches the whole
    # range for every pixel). With pad_left the pair is matched with that many black columns added
    # on the left, and a pixel keeps its disparity d where d <= its column (its match then lies in
    # the right image): depth up to the left edge wherever the right camera sees the point.
    pad_left: bool = False

    def __post_init__(self):
        if self.num_disparities % 16 or self.num_disparities <= 0:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.mode not in MODES:
            raise ValueError(f"unknown SGM mode '{self.mode}'; choose one of {', '.join(MODES)}")

    def to_dict(self) -> dict:
        return asdict(self)


MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh": cv2.STEREO_SGBM_MODE_HH}


class SGMStereo:
    """Callable: (left rgb uint8 (H, W, 3), right rgb) -> depth float32 (H, W) metres, 0 = none.

    ``subpixel``: the learned sub-pixel correction of the disparities (perception/stereo/subpixel.py):
    "default" is the shipped table when it was learned for these params (else none), None is none,
    or a table or the path of one (which must match the params)."""

    def __init__(self, fx: float, baseline_m: float, params: SGMParams | None = None, subpixel="default"):
        p = params or SGMParams()
        self.fx, self.baseline_m, self.params = float(fx), float(baseline_m), p
        bs = p.block_size
        self.matcher = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=p.num_disparities,
            blockSize=bs,
            P1=8 * bs * bs,
            P2=32 * bs * bs,
            disp12MaxDiff=p.disp12_max_diff,
            uniquenessRatio=p.uniqueness,
            speckleWindowSize=p.speckle_window,
            speckleRange=p.speckle_range,
            mode=MODES[p.mode],
        )
        self.subpixel = _subpixel_table(subpixel, p)
        # SGBM's disparities are whole sixteenths of a pixel from -1 (none) to the range: each one's
        # depth, looked up (the same floats as computing them, a quarter of the time)
        fixed = np.arange(-16, 16 * p.num_disparities, dtype=np.int16)
        self._depth_of = self._depth(self._corrected(fixed.astype(np.float32) / 16.0))

    def _fixed(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """SGBM's disparity map (int16, 1/16 px; -16 = none) and, with pad_left, where a pixel's
        match would lie left of the right image (None without)."""
        gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        n = self.params.num_disparities if self.params.pad_left else 0
        if n:
            gl = cv2.copyMakeBorder(gl, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
            gr = cv2.copyMakeBorder(gr, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
        d = self.matcher.compute(gl, gr)
        if not n:
            return d, None
        d = np.ascontiguousarray(d[:, n:])
        return d, d > 16 * np.arange(d.shape[1], dtype=np.int32)

    def _corrected(self, d: np.ndarray) -> np.ndarray:
        return self.subpixel.apply(d) if self.subpixel is not None else d

    def _depth(self, d: np.ndarray) -> np.ndarray:
        ok = d >= self.params.min_disparity_px
        depth = np.zeros(d.shape, np.float32)
        depth[ok] = self.fx * self.baseline_m / d[ok]
        return depth

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        d16, outside = self._fixed(left, right)
        d = d16.astype(np.float32) / 16.0
        if outside is not None:
            d[outside] = -1.0
        return self._corrected(d)

    def settings(self) -> dict:
        """The params and the sub-pixel table in use, for a run's resolved config."""
        t = self.subpixel
        table = (
            None
            if t is None
            else {"edges_px": list(t.edges), "offsets_px": np.round(t.offsets.astype(float), 5).tolist()}
        )
        return {**self.params.to_dict(), "subpixel": table}

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        d16, outside = self._fixed(left, right)
        depth = self._depth_of[d16.astype(np.intp) + 16]
        if outside is not None:
            depth[outside] = 0.0
        return depth


# SGM params a sub-pixel table does not depend on: the range only bounds the disparities searched,
# and the padding only adds the columns SGBM leaves out.
# The table relearned with 64 on the data of the shipped one (96) differs from it by 0.014 px at
# most, 0.002 px on average over its 32 entries (session 30, `python -m perception.stereo.subpixel
# --data runs/data/shapes-v1`, at 64 through a throwaway patch of the default range).
TABLE_FREE_PARAMS = ("num_disparities", "pad_left")


def _same_matcher(learned: dict, params: SGMParams) -> bool:
    """Whether a table learned for the SGM params ``learned`` fits ``params``."""

    def matcher(p: dict) -> dict:
        return {k: v for k, v in p.items() if k not in TABLE_FREE_PARAMS}

    return matcher(learned) == matcher(params.to_dict())


def _subpixel_table(subpixel, params: SGMParams):
    from perception.stereo.subpixel import DEFAULT_SUBPIXEL, SubpixelTable, load_table

    if subpixel is None:
        return None
    if isinstance(subpixel, str) and subpixel == "default":
        if not DEFAULT_SUBPIXEL.is_file():
            return None
        table = load_table(DEFAULT_SUBPIXEL)
        return table if _same_matcher(table.sgm, params) else None
    table = subpixel if isinstance(subpixel, SubpixelTable) else load_table(subpixel)
    if not _same_matcher(table.sgm, params):
        raise ValueError(
            f"the sub-pixel table was learned for other SGM params ({table.sgm}) than these ({params.to_dict()}); "
            "relearn it with `python -m perception.stereo.subpixel` or pass subpixel=None"
        )
    return table
