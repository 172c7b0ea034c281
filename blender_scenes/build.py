"""Building a scene in Blender from a ``SceneSpec``: meshes (cached as numpy, welded for smooth shading), objects
with their pass index, Principled BSDF materials, the HDRI world and the lights. A mixin of ``BlenderRenderer``:
every data block it creates is recorded in ``self._created`` for the renderer's cleanup."""

from __future__ import annotations

import math
import os
import warnings

import bpy
import numpy as np

from blender_scenes.box import box_mesh
from generator.core.meshio import load_obj
from generator.core.spec import LightSpec, MaterialSpec, SceneSpec

#: Blender's minimum pixel filter width (px): samples land within +-0.005 px of the pixel centre.

_UV_MAP = "UVMap"
_MAX_ENV_MAP_RES = 1024  # world importance map resolution cap (Cycles' default)
_MESH_CACHE_BYTES = 256 * 2**20  # bound of the numpy mesh cache
_BUMP_DISTANCE_M = 0.002  # relief of a bump map's full height range (Blender's Bump "Distance")


class SceneBuilder:
    """The scene-construction half of ``BlenderRenderer`` (uses its ``_created`` list and mesh cache)."""

    def _build_scene(self, spec: SceneSpec) -> list[tuple[np.ndarray, np.ndarray]]:
        """Box, world, lights and objects; returns each object's canonical (vertices (N,3), faces (F,3))."""
        scene = self._scene
        bm = box_mesh(spec.box)
        box = self._new_mesh("box", bm.vertices, bm.faces, bm.corner_uv, smooth=False)
        box.polygons.foreach_set("material_index", bm.material_index.astype(np.int32))
        box.materials.append(self._material("floor", spec.box.floor_material))
        box.materials.append(self._material("wall", spec.box.wall_material))
        self._new_object("box", box, np.eye(4), pass_index=0)

        scene.world = self._world(spec)
        for k, light in enumerate(spec.lights):
            self._light(k, light)

        meshes = []
        for o in spec.objects:
            Vo, Fo, uv = self._load_mesh(o.mesh_path)
            meshes.append((Vo, Fo))
            Vw, Fw, corner_uv = _weld(Vo, Fo, uv)
            me = self._new_mesh(f"obj{o.inst_id}", Vw, Fw, corner_uv, smooth=True)
            me.materials.append(self._material(f"obj{o.inst_id}", o.material))
            self._new_object(f"obj{o.inst_id}", me, np.asarray(o.T_world_obj, dtype=np.float64), pass_index=o.inst_id)
        return meshes

    def _load_mesh(self, path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        st = os.stat(path)
        key = f"{os.path.abspath(path)}|{st.st_mtime_ns}|{st.st_size}"
        hit = self._mesh_cache.get(key)
        if hit is None:
            hit = load_obj(path)
            for a in hit:
                if a is not None:
                    a.flags.writeable = False  # shared between scenes
            self._mesh_cache[key] = hit
            self._mesh_cache_bytes += _nbytes(hit)
            while self._mesh_cache_bytes > _MESH_CACHE_BYTES and len(self._mesh_cache) > 1:
                _, old = self._mesh_cache.popitem(last=False)
                self._mesh_cache_bytes -= _nbytes(old)
        else:
            self._mesh_cache.move_to_end(key)
        return hit

    def _new_mesh(self, name: str, V: np.ndarray, F: np.ndarray, corner_uv: np.ndarray | None, *, smooth: bool
                  ) -> bpy.types.Mesh:
        """A mesh from numpy: vertices (N, 3), triangles (F, 3), optional per-corner UVs (F, 3, 2)."""
        me = bpy.data.meshes.new(name)
        self._created.append(me)
        nf = len(F)
        me.vertices.add(len(V))
        me.vertices.foreach_set("co", np.ascontiguousarray(V, dtype=np.float32).ravel())
        me.loops.add(3 * nf)
        me.loops.foreach_set("vertex_index", np.ascontiguousarray(F, dtype=np.int32).ravel())
        me.polygons.add(nf)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
        me.update(calc_edges=True)
        if corner_uv is not None:
            layer = me.uv_layers.new(name=_UV_MAP)
            layer.data.foreach_set("uv", np.ascontiguousarray(corner_uv, dtype=np.float32).ravel())
        if smooth:
            # Smooth shading except across edges sharper than 30 degrees (Blender 4.1+ replacement of
            # "auto smooth"): curved surfaces shade smoothly, flat faces keep their exact plane normal.
            me.shade_smooth()
            me.set_sharp_from_angle(angle=math.radians(30.0))
        else:
            me.shade_flat()
        return me

    def _new_object(self, name: str, data: bpy.types.ID, T_world: np.ndarray, pass_index: int) -> bpy.types.Object:
        ob = bpy.data.objects.new(name, data)
        self._created.append(ob)
        self._scene.collection.objects.link(ob)
        ob.matrix_world = _matrix(T_world)  # our world frame is Blender's: z up, metres
        ob.pass_index = int(pass_index)  # -> Object Index pass = instance id
        return ob

    def _image(self, path: str, *, color: bool = True) -> bpy.types.Image:
        """The image of ``path``, loaded once per scene and colour space (``color`` False: non-colour data)."""
        key = path if color else f"{path}|data"
        img = self._images.get(key)
        if img is None:
            img = bpy.data.images.load(path, check_existing=False)
            if not color:
                img.colorspace_settings.name = "Non-Color"
            self._images[key] = img
            self._created.append(img)
        return img

    def _material(self, name: str, m: MaterialSpec) -> bpy.types.Material:
        if m.kind not in ("color", "texture", "mesh"):
            raise ValueError(f"unknown material kind {m.kind!r}")
        mat = bpy.data.materials.new(name)
        self._created.append(mat)
        if mat.node_tree is None:  # bpy < 5.0 made node trees on request only
            mat.use_nodes = True
        nt = mat.node_tree
        bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = (*(float(c) for c in m.base_color), 1.0)
        bsdf.inputs["Roughness"].default_value = float(m.roughness)
        bsdf.inputs["Metallic"].default_value = float(m.metallic)
        bsdf.inputs["Specular IOR Level"].default_value = float(m.specular)  # bpy 4.0+ name of "Specular"
        textured = m.kind in ("texture", "mesh") and m.texture
        if textured:
            tex = self._image_node(nt, m.texture, m.uv_scale, color=True)
            nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
            for path, socket in ((m.roughness_map, "Roughness"), (m.metallic_map, "Metallic")):
                if path:
                    nt.links.new(self._image_node(nt, path, m.uv_scale).outputs["Color"], bsdf.inputs[socket])
            # Normal and bump maps bend the shading normal only: the aux layer's override material has neither,
            # so the Normal pass stays the geometric (interpolated) normal.
            if m.normal_map:
                img = self._image_node(nt, m.normal_map, m.uv_scale)
                nmap = nt.nodes.new("ShaderNodeNormalMap")
                nmap.space, nmap.uv_map = "TANGENT", _UV_MAP
                nmap.inputs["Strength"].default_value = float(m.normal_strength)
                color = img.outputs["Color"]
                if m.normal_convention == "dx":  # DirectX: green = -v, so g -> 1 - g
                    flip = nt.nodes.new("ShaderNodeVectorMath")
                    flip.operation = "MULTIPLY_ADD"
                    flip.inputs[1].default_value = (1.0, -1.0, 1.0)
                    flip.inputs[2].default_value = (0.0, 1.0, 0.0)
                    nt.links.new(color, flip.inputs[0])
                    color = flip.outputs["Vector"]
                nt.links.new(color, nmap.inputs["Color"])
                nt.links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
            elif m.bump_strength > 0:
                height = self._image_node(nt, m.height_map, m.uv_scale) if m.height_map else tex
                bump = nt.nodes.new("ShaderNodeBump")
                bump.inputs["Strength"].default_value = float(m.bump_strength)
                bump.inputs["Distance"].default_value = _BUMP_DISTANCE_M
                nt.links.new(height.outputs["Color"], bump.inputs["Height"])  # a colour's luminance as height
                nt.links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
        elif m.kind == "texture":
            warnings.warn(f"material {name!r}: kind 'texture' without a texture path: using base_color", stacklevel=3)
        return mat

    def _image_node(self, nt: bpy.types.NodeTree, path: str, uv_scale: tuple[float, float], *, color: bool = False
                    ) -> bpy.types.Node:
        """An image texture node looking up ``path`` at the UV map's coordinates times ``uv_scale`` (repeating);
        data maps (``color`` False: roughness, normal, height) are read as non-colour values."""
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = self._image(path, color=color)
        tex.interpolation = "Linear"
        tex.extension = "REPEAT"
        uvn = nt.nodes.new("ShaderNodeUVMap")
        uvn.uv_map = _UV_MAP
        vec = uvn.outputs["UV"]
        if tuple(uv_scale) != (1.0, 1.0):
            mapping = nt.nodes.new("ShaderNodeMapping")
            mapping.vector_type = "POINT"
            mapping.inputs["Scale"].default_value = (float(uv_scale[0]), float(uv_scale[1]), 1.0)
            nt.links.new(vec, mapping.inputs["Vector"])
            vec = mapping.outputs["Vector"]
        nt.links.new(vec, tex.inputs["Vector"])
        return tex

    def _world(self, spec: SceneSpec) -> bpy.types.World:
        w = spec.world
        world = bpy.data.worlds.new("world")
        self._created.append(world)
        if world.node_tree is None:  # bpy < 5.0
            world.use_nodes = True
        nt = world.node_tree  # bpy 5.0: a new world already has Background -> World Output
        bg = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Strength"].default_value = float(w.strength)
        if w.hdri:
            coord = nt.nodes.new("ShaderNodeTexCoord")
            mapping = nt.nodes.new("ShaderNodeMapping")
            mapping.vector_type = "POINT"
            # Looking up direction R(-a) d shows the environment rotated by +a about world z.
            mapping.inputs["Rotation"].default_value = (0.0, 0.0, -float(w.rotation_z))
            env = nt.nodes.new("ShaderNodeTexEnvironment")
            env.image = self._image(w.hdri)
            env.projection = "EQUIRECTANGULAR"
            # Cycles' AUTOMATIC importance map is 1024 wide whatever the image (~0.8 s per scene on 2 cores,
            # measured); half the HDRI's width resolves its brightest texels at a fraction of that for small maps.
            world.cycles.sampling_method = "MANUAL"
            world.cycles.sample_map_resolution = int(np.clip(env.image.size[0] // 2, 64, _MAX_ENV_MAP_RES))
            nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
            nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
            nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        else:
            bg.inputs["Color"].default_value = (*(float(c) for c in w.color), 1.0)
        return world

    def _light(self, k: int, light: LightSpec) -> None:
        if light.kind not in ("point", "area"):
            raise ValueError(f"unknown light kind {light.kind!r}")
        data = bpy.data.lights.new(f"light{k}", type=light.kind.upper())
        self._created.append(data)
        data.energy = float(light.strength_w)
        data.color = tuple(float(c) for c in light.color)
        T = np.eye(4)
        T[:3, 3] = light.position
        if light.kind == "point":
            data.shadow_soft_size = float(light.size_m) / 2  # radius of the spherical emitter
        else:
            data.shape = "SQUARE"
            data.size = float(light.size_m)
            T[:3, :3] = _frame_with_z(-np.asarray(light.direction, dtype=np.float64))  # area lights emit along -z
        ob = self._new_object(f"light{k}", data, T, pass_index=0)
        # The emitter itself stays out of the picture: camera rays that would hit an area light's square see
        # through it, so the RGB never shows a surface that the depth / instance passes do not have.
        ob.visible_camera = False

    # ----------------------------------------------------------------------------------------- render + passes


def _nbytes(arrays: tuple) -> int:
    return sum(a.nbytes for a in arrays if a is not None)


def _matrix(T: np.ndarray):
    from mathutils import Matrix  # ships with bpy

    return Matrix(np.asarray(T, dtype=np.float64).tolist())


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit vector ``z``."""
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _weld(V: np.ndarray, F: np.ndarray, uv: np.ndarray | None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Merge vertices with identical positions, keeping UVs per face corner.

    Vertex-aligned UVs duplicate vertices along UV seams; Blender stores UVs per face corner, so welding loses
    nothing and keeps smooth-shading normals continuous across seams (no shading seam in the RGB).
    Returns vertices (M, 3), faces (F', 3) without collapsed triangles, corner UVs (F', 3, 2) or None.
    """
    Vw, inv = np.unique(np.asarray(V, dtype=np.float64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    Fw = inv[np.asarray(F, dtype=np.int64)]
    keep = (Fw[:, 0] != Fw[:, 1]) & (Fw[:, 1] != Fw[:, 2]) & (Fw[:, 0] != Fw[:, 2])
    corner_uv = None if uv is None else np.asarray(uv, dtype=np.float64)[np.asarray(F)[keep]]
    return Vw, Fw[keep], corner_uv
