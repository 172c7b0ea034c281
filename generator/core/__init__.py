"""The pure core: conventions, scene specs and sampling, the reference rasteriser, annotation, mesh geometry.

numpy (+ scipy, trimesh for loading) only: no Blender, no PyBullet, no files beyond meshes."""
