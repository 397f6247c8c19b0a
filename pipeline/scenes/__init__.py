"""Scene sources: the mesh model every loader returns, loaders by suffix (glTF, OBJ, PLY, Sweet Home 3D),
the Sweet Home 3D reader, writer and catalog, the procedural and catalog generators, textures, and the free space
waypoints are sampled in."""
