"""User meshes: formats, up axis and units, and an error that names the file for every bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError
from pipeline.scenes.freespace import MAPPING, FreeSpace
from pipeline.scenes.meshes import load_scene

from .conftest import box_room, colored, export_z_up


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found") as e:
        load_scene(tmp_path / "nope.glb")
    assert "nope.glb" in str(e.value)


def test_empty_file(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="empty") as e:
        load_scene(p)
    assert str(p) in str(e.value)


def test_unreadable_file(tmp_path):
    p = tmp_path / "garbage.glb"
    p.write_bytes(b"glTF\x02\x00\x00\x00" + bytes(range(256)) * 4)
    with pytest.raises(InputError, match="cannot be read") as e:
        load_scene(p)
    assert "garbage.glb" in str(e.value) and "valid" in e.value.fix


def test_a_format_the_loader_does_not_read_names_the_formats_and_how_to_convert(tmp_path):
    p = tmp_path / "home.fbx"
    p.write_bytes(b"Kaydara FBX Binary  \x00")
    with pytest.raises(InputError, match=r"\.fbx file, not a mesh format") as e:
        load_scene(p)
    assert str(p) in str(e.value) and ".glb" in e.value.problem and "Export the scene as glb" in e.value.fix


def test_point_cloud_has_no_faces(tmp_path):
    p = tmp_path / "cloud.ply"
    p.write_bytes(trimesh.PointCloud(np.random.default_rng(0).random((100, 3))).export(file_type="ply"))
    with pytest.raises(InputError, match="no triangles") as e:
        load_scene(p)
    assert "cloud.ply" in str(e.value)


def test_folder_and_bad_options(tmp_path):
    with pytest.raises(InputError, match="folder"):
        load_scene(tmp_path)
    p = export_z_up(box_room(), tmp_path / "room.ply")
    with pytest.raises(InputError, match="up"):
        load_scene(p, up="w")
    with pytest.raises(InputError, match="unit-scale"):
        load_scene(p, unit_scale=0)


def test_no_free_space_names_the_file(tmp_path):
    p = export_z_up(trimesh.creation.box(extents=(1, 1, 1)), tmp_path / "solid.obj")
    with pytest.raises(InputError, match="no free space") as e:
        FreeSpace(load_scene(p)).sample(10, MAPPING)
    assert "solid.obj" in str(e.value) and "--up" in str(e.value)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_formats_vertex_coloured_and_plain(tmp_path, suffix):
    room = colored(box_room(), (10, 200, 30))
    p = export_z_up(room, tmp_path / f"room{suffix}")
    scene = load_scene(p)
    np.testing.assert_allclose(scene.bounds, room.bounds, atol=1e-5)
    part = scene.parts[0]
    assert part.colors is not None and np.all(part.colors == (10, 200, 30)), f"{suffix}: the vertex colours were lost"
    plain = export_z_up(box_room(), tmp_path / f"plain{suffix}")
    assert load_scene(plain).num_triangles == len(box_room().faces)


def test_units_and_y_up(tmp_path):
    room_cm = box_room()
    room_cm.apply_scale(100.0)
    p = export_z_up(room_cm, tmp_path / "cm.glb")  # written y-up, in centimetres
    scene = load_scene(p, unit_scale=0.01)
    np.testing.assert_allclose(scene.bounds, box_room().bounds, atol=1e-4)
    # the same file read with an explicit up axis agrees with auto
    np.testing.assert_allclose(load_scene(p, up="y", unit_scale=0.01).bounds, scene.bounds)


def _with_extension(src: Path, out: Path, ext: str, ktx2_image: bool = False) -> Path:
    """A real GLB (from trimesh) whose JSON declares a glTF extension, re-packed as GLB."""

    def declare(doc):
        doc["extensionsUsed"] = [*doc.get("extensionsUsed", []), ext] if ext else doc.get("extensionsUsed", [])
        if ext:
            doc["extensionsRequired"] = [ext]
        if ktx2_image:
            doc.setdefault("images", []).append({"uri": "wall.ktx2", "mimeType": "image/ktx2"})

    return _patch_glb(src, out, declare)


@pytest.mark.parametrize(
    "ext,fix",
    [("KHR_texture_basisu", "plain .glb release"), ("EXT_meshopt_compression", "without meshopt")],
)
def test_gltf_extensions_trimesh_cannot_decode_fail_at_load_naming_file_and_fix(tmp_path, marker_room, ext, fix):
    p = _with_extension(marker_room, tmp_path / "home.basis.glb", ext)
    with pytest.raises(InputError) as e:
        load_scene(p)
    msg = str(e.value)
    assert str(p) in msg and ext in msg and fix in msg


def test_ktx2_images_without_the_declaration_are_caught_and_plain_files_still_load(tmp_path, marker_room):
    with pytest.raises(InputError, match="KHR_texture_basisu"):
        load_scene(_with_extension(marker_room, tmp_path / "undeclared.glb", "", ktx2_image=True))
    assert load_scene(_with_extension(marker_room, tmp_path / "plain.glb", "KHR_materials_emissive_strength")).num_triangles > 0


def _draco_glb(mesh: trimesh.Trimesh, out: Path) -> Path:
    """A GLB whose only primitive is Draco-compressed, as exporters write it (accessors without buffer views)."""
    import json
    import struct

    import DracoPy

    v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32)
    blob = DracoPy.encode(v, f, quantization_bits=16, preserve_order=True)
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [
            {
                "primitives": [
                    {
                        "attributes": {"POSITION": 0},
                        "indices": 1,
                        "extensions": {"KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}},
                    }
                ]
            }
        ],  # noqa: E501
        "accessors": [
            {"componentType": 5126, "count": len(v), "type": "VEC3", "min": v.min(0).tolist(), "max": v.max(0).tolist()},
            {"componentType": 5125, "count": f.size, "type": "SCALAR"},
        ],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(blob)}],
        "buffers": [{"byteLength": len(blob) + (-len(blob) % 4)}],
        "extensionsUsed": ["KHR_draco_mesh_compression"],
        "extensionsRequired": ["KHR_draco_mesh_compression"],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\x00" * (-len(blob) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\x00") + blob
    out.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return out


def test_draco_compressed_glb_loads_the_same_geometry(tmp_path):
    room = box_room(size=(5.0, 4.0, 3.0))
    scene = load_scene(_draco_glb(room, tmp_path / "draco.glb"), up="z")  # trimesh decodes it through DracoPy
    assert scene.num_triangles == len(room.faces)
    np.testing.assert_allclose(scene.bounds, room.bounds, atol=1e-3)  # 16-bit quantisation over a 5.2 m box


def test_draco_without_its_decoder_fails_naming_the_fix(tmp_path, monkeypatch):
    from pipeline.scenes import gltf

    monkeypatch.setattr(gltf, "_draco_available", lambda: False)
    with pytest.raises(InputError, match="KHR_draco_mesh_compression.*DracoPy"):
        load_scene(_draco_glb(box_room(), tmp_path / "draco.glb"), up="z")


def _raw_export(obj, path: Path) -> Path:
    """Write the coordinates as they are, whatever the format's convention (as a careless exporter would)."""
    data = obj.export(file_type=path.suffix[1:])
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def test_auto_up_follows_the_geometry_when_a_file_breaks_its_formats_convention(procedural_scene, tmp_path, caplog):
    """A y-up OBJ (Blender's default export) and a z-up GLB would otherwise load lying on their side and map and
    label without complaint; `auto` reads the up axis off the geometry then, and says so."""
    home = trimesh.load(procedural_scene, force="scene", process=False)  # y-up, as glTF requires
    truth = load_scene(procedural_scene)
    assert truth.up == "y"
    y_up_obj = load_scene(_raw_export(home, tmp_path / "home.obj"))
    assert y_up_obj.up == "y" and "up is y" in caplog.text
    np.testing.assert_allclose(y_up_obj.bounds, truth.bounds, atol=1e-4)
    z_up = home.copy()
    z_up.apply_transform(np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]))  # y-up -> z-up
    z_up_glb = load_scene(_raw_export(z_up, tmp_path / "home_z.glb"))
    assert z_up_glb.up == "z"
    np.testing.assert_allclose(z_up_glb.bounds, truth.bounds, atol=1e-4)
    # an explicit axis is obeyed, even a wrong one
    assert load_scene(tmp_path / "home.obj", up="z").up == "z"


