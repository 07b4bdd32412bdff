#!/usr/bin/env python3
"""Generates relight's shipped example scenes (Wavefront OBJ + MTL + TOML job files).

Run from the repository root:

    python3 scenes/generate.py

It (re)writes, deterministically (same bytes on every run, standard library only):

    scenes/cornell/{cornell.obj, cornell.mtl, job.toml}
    scenes/convex_room/{room.obj, room.mtl, job.toml}
    scenes/paper/{room.obj, room.mtl, job.toml}
    scenes/two_rooms/{room.obj, room.mtl, job.toml}
    scenes/README.md

Conventions: metres, y up, one OBJ face = one patch (before `patch_size` splitting), face
normals (counter-clockwise order) point into rooms and out of blocks, `Kd` in [0, 1).
Every face is checked to be planar, convex and non-degenerate; coplanar faces are checked not
to overlap (no z-fighting); the closed rooms are checked to be watertight; the furniture boxes
are checked not to interpenetrate nor to touch the walls.
"""

import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))
EPS = 1e-9


# --------------------------------------------------------------------------------------------
# Small vector helpers
# --------------------------------------------------------------------------------------------

def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def length(a):
    return math.sqrt(dot(a, a))


def newell(pts):
    """Area-weighted normal of a polygon (length = 2 * area)."""
    n = (0.0, 0.0, 0.0)
    for i, p in enumerate(pts):
        q = pts[(i + 1) % len(pts)]
        n = add(n, cross(p, q))
    return n


def centroid(pts):
    c = (0.0, 0.0, 0.0)
    for p in pts:
        c = add(c, p)
    return scale(c, 1.0 / len(pts))


def polygon_area(pts):
    return 0.5 * length(newell(pts))


def fnum(x):
    """A float as a short decimal that always has a '.' (TOML float, OBJ coordinate)."""
    s = f"{x:.6f}".rstrip("0")
    if s.endswith("."):
        s += "0"
    if s in ("-0.0", "-0."):
        s = "0.0"
    return s


def fvec(v):
    return "[" + ", ".join(fnum(c) for c in v) + "]"


# --------------------------------------------------------------------------------------------
# Mesh
# --------------------------------------------------------------------------------------------

class Mesh:
    def __init__(self):
        self.vertices = []          # rounded (x, y, z)
        self.vertex_index = {}
        self.faces = []             # (group, material, [vertex indices])
        self.materials = {}         # name -> (r, g, b), in insertion order
        self.group = "default"

    def material(self, name, rgb):
        self.materials[name] = tuple(rgb)

    def vertex(self, p):
        key = tuple(round(c, 6) + 0.0 for c in p)
        if key not in self.vertex_index:
            self.vertex_index[key] = len(self.vertices)
            self.vertices.append(key)
        return self.vertex_index[key]

    def face(self, pts, material, toward=None, away=None):
        """Adds a polygon. Its normal is flipped if needed so that it points towards `toward`
        (a point inside a room) or away from `away` (the centre of a block)."""
        assert material in self.materials, material
        pts = [tuple(round(c, 6) + 0.0 for c in p) for p in pts]
        n = newell(pts)
        c = centroid(pts)
        if toward is not None and dot(n, sub(toward, c)) < 0:
            pts = [pts[0]] + pts[:0:-1]
        if away is not None and dot(n, sub(c, away)) < 0:
            pts = [pts[0]] + pts[:0:-1]
        self.faces.append((self.group, material, [self.vertex(p) for p in pts]))

    def face_points(self, f):
        return [self.vertices[i] for i in f[2]]

    # ---------------------------------------------------------------------------- statistics
    def total_area(self):
        return sum(polygon_area(self.face_points(f)) for f in self.faces)

    def mean_reflectance(self):
        """Area-weighted mean reflectance over all faces and the three channels."""
        num = 0.0
        den = 0.0
        for f in self.faces:
            a = polygon_area(self.face_points(f))
            num += a * sum(self.materials[f[1]]) / 3.0
            den += a
        return num / den

    def patch_count(self, patch_size):
        """Patches after splitting: a quad with first edge a and second edge b becomes
        ceil(a/s) x ceil(b/s) patches; a triangle with longest edge e becomes ceil(e/s)^2."""
        if patch_size is None:
            return len(self.faces)

        def cells(x):
            r = x / patch_size
            # Keep the count unambiguous for a renderer computing in f32.
            assert r < 0.999 or abs(r - round(r)) > 1e-3, f"edge {x} is a multiple of {patch_size}"
            return max(1, math.ceil(r))

        total = 0
        for f in self.faces:
            p = self.face_points(f)
            if len(p) == 4:
                total += cells(length(sub(p[1], p[0]))) * cells(length(sub(p[2], p[1])))
            elif len(p) == 3:
                e = max(length(sub(p[(i + 1) % 3], p[i])) for i in range(3))
                total += cells(e) ** 2
            else:
                raise ValueError("patch_count handles triangles and quads only")
        return total

    # -------------------------------------------------------------------------------- checks
    def check_faces(self):
        """Every face planar, convex, non-degenerate."""
        for f in self.faces:
            p = self.face_points(f)
            assert len(set(p)) == len(p), f"repeated vertex in {f}"
            n = newell(p)
            area2 = length(n)
            assert area2 > 1e-8, f"degenerate face {f}"
            nh = scale(n, 1.0 / area2)
            for q in p:
                assert abs(dot(nh, sub(q, p[0]))) < 1e-6, f"non-planar face {f[0]} {p}"
            for i in range(len(p)):
                a, b, c = p[i - 1], p[i], p[(i + 1) % len(p)]
                turn = dot(cross(sub(b, a), sub(c, b)), nh)
                assert turn > 1e-9, f"non-convex or collinear corner in {f[0]} {p}"

    def check_no_coplanar_overlap(self):
        """No two faces lie in the same plane and overlap with positive area (z-fighting)."""
        planes = {}
        for k, f in enumerate(self.faces):
            p = self.face_points(f)
            n = newell(p)
            nh = scale(n, 1.0 / length(n))
            axis = max(range(3), key=lambda i: abs(nh[i]))
            if nh[axis] < 0:
                nh = scale(nh, -1.0)
            d = dot(nh, p[0])
            key = (round(nh[0], 5) + 0.0, round(nh[1], 5) + 0.0, round(nh[2], 5) + 0.0,
                   round(d, 5) + 0.0)
            planes.setdefault(key, []).append((k, axis, p))
        for members in planes.values():
            for i in range(len(members)):
                for j in range(i + 1, len(members)):
                    ka, axis, pa = members[i]
                    kb, _, pb = members[j]
                    area = overlap_area(pa, pb, axis)
                    assert area < 1e-9, (
                        f"coplanar overlapping faces: {self.faces[ka][0]} and {self.faces[kb][0]}"
                        f" (area {area})")

    def check_watertight(self, groups):
        """The faces of `groups` form a closed surface: every edge is used exactly twice, once
        in each direction (consistent orientation)."""
        edges = {}
        for f in self.faces:
            if f[0] not in groups:
                continue
            v = f[2]
            for i in range(len(v)):
                e = (v[i], v[(i + 1) % len(v)])
                edges[e] = edges.get(e, 0) + 1
        for (a, b), count in edges.items():
            assert count == 1 and edges.get((b, a)) == 1, (
                f"open or inconsistent edge {self.vertices[a]} - {self.vertices[b]}")

    # -------------------------------------------------------------------------------- output
    def write(self, obj_path, mtl_name, header):
        lines = [f"# {h}" if h else "#" for h in header]
        lines.append(f"# {len(self.vertices)} vertices, {len(self.faces)} faces")
        lines.append(f"mtllib {mtl_name}")
        for v in self.vertices:
            lines.append("v " + " ".join(fnum(c) for c in v))
        group = None
        material = None
        for g, m, idx in self.faces:
            if g != group:
                lines.append(f"o {g}")
                lines.append(f"g {g}")
                group = g
                material = None
            if m != material:
                lines.append(f"usemtl {m}")
                material = m
            lines.append("f " + " ".join(str(i + 1) for i in idx))
        write_text(obj_path, "\n".join(lines) + "\n")

    def write_mtl(self, mtl_path, header):
        lines = [f"# {h}" if h else "#" for h in header]
        for name, rgb in self.materials.items():
            assert all(0.0 <= c < 1.0 for c in rgb), (name, rgb)
            lines.append("")
            lines.append(f"newmtl {name}")
            lines.append("Kd " + " ".join(f"{c:.6f}" for c in rgb))
        write_text(mtl_path, "\n".join(lines) + "\n")


