"""The scene mesh every stage renders and samples: parts (one draw call each: a texture, vertex colours or a flat
colour) in the world frame, z-up metres, and the conversion of a trimesh surface into a part that every loader shares
(files through pipeline.scenes.meshes, Sweet Home 3D homes through pipeline.scenes.sweethome)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

VERTEX_COLOR = "actloc_color"  # vertex colours of a surface with a material, kept where trimesh's copies keep them


@dataclass
class Part:
    """One draw call: triangles with either a texture (uv), per-vertex colours, or a flat colour."""

    vertices: np.ndarray  # (N, 3) float32, world z-up metres
    faces: np.ndarray  # (M, 3) uint32
    uv: np.ndarray | None = None  # (N, 2) float32, v up (glTF/OBJ convention after trimesh)
    texture: np.ndarray | None = None  # (h, w, 3) uint8
    colors: np.ndarray | None = None  # (N, 3) uint8
    base_color: tuple[float, float, float] = (0.8, 0.8, 0.8)


@dataclass
class SceneMesh:
    parts: list[Part]
    source: str = ""
    up: str = "z"  # the file's up axis it was loaded with
    _geometry: trimesh.Trimesh | None = field(default=None, repr=False)

    @property
    def geometry(self) -> trimesh.Trimesh:
        """All triangles as one mesh, for sampling and ray casts (built once)."""
        if self._geometry is None:
            verts, faces, off = [], [], 0
            for p in self.parts:
                verts.append(p.vertices)
                faces.append(p.faces.astype(np.int64) + off)
                off += len(p.vertices)
            self._geometry = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
        return self._geometry

    @property
    def num_triangles(self) -> int:
        return int(sum(len(p.faces) for p in self.parts))

    @property
    def bounds(self) -> np.ndarray:
        return self.geometry.bounds


def image_rgb(img) -> np.ndarray | None:
    if img is None:
        return None
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


def _vertex_colors(raw, n: int, factor: tuple[float, float, float]) -> np.ndarray | None:
    """glTF COLOR_0 / OBJ vertex colours that trimesh keeps aside when the surface also has a material (exporters
    always write one): times the material's base colour factor, as glTF says; None if there are none."""
    if raw is None or len(raw) != n:
        return None
    c = np.asarray(raw)[:, :3]
    if np.issubdtype(c.dtype, np.floating):
        c = np.clip(c, 0.0, 1.0) * 255.0
    elif c.dtype == np.uint16:
        c = c / 257.0
    return np.clip(np.rint(c * np.asarray(factor)), 0, 255).astype(np.uint8)


def part_from_trimesh(m: trimesh.Trimesh) -> Part:
    v = np.asarray(m.vertices, dtype=np.float32)
    f = np.asarray(m.faces, dtype=np.uint32)
    vis = m.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        tex, factor = None, None
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            tex = image_rgb(mat.baseColorTexture)
            factor = mat.baseColorFactor
        elif mat is not None:
            tex = image_rgb(getattr(mat, "image", None))
            factor = getattr(mat, "diffuse", None)
        base = (0.8, 0.8, 0.8) if factor is None else tuple(float(c) / (255.0 if np.max(factor) > 1 else 1.0) for c in np.asarray(factor)[:3])
        colors = _vertex_colors(m.vertex_attributes.get(VERTEX_COLOR), len(v), base)  # a scan's colours beside a material
        if tex is not None and vis.uv is not None and len(vis.uv) == len(v):
            return Part(v, f, uv=np.asarray(vis.uv, dtype=np.float32), texture=tex, colors=colors, base_color=base)
        return Part(v, f, colors=colors, base_color=base)
    if isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind is not None:
        if vis.kind == "face":
            m = m.copy()
            m.unmerge_vertices()
            v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)
            cols = np.repeat(np.asarray(vis.face_colors)[:, :3], 3, axis=0)
            order = np.asarray(m.faces).reshape(-1)
            colors = np.zeros((len(v), 3), np.uint8)
            colors[order] = cols
            return Part(v, f, colors=colors)
        return Part(v, f, colors=np.asarray(vis.vertex_colors, dtype=np.uint8)[:, :3])
    return Part(v, f)


def apply_uv_maps(m: trimesh.Trimesh, maps: dict[str, np.ndarray]) -> None:
    """Map a surface's uvs by the 3x3 affine its material has (glTF texture transforms, OBJ -s/-o), if any."""
    vis = m.visual
    if isinstance(vis, trimesh.visual.TextureVisuals) and vis.uv is not None and (A := maps.get(getattr(vis.material, "name", None))) is not None:
        uv = np.asarray(vis.uv, dtype=np.float64)
        vis.uv = (uv @ A[:2, :2].T + A[:2, 2]).astype(np.float32)


_MTL_OPTION_ARGS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1, "-mm": 2, "-texres": 1, "-type": 1}


def mtl_texture(line: str) -> tuple[str, tuple[float, float], tuple[float, float]]:
    """A ``map_Kd`` line's file name (may hold spaces), uv scale (-s) and offset (-o).

    Options come before the file name; trimesh reads them as part of it, fails to open that file and loads the
    surface untextured without a word."""
    tok = line.split()[1:]
    scale, offset, i = [1.0, 1.0], [0.0, 0.0], 0
    while i < len(tok) and tok[i].startswith("-") and not _is_number(tok[i]):
        opt, i = tok[i].lower(), i + 1
        if opt in ("-s", "-o", "-t"):
            vals = []
            while i < len(tok) and len(vals) < 3 and _is_number(tok[i]):
                vals.append(float(tok[i]))
                i += 1
            target = {"-s": scale, "-o": offset}.get(opt)
            if target is not None:
                target[: min(len(vals), 2)] = vals[:2]
        else:
            i += _MTL_OPTION_ARGS.get(opt, 0)
    return " ".join(tok[i:]), (scale[0], scale[1]), (offset[0], offset[1])


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