def test_auto_up_keeps_the_convention_where_the_geometry_is_not_clear(tmp_path):
    """A bare corridor is narrower than tall and its walls outweigh its floor: no reason to overrule z-up."""
    corridor = export_z_up(box_room(size=(10.0, 1.5, 2.5)), tmp_path / "corridor.ply")
    assert load_scene(corridor).up == "z"
    cube = export_z_up(box_room(size=(3.0, 3.0, 3.0)), tmp_path / "cube.obj")
    assert load_scene(cube).up == "z"
    shallow = export_z_up(box_room(size=(10.0, 1.5, 2.5)), tmp_path / "corridor.glb")  # y-up by convention, kept
    assert load_scene(shallow).up == "y"


def test_a_home_in_centimetres_is_refused_with_the_unit_scale_that_fixes_it(tmp_path):
    room = box_room(size=(6.0, 5.0, 2.7))
    room.apply_scale(100.0)
    p = export_z_up(room, tmp_path / "room_cm.ply")
    with pytest.raises(InputError, match="unit-scale 0.01") as e:
        load_scene(p)
    assert "room_cm.ply" in str(e.value) and "290 m tall" in str(e.value)  # slab to slab
    assert load_scene(p, unit_scale=0.01).bounds[:, 2] == pytest.approx([-0.1, 2.8])


