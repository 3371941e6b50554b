"""A pybullet world with a bin, a floor and dropped parts: build, settle, query poses, remove.

Each BinWorld starts from an empty pybullet world (a reset or new DIRECT connection), so worlds
are independent of what ran before them in the process; this is what makes renders deterministic
and shards reproducible.

A part's pybullet body frame is placed at its centre of mass (axes parallel to the object frame),
with the mesh attached at -com_obj; the object frame is recovered as
T_world_from_obj = T_world_from_com @ T_com_from_obj with T_com_from_obj a translation by -com_obj.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from binpick_cli.errors import InputError, StageError
from binpick_cli.formats.object_model import ObjectModel
from binpick_cli.geometry import rotations, transforms
from binpick_cli.render import gl_camera


def import_pybullet():
    """pybullet, imported without its C-level "build time" banner (noise in logs and test output)."""
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    try:
        with open(os.devnull, "w") as devnull:
            for fd in saved:
                os.dup2(devnull.fileno(), fd)
            import pybullet
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
    return pybullet


def mesh_centroid_volume(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of mass (3,) and volume (m^3) of a closed triangle mesh of uniform density.

    Falls back to the bounding-box centre (and hull-free bbox volume) for open or degenerate meshes."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    total = vol6.sum() / 6.0
    if abs(total) < 1e-12:
        lo, hi = vertices.min(0), vertices.max(0)
        return (lo + hi) / 2, float(np.prod(hi - lo))
    com = ((a + b + c) * vol6[:, None]).sum(0) / (4.0 * vol6.sum())
    return com, abs(float(total))


@dataclasses.dataclass
class Body:
    body_id: int
    model_index: int
    com_obj: np.ndarray  # (3,) metres, centre of mass in the object frame


_IDLE_CLIENTS: list[int] = []  # this process's connections not used by a live BinWorld


def _fresh_client(p) -> int:
    """A DIRECT connection with an empty world: an idle connection of this process after
    resetSimulation, or a new one. Reset worlds give byte-identical renders to fresh connections
    (checked by the shard and worker-count tests, whose processes render different sequences of
    scenes) and save the connection's set-up on every scene."""
    while _IDLE_CLIENTS:
        cid = _IDLE_CLIENTS.pop()
        if p.isConnected(physicsClientId=cid):
            p.resetSimulation(physicsClientId=cid)
            return cid
    return p.connect(p.DIRECT)


