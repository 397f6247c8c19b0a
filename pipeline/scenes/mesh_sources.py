"""Mesh datasets on disk: which files of a folder are scenes, and a readable name for each.

Datasets ship meshes beside a scene that are not its appearance (HM3D's ``*.semantic.glb`` and ``*.basis.glb``,
Replica's ``mesh_semantic.ply``) and name their scenes by folder (Replica's ``room_0/mesh.ply``); what is known about
their naming lives here.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from pipeline.errors import InputError

from .meshes import MESH_SUFFIXES

log = logging.getLogger(__name__)

_SEMANTIC = re.compile(r"(^|[._-])semantic([._-]|$)", re.IGNORECASE)


def find_meshes(spec: str) -> list[Path]:
    """A folder (searched recursively) or a glob pattern -> the mesh files, sorted.

    Datasets ship meshes beside the scene that are not its appearance: HM3D's ``*.semantic.glb`` and Replica's
    ``mesh_semantic.ply`` colour each object by its label, and HM3D's ``*.basis.glb`` is the same home as the plain
    ``.glb`` with textures this loader cannot decode. A search skips them (saying so); a file named on its own is
    taken as it is."""
    p = Path(spec).expanduser()
    if p.is_file():
        return [p]
    if p.is_dir():
        found = [f for f in p.rglob("*") if f.suffix.lower() in MESH_SUFFIXES]
    else:
        anchor = Path(p.anchor) if p.is_absolute() else Path(".")
        found = [f for f in anchor.glob(str(p.relative_to(anchor)) if p.is_absolute() else str(p)) if f.is_file()]
    skipped = [f for f in found if _SEMANTIC.search(f.stem) or (f.name.lower().endswith(".basis.glb") and f.with_name(f.name[:-10] + ".glb").is_file())]
    if skipped:
        log.warning("%s: skipped %d semantic or duplicate Basis meshes (e.g. %s)", spec, len(skipped), skipped[0])
    found = [f for f in found if f not in skipped]
    if not found:
        what = " (only semantic or Basis duplicates)" if skipped else ""
        raise InputError(spec, f"matches no mesh files ({', '.join(MESH_SUFFIXES)}){what}", "Pass a folder of meshes or a glob like 'meshes/**/*.glb'.")
    return sorted(found)


def mesh_labels(paths: list[Path]) -> list[str]:
    """A readable, distinct name per mesh: its stem, with as many parent folders as it takes to tell them apart
    (Replica's ``room_0/mesh.ply`` and ``room_1/mesh.ply`` -> ``room_0-mesh``, ``room_1-mesh``)."""
    stems = [p.name.split(".")[0] or p.stem for p in paths]
    labels = list(stems)
    for depth in range(1, max((len(p.parts) for p in paths), default=1)):
        counts = {lb: labels.count(lb) for lb in labels}
        if all(c == 1 for c in counts.values()):
            break
        labels = [("-".join([*p.parent.parts[-depth:], stem]) if counts[lb] > 1 else lb) for p, stem, lb in zip(paths, stems, labels, strict=True)]
    return labels
