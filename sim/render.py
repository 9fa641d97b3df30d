"""Offscreen rendering: colour + planar depth in one pass, and a geom-id pass for instance masks.

Backend: ``MUJOCO_GL`` as set by the user; when unset, EGL if libEGL is present, else OSMesa.
Without either, :class:`RenderError` says which Debian packages to install. Renderers hold an
OpenGL context: close them (or use ``with``).
"""

from __future__ import annotations

import ctypes.util
import os
import sys

import numpy as np

GL_HELP = (
    "no offscreen OpenGL backend: install the Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri "
    "(EGL, set MUJOCO_GL=egl) or libosmesa6 (set MUJOCO_GL=osmesa); `make setup` does this as root"
)


class RenderError(RuntimeError):
    pass


GL_BACKENDS = ("egl", "osmesa", "glfw")


def _block_triton() -> None:
    """Keep triton (PyTorch's GPU kernel compiler) out of a process that renders with Mesa.

    Mesa's llvmpipe and triton each load their own LLVM; whichever comes second crashes the
    process (seen here: a segfault importing torchvision after an EGL context existed). Eager
    PyTorch does not need triton, and torch treats a failed `import triton` as "not installed".
    A process that imported triton first (torch before mujoco) is left alone: that order works.
    """
    if "triton" not in sys.modules:
        sys.modules["triton"] = None  # makes `import triton` raise ImportError