def overlap_area(pa, pb, axis):
    """Area of the intersection of two coplanar convex polygons, projected along `axis`."""
    u, v = [i for i in range(3) if i != axis]

    def to2d(p):
        q = [(x[u], x[v]) for x in p]
        s = 0.0
        for i in range(len(q)):
            a, b = q[i], q[(i + 1) % len(q)]
            s += a[0] * b[1] - a[1] * b[0]
        return q if s > 0 else q[::-1]

    subject = to2d(pa)
    clip = to2d(pb)
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]

        def side(p):
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

        out = []
        for j in range(len(subject)):
            p, q = subject[j], subject[(j + 1) % len(subject)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        subject = out
        if len(subject) < 3:
            return 0.0
    s = 0.0
    for i in range(len(subject)):
        a, b = subject[i], subject[(i + 1) % len(subject)]
        s += a[0] * b[1] - a[1] * b[0]
    return abs(s) * 0.5


def write_text(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def job_toml(header, scene, method, paths, seed, patch_size, light, camera):
    lines = [f"# {h}" if h else "#" for h in header]
    lines.append(f'scene = "{scene}"')
    lines.append(f'method = "{method}"')
    lines.append(f"paths = {paths}")
    lines.append(f"seed = {seed}")
    if patch_size is not None:
        lines.append(f"patch_size = {fnum(patch_size)}")
    lines.append("")
    lines.append("[light]")
    lines.append(f"u = {fvec(light['u'])}")
    lines.append(f"v = {fvec(light['v'])}")
    lines.append(f"power = {fvec(light['power'])}")
    p = light["path"]
    lines.append(f"path = {{ from = {fvec(p['from'])}, to = {fvec(p['to'])}, frames = {p['frames']} }}")
    if camera is not None:
        lines.append("")
        lines.append("[camera]")
        lines.append(f"eye = {fvec(camera['eye'])}")
        lines.append(f"look_at = {fvec(camera['look_at'])}")
        lines.append(f"up = {fvec(camera['up'])}")
        lines.append(f"fov_y_deg = {fnum(camera['fov_y_deg'])}")
        lines.append(f"width = {camera['width']}")
        lines.append(f"height = {camera['height']}")
        lines.append(f'shading = "{camera["shading"]}"')
    return "\n".join(lines) + "\n"


def check_light(light, lo, hi, ceiling_y):
    """The emitter rectangle stays inside [lo, hi] (x and z) at every frame, 1 mm under the
    ceiling, and emits downwards."""
    n = cross(light["u"], light["v"])
    assert n[1] < 0 and abs(n[0]) < EPS and abs(n[2]) < EPS, "light must emit downwards"
    p = light["path"]
    for c in (p["from"], p["to"]):
        assert abs(c[1] - (ceiling_y - 0.001)) < 1e-9, "light 1 mm under the ceiling"
        for s in (-0.5, 0.5):
            for t in (-0.5, 0.5):
                q = add(c, add(scale(light["u"], s), scale(light["v"], t)))
                assert lo[0] < q[0] < hi[0] and lo[2] < q[2] < hi[2], f"emitter leaves the room: {q}"


# --------------------------------------------------------------------------------------------
# 1. Cornell box
# --------------------------------------------------------------------------------------------

# Cornell University Program of Computer Graphics, "Cornell Box Data"
# (https://www.graphics.cornell.edu/online/box/data.html), millimetres.
CORNELL_MM = {
    "floor": ("white", [[(552.8, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 559.2), (549.6, 0.0, 559.2)]]),
    "ceiling": ("white", [[(556.0, 548.8, 0.0), (556.0, 548.8, 559.2), (0.0, 548.8, 559.2), (0.0, 548.8, 0.0)]]),
    "back_wall": ("white", [[(549.6, 0.0, 559.2), (0.0, 0.0, 559.2), (0.0, 548.8, 559.2), (556.0, 548.8, 559.2)]]),
    "right_wall": ("green", [[(0.0, 0.0, 559.2), (0.0, 0.0, 0.0), (0.0, 548.8, 0.0), (0.0, 548.8, 559.2)]]),
    # The measured left wall quad is not planar (its 4th corner is 3.2 mm off the plane of the
    # other three), so it is written as the two triangles of its corners.
    "left_wall": ("red", [[(552.8, 0.0, 0.0), (549.6, 0.0, 559.2), (556.0, 548.8, 559.2)],
                          [(552.8, 0.0, 0.0), (556.0, 548.8, 559.2), (556.0, 548.8, 0.0)]]),
    "short_block": ("white", [
        [(130.0, 165.0, 65.0), (82.0, 165.0, 225.0), (240.0, 165.0, 272.0), (290.0, 165.0, 114.0)],
        [(290.0, 0.0, 114.0), (290.0, 165.0, 114.0), (240.0, 165.0, 272.0), (240.0, 0.0, 272.0)],
        [(130.0, 0.0, 65.0), (130.0, 165.0, 65.0), (290.0, 165.0, 114.0), (290.0, 0.0, 114.0)],
        [(82.0, 0.0, 225.0), (82.0, 165.0, 225.0), (130.0, 165.0, 65.0), (130.0, 0.0, 65.0)],
        [(240.0, 0.0, 272.0), (240.0, 165.0, 272.0), (82.0, 165.0, 225.0), (82.0, 0.0, 225.0)],
    ]),
    "tall_block": ("white", [
        [(423.0, 330.0, 247.0), (265.0, 330.0, 296.0), (314.0, 330.0, 456.0), (472.0, 330.0, 406.0)],
        [(423.0, 0.0, 247.0), (423.0, 330.0, 247.0), (472.0, 330.0, 406.0), (472.0, 0.0, 406.0)],
        [(472.0, 0.0, 406.0), (472.0, 330.0, 406.0), (314.0, 330.0, 456.0), (314.0, 0.0, 456.0)],
        [(314.0, 0.0, 456.0), (314.0, 330.0, 456.0), (265.0, 330.0, 296.0), (265.0, 0.0, 296.0)],
        [(265.0, 0.0, 296.0), (265.0, 330.0, 296.0), (423.0, 330.0, 247.0), (423.0, 0.0, 247.0)],
    ]),
}


def cornell():
    out = os.path.join(HERE, "cornell")
    m = Mesh()
    m.material("white", (0.73, 0.73, 0.73))
    m.material("red", (0.63, 0.065, 0.05))
    m.material("green", (0.14, 0.45, 0.09))
    room_centre = (0.278, 0.2744, 0.2796)
    for name, (mat, polys) in CORNELL_MM.items():
        m.group = name
        polys_m = [[tuple(c * 0.001 for c in p) for p in poly] for poly in polys]
        if name.endswith("block"):
            allp = [p for poly in polys_m for p in poly]
            bottom = [p for p in allp if p[1] == 0.0]
            top_y = max(p[1] for p in allp)
            c = centroid(bottom)
            block_centre = (c[0], top_y / 2, c[2])
            for poly in polys_m:
                m.face(poly, mat, away=block_centre)
        else:
            for poly in polys_m:
                m.face(poly, mat, toward=room_centre)
    m.check_faces()
    m.check_no_coplanar_overlap()

    patch_size = 0.04
    light = {
        "u": (0.13, 0.0, 0.0),
        "v": (0.0, 0.0, 0.105),
        "power": (12.0, 10.0, 7.0),
        # Left-front (red wall side, open front) to right-back; y = ceiling - 1 mm.
        "path": {"from": (0.42, 0.5478, 0.14), "to": (0.14, 0.5478, 0.42), "frames": 24},
    }
    check_light(light, (0.0, 0.0, 0.0), (0.5496, 0.5488, 0.5592), 0.5488)
    camera = {"eye": (0.278, 0.273, -0.8), "look_at": (0.278, 0.273, 0.0), "up": (0.0, 1.0, 0.0),
              "fov_y_deg": 39.3, "width": 256, "height": 256, "shading": "smooth"}

    header = ["Cornell box, from the Cornell University Program of Computer Graphics",
              "measurements (https://www.graphics.cornell.edu/online/box/data.html),",
              "converted from millimetres to metres. Open at the front (z = 0) like the",
              "original; the ceiling light opening is not modelled (the job's emitter sits",
              "1 mm under the ceiling). The non-planar measured left wall is two triangles.",
              "Generated by scenes/generate.py: do not edit, regenerate."]
    m.write(os.path.join(out, "cornell.obj"), "cornell.mtl", header)
    m.write_mtl(os.path.join(out, "cornell.mtl"), ["Cornell box materials (diffuse reflectance).",
                                                   "Generated by scenes/generate.py."])
    write_text(os.path.join(out, "job.toml"), job_toml(
        ["Cornell box: a warm 130 x 105 mm emitter moving across the ceiling in 24 frames.",
         "Generated by scenes/generate.py."],
        "cornell.obj", "reuse", 20000, 1, patch_size, light, camera))
    return {"name": "cornell", "faces": len(m.faces), "patches": m.patch_count(patch_size),
            "mean": m.mean_reflectance(), "area": m.total_area(), "patch_size": patch_size}


# --------------------------------------------------------------------------------------------
# 2. Convex room: unit cube, each wall a 10 x 10 grid of quads
# --------------------------------------------------------------------------------------------

def grid_wall(m, axis, coord, material, n, inside):
    """A wall of the unit cube perpendicular to `axis` at `coord`, as an n x n grid."""
    u, v = [i for i in range(3) if i != axis]
    for i in range(n):
        for j in range(n):
            quad = []
            for a, b in ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)):
                p = [0.0, 0.0, 0.0]
                p[axis] = coord
                p[u] = a / n
                p[v] = b / n
                quad.append(tuple(p))
            m.face(quad, material, toward=inside)


