"""Regenerate the built-in object models in this folder (meshes, textures, object.yaml).

Run from the repository root: .venv/bin/python data/objects/generate_builtin.py
The outputs are committed; nothing runs this at install, test or render time.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

HERE = Path(__file__).resolve().parent

# COCO OKS sigma of every built-in keypoint (evaluate: OKS = exp(-d^2 / (2 area (2 sigma)^2))).
# The keypoints are exact rendered corners (and the cuboid centre), not a person's clicks, so they
# get a tighter sigma than the 1/K Ultralytics assumes for custom keypoints (0.25 for 4 corners);
# 0.05 lies within COCO's human range (eyes 0.025 ... hips 0.107). For a 100 x 60 px pack (area
# 6000 px^2) OKS 0.5 is a 9 px error and OKS 0.95 a 2.5 px error, so keypoint mAP50-95 rewards
# pixel-level corners, which is what a pose from four corners needs.
OKS_SIGMA = 0.05


def box_faces(size, atlas=None):
    """Quads of an axis-aligned box centred at the origin, with UVs.

    atlas: {face_name: (u0, v0, u1, v1)} texture rectangles; faces not listed share the default."""
    sx, sy, sz = (s / 2 for s in size)
    # face: (normal axis, sign, corner list in counter-clockwise order seen from outside)
    quads = {
        "+z": [(-sx, -sy, sz), (sx, -sy, sz), (sx, sy, sz), (-sx, sy, sz)],
        "-z": [(sx, -sy, -sz), (-sx, -sy, -sz), (-sx, sy, -sz), (sx, sy, -sz)],
        "+x": [(sx, -sy, -sz), (sx, sy, -sz), (sx, sy, sz), (sx, -sy, sz)],
        "-x": [(-sx, sy, -sz), (-sx, -sy, -sz), (-sx, -sy, sz), (-sx, sy, sz)],
        "+y": [(sx, sy, -sz), (-sx, sy, -sz), (-sx, sy, sz), (sx, sy, sz)],
        "-y": [(-sx, -sy, -sz), (sx, -sy, -sz), (sx, -sy, sz), (-sx, -sy, sz)],
    }
    out = []
    for name, q in quads.items():
        u0, v0, u1, v1 = (atlas or {}).get(name, (0.0, 0.0, 1.0, 1.0))
        uv = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        out.append((q, uv))
    return out


def write_obj(path: Path, quads_or_tris, name: str) -> None:
    lines = [f"# binpick built-in model {name}", f"o {name}"]
    vi = 1
    for poly, uv in quads_or_tris:
        for p in poly:
            lines.append("v {:.6f} {:.6f} {:.6f}".format(*p))
        for t in uv:
            lines.append("vt {:.6f} {:.6f}".format(*t))
        idx = list(range(vi, vi + len(poly)))
        for k in range(1, len(poly) - 1):  # fan triangulation of a convex polygon
            a, b, c = idx[0], idx[k], idx[k + 1]
            lines.append(f"f {a}/{a} {b}/{b} {c}/{c}")
        vi += len(poly)
    path.write_text("\n".join(lines) + "\n")


def dope_keypoints(size):
    """DOPE cuboid order: FrontTopRight, FrontTopLeft, FrontBottomLeft, FrontBottomRight, RearTopRight,
    RearTopLeft, RearBottomLeft, RearBottomRight, Center; x right, y top, z front."""
    x, y, z = (s / 2 for s in size)
    names = ["front_top_right", "front_top_left", "front_bottom_left", "front_bottom_right",
             "rear_top_right", "rear_top_left", "rear_bottom_left", "rear_bottom_right", "center"]
    pts = [[x, y, z], [-x, y, z], [-x, -y, z], [x, -y, z], [x, y, -z], [-x, y, -z], [-x, -y, -z], [x, -y, -z], [0, 0, 0]]
    skeleton = [[1, 2], [2, 3], [3, 4], [4, 1], [5, 6], [6, 7], [7, 8], [8, 5], [1, 5], [2, 6], [3, 7], [4, 8]]
    return names, pts, skeleton


def rot180(axis):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0 if i == axis else -1.0 for i in range(3)])
    return T.tolist()


def rot90_about(axis_idx, k):
    from scipy.spatial.transform import Rotation
    v = np.zeros(3)
    v[axis_idx] = k * np.pi / 2
    T = np.eye(4)
    T[:3, :3] = np.round(Rotation.from_rotvec(v).as_matrix(), 12)
    return T.tolist()


def box_symmetries(size):
    """Proper rotations mapping the box onto itself (identity excluded)."""
    syms = [rot180(0), rot180(1), rot180(2)]
    for ax in range(3):
        others = [s for i, s in enumerate(size) if i != ax]
        if abs(others[0] - others[1]) < 1e-9:  # square cross-section: quarter turns too
            syms += [rot90_about(ax, 1), rot90_about(ax, 3)]
            a, b = [i for i in range(3) if i != ax]
            for diag in ((1, 1), (1, -1)):  # half turns about the square's diagonals
                from scipy.spatial.transform import Rotation
                d = np.zeros(3)
                d[a], d[b] = diag
                T = np.eye(4)
                T[:3, :3] = np.round(Rotation.from_rotvec(d / np.linalg.norm(d) * np.pi).as_matrix(), 12)
                syms.append(T.tolist())
    return syms


def usb_texture(path: Path) -> None:
    """512x256 atlas: left half front label, right half back (barcode side); 1-px margins."""
    h, w = 256, 512
    img = np.full((h, w, 3), 235, np.uint8)
    rng = np.random.default_rng(7)
    # front: blue label, white title bar and an off-centre logo so orientation is visible
    cv2.rectangle(img, (0, 0), (255, 255), (200, 90, 30), -1)
    cv2.rectangle(img, (16, 20), (200, 70), (255, 255, 255), -1)
    for i in range(5):
        cv2.rectangle(img, (24 + 34 * i, 34), (48 + 34 * i, 56), (40, 40, 40), -1)
    cv2.circle(img, (210, 190), 30, (30, 200, 240), -1)
    cv2.rectangle(img, (30, 150), (120, 230), (255, 255, 255), 3)
    cv2.putText(img, "USB", (36, 205), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 3)
    # back: white with a barcode and a text block
    cv2.rectangle(img, (256, 0), (511, 255), (245, 245, 245), -1)
    x = 280
    while x < 480:
        bw = int(rng.integers(2, 7))
        cv2.rectangle(img, (x, 40), (x + bw, 120), (20, 20, 20), -1)
        x += bw + int(rng.integers(2, 6))
    for i in range(6):
        cv2.line(img, (280, 150 + 14 * i), (470 - 25 * (i % 3), 150 + 14 * i), (90, 90, 90), 3)
    cv2.rectangle(img, (430, 200), (490, 240), (0, 0, 200), -1)
    cv2.imwrite(str(path), img)  # colours above are OpenCV BGR


def save(folder: Path, doc: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "object.yaml").write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def make_usb_pack() -> None:
    folder = HERE / "usb_pack"
    folder.mkdir(exist_ok=True)
    size = (0.100, 0.060, 0.010)
    # v grows downwards in images, OBJ v upwards: rows [v0, v1] below are in OBJ convention
    atlas = {"+z": (0.0, 0.0, 0.5, 1.0), "-z": (0.5, 0.0, 1.0, 1.0)}
    side = (0.49, 0.49, 0.5, 0.5)  # sides take a thin grey strip at the atlas centre
    for k in ("+x", "-x", "+y", "-y"):
        atlas[k] = side
    write_obj(folder / "mesh.obj", box_faces(size, atlas), "usb_pack")
    usb_texture(folder / "texture.png")
    x, y, z = (s / 2 for s in size)
    front = [[-x, -y, z], [x, -y, z], [x, y, z], [-x, y, z]]
    back = [[x, -y, -z], [-x, -y, -z], [-x, y, -z], [x, y, -z]]  # same turning sense seen from -z
    names = ["corner_1", "corner_2", "corner_3", "corner_4"]
    skel = [[1, 2], [2, 3], [3, 4], [4, 1]]
    save(folder, {
        "schema": "binpick.object", "schema_version": 1, "name": "usb_pack", "unit": "m",
        "description": "Thin planar pack as in paper 000 (USB packs): 100 x 60 x 10 mm, two visible sides.",
        "mesh": "mesh.obj", "texture": "texture.png", "color_rgb": [0.9, 0.9, 0.9],
        "mass_kg": 0.035, "friction": 0.5,
        "classes": [
            {"name": "usb_pack_front", "view_normal_obj": [0, 0, 1],
             "keypoints": {"names": list(names), "points": front, "oks_sigmas": [OKS_SIGMA] * len(names)},
             "skeleton": [list(e) for e in skel]},
            {"name": "usb_pack_back", "view_normal_obj": [0, 0, -1],
             "keypoints": {"names": names, "points": back, "oks_sigmas": [OKS_SIGMA] * len(names)}, "skeleton": skel},
        ],
        # Symmetries of the shape; the texture tells sides and ends apart.
        "symmetry": {"discrete": [rot180(2), rot180(0), rot180(1)]},
    })


def make_cuboid(name: str, size, mass_kg: float, color, description: str) -> None:
    folder = HERE / name
    folder.mkdir(exist_ok=True)
    write_obj(folder / "mesh.obj", box_faces(size), name)
    names, pts, skel = dope_keypoints(size)
    save(folder, {
        "schema": "binpick.object", "schema_version": 1, "name": name, "unit": "m",
        "description": description, "mesh": "mesh.obj", "color_rgb": color,
        "mass_kg": mass_kg, "friction": 0.5,
        "classes": [{"name": name, "keypoints": {"names": names, "points": pts, "oks_sigmas": [OKS_SIGMA] * len(names)},
                     "skeleton": skel}],
        "symmetry": {"discrete": box_symmetries(size)},
    })


def make_l_bracket() -> None:
    """L-profile (in x-z) extruded along y: base leg 80 x 40 x 6 mm, upright leg 6 x 40 x 50 mm.
    Concave, so collisions use two convex parts (collision.obj, one `o` each)."""
    folder = HERE / "l_bracket"
    folder.mkdir(exist_ok=True)
    L, W, T, H = 0.080, 0.040, 0.006, 0.050
    # origin at the bounding-box centre
    ox, oz = L / 2, H / 2
    prof = [(0, 0), (L, 0), (L, T), (T, T), (T, H), (0, H)]  # counter-clockwise in x-z
    prof = [(x - ox, z - oz) for x, z in prof]
    y0, y1 = -W / 2, W / 2
    polys = []
    # caps: split the L into two convex quads; winding so normals face -y and +y
    q1 = [prof[0], prof[1], prof[2], prof[3]]
    q2 = [prof[0], prof[3], prof[4], prof[5]]
    for q in (q1, q2):
        polys.append(([(x, y1, z) for x, z in q][::-1], [(0.5 + x / L, 0.5 + z / H) for x, z in q][::-1]))
        polys.append(([(x, y0, z) for x, z in q], [(0.5 + x / L, 0.5 + z / H) for x, z in q]))
    for i in range(len(prof)):
        (xa, za), (xb, zb) = prof[i], prof[(i + 1) % len(prof)]
        polys.append(([(xa, y1, za), (xb, y1, zb), (xb, y0, zb), (xa, y0, za)],  # outward normals
                      [(0, 0), (1, 0), (1, 1), (0, 1)]))
    write_obj(folder / "mesh.obj", polys, "l_bracket")
    # convex parts
    lines = ["# convex collision parts of l_bracket (one `o` per part)"]
    vi = 1
    for pname, (xa, xb, za, zb) in {"base": (0, L, 0, T), "upright": (0, T, T, H)}.items():
        lines.append(f"o {pname}")
        corners = [(x - ox, y, z - oz) for x in (xa, xb) for y in (y0, y1) for z in (za, zb)]
        for c in corners:
            lines.append("v {:.6f} {:.6f} {:.6f}".format(*c))
        # the 12 triangles of a box from its 8 corners (index = 4*ix + 2*iy + iz)
        tris = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
        for a, b, c in tris:
            lines.append(f"f {a + vi} {b + vi} {c + vi}")
        vi += 8
    (folder / "collision.obj").write_text("\n".join(lines) + "\n")
    # keypoints: outer corners of the profile at both ends, and the fold
    kp_names = ["base_tip_left", "base_tip_right", "fold_left", "fold_right", "top_left", "top_right"]
    kp = [[L - ox, y0, -oz], [L - ox, y1, -oz], [-ox, y0, -oz], [-ox, y1, -oz], [-ox, y0, H - oz], [-ox, y1, H - oz]]
    save(folder, {
        "schema": "binpick.object", "schema_version": 1, "name": "l_bracket", "unit": "m",
        "description": "Sheet-metal L-bracket (80 x 40 x 50 mm, 6 mm thick): a concave industrial part for CAD registration.",
        "mesh": "mesh.obj", "collision_mesh": "collision.obj", "color_rgb": [0.62, 0.64, 0.68],
        "mass_kg": 0.09, "friction": 0.4,
        "classes": [{"name": "l_bracket", "keypoints": {"names": kp_names, "points": kp,
                                                      "oks_sigmas": [OKS_SIGMA] * len(kp_names)},
                     "skeleton": [[1, 2], [1, 3], [2, 4], [3, 4], [3, 5], [4, 6], [5, 6]]}],
        # mirror y -> -y is not a proper rotation; the half turn about z swaps ends only with a mirror.
        # The half turn about the x axis is not a symmetry either (the upright leg moves), so none.
        "symmetry": {"discrete": []},
    })


if __name__ == "__main__":
    make_usb_pack()
    make_cuboid("soap", (0.094, 0.058, 0.032), 0.11, [0.95, 0.85, 0.55], "Soap box of paper 001, 94 x 58 x 32 mm (DOPE cuboid keypoints).")
    make_cuboid("calcium_tablet", (0.045, 0.045, 0.087), 0.12, [0.85, 0.9, 0.95], "Calcium tablet box of paper 001, 45 x 45 x 87 mm (DOPE cuboid keypoints).")
    make_cuboid("tissue", (0.135, 0.100, 0.070), 0.08, [0.95, 0.95, 0.98], "Tissue box of paper 001, 135 x 100 x 70 mm (DOPE cuboid keypoints).")
    make_l_bracket()
