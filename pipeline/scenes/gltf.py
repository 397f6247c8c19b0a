"""glTF extensions that change what a file means, handled before trimesh reads it.

trimesh does not decode compressed geometry or GPU texture formats, and does not say so: a file with
Basis Universal textures loads untextured (and then maps badly), one with compressed geometry loads empty
or garbled. trimesh decodes Draco geometry itself when DracoPy (the maintained binding of Google's
decoder, a dependency) is installed; every other such file fails here, at load time, naming the file, the
extension and what to use instead. KHR_texture_transform (how exporters write tiled textures), which trimesh
ignores, is applied to the uvs after loading.
"""

from __future__ import annotations

import io
import json
import logging
import struct
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

log = logging.getLogger(__name__)

UNSUPPORTED = {
    "KHR_texture_basisu": (
        "its textures are Basis Universal (KTX2), which no maintained Python package decodes here; it would load untextured",
        "For HM3D use the plain .glb release (e.g. hm3d-*-glb-v0.2), not *.basis.glb; otherwise re-export with PNG/JPEG textures (Blender's glTF exporter)",
    ),
    "KHR_draco_mesh_compression": (  # trimesh decodes it with DracoPy, a dependency: reached only where that is missing
        "its geometry is Draco-compressed, and DracoPy (which trimesh decodes it with) is not installed",
        "Install the project's dependencies (`pip install DracoPy`), or re-export without Draco compression",
    ),
    "EXT_meshopt_compression": (
        "its buffers are meshoptimizer-compressed, which trimesh does not decode",
        "Re-export without meshopt compression (Blender: glTF export), or decompress it with the glTF-Transform CLI",
    ),
    "KHR_meshopt_compression": (
        "its buffers are meshoptimizer-compressed, which trimesh does not decode",
        "Re-export without meshopt compression (Blender: glTF export), or decompress it with the glTF-Transform CLI",
    ),
}