def convex_room():
    out = os.path.join(HERE, "convex_room")
    m = Mesh()
    m.material("floor", (0.5, 0.5, 0.5))
    m.material("ceiling", (0.7, 0.7, 0.7))
    m.material("wall_x0", (0.6, 0.4, 0.3))
    m.material("wall_x1", (0.3, 0.6, 0.4))
    m.material("wall_z0", (0.4, 0.3, 0.6))
    m.material("wall_z1", (0.6, 0.6, 0.6))
    inside = (0.5, 0.5, 0.5)
    walls = [("floor", 1, 0.0, "floor"), ("ceiling", 1, 1.0, "ceiling"),
             ("wall_x0", 0, 0.0, "wall_x0"), ("wall_x1", 0, 1.0, "wall_x1"),
             ("wall_z0", 2, 0.0, "wall_z0"), ("wall_z1", 2, 1.0, "wall_z1")]
    for group, axis, coord, mat in walls:
        m.group = group
        grid_wall(m, axis, coord, mat, 10, inside)
    m.check_faces()
    m.check_no_coplanar_overlap()
    m.check_watertight({w[0] for w in walls})
    assert len(m.faces) == 600

    light = {
        "u": (0.2, 0.0, 0.0),
        "v": (0.0, 0.0, 0.2),
        "power": (10.0, 10.0, 10.0),
        "path": {"from": (0.3, 0.95, 0.5), "to": (0.7, 0.95, 0.5), "frames": 8},
    }
    camera = {"eye": (0.92, 0.55, 0.92), "look_at": (0.25, 0.4, 0.2), "up": (0.0, 1.0, 0.0),
              "fov_y_deg": 75.0, "width": 128, "height": 128, "shading": "smooth"}
    header = ["Convex room: the closed unit cube [0,1]^3, each of its six walls a 10 x 10 grid",
              "of quads (600 patches, no further splitting). Generated by scenes/generate.py."]
    m.write(os.path.join(out, "room.obj"), "room.mtl", header)
    m.write_mtl(os.path.join(out, "room.mtl"), ["Convex room materials (diffuse reflectance).",
                                                "Generated by scenes/generate.py."])
    write_text(os.path.join(out, "job.toml"), job_toml(
        ["Convex room: a 0.2 x 0.2 m emitter 5 cm under the ceiling moving 0.4 m in 8 frames.",
         "Generated by scenes/generate.py."],
        "room.obj", "reuse", 20000, 1, None, light, camera))
    return {"name": "convex_room", "faces": len(m.faces), "patches": m.patch_count(None),
            "mean": m.mean_reflectance(), "area": m.total_area(), "patch_size": None}


