"""Headless MuJoCo: import with a working GL back end, and an offscreen RGB + depth renderer.

``MUJOCO_GL`` picks the back end (egl or osmesa); when unset, the first one whose library is present is used,
and a failed EGL context falls back to OSMesa. Shadows and reflections are off: they cost more than they show.
"""

from __future__ import annotations

import ctypes.util
import importlib
import logging
import os
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.errors import DependencyError

log = logging.getLogger(__name__)

SYSTEM_PACKAGES = "libegl1 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)"


def import_mujoco() -> Any:
    """Import MuJoCo, choosing a headless GL back end first if MUJOCO_GL is unset."""
    if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
        for backend, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
            if ctypes.util.find_library(lib):
                os.environ["MUJOCO_GL"] = backend
                os.environ.setdefault("PYOPENGL_PLATFORM", backend)
                break
    try:
        import mujoco
    except ImportError as exc:
        raise DependencyError(f"mujoco is not available ({exc}); install it with: pip install 'camteleop[sim]'") \
            from exc
    return mujoco


def _use_osmesa() -> None:
    """Switch MuJoCo's offscreen GL context to OSMesa after EGL failed (PyOpenGL is re-imported)."""
    for name in [n for n in sys.modules if n == "OpenGL" or n.startswith("OpenGL.")]:
        del sys.modules[name]
    os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    os.environ["MUJOCO_GL"] = "osmesa"
    osmesa = importlib.import_module("mujoco.osmesa")
    gl_context: Any = importlib.import_module("mujoco.rendering.classic.gl_context")
    gl_context.GLContext = osmesa.GLContext


def _make_renderer(mujoco: Any, model: Any, height: int, width: int) -> Any:
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as first:  # GL back ends raise many types (RuntimeError, ImportError, GLError)
        backend = os.environ.get("MUJOCO_GL", "").lower()
        if backend != "egl":
            raise DependencyError(f"offscreen rendering failed (MUJOCO_GL={backend or 'unset'}): {first}. "
                                  f"Install the system packages {SYSTEM_PACKAGES}, and set MUJOCO_GL=egl "
                                  "or MUJOCO_GL=osmesa") from first
        log.warning("EGL rendering failed (%s); falling back to OSMesa", first)
        try:
            _use_osmesa()
            return mujoco.Renderer(model, height, width)
        except Exception as second:
            raise DependencyError(f"offscreen rendering failed with EGL ({first}) and with OSMesa ({second}). "
                                  f"Install the system packages {SYSTEM_PACKAGES}") from second


class OffscreenRenderer:
    """Renders a model's cameras to numpy arrays.

    Args:
        model: The ``mujoco.MjModel`` (its ``<visual><global offwidth/offheight>`` must fit the size).
        height: Image height, pixels.
        width: Image width, pixels.

    Raises:
        DependencyError: No offscreen OpenGL (the message names the system packages).
    """

    def __init__(self, model: Any, height: int, width: int) -> None:
        mujoco = import_mujoco()
        self._model = model
        self._renderer = _make_renderer(mujoco, model, height, width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        # One pass gives colour and depth only without a skybox: it is drawn inside the far plane, so its depth
        # would read as a surface (mujoco.Renderer's depth pass leaves it out).
        self._one_pass = not bool(np.any(np.asarray(model.tex_type) == int(mujoco.mjtTexture.mjTEXTURE_SKYBOX)))

    def render(self, data: Any, camera: str | int,
               depth: bool = False) -> tuple[NDArray[np.uint8], NDArray[np.float32] | None]:
        """RGB (H x W x 3 uint8) and, if asked, depth along the optical axis (H x W float32 metres, NaN = far)."""
        r = self._renderer
        r.update_scene(data, camera=camera)
        if not depth:
            return r.render(), None
        if self._one_pass:
            rgb, depth_m = self._render_both()
        else:
            rgb = r.render()
            r.enable_depth_rendering()
            try:
                depth_m = r.render().astype(np.float32, copy=False)
            finally:
                r.disable_depth_rendering()
        far_m = self._model.vis.map.zfar * self._model.stat.extent
        depth_m[depth_m >= 0.999 * far_m] = np.nan
        return rgb, depth_m

    def _render_both(self) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Colour and depth from one render pass.

        ``mujoco.Renderer`` renders twice for them, and on a software GL each pass is most of a frame's cost. Its
        GL objects are private attributes (MuJoCo is pinned to 4.0).
        """
        r = self._renderer
        mujoco = import_mujoco()
        h, w = r.height, r.width
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        z = np.empty((h, w), dtype=np.float32)
        if r._gl_context:
            r._gl_context.make_current()
        mujoco.mjr_render(r._rect, r._scene, r._mjr_context)
        mujoco.mjr_readPixels(rgb, z, r._rect, r._mjr_context)
        # The window z of MuJoCo's reversed-Z perspective projection back to metres along the optical axis.
        extent = self._model.stat.extent
        near = np.float32(self._model.vis.map.znear * extent)
        far = np.float32(self._model.vis.map.zfar * extent)
        c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        depth_m = (d / (z.astype(np.float64) + c)).astype(np.float32)
        return np.flipud(rgb).copy(), np.flipud(depth_m).copy()

    def segmentation(self, data: Any, camera: str | int) -> NDArray[np.int64]:
        """The geom id seen at each pixel (H x W; -1 where no geom is seen)."""
        mujoco = import_mujoco()
        r = self._renderer
        r.update_scene(data, camera=camera)
        r.enable_segmentation_rendering()
        try:
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int64)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def close(self) -> None:
        """Free the GL context."""
        self._renderer.close()
