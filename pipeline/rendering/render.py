"""Offscreen rendering with moderngl on EGL: RGB uint8 and metric depth in OpenCV camera conventions.

One GL context is created per Renderer and reused across frames; textures are mipmapped,
colour is multisampled, depth is rendered in a single-sample pass so edges never blend depths.
Shading is unlit (albedo only), like Habitat's textured-mesh renders: textureless walls stay textureless.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry import Intrinsics, pose_from_view
from pipeline.scenes.meshes import SceneMesh

EGL_APT_PACKAGES = "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def check_image_path(path: Path) -> Path:
    """An image name OpenCV can write (checked before the work that makes the image)."""
    from pipeline.errors import InputError

    path = Path(path)
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(path, f"has suffix {path.suffix!r}, not an image format", f"Name the image with one of {', '.join(IMAGE_SUFFIXES)}.")
    return path


def write_image(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB frame (written whole or not at all); OpenCV's imwrite reports failure only by returning False."""
    import cv2

    from pipeline.atomic import replacing
    from pipeline.errors import InputError

    path = check_image_path(path)
    with replacing(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise InputError(path, "could not be written", "Check that its folder exists and is writable, and that the disk has space.")


_VERT = """
#version 330
uniform mat3 R; uniform vec3 t; uniform vec4 K; uniform vec2 size; uniform vec2 nearfar;
in vec3 in_pos; in vec2 in_uv; in vec3 in_color;
out vec2 v_uv; out vec3 v_color; out float v_depth;
void main() {
    vec3 p = R * in_pos + t;                      // OpenCV camera frame
    float n = nearfar.x, f = nearfar.y;
    // pixel centre (u, v) = (fx x/z + cx, fy y/z + cy), NDC x = 2(u+0.5)/W - 1, y flipped (v down)
    float cx = 2.0 * (K.x * p.x + (K.z + 0.5) * p.z) / size.x - p.z;
    float cy = p.z - 2.0 * (K.y * p.y + (K.w + 0.5) * p.z) / size.y;
    float cz = (f + n) / (f - n) * p.z - 2.0 * f * n / (f - n);
    gl_Position = vec4(cx, cy, cz, p.z);
    v_uv = in_uv; v_color = in_color; v_depth = p.z;
}
"""
_FRAG_RGB = """
#version 330
uniform sampler2D tex; uniform bool use_tex;
in vec2 v_uv; in vec3 v_color; in float v_depth;
out vec4 color;
void main() {
    vec3 c = v_color;
    if (use_tex) c *= texture(tex, v_uv).rgb;
    color = vec4(c, 1.0);
}
"""
_FRAG_DEPTH = """
#version 330
in vec2 v_uv; in vec3 v_color; in float v_depth;
out float depth;
void main() { depth = v_depth; }
"""


class EGLUnavailable(RuntimeError):
    pass


_STARTED = []  # set once this process has made a GL context: a fork of it would inherit the driver's state


def has_started_gl() -> bool:
    return bool(_STARTED)


def create_context():
    """A headless OpenGL 3.3 context on EGL (Mesa llvmpipe on CPU machines, the vendor driver on GPUs)."""
    import moderngl

    _STARTED.append(True)
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:
        raise EGLUnavailable(
            f"cannot create a headless OpenGL context on EGL ({e}). Install the EGL/Mesa packages: "
            f"`apt-get install -y {EGL_APT_PACKAGES}` (make setup does this)."
        ) from None


CHUNK_TRIANGLES = 4096  # parts with more triangles are drawn in pieces of CHUNK_M cubes, each culled on its own
CHUNK_M = 2.0


BATCH = 18  # frames drawn before the first is read back: llvmpipe then rasterises them in one go (benchmarks.foundation)


@dataclass
class _Target:
    """One frame's framebuffers: colour (multisampled if asked, resolved into ``rgb``) and the single-sample depth pass."""

    rgb: object
    ms: object | None
    depth: object | None = None


@dataclass
class _Draw:
    vao_rgb: object
    vao_depth: object
    texture: object | None


def chunks(vertices: np.ndarray, faces: np.ndarray, max_triangles: int = CHUNK_TRIANGLES, size: float = CHUNK_M) -> list[np.ndarray]:
    """Face indices of a part's pieces: all of it if small, else one piece per ``size`` cube (by centroid).

    A real mesh (a scan, an HM3D home) is a few large parts of up to millions of triangles; drawn whole, llvmpipe
    shades every vertex of the home for each 60-degree view. Triangles keep their order within a piece.
    """
    if len(faces) <= max_triangles:
        return [np.arange(len(faces))]
    key = np.floor(vertices[faces].mean(axis=1) / size).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    return np.split(order, np.cumsum(np.bincount(inv))[:-1])


def _bounding_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    c = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return c, float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))


