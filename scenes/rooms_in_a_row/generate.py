#!/usr/bin/env python3
"""Rooms in a row: where full path reuse loses (issue #26 part 3).

    python3 scenes/rooms_in_a_row/generate.py

(Re)writes, deterministically, `room.obj`, `room.mtl`, `job.toml` and `study.toml` next to
this file. Eight rooms of 1.2 x 1.0 x 1.0 m in a row along x, joined by doorways (0.3 m wide,
0.7 m high) through walls 0.2 m thick; the doorways alternate between the two sides of the row
(z = 0.1-0.4, then 0.6-0.9), so no straight line passes two of them: a position in one room
sees at most the doorway's strip of the next room and nothing of the rooms beyond. A 0.1 m
emitter facing down walks at 0.55 m through the rooms and their doorways (64 frames, 8 per
room). For a point in a room, only the positions in that room (and those in the doorways) have
a density there: full reuse casts n - 1 shadow rays per hit for a mixture of about n / 8
useful positions. Thick walls, so the single-face side rule (sides = "split") plays no part.

Conventions as scenes/generate.py: metres, y up, one OBJ face = one patch before
`patch_size`, counter-clockwise faces whose normals point into the rooms.
"""

import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))

ROOMS, LENGTH, HEIGHT, DEPTH, WALL = 8, 1.2, 1.0, 1.0, 0.2
DOOR_WIDTH, DOOR_HEIGHT = 0.3, 0.7
DOOR_Z = [0.1, 0.6]  # the doorway's low z, alternating wall by wall
LIGHT_Y, FRAMES = 0.55, 64


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def fnum(x):
    s = f"{x:.6f}".rstrip("0")
    return s + "0" if s.endswith(".") else s


class Mesh:
    def __init__(self):
        self.vertices, self.faces = [], []

    def rect(self, corner, e1, e2, normal, material):
        """The rectangle corner + [0,1] e1 + [0,1] e2, wound so that its normal is `normal`."""
        a = corner
        b = tuple(c + d for c, d in zip(corner, e1))
        c = tuple(x + y + z for x, y, z in zip(corner, e1, e2))
        d = tuple(c_ + d_ for c_, d_ in zip(corner, e2))
        quad = [a, b, c, d]
        n = cross(sub(b, a), sub(d, a))
        assert abs(dot(n, n)) > 1e-12, "degenerate face"
        if dot(n, normal) < 0:
            quad.reverse()
        start = len(self.vertices) + 1
        self.vertices.extend(quad)
        self.faces.append((material, [start, start + 1, start + 2, start + 3]))


def room_x(r):
    """The room's interior along x."""
    x0 = r * (LENGTH + WALL)
    return x0, x0 + LENGTH


def build():
    m = Mesh()
    end = room_x(ROOMS - 1)[1]
    for r in range(ROOMS):
        x0, x1 = room_x(r)
        m.rect((x0, 0, 0), (LENGTH, 0, 0), (0, 0, DEPTH), (0, 1, 0), "floor")
        m.rect((x0, HEIGHT, 0), (LENGTH, 0, 0), (0, 0, DEPTH), (0, -1, 0), "ceiling")
        m.rect((x0, 0, 0), (LENGTH, 0, 0), (0, HEIGHT, 0), (0, 0, 1), "wall")
        m.rect((x0, 0, DEPTH), (LENGTH, 0, 0), (0, HEIGHT, 0), (0, 0, -1), "wall")
    m.rect((0, 0, 0), (0, HEIGHT, 0), (0, 0, DEPTH), (1, 0, 0), "wall")
    m.rect((end, 0, 0), (0, HEIGHT, 0), (0, 0, DEPTH), (-1, 0, 0), "wall")
    for k in range(ROOMS - 1):
        a = room_x(k)[1]
        z0 = DOOR_Z[k % 2]
        z1 = z0 + DOOR_WIDTH
        for x, facing in ((a, -1), (a + WALL, 1)):
            normal = (facing, 0, 0)
            m.rect((x, 0, 0), (0, HEIGHT, 0), (0, 0, z0), normal, "wall")
            m.rect((x, 0, z1), (0, HEIGHT, 0), (0, 0, DEPTH - z1), normal, "wall")
            m.rect((x, DOOR_HEIGHT, z0), (0, HEIGHT - DOOR_HEIGHT, 0), (0, 0, DOOR_WIDTH), normal, "wall")
        m.rect((a, 0, z0), (WALL, 0, 0), (0, 0, DOOR_WIDTH), (0, 1, 0), "floor")
        m.rect((a, DOOR_HEIGHT, z0), (WALL, 0, 0), (0, 0, DOOR_WIDTH), (0, -1, 0), "wall")
        m.rect((a, 0, z0), (WALL, 0, 0), (0, DOOR_HEIGHT, 0), (0, 0, 1), "wall")
        m.rect((a, 0, z1), (WALL, 0, 0), (0, DOOR_HEIGHT, 0), (0, 0, -1), "wall")
    return m