def test_an_obj_whose_textures_are_missing_says_which(procedural_scene, tmp_path, caplog):
    home = trimesh.load(procedural_scene, force="scene", process=False)
    obj = tmp_path / "home.obj"
    home.export(str(obj))  # to a path: material.mtl and its textures beside it
    load_scene(obj)
    assert "missing" not in caplog.text
    gone = sorted(tmp_path.glob("*.png"))[:3]
    for g in gone:
        g.unlink()
    load_scene(obj)
    assert "3 material/texture files are missing" in caplog.text and gone[0].name in caplog.text


def _patch_glb(src: Path, out: Path, edit) -> Path:
    """Re-pack a GLB after ``edit(doc)`` changed its JSON (the binary chunk kept as is)."""
    import struct

    data = src.read_bytes()
    n = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20 : 20 + n])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + data[20 + n :]
    out.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return out


def _textured_wall(uv_gltf: np.ndarray, tex: np.ndarray, path: Path) -> Path:
    """A 2 x 2 m textured wall 2 m ahead of the origin (+x), written as a y-up GLB with the given glTF uvs."""
    from PIL import Image

    v = np.array([[2, 1.0, 0.5], [2, -1.0, 0.5], [2, -1.0, 2.5], [2, 1.0, 2.5]])
    uv = np.column_stack([uv_gltf[:, 0], 1.0 - uv_gltf[:, 1]])  # trimesh holds v up; glTF files store v down
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex), baseColorFactor=[255, 255, 255, 255])
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False)
    return export_z_up(trimesh.Scene(mesh), path)