# --------------------------------------------------------------------------------------------
# 3. Paper scene: a furnished 6 x 3 x 5 m room of axis-aligned boxes
# --------------------------------------------------------------------------------------------

ROOM = (6.0, 3.0, 5.0)
FACES = ("-x", "+x", "-y", "+y", "-z", "+z")


def box_faces(lo, hi):
    """The six faces of an axis-aligned box as (key, axis, coord, outward sign)."""
    out = []
    for key in FACES:
        axis = "xyz".index(key[1])
        sign = 1 if key[0] == "+" else -1
        out.append((key, axis, hi[axis] if sign > 0 else lo[axis], sign))
    return out


def rect_of(lo, hi, axis):
    u, v = [i for i in range(3) if i != axis]
    return (lo[u], hi[u], lo[v], hi[v])


def add_box(m, boxes, name, lo, hi, material, omit=()):
    """An axis-aligned box with outward normals; `omit` lists faces that lie flush against
    another surface (floor, another box) and are left out."""
    for o in omit:
        assert o in FACES, o
    boxes.append({"name": name, "lo": lo, "hi": hi, "omit": set(omit)})
    m.group = name
    centre = scale(add(lo, hi), 0.5)
    for key, axis, coord, sign in box_faces(lo, hi):
        if key in omit:
            continue
        u, v = [i for i in range(3) if i != axis]
        quad = []
        for a, b in ((lo[u], lo[v]), (hi[u], lo[v]), (hi[u], hi[v]), (lo[u], hi[v])):
            p = [0.0, 0.0, 0.0]
            p[axis] = coord
            p[u] = a
            p[v] = b
            quad.append(tuple(p))
        m.face(quad, material, away=centre)