class BinWorld:
    """Bin of inner size (lx, ly, lz) metres standing on a floor at z = 0, centred at the origin."""

    def __init__(self, bin_size_m, wall_thickness_m: float, physics_hz: float, mesh_cache: Path):
        p = import_pybullet()
        self.p = p
        self.client = _fresh_client(p)
        self.bin_size_m = np.asarray(bin_size_m, dtype=np.float64)
        self.wall_m = wall_thickness_m
        self.dt = 1.0 / physics_hz
        self.mesh_cache = mesh_cache
        self.bodies: list[Body] = []
        self._shapes: dict[int, tuple[int, int, np.ndarray]] = {}
        self._textures: dict[str, int] = {}
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=10,
                                    deterministicOverlappingPairs=1, physicsClientId=self.client)
        self.static_ids = self._build_bin()

    def close(self) -> None:
        # the connection stays open for the next world of this process (see _fresh_client)
        if self.client is not None:
            self.bodies.clear()
            _IDLE_CLIENTS.append(self.client)
            self.client = None

    def __enter__(self) -> "BinWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- static geometry -------------------------------------------------------------------------
    def _box(self, half, pos, rgba, mass=0.0) -> int:
        p = self.p
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=self.client)
        return p.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=self.client)

    def _build_bin(self) -> dict[str, int]:
        lx, ly, lz = self.bin_size_m
        t = self.wall_m
        ids = {"floor": self._box([1.5, 1.5, 0.01], [0, 0, -0.01], [0.5, 0.5, 0.5, 1])}
        ids["bin_bottom"] = self._box([lx / 2 + t, ly / 2 + t, t / 2], [0, 0, t / 2], [0.3, 0.4, 0.6, 1])
        z = t + lz / 2
        ids["wall_x_pos"] = self._box([t / 2, ly / 2 + t, lz / 2], [lx / 2 + t / 2, 0, z], [0.3, 0.4, 0.6, 1])
        ids["wall_x_neg"] = self._box([t / 2, ly / 2 + t, lz / 2], [-lx / 2 - t / 2, 0, z], [0.3, 0.4, 0.6, 1])
        ids["wall_y_pos"] = self._box([lx / 2, t / 2, lz / 2], [0, ly / 2 + t / 2, z], [0.3, 0.4, 0.6, 1])
        ids["wall_y_neg"] = self._box([lx / 2, t / 2, lz / 2], [0, -ly / 2 - t / 2, z], [0.3, 0.4, 0.6, 1])
        for bid in ids.values():
            self.p.changeDynamics(bid, -1, lateralFriction=0.6, physicsClientId=self.client)
        return ids

    @property
    def bin_floor_z(self) -> float:
        return self.wall_m

    # -- parts -----------------------------------------------------------------------------------
    def _obj_file(self, model: ObjectModel) -> tuple[str, float]:
        """An OBJ pybullet can read for `model` and the scale that turns its units into metres."""
        if model.mesh_file.suffix.lower() == ".obj":
            return str(model.mesh_file), model.unit_scale_m
        out = self.mesh_cache / f"{model.name}.obj"
        if not out.exists():
            import open3d as o3d

            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(model.vertices_m),
                                             o3d.utility.Vector3iVector(model.faces))
            out.parent.mkdir(parents=True, exist_ok=True)
            # worker processes share the cache: write privately, then rename atomically
            tmp = out.with_name(f".{out.stem}.{os.getpid()}.obj")
            o3d.io.write_triangle_mesh(str(tmp), mesh, write_triangle_uvs=False)
            os.replace(tmp, out)
        return str(out), 1.0

    def _shape(self, model_index: int, model: ObjectModel) -> tuple[int, int, np.ndarray]:
        if model_index in self._shapes:
            return self._shapes[model_index]
        p = self.p
        vis_file, s = self._obj_file(model)
        com, _ = mesh_centroid_volume(model.vertices_m, model.faces)
        if model.collision_file is not None:
            col_file, cs = str(model.collision_file), model.unit_scale_m
        else:
            col_file, cs = vis_file, s
        # Shapes are offset by -com so that the body frame sits at the centre of mass with no inertial
        # offset: pybullet attaches visual shapes to the inertial frame, so baseInertialFramePosition
        # would move the rendered mesh away from the collision shape and from the pose we read back.
        try:
            lo, hi = model.vertices_m.min(0), model.vertices_m.max(0)
            centre = (lo + hi) / 2
            if model.collision_file is None and np.allclose(np.abs(model.vertices_m - centre), (hi - lo) / 2, atol=1e-7):
                # a box-shaped mesh collides as a box primitive: exact, and about 2x cheaper per step
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=((hi - lo) / 2).tolist(),
                                             collisionFramePosition=(centre - com).tolist(), physicsClientId=self.client)
            else:
                col = p.createCollisionShape(p.GEOM_MESH, fileName=col_file, meshScale=[cs] * 3,
                                             collisionFramePosition=(-com).tolist(), physicsClientId=self.client)
            vis = p.createVisualShape(p.GEOM_MESH, fileName=vis_file, meshScale=[s] * 3,
                                      visualFramePosition=(-com).tolist(), physicsClientId=self.client)
            if col < 0 or vis < 0:
                raise p.error(f"{vis_file if vis < 0 else col_file} gave no shape")
        except p.error as exc:
            raise InputError(f"pybullet could not load the mesh ({exc})", file=model.folder / "object.yaml",
                             field="mesh") from None
        self._shapes[model_index] = (col, vis, com)
        return self._shapes[model_index]

    def add_part(self, model_index: int, model: ObjectModel, T_world_from_obj: np.ndarray) -> Body:
        p = self.p
        col, vis, com = self._shape(model_index, model)
        T_world_from_com = T_world_from_obj @ transforms.translation(com)
        q = rotations.quat_xyzw_from_matrix(T_world_from_com[:3, :3])
        bid = p.createMultiBody(baseMass=model.mass_kg, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                basePosition=T_world_from_com[:3, 3].tolist(), baseOrientation=q.tolist(),
                                physicsClientId=self.client)
        p.changeDynamics(bid, -1, lateralFriction=model.friction, spinningFriction=0.001, rollingFriction=0.0005,
                         restitution=0.05, linearDamping=0.04, angularDamping=0.04, physicsClientId=self.client)
        body = Body(bid, model_index, com)
        self.bodies.append(body)
        return body

    def T_world_from_obj(self, body: Body) -> np.ndarray:
        pos, q = self.p.getBasePositionAndOrientation(body.body_id, physicsClientId=self.client)
        T_world_from_com = transforms.make_T(rotations.matrix_from_quat_xyzw(q), pos)
        return T_world_from_com @ transforms.translation(-body.com_obj)

    def instance_mask(self, body_ids: np.ndarray) -> np.ndarray:
        """(H,W) uint16 instance mask from a rendered body id image (H,W) int32 (-1 = none): row + 1
        of self.bodies where a part is seen, 0 for everything else (bin, floor, and any body that is
        not a part, such as a robot)."""
        size = max([b.body_id for b in self.bodies] + [int(body_ids.max()), 0]) + 2
        row_of_body = np.zeros(size, np.uint16)  # body id + 1 -> row + 1, a table lookup
        for row, body in enumerate(self.bodies):
            row_of_body[body.body_id + 1] = row + 1
        return row_of_body[body_ids + 1]

    def remove(self, body: Body) -> None:
        self.p.removeBody(body.body_id, physicsClientId=self.client)
        self.bodies.remove(body)

    def drop(self, models: list[ObjectModel], model_indices: list[int], rng: np.random.Generator) -> None:
        """Spawn parts at random orientations in layers of grid cells above the bin (cells as wide as
        the largest part, so no two spawn overlapping), then let them fall."""
        lx, ly, _ = self.bin_size_m
        diam = max(float(np.linalg.norm(models[mi].extent_m)) for mi in model_indices) * 1.02
        nx, ny = max(1, int(lx // diam)), max(1, int(ly // diam))
        per_layer = nx * ny
        for k, mi in enumerate(model_indices):
            layer, cell = divmod(k, per_layer)
            if cell == 0:  # a new layer: shuffle which cells fill first
                order = rng.permutation(per_layer)
            ix, iy = divmod(int(order[cell]), ny)
            slack = np.array([lx / nx - diam, ly / ny - diam]).clip(0) / 2
            centre = np.array([(ix + 0.5) * lx / nx - lx / 2, (iy + 0.5) * ly / ny - ly / 2])
            xy = centre + rng.uniform(-slack, slack)
            z = self.bin_floor_z + diam * (layer + 0.5) + 0.005
            self.add_part(mi, models[mi], transforms.make_T(rotations.random_rotation(rng), [xy[0], xy[1], z]))

    def settle(self, max_time_s: float, lin_tol_m_s: float = 0.03, ang_tol_rad_s: float = 0.3) -> float:
        """Step until every part is nearly at rest (or max_time_s); return the simulated time."""
        p = self.p
        steps_per_check = max(1, int(round(0.05 / self.dt)))
        t = 0.0
        while t < max_time_s:
            for _ in range(steps_per_check):
                p.stepSimulation(physicsClientId=self.client)
            t += steps_per_check * self.dt
            if t < 0.2:
                continue
            lin2, ang2 = lin_tol_m_s ** 2, ang_tol_rad_s ** 2
            for b in self.bodies:
                v, w = p.getBaseVelocity(b.body_id, physicsClientId=self.client)
                if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > lin2 or w[0] * w[0] + w[1] * w[1] + w[2] * w[2] > ang2:
                    break
            else:
                break  # every part at rest
        return t

    def remove_escaped(self) -> int:
        """Remove parts that left the bin (bounced over a wall or fell through); return how many."""
        lx, ly, lz = self.bin_size_m
        gone = 0
        for b in list(self.bodies):
            pos, _ = self.p.getBasePositionAndOrientation(b.body_id, physicsClientId=self.client)
            if abs(pos[0]) > lx / 2 + self.wall_m or abs(pos[1]) > ly / 2 + self.wall_m or pos[2] < 0:
                self.remove(b)
                gone += 1
        return gone

    def topmost(self) -> Body | None:
        if not self.bodies:
            return None
        zs = [self.p.getBasePositionAndOrientation(b.body_id, physicsClientId=self.client)[0][2] for b in self.bodies]
        return self.bodies[int(np.argmax(zs))]

    # -- appearance and rendering ----------------------------------------------------------------
    def set_color(self, body_id: int, rgba, texture_id: int | None = None) -> None:
        kwargs = {"rgbaColor": list(rgba), "physicsClientId": self.client}
        if texture_id is not None:
            kwargs["textureUniqueId"] = texture_id
        self.p.changeVisualShape(body_id, -1, **kwargs)

    def load_texture(self, path: Path) -> int:
        """pybullet's id of the texture image at path, loaded once per world (a later call with the
        same path returns the first id, whatever the file holds by then)."""
        key = str(path)
        if key not in self._textures:
            tid = self.p.loadTexture(key, physicsClientId=self.client)
            if tid < 0:
                raise StageError(f"pybullet could not load the texture {path}")
            self._textures[key] = tid
        return self._textures[key]

    def render(self, K: np.ndarray, T_world_from_cam: np.ndarray, width_px: int, height_px: int,
               near_m: float, far_m: float, light: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H,W,3) uint8, clean z-depth (H,W) float32 metres (0 = nothing), body ids (H,W) int32 (-1 = none)."""
        p = self.p
        view, proj = gl_camera.pybullet_matrices(K, T_world_from_cam, width_px, height_px, near_m, far_m)
        _, _, rgba, zbuf, seg = p.getCameraImage(
            width_px, height_px, view, proj, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=self.client, **(light or {}))
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height_px, width_px, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(height_px, width_px)
        seg = np.asarray(seg, dtype=np.int32).reshape(height_px, width_px)
        body = np.where(seg < 0, -1, seg & 0xFFFFFF)
        return rgba[..., :3].copy(), gl_camera.depth_from_zbuffer(zbuf, near_m, far_m), body