def gltf_json(path: Path) -> dict | None:
    """The JSON document of a .gltf or .glb file; None if it has none to read (then trimesh reports the file)."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".gltf":
            return json.loads(path.read_text(encoding="utf-8"))
        with open(path, "rb") as f:
            head = f.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                return None
            length, kind = struct.unpack("<I4s", head[12:20])
            if kind != b"JSON":
                return None
            return json.loads(f.read(length).decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, struct.error):
        return None


def used_extensions(doc: dict) -> set[str]:
    """Extensions the document declares, and KTX2 images even where the declaration is missing."""
    used = set(doc.get("extensionsUsed", [])) | set(doc.get("extensionsRequired", []))
    if any(im.get("mimeType") == "image/ktx2" or str(im.get("uri", "")).lower().endswith(".ktx2") for im in doc.get("images", [])):
        used.add("KHR_texture_basisu")
    return used


DRACO = "KHR_draco_mesh_compression"


def _draco_available() -> bool:
    try:
        import DracoPy  # noqa: F401
    except ImportError:
        return False
    return True


QUANTIZED = "KHR_mesh_quantization"


def normalized_attributes(doc: dict) -> list[str]:
    """Vertex attributes stored as normalized integers (KHR_mesh_quantization, gltfpack's default), which trimesh
    reads as raw integers: uvs off by up to 65535, positions by 32767."""
    acc = doc.get("accessors", [])
    found = set()
    for mesh in doc.get("meshes", []):
        for prim in mesh.get("primitives", []):
            for name, i in (prim.get("attributes") or {}).items():
                if name != "COLOR_0" and isinstance(i, int) and i < len(acc) and acc[i].get("normalized") and acc[i].get("componentType", 5126) != 5126:
                    found.add(name)
    return sorted(found)


def check_extensions(path: Path) -> None:
    """Raise InputError for a glTF/GLB file that declares an extension this loader cannot honour."""
    path = Path(path)
    if path.suffix.lower() not in (".glb", ".gltf"):
        return
    doc = gltf_json(path)
    if doc is None:
        return
    used = used_extensions(doc)
    if QUANTIZED in used and (attrs := normalized_attributes(doc)):
        raise InputError(
            path,
            f"uses the glTF extension {QUANTIZED} with normalized integer {', '.join(attrs)}, which trimesh reads unscaled",
            "Dequantize it first, e.g. `npx @gltf-transform/cli dequantize in.glb out.glb`, or re-export without quantization",
        )
    bad = sorted(used & set(UNSUPPORTED) - ({DRACO} if _draco_available() else set()))
    if bad:
        problem, fix = UNSUPPORTED[bad[0]]
        also = f" (also {', '.join(bad[1:])})" if len(bad) > 1 else ""
        raise InputError(path, f"uses the glTF extension {bad[0]}{also}: {problem}", f"{fix}.")


TEXTURE_TRANSFORM = "KHR_texture_transform"
_TAG = "actloc-material-"  # materials are renamed to this + their index, so each loaded mesh says which it uses


def missing_images(path: Path, doc: dict) -> list[str]:
    """Image files a .gltf names beside it that are not on disk (trimesh then loads those surfaces untextured)."""
    from urllib.parse import unquote

    out = []
    for im in doc.get("images", []):
        uri = str(im.get("uri", ""))
        if uri and not uri.startswith("data:") and not (Path(path).parent / unquote(uri)).is_file():
            out.append(str(Path(path).parent / unquote(uri)))
    return sorted(set(out))


_FLIP_V = np.array([[1.0, 0, 0], [0, -1.0, 1.0], [0, 0, 1.0]])  # glTF's v (down) <-> trimesh's (up); its own inverse


def material_name(index: int) -> str:
    return f"{_TAG}{index}"


def uv_transforms(doc: dict) -> dict[str, np.ndarray]:
    """Per material (by its ``tagged`` name), the 3x3 KHR_texture_transform of its base-colour texture, as an affine
    map of uvs as trimesh holds them (v up).

    Exporters write texture tiling this way (three.js's texture.repeat, Blender's mapping scale): the uvs in the
    buffers cover one tile and the transform repeats it. trimesh ignores it, so a tiled floor would render as one
    stretched tile, blurred and nearly featureless.
    """
    out = {}
    for i, mat in enumerate(doc.get("materials", [])):
        info = (mat.get("pbrMetallicRoughness") or {}).get("baseColorTexture") or {}
        ext = (info.get("extensions") or {}).get(TEXTURE_TRANSFORM)
        uv_set = (ext if isinstance(ext, dict) else {}).get("texCoord", info.get("texCoord", 0))
        if uv_set != 0:  # trimesh reads TEXCOORD_0 only
            log.warning("material %d samples its base colour with uv set %s; only set 0 is read, the texture may land wrong", i, uv_set)
        if not isinstance(ext, dict):
            continue
        ox, oy = (float(x) for x in ext.get("offset", (0.0, 0.0)))
        sx, sy = (float(x) for x in ext.get("scale", (1.0, 1.0)))
        r = float(ext.get("rotation", 0.0))
        c, s = np.cos(r), np.sin(r)
        T = np.array([[1, 0, ox], [0, 1, oy], [0, 0, 1.0]]) @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) @ np.diag([sx, sy, 1.0])
        out[material_name(i)] = _FLIP_V @ T @ _FLIP_V
    return out


def tagged(path: Path, doc: dict) -> tuple[io.BytesIO, str]:
    """The file with every material named ``material_name(index)``, as bytes trimesh can load."""
    doc = json.loads(json.dumps(doc))
    for i, mat in enumerate(doc.get("materials", [])):
        mat["name"] = material_name(i)
    text = json.dumps(doc).encode("utf-8")
    if Path(path).suffix.lower() == ".gltf":
        return io.BytesIO(text), "gltf"
    data = Path(path).read_bytes()
    length = struct.unpack("<I", data[12:16])[0]
    rest = data[20 + length :]  # the chunks after the JSON one (the binary buffer)
    text += b" " * (-len(text) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + rest
    return io.BytesIO(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body), "glb"