def check_boxes(boxes, gap=0.003):
    """Boxes do not interpenetrate, stay at least `gap` from the walls and ceiling (they may
    rest on the floor), and each omitted face is covered by a face of a touching box or by the
    floor."""
    for b in boxes:
        lo, hi = b["lo"], b["hi"]
        for i in range(3):
            assert hi[i] - lo[i] > 1e-6, b["name"]
            assert hi[i] <= ROOM[i] - gap + 1e-9, f"{b['name']} touches the wall/ceiling"
            if i != 1:
                assert lo[i] >= gap - 1e-9, f"{b['name']} touches a wall"
        assert lo[1] >= 0.0, b["name"]
        if lo[1] == 0.0:
            assert "-y" in b["omit"], f"{b['name']} rests on the floor: omit its bottom"
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            overlap = all(min(a["hi"][k], b["hi"][k]) - max(a["lo"][k], b["lo"][k]) > 1e-9
                          for k in range(3))
            assert not overlap, f"boxes {a['name']} and {b['name']} interpenetrate"
    # Omitted faces must be covered (within one rectangle) by an emitted opposite face.
    # (axis, outward sign, coordinate, rectangle); the floor faces up (+y).
    emitted = [(1, 1, 0.0, (0.0, ROOM[0], 0.0, ROOM[2]))]
    for b in boxes:
        for key, axis, coord, sign in box_faces(b["lo"], b["hi"]):
            if key not in b["omit"]:
                emitted.append((axis, sign, coord, rect_of(b["lo"], b["hi"], axis)))
    for b in boxes:
        for key, axis, coord, sign in box_faces(b["lo"], b["hi"]):
            if key not in b["omit"]:
                continue
            r = rect_of(b["lo"], b["hi"], axis)
            covered = any(
                e[0] == axis and e[1] == -sign and abs(e[2] - coord) < 1e-9
                and e[3][0] <= r[0] + 1e-9 and r[1] <= e[3][1] + 1e-9
                and e[3][2] <= r[2] + 1e-9 and r[3] <= e[3][3] + 1e-9
                for e in emitted)
            assert covered, f"omitted face {key} of {b['name']} is not flush against a surface"


def paper_geometry(m, boxes):
    X, Y, Z = ROOM
    inside = (X / 2, Y / 2, Z / 2)
    # Room shell: six single quads meeting at shared edges, normals inward.
    shell = [
        ("floor", "floor", [(0, 0, 0), (X, 0, 0), (X, 0, Z), (0, 0, Z)]),
        ("ceiling", "ceiling", [(0, Y, 0), (X, Y, 0), (X, Y, Z), (0, Y, Z)]),
        ("wall_front", "wall", [(0, 0, 0), (X, 0, 0), (X, Y, 0), (0, Y, 0)]),
        ("wall_back", "wall", [(0, 0, Z), (X, 0, Z), (X, Y, Z), (0, Y, Z)]),
        ("wall_left", "wall", [(0, 0, 0), (0, 0, Z), (0, Y, Z), (0, Y, 0)]),
        ("wall_right", "wall_accent", [(X, 0, 0), (X, 0, Z), (X, Y, Z), (X, Y, 0)]),
    ]
    for group, mat, quad in shell:
        m.group = group
        m.face([tuple(float(c) for c in p) for p in quad], mat, toward=inside)

    def box(name, lo, hi, mat, omit=()):
        add_box(m, boxes, name, lo, hi, mat, omit)

    floor = ("-y",)
    # Dining table under the light: top 1.6 x 0.9 m at 0.72..0.76 m, four 6 cm legs.
    tx0, tx1, tz0, tz1 = 2.2, 3.8, 2.05, 2.95
    box("table_top", (tx0, 0.72, tz0), (tx1, 0.76, tz1), "wood")
    for i, (lx, lz) in enumerate([(tx0 + 0.05, tz0 + 0.05), (tx1 - 0.11, tz0 + 0.05),
                                  (tx0 + 0.05, tz1 - 0.11), (tx1 - 0.11, tz1 - 0.11)]):
        box(f"table_leg_{i + 1}", (lx, 0.0, lz), (lx + 0.06, 0.72, lz + 0.06), "wood", ("-y", "+y"))
    # Things on the table.
    box("table_book", (2.5, 0.76, 2.3), (2.8, 0.80, 2.52), "book_red", floor)
    box("table_vase", (3.3, 0.76, 2.45), (3.4, 1.06, 2.55), "ceramic", floor)

    # Two chairs facing the table: seat 0.44 x 0.44 at 0.43..0.47, backrest on the far edge.
    def chair(name, x0, z0, back_at_low_z):
        x1, z1 = x0 + 0.44, z0 + 0.44
        box(f"{name}_seat", (x0, 0.43, z0), (x1, 0.47, z1), "chair")
        for i, (lx, lz) in enumerate([(x0 + 0.02, z0 + 0.02), (x1 - 0.06, z0 + 0.02),
                                      (x0 + 0.02, z1 - 0.06), (x1 - 0.06, z1 - 0.06)]):
            box(f"{name}_leg_{i + 1}", (lx, 0.0, lz), (lx + 0.04, 0.43, lz + 0.04), "chair",
                ("-y", "+y"))
        if back_at_low_z:
            box(f"{name}_back", (x0, 0.47, z0), (x1, 0.95, z0 + 0.04), "chair", ("-y",))
        else:
            box(f"{name}_back", (x0, 0.47, z1 - 0.04), (x1, 0.95, z1), "chair", ("-y",))

    chair("chair_front", 2.78, 1.45, True)
    chair("chair_back", 2.78, 3.11, False)

    # Cabinet against the back wall (5 mm gap).
    box("cabinet", (0.6, 0.0, 4.545), (1.6, 1.9, 4.995), "cabinet", floor)
    # Bookshelf against the back wall (5 mm gap): two side panels and five shelves between them.
    sx0, sx1, sz0, sz1, sh = 2.0, 3.2, 4.645, 4.995, 2.2
    box("shelf_side_1", (sx0, 0.0, sz0), (sx0 + 0.02, sh, sz1), "shelf", floor)
    box("shelf_side_2", (sx1 - 0.02, 0.0, sz0), (sx1, sh, sz1), "shelf", floor)
    shelf_ys = [0.0, 0.55, 1.1, 1.65, sh - 0.02]
    for i, y in enumerate(shelf_ys):
        omit = ("-x", "+x") + (("-y",) if y == 0.0 else ())
        box(f"shelf_board_{i + 1}", (sx0 + 0.02, y, sz0), (sx1 - 0.02, y + 0.02, sz1), "shelf", omit)
    books = [  # (shelf index, x0, x1, height, depth, material)
        (0, 2.05, 2.25, 0.30, 0.25, "book_blue"),
        (0, 2.30, 2.38, 0.27, 0.22, "book_red"),
        (1, 2.10, 2.50, 0.24, 0.24, "book_green"),
        (1, 2.70, 2.80, 0.30, 0.22, "book_yellow"),
        (2, 2.40, 2.75, 0.28, 0.25, "book_red"),
        (3, 2.05, 2.20, 0.22, 0.20, "book_yellow"),
        (3, 2.85, 3.15, 0.32, 0.25, "book_blue"),
    ]
    for i, (s, x0, x1, h, d, mat) in enumerate(books):
        y = shelf_ys[s] + 0.02
        box(f"book_{i + 1}", (x0, y, 4.70), (x1, y + h, 4.70 + d), mat, floor)

    # Bed in the back-right corner: base, headboard against the back wall, pillow.
    bx0, bx1 = 4.595, 5.995
    box("bed_headboard", (bx0, 0.0, 4.935), (bx1, 1.0, 4.995), "bed_frame", floor)
    box("bed_base", (bx0, 0.0, 2.935), (bx1, 0.45, 4.935), "bed", ("-y", "+z"))
    box("bed_pillow", (4.8, 0.45, 4.45), (5.8, 0.57, 4.85), "pillow", floor)
    box("bed_blanket", (bx0 + 0.06, 0.45, 3.0), (bx1 - 0.06, 0.5, 4.2), "blanket", floor)

    # Sofa against the right wall, front part of the room: base, backrest, two armrests.
    fx0, fx1, fz0, fz1 = 5.095, 5.995, 0.4, 2.2
    box("sofa_base", (fx0, 0.0, fz0), (fx1, 0.42, fz1), "sofa", floor)
    box("sofa_back", (fx1 - 0.2, 0.42, fz0), (fx1, 0.85, fz1), "sofa", ("-y",))
    box("sofa_arm_1", (fx0, 0.42, fz0), (fx1 - 0.2, 0.62, fz0 + 0.18), "sofa", ("-y", "+x"))
    box("sofa_arm_2", (fx0, 0.42, fz1 - 0.18), (fx1 - 0.2, 0.62, fz1), "sofa", ("-y", "+x"))
    # Low coffee table (solid block) and rug in front of the sofa.
    box("rug", (3.9, 0.0, 0.6), (4.9, 0.01, 2.0), "rug", floor)
    box("coffee_table", (4.2, 0.01, 1.0), (4.7, 0.41, 1.6), "wood", floor)


