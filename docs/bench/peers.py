#!/usr/bin/env python3
"""Regenerates docs/peers.md and docs/peers/*.svg: relight against Radiance on the same scenes,
on the same machine, in one run.

    python3 docs/bench/peers.py            (about 30 minutes on 2 cores)
    python3 docs/bench/peers.py --quick    (a smoke test of every step: minutes, numbers meaningless)

It installs Radiance from PyPI (`pyradiance` ships rtrace, rcontrib, oconv and obj2rad) with
numpy and matplotlib into docs/bench/.venv (git-ignored) if they are missing, builds relight's
release binary, and then, per scene:

- relight writes its patches and light poses (`relight patches`), so Radiance's sensors sit on
  exactly the patches relight reports, and its emitters exactly where relight's light is;
- the reference: the mean of REFERENCE_RUNS independent high-sample relight renders (reuse,
  hit-point walk: the continuous problem's patch means), whose own variance is subtracted from
  every MSE (as `relight study` does);
- relight at several N, and Radiance by two routes at several quality settings, each timed (wall
  and CPU seconds, 2 threads / processes) and scored by the MSE of the radiosity B = rho H over
  patches and channels against the reference.

The Radiance commands are printed into docs/peers.md. Compare ratios within one run: the machine
is shared and noisy.
"""
import argparse, importlib.metadata, json, math, os, pathlib, re, resource, shutil, subprocess, sys, tempfile, time

ROOT = pathlib.Path(__file__).resolve().parents[2]
VENV = ROOT / "docs/bench/.venv"
PACKAGES = ["pyradiance==1.3.1", "numpy", "matplotlib"]


def ensure_venv():
    """Re-runs this script inside docs/bench/.venv, creating it and installing PACKAGES if needed."""
    python = VENV / "bin/python"
    if pathlib.Path(sys.prefix).resolve() == VENV.resolve():
        return
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    probe = subprocess.run([str(python), "-c", "import pyradiance, numpy, matplotlib"], capture_output=True)
    if probe.returncode != 0:
        subprocess.run([str(python), "-m", "pip", "install", "-q", *PACKAGES], check=True)
    os.execv(str(python), [str(python), __file__, *sys.argv[1:]])


ensure_venv()

import numpy as np  # noqa: E402  (after the venv is in place)
import pyradiance  # noqa: E402

RADIANCE_BIN = pathlib.Path(pyradiance.__file__).parent / "bin"
RADIANCE_ENV = dict(os.environ, PATH=f"{RADIANCE_BIN}:{os.environ['PATH']}",
                    RAYPATH=f".:{pathlib.Path(pyradiance.__file__).parent / 'lib'}")
RELIGHT = ROOT / "target/release/relight"
THREADS = 2
REFERENCE_RUNS = 4


# ----------------------------------------------------------------------------------------------
# Running and timing
# ----------------------------------------------------------------------------------------------

