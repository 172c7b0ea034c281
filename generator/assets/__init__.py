"""Asset library: mesh sources, preprocessing to canonical objects, HDRIs, texture pools and their CLI.

- ``meshes``: where meshes come from (ShapeNetCore v1/v2, any folder, the embedded default) as ``MeshRecord``s;
- ``prepare``: raw mesh -> canonical object (metres, centred, UVs, collision shape), cached by content hash;
- ``hdri`` / ``textures``: environment maps and image pools, procedural or from folders;
- ``fetch``: checksum-verified, resumable downloads of the HDRI manifest;
- ``cli``: ``python -m generator assets list|prepare|stats|fetch-hdris``.

Submodules are imported explicitly (``from generator.assets.meshes import ...``) so that importing this package
pulls in neither trimesh nor pybullet.
"""