def test_khr_texture_transform_tiles_the_texture_as_if_the_uvs_were_baked(tmp_path):
    # exporters write tiling as KHR_texture_transform (three.js texture.repeat, Blender's mapping node); trimesh ignores it
    from pipeline.rendering.render import Renderer

    tex = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]])  # glTF uvs: v down, one tile over the wall
    offset, rotation, scale = (0.25, 0.5), np.pi / 2, (3.0, 2.0)
    # the same uvs baked, by Blender's importer's reading of the extension (a Mapping node in v-flipped space)
    c, s = np.cos(rotation), np.sin(rotation)
    ob = np.array([offset[0] + scale[1] * s, 1 - offset[1] - scale[1] * c])
    pb = np.column_stack([scale[0] * uv[:, 0], scale[1] * (1 - uv[:, 1])])
    out_b = ob + pb @ np.array([[c, -s], [s, c]]).T
    baked = np.column_stack([out_b[:, 0], 1 - out_b[:, 1]])

    def add_transform(doc):
        info = doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"]
        info["extensions"] = {"KHR_texture_transform": {"offset": list(offset), "rotation": rotation, "scale": list(scale)}}
        doc["extensionsUsed"] = [*doc.get("extensionsUsed", []), "KHR_texture_transform"]

    plain = _textured_wall(uv, tex, tmp_path / "plain.glb")
    transformed = _patch_glb(plain, tmp_path / "transformed.glb", add_transform)
    expected = _textured_wall(baked, tex, tmp_path / "baked.glb")
    renders = {}
    for name, p in [("plain", plain), ("transformed", transformed), ("baked", expected)]:
        with Renderer(load_scene(p)) as r:
            renders[name] = r.render_view([0, 0, 1.5], 0, 0)[0].astype(int)
    assert np.abs(renders["transformed"] - renders["baked"]).mean() < 1.0
    assert np.abs(renders["plain"] - renders["baked"]).mean() > 20  # the transform changes what the wall shows


def test_obj_texture_options_scale_and_offset_the_uvs_and_the_texture_still_loads(tmp_path):
    # `map_Kd -s 3 2 1 -o 0.25 0.5 0 wall.png`: trimesh reads the options as part of the file name and drops the texture
    from PIL import Image

    from pipeline.rendering.render import Renderer

    tex = np.random.default_rng(1).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    v = np.array([[2, 1.0, 0.5], [2, -1.0, 0.5], [2, -1.0, 2.5], [2, 1.0, 2.5]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])

    def wall(uvs, folder):
        mat = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(tex), name="wall")
        mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uvs, material=mat), process=False)
        (tmp_path / folder).mkdir()
        trimesh.exchange.export.export_mesh(mesh, tmp_path / folder / "wall.obj")
        return tmp_path / folder / "wall.obj"

    plain, baked = wall(uv, "plain"), wall(uv * [3, 2] + [0.25, 0.5], "baked")
    opts = tmp_path / "options"
    opts.mkdir()
    for f in plain.parent.iterdir():
        text = f.read_bytes()
        if f.suffix == ".mtl":
            lines = [("map_Kd -s 3 2 1 -o 0.25 0.5 0 " + ln.split(None, 1)[1]) if ln.startswith("map_Kd") else ln for ln in text.decode().splitlines()]
            text = "\n".join(lines).encode()
        (opts / f.name).write_bytes(text)
    renders = {}
    for name, p in [("plain", plain), ("options", opts / "wall.obj"), ("baked", baked)]:
        scene = load_scene(p, up="z")
        assert all(part.texture is not None for part in scene.parts), name
        with Renderer(scene) as r:
            renders[name] = r.render_view([0, 0, 1.5], 0, 0)[0].astype(int)
    assert np.abs(renders["options"] - renders["baked"]).mean() < 1.0
    assert np.abs(renders["plain"] - renders["baked"]).mean() > 10  # the wall fills half the image


def test_vertex_colours_beside_a_material_are_kept_and_tinted_by_its_factor(tmp_path):
    # scans exported as glTF (Blender, phone scanners) carry COLOR_0 and a material: trimesh keeps the colours aside
    from pipeline.rendering.render import Renderer

    v = np.array([[2, 1.0, 0.5], [2, -1.0, 0.5], [2, -1.0, 2.5], [2, 1.0, 2.5]])
    wall = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    wall.visual = trimesh.visual.ColorVisuals(wall, vertex_colors=np.tile([0, 255, 0, 255], (4, 1)).astype(np.uint8))
    plain = export_z_up(trimesh.Scene(wall), tmp_path / "plain.glb")

    def add_material(doc):
        doc["materials"] = [{"pbrMetallicRoughness": {"baseColorFactor": [1.0, 0.5, 1.0, 1.0]}}]
        doc["meshes"][0]["primitives"][0]["material"] = 0

    p = _patch_glb(plain, tmp_path / "with_material.glb", add_material)
    with Renderer(load_scene(p)) as r:
        rgb = r.render_view([0, 0, 1.5], 0, 0)[0].astype(int)
    np.testing.assert_allclose(rgb[160, 160], [0, 128, 0], atol=3)


