"""Scene meshes: load any trimesh-readable file into one z-up, metric, renderable representation."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh

from pipeline.errors import InputError
from pipeline.geometry import up_axis_to_z

from . import gltf
from .mesh_model import VERTEX_COLOR, SceneMesh, apply_uv_maps, mtl_texture, part_from_trimesh

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl", ".sh3d")  # .sh3d: a Sweet Home 3D home (pipeline.scenes.sweethome)
PLANE_MARGIN, EXTENT_MARGIN = 1.15, 1.3  # how clearly geometry must say another up axis than the format's convention
MAX_HEIGHT_M = 100.0  # taller is no indoor scene in metres: centimetres or millimetres
MIN_STOREY_M = 2.0  # an up axis along which the scene is lower than this cannot be one people stand in

log = logging.getLogger(__name__)


def _finite(m: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    """The mesh without the triangles that touch non-finite vertices (an exporter's NaNs fail those, not the scene)."""
    bad = ~np.isfinite(np.asarray(m.vertices)).all(axis=1)
    if not bad.any():
        return m
    m = m.copy()
    keep = ~bad[m.faces].any(axis=1)
    log.warning("%s: dropped %d triangles with non-finite vertices", path, int((~keep).sum()))
    m.update_faces(keep)
    m.vertices[bad] = 0.0
    return m


class _MtlResolver(trimesh.resolvers.FilePathResolver):
    """Hands trimesh each MTL with the options taken out of its map_Kd lines, and keeps them per material."""

    def __init__(self, source: str):
        super().__init__(source)
        self.uv: dict[str, np.ndarray] = {}  # material -> its uv scale and offset as a 3x3 affine

    def get(self, name: str) -> bytes:
        data = super().get(name)
        if not str(name).lower().endswith(".mtl"):
            return data
        lines, material = [], None
        for line in data.decode("utf-8", errors="replace").splitlines():
            words = line.split()
            if words and words[0].lower() == "newmtl":
                material = " ".join(words[1:])
            if words and words[0].lower() == "map_kd" and len(words) > 2:
                file, scale, offset = mtl_texture(line)
                if material is not None and (scale, offset) != ((1.0, 1.0), (0.0, 0.0)):
                    self.uv[material] = np.array([[scale[0], 0, offset[0]], [0, scale[1], offset[1]], [0, 0, 1.0]])
                line = f"{words[0]} {file}"
            lines.append(line)
        return "\n".join(lines).encode("utf-8")


def missing_obj_textures(path: Path) -> list[str]:
    """Texture files an OBJ's materials name that are not on disk (trimesh then loads those parts untextured, and a
    scene without its textures maps badly or not at all, with no word about why)."""
    missing = []
    with open(path, errors="replace") as f:
        libs = [line.split(None, 1)[1].strip() for line in f if line.startswith("mtllib ") and len(line.split(None, 1)) > 1]
    for lib in libs:
        mtl = Path(path).parent / lib
        if not mtl.is_file():
            missing.append(str(mtl))
            continue
        for line in mtl.read_text(errors="replace").splitlines():
            parts = line.split()
            if parts and parts[0].lower() in ("map_kd", "map_ka") and len(parts) > 1:
                tex = mtl.parent / mtl_texture(line)[0]
                if not tex.is_file():
                    missing.append(str(tex))
    return sorted(set(missing))


def geometric_up(meshes: list[trimesh.Trimesh], unit_scale: float = 1.0) -> str | None:
    """The up axis the geometry says, in the file's coordinates, or None when it does not say one clearly.

    Two signals must agree, each with a margin over the runner-up: the axis across which the largest plane lies
    (every room's floor is one plane, and so is every ceiling; walls split between two axes and rarely line up as
    far) and the axis of the smallest extent (homes are wider than tall). The scene must be at least MIN_STOREY_M high
    along it (no corridor turned on its side). Signed so that the area-weighted median of the faces lying across it is
    in the lower half: floors and furniture tops low, at most a ceiling high.
    """
    lo = np.min([m.bounds[0] for m in meshes], axis=0)
    hi = np.max([m.bounds[1] for m in meshes], axis=0)
    extent = (hi - lo) * unit_scale
    plane = np.zeros(3)
    flat: list[tuple[np.ndarray, np.ndarray]] = []
    for k in range(3):
        sel = [np.abs(m.face_normals[:, k]) > 0.95 for m in meshes]
        h = np.concatenate([m.triangles_center[s, k] for m, s in zip(meshes, sel, strict=True)])
        w = np.concatenate([m.area_faces[s] for m, s in zip(meshes, sel, strict=True)])
        flat.append((h, w))
        if len(h):
            b = np.clip(np.floor((h - lo[k]) * unit_scale / 0.05), 0, None).astype(np.int64)  # 5 cm slabs, a plane may straddle two
            acc = np.bincount(b, weights=w)
            plane[k] = (acc + np.append(acc[1:], 0.0)).max()
    by_plane, by_extent = np.argsort(-plane), np.argsort(extent)
    k = int(by_plane[0])
    if k != by_extent[0] or plane[k] < PLANE_MARGIN * plane[by_plane[1]] or extent[by_extent[1]] < EXTENT_MARGIN * extent[k]:
        return None
    if extent[k] < MIN_STOREY_M:
        return None
    h, w = flat[k]
    order = np.argsort(h)
    median = h[order][np.searchsorted(np.cumsum(w[order]), 0.5 * w.sum())]
    return "xyz"[k] if median <= 0.5 * (lo[k] + hi[k]) else f"-{'xyz'[k]}"


def _check_mesh_file(path: Path, unit_scale: float) -> Path:
    """The file exists, is not empty and has a suffix this loader reads; the unit scale is a positive number."""
    if not path.exists():
        raise InputError(path, "file not found", "Check the path, or generate a scene with `actloc scene generate`.")
    if path.is_dir():
        raise InputError(path, "is a folder, not a mesh file", f"Pass one file ending in {', '.join(MESH_SUFFIXES)}.")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(
            path,
            f"is a {path.suffix or 'suffix-less'} file, not a mesh format this loader reads ({', '.join(MESH_SUFFIXES)})",
            "Export the scene as glb (Blender: File > Export > glTF 2.0) or obj/ply.",
        )
    if path.stat().st_size == 0:
        raise InputError(path, "file is empty", "Re-export or re-download the mesh.")
    if not np.isfinite(unit_scale) or unit_scale <= 0:
        raise InputError("--unit-scale", f"must be a positive number, got {unit_scale}", "Use e.g. 1 for metres, 0.01 for centimetres.")
    return path


def load_scene(path: str | Path, up: str = "auto", unit_scale: float = 1.0) -> SceneMesh:
    """Load a mesh file (glb/gltf/obj/ply/...) or a Sweet Home 3D home (.sh3d) as a z-up, metric SceneMesh.

    ``up='auto'`` means y-up for glTF/GLB (the glTF convention, also HM3D's) and z-up otherwise, unless the geometry
    clearly says another axis (``geometric_up``: a y-up OBJ from Blender, a z-up glb), which then wins with a warning.
    ``unit_scale`` multiplies coordinates into metres (e.g. 0.01 for centimetres).
    """
    path = _check_mesh_file(Path(path), unit_scale)
    if path.suffix.lower() == ".sh3d":
        if up != "auto" or unit_scale != 1.0:
            raise InputError(path, "is a Sweet Home 3D home, which says its own up axis and units", "Leave --up and --unit-scale out for .sh3d files.")
        from .sweethome import load_home

        return load_home(path)
    if up != "auto":
        try:
            up_axis_to_z(up)
        except ValueError as e:
            raise InputError("--up", str(e), "Pass x, y, z (optionally with a leading '-') or auto.") from None
    gltf.check_extensions(path)  # extensions trimesh would silently mis-read
    if path.suffix.lower() == ".obj" and (missing := missing_obj_textures(path)):
        log.warning("%s: %d material/texture files are missing (%s); those surfaces load untextured", path, len(missing), ", ".join(missing[:5]))
    doc = gltf.gltf_json(path) if path.suffix.lower() in (".glb", ".gltf") else None
    uv_transforms = gltf.uv_transforms(doc) if doc else {}
    if doc and (missing := gltf.missing_images(path, doc)):
        log.warning("%s: %d image files are missing (%s); those surfaces load untextured", path, len(missing), ", ".join(missing[:5]))
    try:
        mtl = _MtlResolver(str(path)) if path.suffix.lower() == ".obj" else None
        if uv_transforms:  # load a copy whose materials say their index, to apply each one's transform
            data, kind = gltf.tagged(path, doc)
            loaded = trimesh.load(data, file_type=kind, resolver=trimesh.resolvers.FilePathResolver(str(path)), force="scene", process=False)
        else:
            loaded = trimesh.load(str(path), force="scene", process=False, resolver=mtl)
    except Exception as e:  # trimesh raises many types for corrupt input
        raise InputError(
            path, f"cannot be read as a mesh ({type(e).__name__}: {e})", "Check that the file is a valid glb/gltf/obj/ply and not truncated."
        ) from None
    for g in loaded.geometry.values() if isinstance(loaded, trimesh.Scene) else []:
        va = getattr(g.visual, "vertex_attributes", None)  # copies made by dump() drop the visual's own attributes
        if isinstance(g, trimesh.Trimesh) and va is not None and "color" in va:
            g.vertex_attributes[VERTEX_COLOR] = np.asarray(va["color"])
    meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)] if isinstance(loaded, trimesh.Scene) else []
    meshes = [m for m in (_finite(m, path) for m in meshes) if len(m.faces) > 0]
    if not meshes:
        raise InputError(path, "contains no triangles (a point cloud or empty scene)", "Pass a triangle mesh of the scene, not a point cloud.")
    if up == "auto":
        up = "y" if path.suffix.lower() in (".glb", ".gltf") else "z"
        geo = geometric_up(meshes, unit_scale)
        if geo is not None and geo.lstrip("-") != up:
            log.warning("%s: its geometry says up is %s, not %s as its format suggests; using %s (force with --up)", path, geo, up, geo)
            up = geo
    T = up_axis_to_z(up)
    T[:3, :3] *= unit_scale
    uv_maps = uv_transforms | (mtl.uv if mtl is not None else {})  # filled by the resolver while trimesh read the MTL
    parts, no_uv = [], 0
    for m in meshes:
        m = m.copy()
        m.apply_transform(T)
        apply_uv_maps(m, uv_maps)
        parts.append(part_from_trimesh(m))
        mat = getattr(m.visual, "material", None)
        no_uv += parts[-1].texture is None and (getattr(mat, "image", None) is not None or getattr(mat, "baseColorTexture", None) is not None)
    if no_uv:  # e.g. an OBJ whose faces name no or out-of-range uv indices
        log.warning("%s: %d of %d surfaces have a texture but no usable uv coordinates; they render in their base colour", path, no_uv, len(parts))
    scene = SceneMesh(parts, source=str(path), up=up)
    ext = scene.bounds[1] - scene.bounds[0]
    if not np.all(np.isfinite(ext)) or ext.max() <= 0:
        raise InputError(path, "has degenerate geometry (zero or non-finite extent)", "Check the mesh in a viewer.")
    if ext[2] > MAX_HEIGHT_M:  # left alone it maps nothing, and the failed gate would not say why
        raise InputError(
            path,
            f"is {ext[2]:.0f} m tall at --unit-scale {unit_scale:g}, {ext[0]:.0f} x {ext[1]:.0f} m across (up: {up})",
            "If its units are centimetres pass --unit-scale 0.01 (millimetres: 0.001); if it lies on its side pass --up.",
        )
    return scene


def scene_glb(scene: SceneMesh) -> bytes:
    """A SceneMesh as GLB bytes in its own (z-up, metric) frame, textures and colours kept: the mesh in the frame of
    the poses and SfM model made from it, which a reader that takes a GLB's coordinates as they are (the ActLoc
    challenge's Open3D capture script) needs. glTF's own convention is y-up, so a glTF viewer shows it lying down."""
    from PIL import Image

    meshes = []
    for p in scene.parts:
        if p.texture is not None and p.uv is not None:
            mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(p.texture), baseColorFactor=[255, 255, 255, 255])
            visual = trimesh.visual.TextureVisuals(uv=p.uv, material=mat)
        elif p.colors is not None:
            visual = trimesh.visual.ColorVisuals(vertex_colors=np.column_stack([p.colors, np.full(len(p.colors), 255, np.uint8)]))
        else:
            mat = trimesh.visual.material.PBRMaterial(baseColorFactor=[int(255 * c) for c in p.base_color] + [255])
            visual = trimesh.visual.TextureVisuals(material=mat)
        meshes.append(trimesh.Trimesh(p.vertices, p.faces, visual=visual, process=False))
    return trimesh.Scene(meshes).export(file_type="glb")