PAPER_BASE_COLOURS = {
    "floor": (0.80, 0.70, 0.55),
    "ceiling": (0.93, 0.93, 0.93),
    "wall": (0.86, 0.85, 0.82),
    "wall_accent": (0.84, 0.86, 0.90),
    "wood": (0.75, 0.60, 0.42),
    "chair": (0.62, 0.72, 0.80),
    "cabinet": (0.88, 0.86, 0.80),
    "shelf": (0.78, 0.66, 0.50),
    "ceramic": (0.90, 0.88, 0.84),
    "book_red": (0.80, 0.40, 0.35),
    "book_blue": (0.40, 0.55, 0.85),
    "book_green": (0.50, 0.78, 0.45),
    "book_yellow": (0.90, 0.82, 0.40),
    "bed": (0.86, 0.86, 0.90),
    "bed_frame": (0.70, 0.55, 0.40),
    "pillow": (0.92, 0.92, 0.92),
    "blanket": (0.70, 0.78, 0.88),
    "sofa": (0.60, 0.75, 0.65),
    "rug": (0.82, 0.55, 0.48),
}
PAPER_MEAN = 0.80


def paper():
    out = os.path.join(HERE, "paper")
    # First pass with the base colours to get the areas; then scale every Kd by one factor
    # so that the area-weighted mean reflectance is exactly PAPER_MEAN.
    base = Mesh()
    for name, rgb in PAPER_BASE_COLOURS.items():
        base.material(name, rgb)
    paper_geometry(base, [])
    k = PAPER_MEAN / base.mean_reflectance()

    m = Mesh()
    for name, rgb in PAPER_BASE_COLOURS.items():
        m.material(name, tuple(round(c * k, 6) for c in rgb))
        assert all(c < 0.95 for c in m.materials[name]), (name, m.materials[name])
    boxes = []
    paper_geometry(m, boxes)
    m.check_faces()
    m.check_no_coplanar_overlap()
    m.check_watertight({"floor", "ceiling", "wall_front", "wall_back", "wall_left", "wall_right"})
    check_boxes(boxes)
    mean = m.mean_reflectance()
    assert abs(mean - PAPER_MEAN) < 1e-5, mean

    patch_size = 0.13
    light = {
        "u": (0.4, 0.0, 0.0),
        "v": (0.0, 0.0, 0.4),
        "power": (100.0, 100.0, 100.0),
        # 30 positions 1 cm apart (0.29 m in total), 1 mm under the ceiling, above the table.
        "path": {"from": (2.8, 2.999, 2.5), "to": (3.09, 2.999, 2.5), "frames": 30},
    }
    check_light(light, (0.0, 0.0, 0.0), ROOM, ROOM[1])
    camera = {"eye": (0.5, 1.7, 0.4), "look_at": (3.6, 0.6, 3.0), "up": (0.0, 1.0, 0.0),
              "fov_y_deg": 55.0, "width": 256, "height": 192, "shading": "smooth"}
    header = ["Paper test scene: a closed 6 x 3 x 5 m room furnished with axis-aligned boxes",
              f"({len(boxes)} boxes: table, two chairs, cabinet, bookshelf with books, bed, sofa,",
              "coffee table, rug). Bottom faces of boxes resting on the floor or on another box,",
              "and faces flush against another box, are omitted.",
              "Generated by scenes/generate.py: do not edit, regenerate."]
    m.write(os.path.join(out, "room.obj"), "room.mtl", header)
    m.write_mtl(os.path.join(out, "room.mtl"), [
        f"Paper scene materials: base colours scaled by {k:.6f} so that the area-weighted",
        f"mean reflectance of all surfaces is {PAPER_MEAN:.2f} (mean path length 5).",
        "Generated by scenes/generate.py."])
    write_text(os.path.join(out, "job.toml"), job_toml(
        ["Paper test scene: a 0.4 x 0.4 m emitter 1 mm under the ceiling at 30 heavily",
         "overlapping positions 1 cm apart. Generated by scenes/generate.py."],
        "room.obj", "reuse", 50000, 1, patch_size, light, camera))
    return {"name": "paper", "faces": len(m.faces), "patches": m.patch_count(patch_size),
            "mean": mean, "area": m.total_area(), "patch_size": patch_size, "boxes": len(boxes)}


