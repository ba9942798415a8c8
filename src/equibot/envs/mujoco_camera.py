"""Depth and segmentation from one MuJoCo render pass.

``mujoco.Renderer`` draws the scene twice when a caller wants both images: once in depth mode and
once in segmentation mode. Both modes draw with the same scene flags (``mjRND_SEGMENT`` and
``mjRND_IDCOLOR``), so a single ``mjr_render`` followed by one ``mjr_readPixels`` of the colour
*and* the depth buffer gives exactly the two images, in half the time (render times:
``benchmarks/results-robomimic-envs.md``).

The single pass uses the renderer's drawing state (``_rect``, ``_scene``, ``_mjr_context``,
``_gl_context``, ``_model``), which is not public API; when a mujoco release changes it, the
function falls back to the renderer's two public passes (same images, twice the time). A test
checks that the two paths agree exactly.

Images follow ``mujoco.Renderer``: ``depth`` is [H, W] float32 metric distance along the camera
axis, ``seg`` is [H, W, 2] int32 (object id, object type), (-1, -1) for background.
"""

from __future__ import annotations

import numpy as np

_STATE = ("_rect", "_scene", "_mjr_context", "_gl_context", "_model")


def render_depth_and_segmentation(renderer, data, camera: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] and segmentation [H, W, 2] of ``camera`` for ``data``, drawn once when possible."""
    if not all(hasattr(renderer, a) for a in _STATE):
        return render_depth_and_segmentation_two_pass(renderer, data, camera)
    import mujoco

    renderer.enable_segmentation_rendering()
    try:
        renderer.update_scene(data, camera=camera)
    finally:
        renderer.disable_segmentation_rendering()
    scene = renderer._scene
    flags = scene.flags.copy()
    scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
    scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
    h, w = renderer.height, renderer.width
    rgb = np.empty((h, w, 3), dtype=np.uint8)
    zbuf = np.empty((h, w), dtype=np.float32)
    try:
        if renderer._gl_context:
            renderer._gl_context.make_current()
        mujoco.mjr_render(renderer._rect, scene, renderer._mjr_context)
        mujoco.mjr_readPixels(rgb, zbuf, renderer._rect, renderer._mjr_context)
    finally:
        np.copyto(scene.flags, flags)
    depth = _metric_depth(zbuf, renderer._model)
    seg = _segment_ids(rgb, scene)
    if renderer._gl_context:  # GL contexts read the image bottom row first
        depth, seg = np.flipud(depth), np.flipud(seg)
    return np.ascontiguousarray(depth), np.ascontiguousarray(seg)


def render_depth_and_segmentation_two_pass(renderer, data, camera: int) -> tuple[np.ndarray, np.ndarray]:
    """The same two images through ``mujoco.Renderer``'s public depth and segmentation modes."""
    renderer.enable_depth_rendering()
    renderer.update_scene(data, camera=camera)
    depth = renderer.render().copy()
    renderer.disable_depth_rendering()
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=camera)
    seg = renderer.render()
    renderer.disable_segmentation_rendering()
    return depth, seg


def _metric_depth(zbuf: np.ndarray, model) -> np.ndarray:
    """Reverse-Z depth-buffer values [H, W] -> metric depth, with mujoco.Renderer's float32 constants."""
    extent = model.stat.extent
    znear = np.float32(model.vis.map.znear * extent)
    zfar = np.float32(model.vis.map.zfar * extent)
    # the OpenGL perspective terms (glFrustum), then mujoco's reverse-Z remapping of them
    c = -(zfar + znear) / (zfar - znear)
    d = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c = np.float32(-0.5) * c - np.float32(0.5)
    d = np.float32(-0.5) * d
    # float64 for the division, as the renderer does, then back to float32
    return (d / (zbuf.astype(np.float64) + c)).astype(np.float32)


def _segment_ids(rgb: np.ndarray, scene) -> np.ndarray:
    """ID-colour image [H, W, 3] uint8 -> (object id, object type) [H, W, 2] int32, (-1, -1) background."""
    seg_id = rgb[..., 0].astype(np.uint32) + (rgb[..., 1].astype(np.uint32) << 8) + (rgb[..., 2].astype(np.uint32) << 16)
    ngeom = scene.ngeom
    table = np.full((ngeom + 1, 2), -1, dtype=np.int32)  # colour id k + 1 <-> scene geom with segid k
    for g in scene.geoms[:ngeom]:
        if g.segid != -1:
            table[g.segid + 1] = (g.objid, g.objtype)
    return table[seg_id]
