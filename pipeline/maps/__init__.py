"""The prior SfM map of a scene: the mapping capture, SIFT features, image pairs, matching, the
reconstruction (pycolmap) and its gate, COLMAP model import, the map folder's files and its tracks."""