# --------------------------------------------------------------------------------------------
# 4. Two rooms with one-face-thick interior surfaces
# --------------------------------------------------------------------------------------------

TWO_ROOMS = (8.0, 2.5, 3.0)     # both rooms together: x in [0, 8] (the wall at x = 4), y up, z
DOOR = (1.0, 2.0, 2.1)          # the doorway: z from, z to, height


def two_rooms():
    """Two 4 x 2.5 x 3 m rooms side by side sharing a single-face wall (x = 4, front towards
    the second room) with a doorway, and a single-quad table top in the first room: surfaces one
    face thick, lit from both sides as the light walks from one room into the next."""
    out = os.path.join(HERE, "two_rooms")
    m = Mesh()
    m.material("plaster", (0.7, 0.7, 0.68))
    m.material("floor", (0.45, 0.38, 0.3))
    m.material("wood", (0.55, 0.4, 0.25))
    (w, h, d), half = TWO_ROOMS, TWO_ROOMS[0] / 2
    for room, (x0, x1) in (("a", (0.0, half)), ("b", (half, w))):
        centre = ((x0 + x1) / 2, h / 2, d / 2)
        m.group = f"room_{room}"
        corners = [(x0, 0.0, 0.0), (x1, 0.0, 0.0), (x1, 0.0, d), (x0, 0.0, d)]
        m.face(corners, "floor", toward=centre)
        m.face([(x, h, z) for x, _, z in corners], "plaster", toward=centre)
        m.face([(x0, 0.0, 0.0), (x1, 0.0, 0.0), (x1, h, 0.0), (x0, h, 0.0)], "plaster", toward=centre)
        m.face([(x0, 0.0, d), (x1, 0.0, d), (x1, h, d), (x0, h, d)], "plaster", toward=centre)
        end = x0 if room == "a" else x1
        m.face([(end, 0.0, 0.0), (end, h, 0.0), (end, h, d), (end, 0.0, d)], "plaster", toward=centre)
    m.group = "partition"
    (z0, z1, top), room_b = DOOR, (half + 1.0, h / 2, d / 2)
    for za, zb, ya, yb in ((0.0, z0, 0.0, h), (z1, d, 0.0, h), (z0, z1, top, h)):
        m.face([(half, ya, za), (half, yb, za), (half, yb, zb), (half, ya, zb)], "plaster", toward=room_b)
    m.group = "table_top"
    table = [(1.2, 0.75, 0.9), (2.6, 0.75, 0.9), (2.6, 0.75, 2.1), (1.2, 0.75, 2.1)]
    m.face(table, "wood", toward=(1.9, 2.0, 1.5))
    m.check_faces()
    m.check_no_coplanar_overlap()
    m.check_watertight({"room_a", "room_b"})
    mean = m.mean_reflectance()

    patch_size = 0.26
    light = {
        "u": (0.3, 0.0, 0.0),
        "v": (0.0, 0.0, 0.3),
        "power": (60.0, 60.0, 60.0),
        # Through the doorway's middle, 10 cm under its lintel, from one room into the next.
        "path": {"from": (1.9, 2.0, 1.5), "to": (6.1, 2.0, 1.5), "frames": 24},
    }
    n = cross(light["u"], light["v"])
    assert n[1] < 0, "light must emit downwards"
    lo, hi = light["path"]["from"], light["path"]["to"]
    assert lo[1] + 0.0 < top and z0 < lo[2] - 0.15 and lo[2] + 0.15 < z1, "the emitter passes through the doorway"
    assert 0.15 < lo[0] and hi[0] < w - 0.15, "the emitter stays in the rooms"
    camera = {"eye": (7.7, 1.6, 2.8), "look_at": (4.0, 1.0, 1.4), "up": (0.0, 1.0, 0.0),
              "fov_y_deg": 60.0, "width": 192, "height": 144, "shading": "smooth"}
    header = ["Two rooms of 4 x 2.5 x 3 m side by side, sharing a wall drawn as single faces (x = 4,",
              "front towards the second room) with a 1 x 2.1 m doorway, and a single-quad table top",
              "(0.75 m high, no legs) in the first room: surfaces one face thick, as architectural",
              "models draw them. Generated by scenes/generate.py: do not edit, regenerate."]
    m.write(os.path.join(out, "room.obj"), "room.mtl", header)
    m.write_mtl(os.path.join(out, "room.mtl"), ["Two rooms materials (diffuse reflectance).",
                                                "Generated by scenes/generate.py."])
    job = job_toml(
        ["Two rooms: a 0.3 x 0.3 m emitter walks through the doorway from the first room into",
         "the second in 24 frames; each side of every face has its own radiosity (sides), seen",
         "from the second room. Generated by scenes/generate.py."],
        "room.obj", "reuse", 20000, 1, patch_size, light, camera)
    job = job.replace("patch_size = 0.26\n", 'patch_size = 0.26\nsides = "split"\nreuse_window = 4\n')
    write_text(os.path.join(out, "job.toml"), job)
    return {"name": "two_rooms", "faces": len(m.faces), "patches": m.patch_count(patch_size),
            "mean": mean, "area": m.total_area(), "patch_size": patch_size}


