"""glTF extensions that change what a file means, handled before trimesh reads it.

trimesh does not decode compressed geometry or GPU texture formats, and does not say so: a file with
Basis Universal textures loads untextured (and then maps badly), one with compressed geometry loads empty
or garbled. trimesh decodes Draco geometry itself when DracoPy (the maintained binding of Google's
decoder, a dependency) is installed; every other such file fails here, at load time, naming the file, the
extension and what to use instead.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from .errors import InputError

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


def check_extensions(path: Path) -> None:
    """Raise InputError for a glTF/GLB file that declares an extension this loader cannot honour."""
    path = Path(path)
    if path.suffix.lower() not in (".glb", ".gltf"):
        return
    doc = gltf_json(path)
    if doc is None:
        return
    used = used_extensions(doc)
    bad = sorted(used & set(UNSUPPORTED) - ({DRACO} if _draco_available() else set()))
    if bad:
        problem, fix = UNSUPPORTED[bad[0]]
        also = f" (also {', '.join(bad[1:])})" if len(bad) > 1 else ""
        raise InputError(path, f"uses the glTF extension {bad[0]}{also}: {problem}", f"{fix}.")