class Timed:
    """Wall and CPU seconds (user + system of the process and every child it waited for)."""

    def __init__(self):
        self.wall = 0.0
        self.cpu = 0.0

    def run(self, args, stdin=None, cwd=None, env=None):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run([str(a) for a in args], input=stdin, capture_output=True, cwd=cwd, env=env)
        self.wall += time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.cpu += (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if done.returncode != 0:
            raise SystemExit(f"{args[0]} failed ({done.returncode}): {done.stderr.decode(errors='replace')[-2000:]}")
        return done.stdout


def radiance(timer, tool, *args, stdin=None, cwd=None):
    return timer.run([RADIANCE_BIN / tool, *args], stdin=stdin, cwd=cwd, env=RADIANCE_ENV)


# ----------------------------------------------------------------------------------------------
# The scenes, as relight sees them
# ----------------------------------------------------------------------------------------------

class Scene:
    """A job variant for this comparison (hit-point walk, no camera: neither tool draws pictures),
    its patches and light poses from `relight patches`."""

    def __init__(self, name, title, job, work):
        self.name, self.title = name, title
        self.work = work / name
        self.work.mkdir(parents=True)
        self.job = self.work / "job.toml"
        self.job.write_text(job_variant(ROOT / job))
        self.obj = scene_path(ROOT / job)
        subprocess.run([RELIGHT, "patches", self.job, "--out", self.work / "patches.json"], check=True)
        data = json.loads((self.work / "patches.json").read_text())
        self.patches = data["patches"]
        self.poses = data["light"]
        self.rho = np.array([p["reflectance"] for p in self.patches], dtype=np.float64)
        self.frames = len(self.poses)


def scene_path(job):
    scene = re.search(r'^scene = "(.*)"$', job.read_text(), re.M).group(1)
    return (job.parent / scene).resolve()


def job_variant(job):
    """The job with an absolute scene path, the hit-point walk and no camera."""
    text = job.read_text()
    text = re.sub(r'^scene = ".*"$', f'scene = "{scene_path(job)}"', text, flags=re.M)
    text = re.sub(r'^walk = .*\n', "", text, flags=re.M)
    text = text.split("[camera]")[0]
    return 'walk = "hit_point"\n' + text


# ----------------------------------------------------------------------------------------------
# relight
# ----------------------------------------------------------------------------------------------

def relight_render(scene, paths, seed, tag):
    """One in-process relight render (reuse, 2 threads): radiosity [frame][patch][rgb] and times."""
    out = scene.work / f"relight-{tag}"
    timer = Timed()
    timer.run([RELIGHT, "render", scene.job, "--out", out, "--paths", paths, "--seed", seed,
               "--threads", THREADS, "--quiet"])
    b = np.load(out / "radiosity.npy").astype(np.float64)
    trace = json.loads((out / "run.json").read_text())["wall_seconds"]["trace"]
    shutil.rmtree(out)
    return b, timer, trace


class Reference:
    """The mean of independent high-sample relight renders; `variance` is its own per-element
    variance (the spread of the runs / runs), subtracted from every MSE."""

    def __init__(self, scene, paths, runs):
        estimates = [relight_render(scene, paths, 1_000_000 + r, f"ref{r}")[0] for r in range(runs)]
        stack = np.stack(estimates)
        self.b = stack.mean(axis=0)
        self.variance = float((stack.var(axis=0, ddof=1) / runs).mean())
        self.paths, self.runs = paths, runs

    def mse(self, b, frames=None):
        """Mean over `frames` (all by default) of each frame's MSE over patches and channels."""
        frames = range(self.b.shape[0]) if frames is None else frames
        per_frame = [float(((b[i] - self.b[k]) ** 2).mean()) - self.variance for i, k in enumerate(frames)]
        return float(np.mean(per_frame))


# ----------------------------------------------------------------------------------------------
# Radiance: the scene, the emitters, the sensors
# ----------------------------------------------------------------------------------------------

def mtl_materials(obj):
    """Radiance plastic (no specular: Lambertian) of each MTL material's Kd."""
    lib = re.search(r"^mtllib (.*)$", obj.read_text(), re.M).group(1).split()[0]
    lines, name = [], None
    for line in (obj.parent / lib).read_text().splitlines():
        words = line.split()
        if words[:1] == ["newmtl"]:
            name = words[1]
        elif words[:1] == ["Kd"] and name:
            lines.append(f"void plastic {name} 0 0 5 {' '.join(words[1:4])} 0 0")
    return "\n".join(lines) + "\n"


def radiance_of(pose):
    """Radiance of relight's Lambertian emitter, L = Phi / (pi A_L) per channel."""
    area = np.linalg.norm(np.cross(pose["u"], pose["v"]))
    return [p / (math.pi * area) for p in pose["power"]]


def polygon(material, name, corners):
    points = "\n".join("  " + " ".join(f"{c:.9g}" for c in p) for p in corners)
    return f"{material} polygon {name}\n0\n0\n{3 * len(corners)}\n{points}\n"


def emitter(pose, name, s=(-0.5, 0.5), t=(-0.5, 0.5)):
    """An `illum` with no alternate material over the part [s0,s1] x [t0,t1] of the light's
    rectangle (local coordinates of `LightPose::point`), emitting on the side u x v: Radiance
    samples it as a source with shadow rays and every other ray passes through it from behind;
    from the front, Radiance's indirect rays stop on it (source.c, `badcomponent`: its light is
    counted by the shadow rays), where relight's light is no geometry at all (see docs/peers.md)."""
    c, u, v = (np.array(pose[k], dtype=np.float64) for k in ("centre", "u", "v"))
    corners = [c + a * u + b * v for a, b in ((s[0], t[0]), (s[1], t[0]), (s[1], t[1]), (s[0], t[1]))]
    value = " ".join(f"{x:.9g}" for x in radiance_of(pose))
    return f"void illum {name}\n0\n0\n3 {value}\n" + polygon(name, f"{name}.surface", corners)


class LightGrid:
    """The light's swept area cut along every position's rectangle edges: a grid of cells such
    that each position's rectangle is exactly a union of cells. Coordinates (s, t) are the first
    pose's local ones (`LightPose::point`); cell (i, j) spans [s_i, s_i+1] x [t_j, t_j+1] and has
    index i + j (len(s) - 1). `members[k, cell]` is 1 if the cell lies in position k's rectangle.
    Needs every pose to be the first one translated in its own plane."""

    def __init__(self, poses):
        first = poses[0]
        self.pose = first
        self.c0, self.u, self.v = (np.array(first[k], dtype=np.float64) for k in ("centre", "u", "v"))
        u, v = self.u, self.v
        assert abs(u @ v) < 1e-9 * (u @ u + v @ v), "the cells need orthogonal edges u, v"
        normal = np.cross(u, v)
        self.normal = normal / np.linalg.norm(normal)
        offsets = []
        for p in poses:
            assert p["u"] == first["u"] and p["v"] == first["v"] and p["power"] == first["power"], \
                "the cells need one rectangle of one power, translated"
            d = np.array(p["centre"]) - self.c0
            assert abs(d @ self.normal) < 1e-9 * np.linalg.norm(u), "the cells need positions in one plane"
            offsets.append((d @ u / (u @ u), d @ v / (v @ v)))
        offsets = np.array(offsets)
        self.s, self.t = (np.unique(np.round(np.concatenate([offsets[:, i] - 0.5, offsets[:, i] + 0.5]), 9))
                          for i in (0, 1))
        centres = [((s0 + s1) / 2, (t0 + t1) / 2) for t0, t1 in zip(self.t[:-1], self.t[1:])
                   for s0, s1 in zip(self.s[:-1], self.s[1:])]
        self.ranges = [((s0, s1), (t0, t1)) for t0, t1 in zip(self.t[:-1], self.t[1:])
                       for s0, s1 in zip(self.s[:-1], self.s[1:])]
        self.members = np.array([[float(np.all(np.abs(o - c) < 0.5)) for c in centres] for o in offsets])

    def used(self):
        """Indices of the cells inside some position's rectangle."""
        return [i for i in range(len(self.ranges)) if self.members[:, i].any()]

    def unit_pose(self):
        """The first pose with the power that gives radiance 1 (`radiance_of`)."""
        area = float(np.linalg.norm(np.cross(self.u, self.v)))
        return dict(self.pose, power=[math.pi * area] * 3)

    def front(self):
        """An expression positive for rays arriving on the emitting side (rcontrib's Dx, Dy, Dz)."""
        n = self.normal
        return f"-(Dx*{n[0]:.9g}+Dy*{n[1]:.9g}+Dz*{n[2]:.9g})"

    def bin(self):
        """rcontrib's bin expression: the cell index of the hit point (Px, Py, Pz), counting the
        interior grid edges below it along u and v; -1 (ignored) for rays from behind."""
        def coordinate(axis):
            w = axis / (axis @ axis)
            c = self.c0
            return (f"((Px-{c[0]:.9g})*{w[0]:.9g}+(Py-{c[1]:.9g})*{w[1]:.9g}+(Pz-{c[2]:.9g})*{w[2]:.9g})")
        count = lambda var, edges: "+".join(f"if({var}-{e:.9g},1,0)" for e in edges[1:-1]) or "0"  # noqa: E731
        return (f"cell_s = {coordinate(self.u)};\ncell_t = {coordinate(self.v)};\n"
                f"cell_bin = if({self.front()}, {count('cell_s', self.s)} + "
                f"{len(self.s) - 1}*({count('cell_t', self.t)}), -1);\n")


def sensors(scene, per_side, seed):
    """`per_side`^2 jittered stratified points on each patch (origin and the patch normal as
    direction, 6 numbers a ray), patch after patch: uniform over the patch's area for the
    parallelograms all patches here are (the general case samples its triangles by area)."""
    rng = np.random.default_rng(seed)
    m = per_side
    grid = (np.stack(np.meshgrid(np.arange(m), np.arange(m), indexing="ij"), -1).reshape(-1, 2) + 0.5) / m
    rays = []
    for patch in scene.patches:
        v = np.array(patch["vertices"], dtype=np.float64)
        st = grid + (rng.random(grid.shape) - 0.5) / m
        if len(v) == 4 and np.allclose(v[0] + v[2], v[1] + v[3], atol=1e-9 * np.abs(v).max()):
            points = v[0] + st[:, :1] * (v[1] - v[0]) + st[:, 1:] * (v[3] - v[0])
        else:
            points = triangle_points(v, patch["triangles"], st)
        normal = np.broadcast_to(np.array(patch["normal"], dtype=np.float64), points.shape)
        rays.append(np.hstack([points, normal]))
    return np.vstack(rays)


def triangle_points(v, triangles, st):
    """Points of a patch's triangles, one per (s, t): s picks the triangle by area, then a uniform
    point in it."""
    tris = v[np.array(triangles)]
    areas = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    cdf = np.cumsum(areas) / areas.sum()
    out = []
    for s, t in st:
        k = min(int(np.searchsorted(cdf, s)), len(tris) - 1)
        s = (s - (cdf[k - 1] if k else 0.0)) / (cdf[k] - (cdf[k - 1] if k else 0.0))
        a, b = (s, t) if s + t <= 1 else (1 - s, 1 - t)
        out.append(tris[k, 0] + a * (tris[k, 1] - tris[k, 0]) + b * (tris[k, 2] - tris[k, 0]))
    return np.array(out)


class RadianceScene:
    """The scene for Radiance: the OBJ through obj2rad, its MTL's Kd as plastic, the sensors."""

    def __init__(self, scene, per_side):
        self.scene = scene
        self.dir = scene.work / f"radiance-{per_side}"
        self.dir.mkdir()
        setup = Timed()
        (self.dir / "materials.rad").write_text(mtl_materials(scene.obj))
        (self.dir / "room.rad").write_bytes(radiance(setup, "obj2rad", scene.obj))
        self.per_patch = per_side * per_side
        self.rays = sensors(scene, per_side, seed=7)
        self.ray_bytes = self.rays.astype(np.float64).tobytes()
        self.patches = len(scene.patches)

    def octree(self, timer, name, lights):
        (self.dir / f"{name}.rad").write_text(lights)
        octree = radiance(timer, "oconv", "materials.rad", "room.rad", f"{name}.rad", cwd=self.dir)
        (self.dir / f"{name}.oct").write_bytes(octree)
        return f"{name}.oct"

    def patch_means(self, out, values_per_ray):
        """rtrace output (one RGB per sensor) -> per-patch means [patch][value][rgb]."""
        data = np.frombuffer(out, dtype=np.float64).reshape(self.patches, self.per_patch, values_per_ray, 3)
        return data.mean(axis=1)


def rtrace_route(rs, options, frames):
    """Radiance's per-frame route: for each frame an octree with that frame's emitter and one
    rtrace -I+ pass over all sensors with a fresh ambient cache (shared by the -n processes
    through its file). Returns B [frame][patch][rgb] for `frames`, the timer, the command."""
    timer = Timed()
    b = []
    command = ""
    for k in frames:
        octree = rs.octree(timer, f"frame{k}", emitter(rs.scene.poses[k], "lamp"))
        ambient = rs.dir / f"frame{k}.amb"
        ambient.unlink(missing_ok=True)
        args = ["-h", "-I+", "-fdd", "-n", THREADS, *options, "-af", ambient.name, octree]
        out = radiance(timer, "rtrace", *args, stdin=rs.ray_bytes, cwd=rs.dir)
        b.append(rs.patch_means(out, 1)[:, 0] * rs.scene.rho)
        command = "rtrace " + " ".join(str(a) for a in args) + " < sensors"
        ambient.unlink(missing_ok=True)
    return np.stack(b), timer, command


def frames_from_cells(rs, grid, per_cell):
    """Per-patch contributions of unit-radiance cells [patch][cell][rgb] -> B [frame][patch][rgb]:
    a frame is its rectangle's cells times its radiance, times the patch's reflectance."""
    h = np.einsum("kc,pcx->kpx", grid.members, per_cell)
    radiances = np.array([radiance_of(p) for p in rs.scene.poses])
    return h * radiances[:, None, :] * rs.scene.rho[None]


def rcontrib_cells_route(rs, options):
    """One rcontrib -I+ pass, each used cell of the light's grid an emitter with a modifier of its
    own (-M: the list of names): every path vertex sends a shadow ray to every cell. The bin
    expression keeps only rays arriving on a cell's emitting side: rcontrib credits a modifier
    with every ray that hits its surface (rcontrib.c, `trace_contrib`), so an indirect ray passing
    through an illum from behind would count as that cell's, with all the radiance seen through it
    (the ceiling above the light came out twice too bright); shadow rays always arrive in front."""
    timer = Timed()
    grid = LightGrid(rs.scene.poses)
    used = grid.used()
    unit = grid.unit_pose()
    lights = "".join(emitter(unit, f"cell{i}", *grid.ranges[i]) for i in used)
    octree = rs.octree(timer, "cells", lights)
    (rs.dir / "cells.txt").write_text("".join(f"cell{i}\n" for i in used))
    args = ["-h", "-I+", "-V+", "-fdd", "-c", rs.per_patch, "-n", THREADS, *options,
            "-b", f"if({grid.front()},0,-1)", "-bn", 1, "-M", "cells.txt", octree]
    out = radiance(timer, "rcontrib", *args, stdin=rs.ray_bytes, cwd=rs.dir)
    per_cell = np.zeros((rs.patches, len(grid.ranges), 3))
    per_cell[:, used] = np.frombuffer(out, dtype=np.float64).reshape(rs.patches, len(used), 3)
    return frames_from_cells(rs, grid, per_cell), timer, "rcontrib " + " ".join(map(str, args)) + " < sensors"


def rcontrib_bins_route(rs, options):
    """One rcontrib -I+ pass with one emitter over the light's whole swept area, its contribution
    split into the grid's cells by where each shadow ray hits it (-b: the bin expression of
    `LightGrid.bin`, in bins.cal; the daylight-coefficient idiom, with cells for sky patches).
    Radiance samples the emitter as one source cut into sub-sources by -ds, each at a jittered
    point (-dj 1) that carries the sub-source's whole solid angle into the cell it falls in: a
    cell's share is right only as the sub-sources shrink (the sweep sets -ds), and the shadow rays
    per vertex grow with 1 / ds^2, whatever the number of cells."""
    timer = Timed()
    grid = LightGrid(rs.scene.poses)
    octree = rs.octree(timer, "swept", emitter(grid.unit_pose(), "swept", (grid.s[0], grid.s[-1]),
                                                   (grid.t[0], grid.t[-1])))
    (rs.dir / "bins.cal").write_text(grid.bin())
    args = ["-h", "-I+", "-V+", "-fdd", "-c", rs.per_patch, "-n", THREADS, *options,
            "-f", "bins.cal", "-b", "cell_bin", "-bn", len(grid.ranges), "-m", "swept", octree]
    out = radiance(timer, "rcontrib", *args, stdin=rs.ray_bytes, cwd=rs.dir)
    per_cell = np.frombuffer(out, dtype=np.float64).reshape(rs.patches, len(grid.ranges), 3)
    return frames_from_cells(rs, grid, per_cell), timer, "rcontrib " + " ".join(map(str, args)) + " < sensors"


def back_side_check(rs, frame):
    """Irradiance on the back of every patch (the side away from its normal) in one frame, cheap
    quality: relight counts light arriving on either side, the Radiance routes sense the front
    only, which is right when every back side is dark (inside a closed box or outside the room)."""
    timer = Timed()
    octree = rs.octree(timer, "backs", emitter(rs.scene.poses[frame], "lamp"))
    centres = np.array([np.mean(p["vertices"], axis=0) for p in rs.scene.patches])
    normals = np.array([p["normal"] for p in rs.scene.patches], dtype=np.float64)
    rays = np.hstack([centres, -normals]).tobytes()
    out = radiance(timer, "rtrace", "-h", "-I+", "-fdd", "-n", THREADS, "-ab", 2, "-aa", 0, "-ad", 64, "-lw", 1e-3,
                   octree, stdin=rays, cwd=rs.dir)
    return np.frombuffer(out, dtype=np.float64).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------
# The sweep
# ----------------------------------------------------------------------------------------------

# Direct light. rtrace samples its one emitter at sub-source centres (-dj 0), sub-sources at most
# 0.1 of their distance across (-ds 0.1); rcontrib's cells are narrow already, one jittered shadow
# ray each (-ds 0 -dj 1); its one swept emitter in bins is cut into sub-sources of the size each
# setting gives (bins_settings: -ds 0.2, Radiance's default, down to 0.025), jittered (-dj 1). No source culling
# (-dt 0 -dc 1); Russian roulette without a depth cap (-lr 0).
CACHED = "rtrace per frame, ambient cache"
UNCACHED = "rtrace per frame, no cache"
CELLS = "rcontrib, one pass, an emitter per cell"
BINS = "rcontrib, one pass, one emitter in bins"
SHARED = ["-dt", 0, "-dc", 1, "-lr", 0]
COMMON = {CELLS: ["-ds", 0, "-dj", 1, *SHARED], BINS: ["-dj", 1, *SHARED],
          UNCACHED: ["-ds", 0.1, "-dj", 0, *SHARED], CACHED: ["-ds", 0.1, "-dj", 0, *SHARED]}


PER_SIDE = 2  # Radiance sensors per patch: PER_SIDE x PER_SIDE, stratified (unless a setting says)


def cache_settings(bounces):
    """(label, options, sensors per side): ambient cache settings from coarse to fine."""
    return [(f"-ab {ab} -ad {ad} -as {ad // 2} -aa {aa} -ar {ar}",
             ["-ab", ab, "-ad", ad, "-as", ad // 2, "-aa", aa, "-ar", ar, "-lw", 1e-4], PER_SIDE)
            for ab, ad, aa, ar in bounces]


def path_setting(bounces, per_side, divisions):
    """(label, options, sensors per side) without a cache (-aa 0, as rcontrib always is):
    `divisions` first-bounce rays (-ad) per sensor; -lw about half the first bounce's ray weight,
    so Russian roulette (unbiased) ends paths soon after it instead of at the -ab cap; no
    super-samples (-as 0)."""
    ad, lw = divisions, f"{0.5 / divisions:.3g}"
    return (f"{per_side}x{per_side} sensors, -ab {bounces} -ad {ad} -lw {lw}",
            ["-ab", bounces, "-aa", 0, "-as", 0, "-ad", ad, "-lw", lw], per_side)


def path_settings(bounces, divisions, per_side=None):
    """`path_setting`s: -ad from coarse to fine (and, if given, the sensors per patch side for -ad 1)."""
    pairs = [(m, 1) for m in per_side or []] + [(PER_SIDE, ad) for ad in divisions]
    return [path_setting(bounces, m, ad) for m, ad in pairs]


def bins_settings(bounces, triples):
    """`path_setting`s of the binned one-pass route, each with its sub-source size: (-ds, sensors
    per side, -ad) triples. A bin's share is exact only as the sub-sources shrink (a jittered
    point is uniform over a sub-source's area, its weight the sub-source's whole solid angle), so
    -ds trades shadow rays per vertex against that bias; the sweep measures where it pays."""
    out = []
    for ds, per_side, divisions in triples:
        label, options, m = path_setting(bounces, per_side, divisions)
        out.append((f"-ds {ds}, {label}", ["-ds", ds, *options], m))
    return out


SWEEPS = {
    "closed_room": dict(
        title="Closed room: 600 patches, 30 positions 1 cm apart, mean reflectance 0.52",
        job="scenes/closed_room/job.toml", reference_paths=300_000,
        relight_paths=[500, 2000, 8000, 32000],
        routes={BINS: bins_settings(12, [(0.2, 1, 1), (0.2, 3, 1), (0.2, 4, 1), (0.2, 2, 1), (0.2, 2, 4),
                                         (0.2, 2, 16), (0.05, 2, 4), (0.05, 2, 16), (0.05, 4, 1), (0.05, 4, 4),
                                         (0.025, 2, 16), (0.025, 4, 4)]),
                CELLS: path_settings(12, [1, 4, 16]),
                UNCACHED: path_settings(12, [1, 4, 16]),
                CACHED: cache_settings([(4, 64, 0.25, 8), (4, 128, 0.2, 16), (6, 256, 0.15, 32)])},
        rtrace_frames=[0, 15]),
    "paper": dict(
        title="Paper room: 11,115 patches, 30 positions 1 cm apart, mean reflectance 0.80",
        job="scenes/paper/job.toml", reference_paths=150_000,
        relight_paths=[250, 1000, 4000, 16000, 64000],
        routes={BINS: bins_settings(24, [(0.2, 1, 1), (0.2, 3, 1), (0.2, 4, 1), (0.2, 2, 1), (0.2, 2, 4),
                                         (0.05, 4, 1), (0.05, 2, 4), (0.025, 4, 1)]),
                CELLS: path_settings(24, [1]),
                UNCACHED: path_settings(24, [1, 4]),
                CACHED: cache_settings([(12, 32, 0.3, 8), (10, 64, 0.25, 16), (8, 128, 0.2, 32)])},
        rtrace_frames=[16]),
}
QUICK = {
    "closed_room": dict(reference_paths=20_000, relight_paths=[500, 2000], rtrace_frames=[0],
                        routes={BINS: bins_settings(4, [(0.2, 2, 1), (0.05, 3, 2)]), CELLS: path_settings(4, [1]), UNCACHED: path_settings(4, [1]),
                                CACHED: cache_settings([(2, 32, 0.3, 8)])}),
    "paper": dict(reference_paths=2_000, relight_paths=[250], rtrace_frames=[16],
                  routes={BINS: bins_settings(2, [(0.2, 2, 1)]), CELLS: path_settings(2, [1]), UNCACHED: path_settings(2, [1]),
                          CACHED: cache_settings([(2, 32, 0.3, 8)])}),
}
SEEDS = [1, 2]


def point(tool, route, setting, frames, b, timer, reference, scene, **extra):
    """One measured run; times are for the whole animation (per-frame routes measured on
    `frames` and scaled by frames / measured)."""
    scale = scene.frames / len(frames)
    mse = reference.mse(b, frames)
    bias = float(b.sum() / reference.b[list(frames)].sum() - 1.0)
    return dict(scene=scene.name, tool=tool, route=route, setting=setting, frames=len(frames),
                mse=mse, wall=timer.wall * scale, cpu=timer.cpu * scale, bias=bias, **extra)


PAIRED_ROUNDS = 5


class Runs:
    """The runs of one scene, each a function that measures once and returns a point, so that
    the best of each tool can be timed again."""

    def __init__(self, scene, reference):
        self.scene, self.reference = scene, reference
        self.radiance = {}  # RadianceScene by sensors per patch side
        self.commands = {}

    def relight(self, paths, seed):
        def run():
            b, timer, trace = relight_render(self.scene, paths, seed, f"{paths}-{seed}")
            return point("relight", "reuse", f"N = {paths}, seed {seed}", range(self.scene.frames), b, timer,
                         self.reference, self.scene, trace=trace)
        return run

    def radiance_scene(self, per_side):
        if per_side not in self.radiance:
            self.radiance[per_side] = RadianceScene(self.scene, per_side)
        return self.radiance[per_side]

    def route(self, route, label, options, per_side, rtrace_frames):
        def run():
            rs = self.radiance_scene(per_side)
            if route in (CELLS, BINS):
                one_pass = rcontrib_cells_route if route == CELLS else rcontrib_bins_route
                b, timer, command = one_pass(rs, COMMON[route] + options)
                frames = range(self.scene.frames)
            else:
                frames = rtrace_frames
                b, timer, command = rtrace_route(rs, COMMON[route] + options, frames)
            if per_side == PER_SIDE:
                self.commands[route] = command  # the report shows each route's finest usual setting
            return point("Radiance", route, label, frames, b, timer, self.reference, self.scene)
        return run


def paired(points, runs, log):
    """Times each tool's best setting of the sweep (least MSE x wall) again in PAIRED_ROUNDS
    alternating rounds, relight then Radiance: the machine's load drifts, and a round's two runs
    see about the same. Returns the two settings, every round's points, and the median over the
    rounds of the ratio of their MSE x wall (and x CPU)."""
    chosen = {tool: best(points, tool, "wall") for tool in ("relight", "Radiance")}
    again = {tool: runs[points.index(p)] for tool, p in chosen.items()}
    return dict(settings={tool: p["setting"] for tool, p in chosen.items()},
                routes={tool: p["route"] for tool, p in chosen.items()}, **timed_rounds(again, log))


def timed_rounds(again, log):
    """PAIRED_ROUNDS alternating rounds of `again` (a run per tool): every round's points and the
    medians of the rounds' ratios."""
    rounds = []
    for r in range(PAIRED_ROUNDS):
        rounds.append({tool: again[tool]() for tool in ("relight", "Radiance")})
        log(f"  paired round {r + 1}: Radiance / relight MSE x wall "
            f"{ratio_of(rounds[-1], 'wall'):.1f}, x CPU {ratio_of(rounds[-1], 'cpu'):.1f}")
    return dict(rounds=rounds, wall=float(np.median([ratio_of(x, "wall") for x in rounds])),
                cpu=float(np.median([ratio_of(x, "cpu") for x in rounds])))


def ratio_of(pair, key):
    q, r = pair["Radiance"], pair["relight"]
    return (q["mse"] * q[key]) / (r["mse"] * r[key])


def sweep_runs(runs, sweep):
    """Every run of the sweep as (tool, route, setting, run), relight's first."""
    out = [("relight", "reuse", f"N = {paths}, seed {seed}", runs.relight(paths, seed))
           for paths in sweep["relight_paths"] for seed in SEEDS]
    out += [("Radiance", route, label, runs.route(route, label, options, per_side, sweep["rtrace_frames"]))
            for route, settings in sweep["routes"].items() for label, options, per_side in settings]
    return out


def scene_runs(name, sweep, work, log):
    """The scene, its reference (REFERENCE_RUNS relight renders) and the runs that score against it."""
    scene = Scene(name, sweep["title"], sweep["job"], work)
    log(f"{name}: reference, {REFERENCE_RUNS} relight renders of N = {sweep['reference_paths']}")
    reference = Reference(scene, sweep["reference_paths"], REFERENCE_RUNS)
    return scene, reference, Runs(scene, reference)


def measure_scene(name, sweep, work, log):
    scene, reference, runs = scene_runs(name, sweep, work, log)
    labelled = sweep_runs(runs, sweep)
    backs = back_side_check(runs.radiance_scene(PER_SIDE), scene.frames // 2)
    points = []
    for *_, run in labelled:
        points.append(run())
        p = points[-1]
        log(f"  {p['tool']} {p['route']} {p['setting']}: MSE {p['mse']:.3g}, {p['wall']:.2f} s for all frames")
    facts = dict(name=name, title=sweep["title"], patches=len(scene.patches), frames=scene.frames,
                 reference_paths=reference.paths, reference_runs=reference.runs,
                 reference_rms=math.sqrt(reference.variance), mean_b=float(reference.b.mean()),
                 back_max=float(backs.max()), front_mean=float((reference.b / scene.rho).mean()),
                 cells=len(LightGrid(scene.poses).used()), sensors=len(runs.radiance_scene(PER_SIDE).rays),
                 rtrace_frames=sweep["rtrace_frames"], commands=runs.commands,
                 paired=paired(points, [run for *_, run in labelled], log))
    return points, facts


def rounds_again(name, sweep, facts, work, log):
    """The paired rounds of a stored run's two best settings timed again, against a fresh
    reference (`--rounds-only`): the sweep stays as it was measured."""
    _, _, runs = scene_runs(name, sweep, work, log)
    pair = facts["paired"]
    again = {tool: run for tool, route, setting, run in sweep_runs(runs, sweep)
             if (route, setting) == (pair["routes"][tool], pair["settings"][tool])}
    if set(again) != {"relight", "Radiance"}:
        raise SystemExit(f"docs/peers/results.json: {name}'s paired settings {pair['settings']} are not in the "
                         "sweep of this script; run the whole comparison (without --rounds-only)")
    facts["paired"] = dict(pair, **timed_rounds(again, log))


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------

def best(points, tool, key):
    """The point of `tool` with the least MSE x time (`key`: "wall" or "cpu")."""
    candidates = [p for p in points if p["tool"] == tool and p["mse"] > 0]
    return min(candidates, key=lambda p: p["mse"] * p[key])


CHART_STYLES = {("relight", "reuse"): ("o", "C0"), ("Radiance", BINS): ("D", "C3"), ("Radiance", CELLS): ("s", "C4"),
                ("Radiance", UNCACHED): ("v", "C1"), ("Radiance", CACHED): ("^", "C2")}


def chart_panel(ax, points, key):
    """Time (`key`: "wall" or "cpu") against MSE, a line per route (the binned route's settings
    vary -ds and the sensors as well as -ad, so its points stand alone), and relight's best MSE x time."""
    for (tool, route), (marker, colour) in CHART_STYLES.items():
        chosen = [p for p in points if p["tool"] == tool and p["route"] == route]
        settings = list(dict.fromkeys(p["setting"].split(", seed")[0] for p in chosen))
        line = []  # one point per setting: the mean over its seeds
        for setting in settings:
            group = [p for p in chosen if p["setting"].split(", seed")[0] == setting]
            line.append((np.mean([p[key] for p in group]), np.mean([max(p["mse"], 1e-12) for p in group])))
        if line:
            line.sort()
            style = "-" if tool == "relight" else ("none" if route == BINS else "--")
            ax.plot(*zip(*line), marker=marker, color=colour, linestyle=style, label=f"{tool}: {route}")
    top = best(points, "relight", key)
    xs = np.geomspace(min(p[key] for p in points) / 2, max(p[key] for p in points) * 2, 50)
    for factor, style in ((1, ":"), (10, "-.")):
        ax.plot(xs, factor * top["mse"] * top[key] / xs, style, color="grey", linewidth=0.8,
                label="relight's best MSE x time" + (" x 10" if factor > 1 else ""))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(min(p["mse"] for p in points if p["mse"] > 0) / 3, max(p["mse"] for p in points) * 3)
    ax.set_xlabel(("wall" if key == "wall" else "CPU") + " seconds for all 30 frames (2 threads)")
    ax.set_ylabel("MSE of B, (W/m$^2$)$^2$")
    ax.grid(True, which="both", alpha=0.3)


def chart(points, facts, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams["svg.fonttype"] = "none"
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    for ax, key in zip(axes, ("wall", "cpu")):
        chart_panel(ax, points, key)
    axes[0].legend(fontsize=7)
    fig.suptitle(facts["title"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def relight_curve(points):
    """relight's sweep as (MSE, wall) per N, the mean over its seeds, from the largest error down."""
    chosen = [p for p in points if p["tool"] == "relight"]
    settings = dict.fromkeys(p["setting"].split(", seed")[0] for p in chosen)
    curve = []
    for setting in settings:
        group = [p for p in chosen if p["setting"].split(", seed")[0] == setting]
        curve.append((float(np.mean([p["mse"] for p in group])), float(np.mean([p["wall"] for p in group]))))
    return sorted(curve, reverse=True)


def relight_time_at(curve, mse):
    """relight's wall seconds for an MSE, read off its sweep (log-log between its points). Above
    its largest error: the time of that run, an upper bound ("<="; a process's start-up sets a
    floor); below its smallest: that run's MSE x time held constant (its variance regime, "~")."""
    (worst, slowest), (best_mse, fastest) = curve[0], curve[-1]
    if mse >= worst:
        return slowest, "<= "
    if mse <= best_mse:
        return best_mse * fastest / mse, "~"
    for (m0, t0), (m1, t1) in zip(curve, curve[1:]):
        if m1 <= mse <= m0:
            f = math.log(mse / m0) / math.log(m1 / m0)
            return math.exp(math.log(t0) + f * math.log(t1 / t0)), ""
    raise AssertionError("the curve covers every MSE between its ends")


def table(points):
    """Every run, and for Radiance's the time relight needs for the same MSE (equal-error speed-up)."""
    curve = relight_curve(points)
    rows = ["| tool | route | setting | frames measured | MSE of B | wall s | CPU s | MSE x wall | MSE x CPU | "
            "mean B vs reference | relight's wall s at this MSE | Radiance's wall / relight's at equal MSE |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in points:
        equal = "| |"
        if p["tool"] == "Radiance" and p["mse"] > 0:
            seconds, mark = relight_time_at(curve, p["mse"])
            equal = f"| {mark}{seconds:.3g} | {'>= ' if mark == '<= ' else mark}{p['wall'] / seconds:.3g} |"
        rows.append(f"| {p['tool']} | {p['route']} | `{p['setting']}` | {p['frames']} | {p['mse']:.3g} | {p['wall']:.3g} | "
                    f"{p['cpu']:.3g} | {p['mse'] * p['wall']:.3g} | {p['mse'] * p['cpu']:.3g} | {100 * p['bias']:+.2f} % "
                    f"{equal}")
    return "\n".join(rows)


def ratios(points):
    out = {}
    for key in ("wall", "cpu"):
        r, q = best(points, "relight", key), best(points, "Radiance", key)
        out[key] = (q["mse"] * q[key]) / (r["mse"] * r[key]), r, q
    return out


def radiance_version():
    out = subprocess.run([RADIANCE_BIN / "rtrace", "-version"], capture_output=True, text=True, env=RADIANCE_ENV)
    return (out.stdout or out.stderr).strip()


def summary_rows(results):
    rows = ["| scene | relight's best | Radiance's best | Radiance's MSE x wall / relight's | the same with CPU seconds |",
            "|---|---|---|---|---|"]
    for _, facts in results:
        pair = facts["paired"]
        median = {tool: {key: float(np.median([x[tool][key] for x in pair["rounds"]])) for key in ("mse", "wall")}
                  for tool in ("relight", "Radiance")}
        r, q = median["relight"], median["Radiance"]
        rows.append(f"| {facts['name']} | reuse `{pair['settings']['relight']}`: MSE {r['mse']:.3g} in {r['wall']:.3g} s | "
                    f"{pair['routes']['Radiance']} `{pair['settings']['Radiance']}`: MSE {q['mse']:.3g} in "
                    f"{q['wall']:.3g} s | **{pair['wall']:.1f}** | {pair['cpu']:.1f} |")
    return "\n".join(rows)


def commands(results, route):
    """The command of a route's finest setting on the first scene."""
    return results[0][1]["commands"].get(route, "")


def ab8_bias(results):
    found = [p for points, _ in results for p in points if p["route"] == CACHED and p["setting"].startswith("-ab 8 ")]
    return f"{100 * found[0]['bias']:+.1f} %" if found else "(not measured)"


def finest_bias(points, route):
    chosen = [p for p in points if p["route"] == route]
    return chosen[-1]["bias"] if chosen else float("nan")


def best_route_notes(results):
    """What the result says, from the numbers: how the margin was measured, per scene."""
    lines = [f"Each tool's best setting in the sweep below (least MSE x wall) was timed again in {PAIRED_ROUNDS} "
             "alternating rounds (relight, then Radiance); the ratios are the medians over the rounds of the "
             "round's ratio, the MSE and seconds above their medians. Per scene:", ""]
    for points, facts in results:
        pair = facts["paired"]
        rounds = ", ".join(f"{ratio_of(x, 'wall'):.1f}" for x in pair["rounds"])
        sweep_ratio = ratios(points)["wall"][0]
        lines.append(f"- {facts['name']}: Radiance's MSE x wall over relight's in the rounds: {rounds} "
                     f"(median {pair['wall']:.1f}; in the sweep {sweep_ratio:.1f}); in CPU seconds, median {pair['cpu']:.1f}.")
    if all(facts["paired"]["routes"]["Radiance"] == BINS for _, facts in results):
        lines.append("- Radiance's strongest route is the one-pass rcontrib with one emitter binned by cell: like relight's "
                     "path reuse it uses every path for all 30 positions (the positions are parts of one swept emitter, "
                     "and each shadow ray's contribution lands in the cell it hit), with a few shadow rays per path "
                     "vertex for all positions at once. Per-frame routes pay for every frame again: rtrace without a "
                     "cache is the same path tracer 30 times over, and the ambient cache, rebuilt for every frame, "
                     "costs more than it saves at these accuracies.")
    lines += accuracy_notes(results)
    lines.append("")
    return lines


def accuracy_notes(results):
    """Equal error and the least error each tool reached, per scene, from the sweep."""
    lines = []
    for points, facts in results:
        curve = relight_curve(points)
        q = best(points, "Radiance", "wall")
        seconds, mark = relight_time_at(curve, q["mse"])
        floor = min((p for p in points if p["tool"] == "Radiance"), key=lambda p: p["mse"])
        ours = min((p for p in points if p["tool"] == "relight"), key=lambda p: p["mse"])
        lines.append(
            f"- {facts['name']}, at equal error: Radiance's best point (MSE {q['mse']:.3g} in {q['wall']:.3g} s) "
            f"relight reaches in {mark}{seconds:.3g} s ({'>= ' if mark == '<= ' else mark}{q['wall'] / seconds:.3g}x "
            f"faster; the last columns of the tables below do this for every Radiance run). The least MSE "
            f"Radiance reached: {floor['mse']:.3g} ({floor['route']}, `{floor['setting']}`, {floor['wall']:.3g} s, "
            f"mean B {100 * floor['bias']:+.2f} % against the reference); relight's: {ours['mse']:.3g} "
            f"(`{ours['setting']}`, {ours['wall']:.3g} s).")
    return lines


def noise_notes(results, meta):
    """How much of a core each tool got in the paired rounds (CPU / wall), and what that means."""
    share = {tool: [x[tool]["cpu"] / x[tool]["wall"] for _, f in results for x in f["paired"]["rounds"]]
             for tool in ("relight", "Radiance")}
    span = {tool: f"{min(v):.2f}-{max(v):.2f}" for tool, v in share.items()}
    load = meta.get("rounds", meta)
    bias_share = []
    for points, facts in results:
        q = best(points, "Radiance", "wall")
        offset = (q["bias"] * facts["mean_b"]) ** 2
        bias_share.append(f"{facts['name']} {100 * offset / q['mse']:.1f} %")
    return [
        "### Noise",
        "",
        f"- In the paired rounds relight's process got {span['relight']} CPU seconds per wall second (of the "
        f"2 its threads could use), Radiance's {span['Radiance']}, on a machine whose load average went from "
        f"{load['load_start']:.1f} to {load['load_end']:.1f} during them (2 cores). When relight gets much "
        "less of a core per wall second than Radiance, the wall ratios above are the loaded machine's, and the "
        "CPU ratios, which count each tool's own work, are closer to what an idle machine would give if both "
        "scale alike on 2 cores. Why the shares differed in the run of 2026-12-19 (load 9 to 15, other "
        "helpers' compilers): `top` during it showed relight's two threads, which never sleep, at their fair "
        "share of about 14 % each, while an rcontrib process, whose processes wait on pipes to each other and "
        "are favoured by the scheduler on waking, stood at 62 %." + rerun_note(meta),
        "- The part of Radiance's best point's MSE that is its uniform offset from the reference "
        f"((mean B offset x mean B)^2): {', '.join(bias_share)}; the rest is noise and the patch-to-patch "
        "shape of the model differences below.",
        "",
    ]


def rerun_note(meta):
    """Whether the paired rounds were timed again alone (`--rounds-only`), and when."""
    rounds = meta.get("rounds")
    if rounds is None:
        return " No idle machine was available to settle it."
    return (f" The paired rounds above were timed again on {rounds['date']} with nothing else running "
            f"(`peers.py --rounds-only`, relight {rounds.get('relight', '')}, {rounds['minutes']:.0f} minutes, load "
            f"average {rounds['load_start']:.1f} at their start and {rounds['load_end']:.1f} at their end); the sweep's "
            f"tables below are the run of {meta['date']}.")


def report(results, meta):
    def verdict(key):
        met = all(facts["paired"][key] >= 10 for _, facts in results)
        ratios_ = ", ".join(f"{facts['name']} {facts['paired'][key]:.1f}x" for _, facts in results)
        return f"**{'met' if met else 'not met'}** in {'wall' if key == 'wall' else 'CPU'} seconds ({ratios_})"
    lines = [
        "# relight and Radiance, side by side",
        "",
        f"Regenerated by `python3 docs/bench/peers.py` on {meta['cores']} cores, {meta['date']}, in "
        f"{meta['minutes']:.0f} minutes; {meta['radiance']} from PyPI (pyradiance {meta['pyradiance']}). "
        f"The machine is shared with other work (load average {meta['load_start']:.1f} at the start, "
        f"{meta['load_end']:.1f} at the end): every number below comes from this one run, and CPU seconds "
        "(user + system of the tool and its children), which other processes disturb less, stand beside wall seconds.",
        "",
        "## Result",
        "",
        "Figure of merit: MSE x time, the time for all 30 frames (for a Monte Carlo method it does not depend on "
        "the sample count; a biased method only gets worse with more time once its bias dominates). "
        f"Goal: relight >= 10x better than Radiance's best route on both scenes: {verdict('wall')}; "
        f"{verdict('cpu')}. " + ("The paired rounds were timed with nothing else running (*Noise* below)."
                                 if "rounds" in meta else "Which of the two stands for an idle machine is argued "
                                 "under *Noise* below."),
        "",
        summary_rows(results),
        "",
        *best_route_notes(results),
        *noise_notes(results, meta),
        "## What is compared",
        "",
        "- The quantity: every patch's mean radiosity `B = rho H` per frame (`H`: irradiance, W/m^2), the MSE over "
        "patches and RGB channels of each frame against the reference, averaged over the frames measured, minus "
        "the reference's own variance.",
        "- The problem: the continuous one (relight's hit-point walk: a path continues from the point it hit), "
        "which Radiance solves too. The closed room's study job uses the discrete walk, whose exact reference is "
        "the patch-constant form-factor solve; its patch means differ from the continuous problem's by the "
        "discretisation error (about 0.5 % RMS), so here both tools are scored on the continuous problem.",
        f"- The reference, per scene: the mean of {REFERENCE_RUNS} independent relight renders (reuse, hit-point "
        "walk, seeds 1000000..) at high N; its own variance (the spread of the renders / their number) is "
        "subtracted from every MSE, as `relight study` does. It is not Radiance's answer: where Radiance's model "
        "differs from relight's (below), that shows as Radiance's error.",
        "- Time: the whole animation on 2 threads. relight: one `relight render` process (reading the scene, "
        "the BVH, the trace, the reuse overlap pilot, writing `radiosity.npy`). Radiance: `oconv` and "
        "`rtrace`/`rcontrib` (the per-frame route is run on the frames listed and its time scaled to 30 "
        "frames: its frames are independent). Converting the scene and writing sensors are not timed.",
        "",
        "## How relight runs",
        "",
        "The scene's job with `walk = \"hit_point\"` and without its camera (neither tool draws pictures), "
        "relight's default method (path reuse):",
        "",
        "    relight render job.toml --out DIR --paths N --seed S --threads 2 --quiet",
        "",
        "## How Radiance runs: its two routes for per-patch irradiance of many light positions",
        "",
        "Scene: the same OBJ through Radiance's own converter, each MTL `Kd` as a Lambertian material; sensors: "
        f"{PER_SIDE} x {PER_SIDE} jittered stratified points on every relight patch (`relight patches` writes "
        "them in `radiosity.npy`'s order), facing along the patch normal (`-I+` moves each 1e-4 off the "
        "surface); the emitter: relight's rectangle, radiance `L = Phi / (pi A_L)` per channel, emitting on its "
        "`u x v` side:",
        "",
        "    obj2rad room.obj > room.rad",
        "    # materials.rad, one line per MTL material:   void plastic NAME 0 0 5 Kd_r Kd_g Kd_b 0 0",
        "    # an emitter:   void illum lamp 0 0 3 L L L   lamp polygon lamp.surface 0 0 12 (its 4 corners)",
        "",
        "1. **rcontrib, one pass for all positions** (Radiance's way to get many sources' contributions at once, "
        "as for daylight coefficients: Monte Carlo path tracing from the sensors with shadow rays to the sources "
        "at every vertex, no ambient cache, which rcontrib forbids). One modifier per light position cannot "
        "work here: the 30 rectangles overlap, and each would shadow the others (a shadow ray to one source "
        "that hits another is discarded, source.c). So the light's swept area is cut along every rectangle's "
        f"edges into cells ({' and '.join(str(f['cells']) for _, f in results)} strips in the two scenes): each "
        "position's rectangle is exactly a union of cells, and frame `k` is `L_k` times the sum of its cells' "
        "contributions of unit radiance. `-c` makes a record the mean over a patch's sensors. Two ways:",
        "",
        "   a. **one emitter over the swept area, its contribution binned by cell**: the bin of a contribution "
        "is the cell holding the point where its shadow ray hit the emitter (`-f bins.cal -b cell_bin`, the "
        "idiom of sky patches in daylight coefficients). Radiance samples the emitter as one source cut into "
        "sub-sources (`-ds`), each by one shadow ray to a jittered point (`-dj 1`) that carries the "
        "sub-source's whole solid angle into the cell it falls in. So a cell's share is right only as the "
        "sub-sources shrink: at Radiance's default `-ds 0.2` the closed room's MSE stops falling near 0.02 "
        "whatever `-ad`; the sweep tries `-ds` 0.2, 0.05 and 0.025 (shadow rays per vertex grow as "
        "1 / ds^2, but not with the number of cells):",
        "",
        "          oconv materials.rad room.rad swept.rad > swept.oct",
        f"          {commands(results, BINS)}",
        "",
        "   b. **an emitter per cell**, each with a modifier of its own (`-M cells.txt`, the names): every vertex "
        "sends a shadow ray to every cell, one jittered point each (`-ds 0 -dj 1`); more rays, less noise per "
        "vertex:",
        "",
        "          oconv materials.rad room.rad cells.rad > cells.oct",
        f"          {commands(results, CELLS)}",
        "",
        "   These are the first scene's commands at one setting; every row of the tables below is the same command "
        "with its row's setting (`-ds`, `-ab`, `-ad`, `-lw`; `-c` the sensors per patch: 1, 4, 9 or 16 for "
        "1 x 1 to 4 x 4; the paper room's `-bn` is its number of cells). "
        "Quality: `-ad` (first-bounce rays per sensor; every later bounce continues one ray, there being no "
        "cache), `-lw` (Russian roulette below that weight, unbiased with `-lr 0`), `-ab` high enough that the "
        "bounce cap costs little. The bin expression also drops rays that reach an emitter from behind: "
        "see below.",
        "2. **rtrace per frame, no cache**: the same path tracing, one frame at a time with that frame's "
        "emitter (one shadow ray per sub-source instead of one per cell):",
        "",
        "        oconv materials.rad room.rad frameK.rad > frameK.oct",
        f"        {commands(results, UNCACHED)}",
        "",
        "3. **rtrace per frame, with the ambient cache** (the usual route for illuminance at many points: "
        "irradiance caching interpolates indirect light between cached hemisphere samples, fast per point "
        "but biased), a fresh cache file per frame shared by the 2 processes:",
        "",
        f"        {commands(results, CACHED)}",
        "",
        "   Quality: `-ab` (bounces), `-ad`/`-as` (hemisphere samples and super-samples per cached value), "
        "`-aa`/`-ar` (cache accuracy and resolution).",
        "",
        "The rtrace routes sample the emitter at sub-sources of at most 0.1 of their distance, at their "
        "centres (`-ds 0.1 -dj 0`); no route culls sources (`-dt 0 -dc 1`).",
        "",
        "## Where the models differ, and what it costs Radiance",
        "",
        "- **Radiance's light is a surface.** relight's light is no geometry: it neither blocks nor reflects. "
        "An `illum` with no alternate material comes closest: rays pass through it from behind (the ceiling "
        "above it still sees the room; a `light` polygon would be black there), but an indirect ray that "
        "reaches its emitting side stops (source.c, `badcomponent`: its light is already counted by the "
        "shadow rays), so the ceiling behind the emitter is hidden from the room. In the one-pass route all "
        "cells are present at once, so what is hidden is the union of the 30 rectangles, not one. Measured "
        "as the mean B against the reference at each route's finest setting: rcontrib "
        + ", ".join(f"{facts['name']} {100 * finest_bias(points, BINS):+.2f} %" for points, facts in results)
        + "; rtrace without cache " + ", ".join(f"{facts['name']} {100 * finest_bias(points, UNCACHED):+.2f} %"
                                                for points, facts in results)
        + " (this includes each route's own bias: the bounce cap, the cache). Whose offset it is: on the closed "
        "room relight's hit-point walk is checked against an independent finer form-factor solve averaged back "
        "(`tests/method_checks.rs`, `hit_point_walk_matches_a_finer_solve_averaged_back`), and the per-frame "
        "route, with one rectangle present, is offset less than the one-pass route, with all 30: the offset "
        "follows the hidden area. The paper room has no reference independent of relight; its offset is not "
        "split here between the hidden ceiling and any other cause.",
        "- **rcontrib credits a modifier with every ray that hits its surface** (rcontrib.c, `trace_contrib`), "
        "including indirect rays passing through an `illum` from behind, with all the radiance seen through "
        "it: in a trial without the test below, the ceiling above the light came out about twice as bright. The bin expression `-b` keeps only "
        "rays that reach a cell from its emitting side (a negative bin is ignored); shadow rays always do.",
        "- **Bounces.** relight's walks end by absorption only; Radiance caps them at `-ab` (beyond it, the "
        "ambient value `-av`, here 0). With mean reflectance 0.8 (the paper room) `-ab 8` leaves out roughly "
        f"0.8^9 = 13 % of the light: the ambient-cache row with `-ab 8` is {ab8_bias(results)} off in mean B. "
        "The path-tracing routes set `-ab` at 12 and 24 and end paths by Russian roulette well before (a check "
        "on the paper room, binned rcontrib at `-ds 0.2`, 1 x 1 sensors: `-ab 64` instead of 24 moved the mean B "
        "by 0.05 %, within that run's noise).",
        "- **Both sides.** relight counts light arriving on either side of a patch; the sensors face the "
        "front only. Every back side here is dark (inside a closed box or outside the room): a check with "
        "sensors on the back of every patch found at most "
        + ", ".join(f"{facts['name']} {facts['back_max']:.2g} W/m^2 (mean front H {facts['front_mean']:.2g})"
                    for _, facts in results) + ".",
        "",
    ]
    lines += [
        "## Not tried",
        "",
        "- Photon mapping (`mkpmap -apC`, contribution photons, which rcontrib can read): density estimates, "
        "biased by their bandwidth, a different trade of accuracy for time; this page compares estimators "
        "that converge to the answer.",
        "- Reusing an ambient cache across frames: its values hold the indirect light of one light position.",
        "- `rfluxmtx`: a front end that builds rcontrib commands; the engine is the same.",
        "",
    ]
    for points, facts in results:
        lines += [
            f"## {facts['title']}",
            "",
            f"{facts['patches']} patches, {facts['frames']} frames; Radiance: {facts['sensors']} sensors, "
            f"{facts['cells']} cells for rcontrib, rtrace measured on frames "
            f"{', '.join(str(k + 1) for k in facts['rtrace_frames'])}. Reference: {facts['reference_runs']} relight "
            f"renders of N = {facts['reference_paths']} per position; RMS of its own error "
            f"{facts['reference_rms']:.2g} W/m^2 (mean B {facts['mean_b']:.3g} W/m^2).",
            "",
            f"![time against error](peers/{facts['name']}.svg)",
            "",
            "Left: wall seconds; right: CPU seconds (both tools' user + system time). Each Radiance marker of the "
            "binned route is one setting (`-ds`, sensors, `-ad` vary together); the lines join settings of one knob.",
            "",
            table(points),
            "",
        ]
    lines += ["Raw results: [`peers/results.json`](peers/results.json) (`python3 docs/bench/peers.py --report-only` "
              "rewrites this page and the charts from it).", ""]
    return "\n".join(lines)


def write_outputs(out, results, meta):
    """The charts, the raw results (everything the report is made of) and the report."""
    (out / "peers").mkdir(exist_ok=True)
    for points, facts in results:
        chart(points, facts, out / "peers" / f"{facts['name']}.svg")
    raw = dict(meta=meta, scenes=[dict(facts=facts, points=points) for points, facts in results])
    (out / "peers/results.json").write_text(json.dumps(raw, indent=1) + "\n")
    (out / "peers.md").write_text(report(results, meta))


def start():
    """Builds relight's release binary; returns a fresh work folder, the start time and a log."""
    subprocess.run(["cargo", "build", "--release", "-q", "-p", "relight"], cwd=ROOT, check=True)
    started = time.time()
    return (pathlib.Path(tempfile.mkdtemp(prefix="relight-peers-")), started,
            lambda m: print(f"[{time.time() - started:6.0f} s] {m}", flush=True))


def rounds_only():
    raw = json.loads((ROOT / "docs/peers/results.json").read_text())
    work, started, log = start()
    load_start = os.getloadavg()[0]
    for scene in raw["scenes"]:
        rounds_again(scene["facts"]["name"], SWEEPS[scene["facts"]["name"]], scene["facts"], work, log)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    raw["meta"]["rounds"] = dict(date=time.strftime("%Y-%m-%d", time.gmtime()), minutes=(time.time() - started) / 60,
                                 load_start=load_start, load_end=os.getloadavg()[0], relight=commit.strip())
    write_outputs(ROOT / "docs", [(s["points"], s["facts"]) for s in raw["scenes"]], raw["meta"])
    log(f"wrote {ROOT / 'docs/peers.md'}")
    shutil.rmtree(work)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke test of every step (numbers meaningless)")
    parser.add_argument("--report-only", action="store_true",
                        help="rewrite docs/peers.md and the charts from docs/peers/results.json, measuring nothing")
    parser.add_argument("--rounds-only", action="store_true",
                        help="time the paired rounds of docs/peers/results.json's best settings again (for an idle "
                             "machine: minutes), keeping its sweep, and rewrite docs/peers.md")
    args = parser.parse_args()
    if args.report_only:
        raw = json.loads((ROOT / "docs/peers/results.json").read_text())
        write_outputs(ROOT / "docs", [(s["points"], s["facts"]) for s in raw["scenes"]], raw["meta"])
        return
    if args.rounds_only:
        return rounds_only()
    work, started, log = start()
    load_start = os.getloadavg()[0]
    results = []
    for name, sweep in SWEEPS.items():
        results.append(measure_scene(name, dict(sweep, **QUICK[name]) if args.quick else sweep, work, log))
    meta = dict(cores=os.cpu_count(), date=time.strftime("%Y-%m-%d", time.gmtime()), minutes=(time.time() - started) / 60,
                radiance=radiance_version(), pyradiance=importlib.metadata.version("pyradiance"), load_start=load_start,
                load_end=os.getloadavg()[0])
    out = work if args.quick else ROOT / "docs"
    write_outputs(out, results, meta)
    log(f"wrote {out / 'peers.md'}")
    if not args.quick:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