# --------------------------------------------------------------------------------------------
# README
# --------------------------------------------------------------------------------------------

def readme(c, r, p, t):
    text = f"""# Example scenes

All files here are generated: regenerate with `python3 scenes/generate.py` (run from the
repository root; standard library only, deterministic). Units are metres, y is up; each OBJ
face is one patch before `patch_size` splitting; normals point into rooms and out of blocks.
Patch counts after splitting use the rule: a quad with first edge a and second edge b becomes
ceil(a/s) x ceil(b/s) patches, a triangle with longest edge e becomes ceil(e/s)^2.

**cornell/**: the Cornell box, open at the front, with its short and tall blocks. The geometry
is the public Cornell University Program of Computer Graphics measurement data
(<https://www.graphics.cornell.edu/online/box/data.html>) converted from millimetres to metres.
The ceiling is one quad (the light opening is not modelled); the measured left (red) wall is not
planar (3.2 mm), so it is written as two triangles. {c['faces']} faces, {c['patches']} patches
with `patch_size = {fnum(c['patch_size'])}`; area-weighted mean reflectance {c['mean']:.3f}. The
job moves a warm 130 x 105 mm emitter 1 mm under the ceiling from the left-front to the
right-back in 24 frames, seen from the standard Cornell camera.

**convex_room/**: a closed unit cube [0,1]^3 whose six walls are each a 10 x 10 grid of quads
in the OBJ: {r['patches']} patches, no further splitting. Synthetic geometry (no external
source), meant for tests: every wall sees every other, nothing is occluded. Each wall has its
own reflectance; area-weighted mean reflectance {r['mean']:.3f}. The job moves a 0.2 x 0.2 m
emitter at y = 0.95 from x = 0.3 to x = 0.7 in 8 frames.

**paper/**: a furnished closed room of 6 x 3 x 5 m like the paper's test scene, built from
{p['boxes']} axis-aligned boxes (a table with four legs and two objects on it, two chairs, a
cabinet, a bookshelf with books, a bed, a sofa, a coffee table and a rug). Synthetic geometry
(no external source). {p['faces']} faces, {p['patches']} patches with
`patch_size = {fnum(p['patch_size'])}`. The reflectances are scaled so that the area-weighted
mean reflectance is {p['mean']:.3f} (mean path length 1/(1-0.8) = 5); no channel reaches
0.95. The job places a 0.4 x 0.4 m emitter 1 mm under the ceiling at 30 heavily overlapping
positions 1 cm apart.

**two_rooms/**: two rooms of 4 x 2.5 x 3 m side by side whose shared wall is drawn as single
faces (no thickness, as most architectural models draw interior walls) with a 1 x 2.1 m
doorway, and a single-quad table top in the first room. Synthetic geometry (no external
source). {t['faces']} faces, {t['patches']} patches with `patch_size = {fnum(t['patch_size'])}`
({2 * t['patches']} rows: the job asks for `sides = "split"`, each side of a face its own
radiosity); area-weighted mean reflectance {t['mean']:.3f}. The job walks a 0.3 x 0.3 m emitter
through the doorway from the first room into the second in 24 frames (windowed reuse, W = 4),
seen from the second room: the wall's side there stays dark while the light is next door.

**rooms_in_a_row/** (its own generator, `rooms_in_a_row/generate.py`): eight rooms of
1.2 x 1 x 1 m in a row, joined by 0.3 x 0.7 m doorways through walls 0.2 m thick that alternate
between the two sides of the row, so no straight line passes two doorways. A 0.1 m emitter walks
through all of them in 64 frames: each position sees its own room and little else, so full
reuse casts 63 shadow rays per path for about 8 useful positions, and loses to classical;
windows and `reuse_window = "auto"` win (`docs/qmc.md`, part 3; `study.toml`).
"""
    write_text(os.path.join(HERE, "README.md"), text)


def main():
    results = [cornell(), convex_room(), paper(), two_rooms()]
    for s in results:
        ps = "none" if s["patch_size"] is None else fnum(s["patch_size"])
        print(f"{s['name']:12s} faces {s['faces']:5d}  patch_size {ps:5s}  patches {s['patches']:6d}"
              f"  area {s['area']:8.3f} m^2  area-weighted mean reflectance {s['mean']:.4f}")
    readme(*results)


if __name__ == "__main__":
    main()
