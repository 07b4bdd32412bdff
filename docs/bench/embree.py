#!/usr/bin/env python3
"""Traces the rays `relight bench` wrote through bare Embree (the PyPI package embreex), one
thread, and prints rays/s as JSON: the reference point for relight's ray engine.

    python3 docs/bench/embree.py DIR        (DIR holds triangles.f32, rays.f32, segments.f32)
"""
import json, sys, time
import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

d = sys.argv[1]
tris = np.fromfile(f"{d}/triangles.f32", dtype="<f4").reshape(-1, 3, 3)
rays = np.fromfile(f"{d}/rays.f32", dtype="<f4").reshape(-1, 6)
segs = np.fromfile(f"{d}/segments.f32", dtype="<f4").reshape(-1, 6)
scene = rtcs.EmbreeScene()
TriangleMesh(scene, tris)
eps = 2e-4  # the same back-off relight uses (rays start behind their origin, tmin = back-off)
origins, directions = rays[:, :3].copy(), rays[:, 3:].copy()
seg_o = segs[:, :3]
seg_d = segs[:, 3:] - seg_o
length = np.linalg.norm(seg_d, axis=1)
seg_d = (seg_d / length[:, None]).astype(np.float32)

def best(f, rays=len(origins)):
    times = []
    for _ in range(3):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return rays / min(times), out

# Nearest hit: origins nudged off the surface along the direction (Embree has no plane filter).
o = (origins + directions * eps).astype(np.float32)
near_rate, ids = best(lambda: scene.run(o, directions, query="INTERSECT"))
so = (seg_o + seg_d * eps).astype(np.float32)
far = (length - 2 * eps).astype(np.float32)
occ_rate, occ = best(lambda: scene.run(so, seg_d, query="OCCLUDED", dists=far))
# The walks' own nearest-hit rays (relight bench's walk_rays.f32), nudged the same way.
walk = np.fromfile(f"{d}/walk_rays.f32", dtype="<f4").reshape(-1, 6)
walk_d = walk[:, 3:].copy()
walk_o = (walk[:, :3] + walk_d * eps).astype(np.float32)
walk_rate, _ = best(lambda: scene.run(walk_o, walk_d, query="INTERSECT"), len(walk))
print(json.dumps({"triangles": len(tris), "rays": len(origins), "walk_nearest_rays_per_second": walk_rate,
                  "nearest_rays_per_second": near_rate,
                  "occlusion_rays_per_second": occ_rate, "nearest_hits": int((np.asarray(ids) >= 0).sum()),
                  "occluded": int((np.asarray(occ) >= 0).sum() if np.asarray(occ).dtype != bool else np.asarray(occ).sum())}))