def test_quantized_gltf_with_normalized_uvs_fails_naming_the_extension_and_the_fix(tmp_path):
    tex = np.zeros((8, 8, 3), np.uint8)
    plain = _textured_wall(np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]]), tex, tmp_path / "plain.glb")

    def declare(doc):
        doc["extensionsUsed"] = [*doc.get("extensionsUsed", []), "KHR_mesh_quantization"]

    def quantize_uvs(doc):  # as gltfpack writes them: normalized uint16, rescaled by a texture transform
        declare(doc)
        acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
        acc.update(componentType=5123, normalized=True)

    assert load_scene(_patch_glb(plain, tmp_path / "float.glb", declare)).num_triangles == 2  # declared, all floats: fine
    p = _patch_glb(plain, tmp_path / "quantized.glb", quantize_uvs)
    with pytest.raises(InputError) as e:
        load_scene(p)
    assert str(p) in str(e.value) and "KHR_mesh_quantization" in str(e.value) and "TEXCOORD_0" in str(e.value) and "dequantize" in str(e.value)


def test_triangles_with_non_finite_vertices_are_dropped_not_the_scene(tmp_path, caplog):
    room = box_room()
    v = np.vstack([room.vertices, [[np.nan, 0, 0], [1, np.inf, 0], [0, 0, 1]]])
    n = len(room.vertices)
    broken = trimesh.Trimesh(v, np.vstack([room.faces, [[n, n + 1, n + 2]]]), process=False)
    p = tmp_path / "nan.ply"
    p.write_bytes(broken.export(file_type="ply"))
    scene = load_scene(p)
    assert scene.num_triangles == len(room.faces) and np.all(np.isfinite(scene.bounds))
    assert "non-finite" in caplog.text
    assert len(FreeSpace(scene).sample(10, MAPPING)) == 10


def test_a_texture_without_uvs_is_reported(tmp_path, caplog):
    from PIL import Image

    v = np.array([[2, 1.0, 0.5], [2, -1.0, 0.5], [2, -1.0, 2.5], [2, 1.0, 2.5]])
    mat = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(np.zeros((4, 4, 3), np.uint8)), name="wall")
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False)
    obj = tmp_path / "wall.obj"
    trimesh.exchange.export.export_mesh(mesh, obj)
    lines = [ln for ln in obj.read_text().splitlines() if not ln.startswith("vt ")]
    obj.write_text("\n".join(" ".join(w.split("/")[0] for w in ln.split()) if ln.startswith("f ") else ln for ln in lines))
    scene = load_scene(obj, up="z")
    assert scene.parts[0].texture is None and "no usable uv" in caplog.text


def test_a_gltf_whose_images_are_missing_says_which(tmp_path, caplog):
    tex = np.zeros((8, 8, 3), np.uint8)
    wall = trimesh.load(_textured_wall(np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]]), tex, tmp_path / "w.glb"), force="scene")
    for name, data in wall.export(file_type="gltf").items():
        (tmp_path / name).write_bytes(data)
    doc = json.loads((tmp_path / "model.gltf").read_text())
    doc["images"] = [{"uri": "wall texture.png"}]  # an external image, as most .gltf exports write them
    doc["textures"][0]["source"] = 0
    (tmp_path / "model.gltf").write_text(json.dumps(doc))
    load_scene(tmp_path / "model.gltf")
    assert "1 image files are missing" in caplog.text and "wall texture.png" in caplog.text


def test_a_base_colour_on_another_uv_set_is_reported(tmp_path, caplog):
    plain = _textured_wall(np.array([[0, 1], [1, 1], [1, 0], [0, 0.0]]), np.zeros((4, 4, 3), np.uint8), tmp_path / "plain.glb")

    def second_set(doc):
        doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"]["texCoord"] = 1

    load_scene(_patch_glb(plain, tmp_path / "uv1.glb", second_set))
    assert "uv set 1" in caplog.text