def light_positions():
    """FRAMES points evenly spaced by arc length along the walk: the first room's far end, each
    doorway's middle and each room's centre on the way, the last room's far end."""
    points = [(room_x(0)[0] + 0.3, LIGHT_Y, 0.5)]
    for k in range(ROOMS - 1):
        a = room_x(k)[1]
        z = DOOR_Z[k % 2] + DOOR_WIDTH / 2
        points += [(a - 0.15, LIGHT_Y, z), (a + WALL / 2, LIGHT_Y, z), (a + WALL + 0.15, LIGHT_Y, z)]
        if k + 1 < ROOMS - 1:
            points.append((sum(room_x(k + 1)) / 2, LIGHT_Y, 0.5))
    points.append((room_x(ROOMS - 1)[1] - 0.3, LIGHT_Y, 0.5))
    lengths = [math.dist(p, q) for p, q in zip(points, points[1:])]
    total = sum(lengths)
    out = []
    for f in range(FRAMES):
        s = total * f / (FRAMES - 1)
        for (p, q), d in zip(zip(points, points[1:]), lengths):
            if s <= d or (p, q) == (points[-2], points[-1]):
                t = min(s / d, 1.0)
                out.append(tuple(a + (b - a) * t for a, b in zip(p, q)))
                break
            s -= d
    return out


def write(name, text):
    with open(os.path.join(HERE, name), "w", newline="\n") as f:
        f.write(text)


def main():
    m = build()
    obj = ["# Rooms in a row (scenes/rooms_in_a_row/generate.py)", "mtllib room.mtl"]
    obj += [f"v {fnum(x)} {fnum(y)} {fnum(z)}" for x, y, z in m.vertices]
    current = None
    for material, face in m.faces:
        if material != current:
            obj.append(f"usemtl {material}")
            current = material
        obj.append("f " + " ".join(map(str, face)))
    write("room.obj", "\n".join(obj) + "\n")
    write("room.mtl", "newmtl floor\nKd 0.45 0.4 0.35\n\nnewmtl wall\nKd 0.6 0.6 0.6\n\nnewmtl ceiling\nKd 0.7 0.7 0.7\n")
    positions = ", ".join(f"[{fnum(x)}, {fnum(y)}, {fnum(z)}]" for x, y, z in light_positions())
    write("study.toml", """# relight study scenes/rooms_in_a_row/study.toml --out docs/results/rooms_in_a_row
# Where full reuse loses (docs/qmc.md, part 3): classical, full reuse, windows and auto at equal
# time on the job's light (chart 7), and full reuse and auto against how far the light walks
# (the first share of its walk: chart 4, where reuse stops paying). Generated by generate.py.
job = "job.toml"
reference = "converged"
reference_method = "classical"
reference_paths = 40000
reference_runs = 4
paths = [2000]
seeds = [1, 2, 3]
frames = []
windows = [1, 2, 4, 8, 16]
spreads = [0.125, 0.25, 0.5, 1.0]
spread_mode = "along"
clock = "cpu"
""")
    write("job.toml", f"""# Rooms in a row: a 0.1 m emitter walks through eight rooms joined by staggered doorways in
# {FRAMES} frames; full reuse loses here (docs/qmc.md, part 3). Generated by
# scenes/rooms_in_a_row/generate.py.
scene = "room.obj"
method = "reuse"
paths = 2000
seed = 1
patch_size = 0.2

[light]
u = [0.1, 0.0, 0.0]
v = [0.0, 0.0, 0.1]
power = [5.0, 5.0, 5.0]
positions = [{positions}]
""")


if __name__ == "__main__":
    main()