class Renderer:
    """Renders one scene from many viewpoints with one context; use as a context manager or call release()."""

    def __init__(
        self,
        scene: SceneMesh,
        intrinsics: Intrinsics = Intrinsics(),
        samples: int = 4,
        anisotropy: float = 1.0,
        near: float = 0.02,
        far: float = 100.0,
        cull: bool = True,
        chunk_triangles: int = CHUNK_TRIANGLES,
        chunk_m: float = CHUNK_M,
        batch: int = BATCH,
    ):
        """``anisotropy`` > 1 sharpens grazing textures but costs ~4x per frame on llvmpipe; worth it on a GPU.

        ``cull`` draws only the pieces (parts, and ``chunk_m`` cubes of parts over ``chunk_triangles``) whose bounding
        sphere reaches into the view: the same image, faster on large homes (`python -m benchmarks.render` times both).

        ``batch``: how many frames ``render_many`` draws, each into its own framebuffer, before reading any back.
        """
        import moderngl

        self.K, self.near, self.far, self.cull = intrinsics, near, far, cull
        self.ctx = create_context()
        ctx = self.ctx
        self.samples = min(samples, ctx.max_samples)
        self.prog_rgb = ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG_RGB)
        self.prog_depth = ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG_DEPTH)
        self._buffers: list = []
        self.draws: list[_Draw] = []
        centers, radii = [], []
        for part in scene.parts:
            n = len(part.vertices)
            uv = part.uv if part.uv is not None else np.zeros((n, 2), np.float32)
            col = (part.colors.astype(np.float32) / 255.0) if part.colors is not None else np.tile(np.asarray(part.base_color, np.float32), (n, 1))
            data = np.hstack([part.vertices.astype(np.float32), uv.astype(np.float32), col.astype(np.float32)])
            vbo = ctx.buffer(np.ascontiguousarray(data, dtype="f4").tobytes())
            self._buffers.append(vbo)
            tex = None
            if part.texture is not None and part.uv is not None:
                img = np.ascontiguousarray(part.texture[::-1])  # GL rows start at the bottom; uv v is up
                tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
                tex.build_mipmaps()
                tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
                tex.anisotropy = anisotropy
            for piece in chunks(part.vertices, part.faces, chunk_triangles, chunk_m) if cull else [np.arange(len(part.faces))]:
                faces = part.faces[piece]
                ibo = ctx.buffer(np.ascontiguousarray(faces, dtype="u4").tobytes())
                self._buffers.append(ibo)
                vao_rgb = ctx.vertex_array(self.prog_rgb, [(vbo, "3f 2f 3f", "in_pos", "in_uv", "in_color")], index_buffer=ibo, index_element_size=4)
                vao_depth = ctx.vertex_array(self.prog_depth, [(vbo, "3f 8x 12x", "in_pos")], index_buffer=ibo, index_element_size=4)
                self.draws.append(_Draw(vao_rgb, vao_depth, tex))
                c, r = _bounding_sphere(part.vertices[faces.reshape(-1)].astype(np.float64))
                centers.append(c)
                radii.append(r)
        self._centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        self._radii = np.asarray(radii, dtype=np.float64) * 1.001 + 1e-3
        W, H = intrinsics.width, intrinsics.height
        # the view frustum's side planes in the camera frame (pixels cover u in [-0.5, W - 0.5]), inward unit normals
        lo_x, hi_x = (-0.5 - intrinsics.cx) / intrinsics.fx, (W - 0.5 - intrinsics.cx) / intrinsics.fx
        lo_y, hi_y = (-0.5 - intrinsics.cy) / intrinsics.fy, (H - 0.5 - intrinsics.cy) / intrinsics.fy
        planes = np.array([[1, 0, -lo_x], [-1, 0, hi_x], [0, 1, -lo_y], [0, -1, hi_y]], dtype=np.float64)
        self._planes = planes / np.linalg.norm(planes, axis=1, keepdims=True)
        self.batch = max(1, batch)
        self._targets: list[_Target] = []
        self._use_tex = self.prog_rgb["use_tex"]
        self.prog_rgb["tex"].value = 0  # texture unit 0, bound per draw
        for prog in (self.prog_rgb, self.prog_depth):
            prog["K"].value = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
            prog["size"].value = (float(W), float(H))
            prog["nearfar"].value = (near, far)
        ctx.__exit__(None, None, None)  # made current by its creation: from here on current only while drawing

    @contextmanager
    def _current(self):
        """This renderer's context current on this thread for the block, and none after.

        OpenGL draws into whatever context is current on the calling thread. Left current, a context goes on
        receiving calls meant for another renderer: one made later in the process, or one used from another thread,
        drew into the wrong context (another scene's buffers under the same names: wrong pixels, reads past a
        buffer's end). Released while current, a context is only marked for deletion and stays the thread's
        current one. Each use makes its own context current and leaves none."""
        self.ctx.__enter__()
        try:
            yield
        finally:
            self.ctx.__exit__(None, None, None)

    def _set_pose(self, R: np.ndarray, t: np.ndarray, progs: tuple) -> None:
        for prog in progs:
            prog["R"].write(np.asarray(R, dtype="f4").T.tobytes())  # GLSL mat3 is column-major
            prog["t"].value = tuple(float(x) for x in t)

    def render(self, R: np.ndarray, t: np.ndarray, depth: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and, if asked, metric depth along the optical axis (H, W) float32, inf where empty."""
        return self.render_many([(R, t)], depth=depth)[0]

    def render_many(self, poses, depth: bool = False) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """``render`` for many (R, t) poses, the same pixels: up to ``batch`` frames are drawn, each into its own
        framebuffer, before the first is read back, which spares llvmpipe a flush and a wait per frame."""
        out = []
        with self._current():
            for s in range(0, len(poses), self.batch):
                part = poses[s : s + self.batch]
                targets = self._frame_targets(len(part), depth)
                for target, (R, t) in zip(targets, part, strict=True):
                    self._draw(target, R, t, depth)
                out += [self._read(target, depth) for target in targets]
        return out

    def _frame_targets(self, n: int, depth: bool) -> list[_Target]:
        ctx, size = self.ctx, (self.K.width, self.K.height)
        while len(self._targets) < n:
            if self.samples:
                colour, z = ctx.renderbuffer(size, 4, samples=self.samples), ctx.depth_renderbuffer(size, samples=self.samples)
                ms = ctx.framebuffer(color_attachments=[colour], depth_attachment=z)
                rgb = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 4)])
            else:  # nothing to resolve: draw straight into the frame that is read
                ms, rgb = None, ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 4)], depth_attachment=ctx.depth_renderbuffer(size))
            self._targets.append(_Target(rgb, ms))
        targets = self._targets[:n]
        for tg in targets:
            if depth and tg.depth is None:
                tg.depth = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 1, dtype="f4")], depth_attachment=ctx.depth_renderbuffer(size))
        return targets

    def _draw(self, target: _Target, R: np.ndarray, t: np.ndarray, depth: bool) -> None:
        import moderngl

        ctx = self.ctx
        self._set_pose(R, t, (self.prog_rgb, self.prog_depth) if depth else (self.prog_rgb,))
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        fbo = target.ms or target.rgb
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 1.0)
        draws = self.visible_draws(R, t)
        use_tex = None  # uniforms are set only when they change: per-draw Python -> GL calls are a fifth of a frame
        for d in draws:
            if (d.texture is not None) != use_tex:
                use_tex = d.texture is not None
                self._use_tex.value = use_tex
            if use_tex:
                d.texture.use(0)
            d.vao_rgb.render(moderngl.TRIANGLES)
        if target.ms is not None:
            ctx.copy_framebuffer(target.rgb, target.ms)
        if depth:
            target.depth.use()
            target.depth.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            for d in draws:
                d.vao_depth.render(moderngl.TRIANGLES)

    def _read(self, target: _Target, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        W, H = self.K.width, self.K.height
        rgb = np.frombuffer(target.rgb.read(components=3, alignment=1), np.uint8).reshape(H, W, 3)[::-1].copy()
        if not depth:
            return rgb, None
        dep = np.frombuffer(target.depth.read(components=1, dtype="f4", alignment=1), np.float32).reshape(H, W)[::-1].copy()
        dep[dep <= 0] = np.inf
        return rgb, dep

    def visible_draws(self, R: np.ndarray, t: np.ndarray) -> list[_Draw]:
        """The draws whose bounding sphere reaches into the view frustum (the rest cannot put a pixel in the image)."""
        if not self.cull:
            return self.draws
        c = self._centers @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64)
        inside = (c @ self._planes.T >= -self._radii[:, None]).all(axis=1)
        inside &= (c[:, 2] >= self.near - self._radii) & (c[:, 2] <= self.far + self._radii)
        return [d for d, keep in zip(self.draws, inside, strict=True) if keep]

    def render_view(self, position, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0, depth: bool = False):
        R, t = pose_from_view(position, yaw_deg, pitch_deg, roll_deg)
        return self.render(R, t, depth=depth)

    def release(self) -> None:
        self.ctx.release()  # not current anywhere (see _current): destroyed at once

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.release()