def choose_gl_backend() -> str:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) before mujoco is imported; returns the backend."""
    _block_triton()
    gl = os.environ.get("MUJOCO_GL")
    if gl and gl.lower() not in GL_BACKENDS:
        raise RenderError(
            f"MUJOCO_GL={gl!r} is not a backend; set it to one of {', '.join(GL_BACKENDS)} "
            "(egl or osmesa for offscreen rendering), or unset it to choose automatically"
        )
    if not gl:
        if ctypes.util.find_library("EGL"):
            gl = "egl"
        elif ctypes.util.find_library("OSMesa"):
            gl = "osmesa"
        else:
            raise RenderError(GL_HELP)
        os.environ["MUJOCO_GL"] = gl
    if gl in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", gl)
    return gl


def import_mujoco():
    """mujoco, imported after the GL backend is chosen (it binds one at import)."""
    choose_gl_backend()
    try:
        import mujoco
    except (ImportError, RuntimeError, OSError) as e:
        raise RenderError(f"{GL_HELP} (importing mujoco with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e})") from None
    return mujoco


class SceneRenderer:
    """Renders cameras of one model at a fixed size.

    ``rgb_depth(data, cam)`` -> (uint8 (H, W, 3), float32 planar depth (H, W) in metres, inf where
    nothing was drawn); ``geom_ids(data, cam)`` -> int32 (H, W) geom id per pixel, -1 for sky.
    With ``supersample`` s > 1, ``rgb`` renders s times the size and averages each s x s block (a
    box filter, as a sensor's pixel integrates its area); the other passes need s = 1.
    """

    def __init__(
        self,
        model,
        width: int,
        height: int,
        shadows: bool = False,
        fog: bool = True,
        multisample: bool | None = None,
        supersample: int = 1,
    ):
        """multisample: None = the model's setting; False = a single-sample buffer (exact ids and
        depth per pixel, and cheaper: label passes use it)."""
        mujoco = import_mujoco()
        self._mj = mujoco
        self.ss = int(supersample)
        if self.ss < 1:
            raise RenderError(f"supersample must be >= 1, got {supersample}")
        W, H = width * self.ss, height * self.ss
        if W > model.vis.global_.offwidth or H > model.vis.global_.offheight:
            raise RenderError(
                f"image {W}x{H} is larger than the offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.model = model
        self.width, self.height = width, height
        try:
            self._gl = mujoco.GLContext(W, H)
            self._gl.make_current()
        except Exception as e:  # noqa: BLE001 - the backend's own error is kept in the message
            raise RenderError(f"{GL_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e})") from None
        samples = model.vis.quality.offsamples
        if multisample is False:
            model.vis.quality.offsamples = 0
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        finally:
            model.vis.quality.offsamples = samples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom + 100))
        self._opt = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, W, H)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._shadows = shadows
        self._fog = fog
        ext = model.stat.extent
        self.znear = float(model.vis.map.znear * ext)
        self.zfar = float(model.vis.map.zfar * ext)
        self._rgb = np.empty((H, W, 3), np.uint8)
        self._depth = np.empty((H, W), np.float32)

    def _update(self, data, cam_id: int) -> None:
        mj = self._mj
        self._cam.fixedcamid = cam_id
        mj.mjv_updateScene(self.model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene)
        f = self._scene.flags
        f[mj.mjtRndFlag.mjRND_SHADOW] = self._shadows
        f[mj.mjtRndFlag.mjRND_FOG] = self._fog
        f[mj.mjtRndFlag.mjRND_SKYBOX] = True
        f[mj.mjtRndFlag.mjRND_SEGMENT] = False
        f[mj.mjtRndFlag.mjRND_IDCOLOR] = False

    def rgb(self, data, cam_id: int) -> np.ndarray:
        mj = self._mj
        self._gl.make_current()
        self._update(data, cam_id)
        mj.mjr_render(self._rect, self._scene, self._ctx)
        mj.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        img = np.flipud(self._rgb)
        if self.ss == 1:
            return img.copy()
        s, n = self.ss, self.ss * self.ss
        block = img.reshape(self.height, s, self.width, s, 3).sum((1, 3), dtype=np.uint32)
        return ((block + n // 2) // n).astype(np.uint8)  # rounded, in integers: the same bytes anywhere

    def rgb_depth(self, data, cam_id: int) -> tuple[np.ndarray, np.ndarray]:
        self._single("rgb_depth")
        mj = self._mj
        self._gl.make_current()
        self._update(data, cam_id)
        mj.mjr_render(self._rect, self._scene, self._ctx)
        mj.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        return np.flipud(self._rgb).copy(), np.flipud(self.linear_depth(self._depth))

    def _single(self, what: str) -> None:
        if self.ss != 1:
            raise RenderError(f"{what} needs a renderer without supersampling (this one renders {self.ss}x)")

    def linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """Planar depth (m) from MuJoCo's depth buffer (zero at the far plane); inf at the far plane."""
        n, f = np.float64(self.znear), np.float64(self.zfar)
        z = zbuf.astype(np.float64)
        c = 0.5 * (f + n) / (f - n) - 0.5
        d = f * n / (f - n)
        depth = d / (z + c)
        depth[z <= 0] = np.inf
        return depth.astype(np.float32)

    def geom_ids(self, data, cam_id: int) -> np.ndarray:
        return self.geom_ids_depth(data, cam_id, with_depth=False)[0]

    def geom_ids_depth(self, data, cam_id: int, with_depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Geom id per pixel (int32 (H, W), -1 = nothing drawn) and, from the same pass, planar
        depth (float32 (H, W) metres, inf = nothing drawn)."""
        self._single("geom_ids_depth")
        mj = self._mj
        self._gl.make_current()
        self._update(data, cam_id)
        f = self._scene.flags
        f[mj.mjtRndFlag.mjRND_SEGMENT] = True
        f[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        f[mj.mjtRndFlag.mjRND_SHADOW] = False
        f[mj.mjtRndFlag.mjRND_FOG] = False
        mj.mjr_render(self._rect, self._scene, self._ctx)
        mj.mjr_readPixels(self._rgb, self._depth if with_depth else None, self._rect, self._ctx)
        seg = self._rgb.astype(np.int64)
        seg = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)
        ng = self._scene.ngeom
        table = np.full(ng + 2, -1, np.int32)
        geoms = self._scene.geoms
        for i in range(ng):
            g = geoms[i]
            if g.segid >= 0 and g.objtype == mj.mjtObj.mjOBJ_GEOM:
                table[g.segid + 1] = g.objid
        seg = np.clip(seg, 0, ng + 1)  # 0 = nothing drawn
        ids = np.flipud(table[seg])
        return ids, (np.flipud(self.linear_depth(self._depth)) if with_depth else None)

    def close(self) -> None:
        if getattr(self, "_ctx", None) is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def rgb_renderer(model, world, render_cfg) -> SceneRenderer:
    """The RGB renderer of a built world as its scenario's ``render`` settings ask (shadows,
    supersampling; MuJoCo's fog where the world has haze)."""
    return SceneRenderer(
        model,
        world.rig.width,
        world.rig.height,
        shadows=render_cfg.shadows,
        fog=world.haze > 0,
        supersample=render_cfg.supersample,
    )
