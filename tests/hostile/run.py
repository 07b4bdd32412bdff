#!/usr/bin/env python3
"""The hostile-input suite: cases generated from a seed over every input relight takes (job
keys, command-line flags, OBJ, MTL, the files named, checkpoint bytes, RPC messages), each run
against the built binaries with a time limit and an address-space limit, each given a verdict.

    python3 tests/hostile/run.py [--bin target/debug] [--seed 1] [--write docs/reliability.md]

Pass: exit code 2 with one line `error: ...` on stderr (a refusal; warnings may precede it), or
exit 0 where the input is valid. Fail: a panic (101), a signal (an abort on a failed
allocation under the limit included), the time limit, a refusal of several lines, exit 1 for
bad input, or a case that expected a refusal and got a render (and the reverse). RPC cases
pass when the coordinator answers with a gRPC status, stays healthy and small, and still
finishes the job with the in-process render's bits. Exits 1 if any case fails. Python 3, no
packages beyond the standard library (`relight-probe` is built with the tests).
"""
import argparse
import hashlib
import json
import os
import random
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TIME_LIMIT = 20.0
MEMORY_LIMIT = 4 << 30
# The memory relight may plan for (its size checks), well under the address-space limit, which
# also counts thread stacks and allocator arenas.
BUDGET = "2G"
TOKEN = "hostile-token-0123456789abcdef"

GOOD_JOB = {
    "top": {"scene": '"room.obj"', "method": '"reuse"', "paths": "10", "seed": "1"},
    "light": {"u": "[0.2, 0.0, 0.0]", "v": "[0.0, 0.0, 0.2]", "power": "[10.0, 10.0, 10.0]",
              "positions": "[[0.5, 0.9, 0.5]]"},
    "camera": None,
}
GOOD_OBJ = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 1 4 3 2\n"
GOOD_MTL = "newmtl white\nKd 0.5 0.5 0.5\n"
CAMERA = {"eye": "[0.5, 0.5, -1.0]", "look_at": "[0.5, 0.5, 0.0]", "width": "8", "height": "8"}


class Case:
    def __init__(self, category, what, expect, run):
        self.category, self.what, self.expect, self.run = category, what, expect, run
        self.code = self.seconds = self.mib = None
        self.verdict, self.outcome = "fail", ""


def toml(job):
    lines = [f"{k} = {v}" for k, v in job["top"].items()]
    for table in ("light", "camera"):
        if job.get(table) is not None:
            lines.append(f"[{table}]")
            lines += [f"{k} = {v}" for k, v in job[table].items()]
    return "\n".join(lines) + "\n"


def limited():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
    os.setsid()


def bounded(argv, timeout=TIME_LIMIT, stdin=None):
    """Runs argv with the limits; (exit code or -signal, seconds, peak RSS MiB, stderr, timed out)."""
    env = dict(os.environ, RELIGHT_MEMORY_LIMIT=BUDGET)
    with tempfile.TemporaryFile() as err:
        start = time.monotonic()
        p = subprocess.Popen(argv, stdin=stdin or subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                             preexec_fn=limited, env=env)
        timed_out = False
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - start > timeout:
                timed_out = True
                os.killpg(p.pid, signal.SIGKILL)
                pid, status, usage = os.wait4(p.pid, 0)
                break
            time.sleep(0.005)
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        stderr = err.read().decode("utf-8", "replace")
    return p.returncode, time.monotonic() - start, usage.ru_maxrss / 1024, stderr, timed_out


def judge(case, code, timed_out, stderr):
    lines = [l for l in stderr.strip().splitlines() if l.strip()]
    errors = [l for l in lines if l.startswith("error:")]
    if timed_out:
        return "fail", f"no end within {TIME_LIMIT:.0f} s"
    if "panicked" in stderr or code == 101:
        return "fail", "panic: " + next((l for l in lines if "panicked" in l), "")
    if "memory allocation" in stderr:
        return "fail", "out of memory: " + errors[-1] if errors else "out of memory"
    if code is not None and code < 0:
        return "fail", f"killed by signal {-code}"
    if code == 2:
        others = [l for l in lines if not l.startswith(("error:", "warning:", "relight: "))]
        if len(errors) != 1 or lines[-1] != errors[0] or others:
            return "fail", "not one line: " + " | ".join(lines)[:200]
        if case.expect == "accept":
            return "fail", "refused a valid input: " + errors[0]
        return "pass", errors[0]
    if code == 0:
        if case.expect == "refuse":
            return "fail", "accepted: ran to the end"
        return "pass", "ran to the end"
    return "fail", f"exit {code}: " + (lines[-1] if lines else "")


class Suite:
    def __init__(self, bin_dir, seed, tmp):
        self.bin, self.rng, self.tmp = Path(bin_dir), random.Random(seed), Path(tmp)
        self.cases, self.count, self.failed_early = [], 0, []
        (self.tmp / "token").write_text(TOKEN)

    def relight(self):
        return str(self.bin / "relight")

    def folder(self):
        self.count += 1
        d = self.tmp / f"case{self.count:03d}"
        d.mkdir()
        return d

    def render_case(self, category, what, expect, job=None, obj=GOOD_OBJ, mtl=GOOD_MTL, flags=(), setup=None):
        """A case that writes a job folder and runs `relight render` on it."""
        def run():
            d = self.folder()
            (d / "job.toml").write_text(toml(job or GOOD_JOB) if not isinstance(job, str) else job)
            for name, text in (("room.obj", obj), ("room.mtl", mtl)):
                (d / name).write_bytes(text if isinstance(text, bytes) else text.encode())
            if setup:
                setup(d)
            return bounded([self.relight(), "render", str(d / "job.toml"), "--quiet", "--out", str(d / "out"),
                            *flags])
        self.cases.append(Case(category, what, expect, run))

    # --- job keys -----------------------------------------------------------------------
    def job_keys(self, count):
        keys = [("top", "paths"), ("top", "seed"), ("top", "method"), ("top", "walk"), ("top", "patch_size"),
                ("top", "reuse_window"), ("top", "scene"), ("top", "samples"), ("light", "u"), ("light", "v"),
                ("light", "power"), ("light", "positions"), ("light", "powers"), ("light", "turn"),
                ("light", "path"), ("camera", "eye"), ("camera", "width"), ("camera", "height"),
                ("camera", "fov_y_deg"), ("camera", "up"), ("camera", "shading")]
        values = ["0", "-1", "1e308", "-1e308", "9223372036854775807", "18446744073709551616", "nan", "inf",
                  "-0.0", '"text"', "[]", "[1.0, 2.0]", "[1.0, 2.0, 3.0, 4.0]", "[[0.5, 0.9, 0.5]]", "{}", "true",
                  "1e-300", "1e-45", '"' + "x" * 100_000 + '"', "[0.0, 0.0, 0.0]", "[nan, 0.0, 0.0]",
                  "{ from = [0, 0, 0], to = [1, 0, 0], frames = 100001 }",
                  "{ from = [0, 0, 0], to = [1, 0, 0], frames = -5 }", "{ axis = [0, 0, 0], degrees = 90 }",
                  "[" + ", ".join(["[0.5, 0.9, 0.5]"] * 100_001) + "]", "16385", "3"]
        pairs = self.rng.sample([(t, k, v) for t, k in keys for v in values], count)
        for table, key, value in pairs:
            job = json.loads(json.dumps(GOOD_JOB))
            if table == "camera":
                job["camera"] = dict(CAMERA)
            if key == "path":
                job["light"].pop("positions")
            job[table][key] = value
            expect = "refuse" if self.surely_bad(table, key, value) else "either"
            self.render_case("job key", f"{table}.{key} = {value[:40]}", expect, job=job)

    @staticmethod
    def surely_bad(table, key, value):
        vector = key in ("u", "v", "power", "eye", "up")
        if vector and value in ("[1.0, 2.0]", "[1.0, 2.0, 3.0, 4.0]", "[nan, 0.0, 0.0]", "[]"):
            return True
        return value in ("nan", "inf", "{}", "[]") or key == "samples"

    def curated_jobs(self):
        four = dict(GOOD_JOB, light=dict(GOOD_JOB["light"], u="[0.2, 0.0, 0.0, 1.0]"))
        self.render_case("job key", "light.u of 4 numbers (was accepted)", "refuse", job=four)
        eye = dict(GOOD_JOB, camera=dict(CAMERA, eye="[0.5, 0.5, -1.0, 7.0]"))
        self.render_case("job key", "camera.eye of 4 numbers (was accepted)", "refuse", job=eye)
        for size in ("1e-9", "1e-6", "1e-4", "1e-50"):
            job = dict(GOOD_JOB, top=dict(GOOD_JOB["top"], patch_size=size))
            self.render_case("job key", f"patch_size = {size} (panicked / 240 GB / grew)", "refuse", job=job)
        light = {k: v for k, v in GOOD_JOB["light"].items() if k != "positions"}
        light["path"] = "{ from = [0.4, 0.9, 0.5], to = [0.6, 0.9, 0.5], frames = 100000 }"
        long = dict(GOOD_JOB, top=dict(GOOD_JOB["top"], patch_size="0.001", paths="1"), light=light)
        self.render_case("job key", "100,000 frames x 1M patches (2.2 TiB sum)", "refuse", job=long)
        big = dict(GOOD_JOB, camera=dict(CAMERA, width="16384", height="16384"),
                   light=dict(GOOD_JOB["light"], positions="[" + ", ".join(["[0.5, 0.9, 0.5]"] * 50) + "]"))
        self.render_case("job key", "50 pictures of 16384^2 pixels", "refuse", job=big)
        for key, value, expect in (("sampling", '"sobol"', "refuse"), ("sampling", "1", "refuse"),
                                   ("sampling", '"mc"', "accept"), ("reuse_window", '"wide"', "refuse"),
                                   ("reuse_window", "2.5", "refuse"), ("reuse_window", "-1", "refuse"),
                                   ("reuse_window", '"auto"', "accept"), ("reuse_window", '"full"', "accept"),
                                   ("continuations", "0", "refuse"), ("continuations", "17", "refuse"),
                                   ("continuations", "1.5", "refuse"), ("continuations", '"many"', "refuse"),
                                   ("continuations", "3", "accept"), ("continuations", '"auto"', "accept")):
            job = dict(GOOD_JOB, top=dict(GOOD_JOB["top"], **{key: value}))
            self.render_case("job key", f"{key} = {value}", expect, job=job)
        self.render_case("flag", "--sampling halton", "refuse", flags=["--sampling", "halton"])
        self.render_case("flag", "--continuations 0", "refuse", flags=["--continuations", "0"])
        self.render_case("job key", "the good job", "accept")
        self.render_case("job key", "a job that is not TOML", "refuse", job="\x00\x01 binary [[[")

    # --- flags --------------------------------------------------------------------------
    def flags(self, count):
        options = {"--threads": ["0", "1", "3", "100000", "-1", "abc", "18446744073709551616"],
                   "--local-workers": ["100000", "65", "-1"],
                   "--paths": ["0", "1099511627777", "-5", "1.5"],
                   "--seed": ["-1", "18446744073709551615", "18446744073709551616"],
                   "--batch-size": ["0", "1", "18446744073709551615", "-3"],
                   "--method": ["quantum", ""], "--resume": [None], "--bogus": [None]}
        pairs = [(f, v) for f, vs in options.items() for v in vs]
        for flag, value in self.rng.sample(pairs, min(count, len(pairs))):
            argv = [flag] if value is None else [flag, value]
            bad = (flag, value) in {("--threads", "100000"), ("--local-workers", "100000"), ("--threads", "0"),
                                    ("--paths", "0"), ("--batch-size", "0"), ("--method", "quantum"),
                                    ("--resume", None), ("--bogus", None)}
            self.render_case("flag", " ".join(argv), "refuse" if bad else "either", flags=argv)

    # --- OBJ and MTL ----------------------------------------------------------------------
    def mutated(self, text, corpus):
        data = bytearray(text.encode())
        for _ in range(1 + self.rng.randrange(4)):
            at = self.rng.randrange(len(data) + 1)
            kind = self.rng.randrange(3)
            if kind == 0 and at < len(data):
                del data[at]
            elif kind == 1:
                data[at:at] = self.rng.choice(corpus).encode()
            elif at < len(data):
                data[at] = ord(self.rng.choice("0123456789 -.e/#\nvfK"))
        return bytes(data)

    def objs(self, count):
        corpus = ["99999999999999999999", "-2147483649", "1e39", "3.5e38", "nan", "inf", "/", "#", "\n", "f ",
                  "v ", "usemtl ", "mtllib ", "-0", "0x10", "\t", "\r"]
        for _ in range(count):
            obj = self.mutated(GOOD_OBJ, corpus)
            self.render_case("OBJ", "mutated: " + obj.decode("utf-8", "replace")[:60].replace("\n", "\\n"),
                             "either", obj=obj)
        disc = "mtllib room.mtl\nusemtl white\n" + "".join(f"v {i} 0 {i * i % 7}\n" for i in range(300)) + \
               "f " + " ".join(str(i) for i in range(1, 301)) + "\n"
        million = "mtllib room.mtl\nusemtl white\n" + "v 0 0 0\n" * 200_000 + "v 1 0 0\nv 0 0 1\nf -3 -2 -1\n"
        curated = [
            ("a 300-vertex face", "refuse", disc),
            ("binary junk", "refuse", bytes(self.rng.randrange(256) for _ in range(65536))),
            ("empty", "refuse", ""),
            ("vertices of 1e38 (finite in f32)", "either", GOOD_OBJ.replace("v 1 0 0", "v 1e38 0 0")),
            ("a vertex of 3.5e38 (infinite in f32)", "refuse", GOOD_OBJ.replace("v 1 0 0", "v 3.5e38 0 0")),
            ("mtllib /dev/zero", "refuse", GOOD_OBJ.replace("mtllib room.mtl", "mtllib /dev/zero")),
            ("mtllib /dev/urandom", "refuse", GOOD_OBJ.replace("mtllib room.mtl", "mtllib /dev/urandom")),
            ("mtllib naming a folder", "refuse", GOOD_OBJ.replace("mtllib room.mtl", "mtllib .")),
            ("mtllib naming the OBJ itself", "refuse", GOOD_OBJ.replace("mtllib room.mtl", "mtllib room.obj")),
            ("200,000 repeated vertices, one face", "either", million),
            ("a vertex line of 10 MB (5M numbers: x y z w read, the rest not)", "either",
             GOOD_OBJ + "v " + "0 " * 5_000_000 + "\n"),
            ("an index past i64", "refuse", GOOD_OBJ.replace("f 1 4 3 2", "f 1 4 3 99999999999999999999")),
            ("CRLF and a byte-order mark", "accept", "\ufeff" + GOOD_OBJ.replace("\n", "\r\n")),
        ]
        for what, expect, obj in curated:
            self.render_case("OBJ", what, expect, obj=obj)

    def mtls(self, count):
        corpus = ["Kd ", "newmtl ", "1.0", "-0.1", "nan", "1e400", "map_Kd ", "v ", "f 1 2 3", "\n", "#"]
        for _ in range(count):
            mtl = self.mutated(GOOD_MTL, corpus)
            self.render_case("MTL", "mutated: " + mtl.decode("utf-8", "replace")[:60].replace("\n", "\\n"),
                             "either", mtl=mtl)
        curated = [
            ("the OBJ as its MTL", "refuse", GOOD_OBJ),
            ("a picture's bytes", "refuse", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(200)),
            ("Kd 1 1 1 (no finite radiosity)", "refuse", "newmtl white\nKd 1 1 1\n"),
            ("Kd of 2 numbers", "refuse", "newmtl white\nKd 0.5 0.5\n"),
            ("an unknown statement", "refuse", GOOD_MTL + "frobnicate 3\n"),
            ("statements but no newmtl", "refuse", "Ns 10\nillum 2\n"),
            ("100,000 materials", "either", "".join(f"newmtl m{i}\nKd 0.5 0.5 0.5\n" for i in range(100_000)) +
             GOOD_MTL),
            ("a Blender export", "accept", "newmtl white\nNs 250\nKa 1 1 1\nKd 0.5 0.5 0.5\nKs 0.5 0.5 0.5\n"
             "Ke 0 0 0\nNi 1.45\nd 1\nillum 2\nmap_Bump -bm 1 n.png\n"),
        ]
        for what, expect, mtl in curated:
            self.render_case("MTL", what, expect, mtl=mtl)

    # --- the files named ----------------------------------------------------------------
    def files(self):
        def scene(path):
            return dict(GOOD_JOB, top=dict(GOOD_JOB["top"], scene=f'"{path}"'))
        for device in ("/dev/zero", "/dev/urandom", "/dev/null"):
            self.render_case("file", f"scene = {device}", "refuse", job=scene(device))

        def fifo(d):
            (d / "room.obj").unlink()
            os.mkfifo(d / "room.obj")

        def link(d):
            (d / "room.mtl").unlink()
            os.symlink("/dev/zero", d / "room.mtl")
        self.render_case("file", "the OBJ is a FIFO without a writer (hung)", "refuse", setup=fifo)
        self.render_case("file", "the MTL is a symlink to /dev/zero", "refuse", setup=link)
        self.render_case("file", "scene = a folder", "refuse", job=scene("."))
        self.render_case("file", "scene = a missing file", "refuse", job=scene("missing.obj"))
        self.render_case("file", "a 17 MiB job file (a valid one)", "refuse",
                         job=toml(GOOD_JOB) + "# " + "x" * (17 << 20) + "\n")

        def run_on(path, what):
            def run():
                d = self.folder()
                return bounded([self.relight(), "render", path, "--quiet", "--out", str(d / "out")])
            self.cases.append(Case("file", what, "refuse", run))
        run_on("/dev/zero", "the job is /dev/zero")
        run_on(str(self.tmp), "the job is a folder")

    # --- checkpoints --------------------------------------------------------------------
    def serve_argv(self, d, job, extra=()):
        return [self.relight(), "serve", str(job), "--quiet", "--paths", "12000", "--seed", "7", "--batch-size",
                "200", "--listen", "127.0.0.1:0", "--token-file", str(self.tmp / "token"), "--out", str(d / "out"),
                *extra]

    def make_checkpoint(self):
        """A real checkpoint of a seed-7 run with some batches done and some not."""
        d = self.tmp / "checkpoint-source"
        d.mkdir()
        job = ROOT / "scenes/convex_room/job.toml"
        log = open(d / "serve.log", "w+")
        serve = subprocess.Popen(self.serve_argv(d, job, ["--checkpoint-seconds", "0.1"]), stderr=log)
        address = None
        for _ in range(300):
            log.seek(0)
            found = [l.split("listening on ")[1].strip() for l in log if "listening on " in l]
            if found:
                address = found[0]
                break
            time.sleep(0.02)
        worker = subprocess.Popen([str(self.bin / "relight-worker"), "--coordinator", f"http://{address}",
                                   "--token-file", str(self.tmp / "token"), "--threads", "1", "--quiet"])
        path, data = d / "out/checkpoint.bin", b""
        for _ in range(500):
            if path.exists():
                data = path.read_bytes()
                try:
                    if len(data) > 100 and parse_checkpoint(data)["done"]:
                        break
                except (struct.error, IndexError):
                    pass
            time.sleep(0.01)
        serve.kill()
        worker.kill()
        serve.wait()
        worker.wait()
        self.checkpoint_out = d / "out"  # the frames written before it (a resume needs them)
        return data

    def checkpoints(self):
        original = self.make_checkpoint()
        try:
            c = parse_checkpoint(original)
        except (struct.error, IndexError):
            failed = Case("checkpoint", "making a checkpoint of format 06 to edit", "accept", None)
            failed.outcome = f"the coordinator wrote {len(original)} bytes of another format"
            self.failed_early = [failed]
            return
        job = ROOT / "scenes/convex_room/job.toml"

        def resume_case(what, expect, data):
            def run():
                d = self.folder()
                (d / "out").mkdir()
                if isinstance(data, str):
                    os.symlink(data, d / "out/checkpoint.bin")
                else:
                    (d / "out/checkpoint.bin").write_bytes(data)
                return bounded(self.serve_argv(d, job, ["--resume"]), timeout=5 if expect == "refuse" else 60)
            self.cases.append(Case("checkpoint", what, expect, run))
        for _ in range(8):
            at = self.rng.randrange(len(original))
            damaged = bytearray(original)
            damaged[at] ^= 1 << self.rng.randrange(8)
            resume_case(f"a flipped bit at byte {at}", "refuse", bytes(damaged))
        for _ in range(4):
            cut = self.rng.randrange(len(original))
            resume_case(f"cut to {cut} bytes", "refuse", original[:cut])
        first = c["done"][0]
        forged = [
            ("a batch id twice (re-checksummed)", dict(done=[first] + c["done"])),
            ("every batch marked done (re-checksummed)", dict(done=[done_batch(c, b) for b in range(c["batches"])])),
            ("one path more in the sum (re-checksummed)", dict(paths=c["paths"] + 1)),
            ("a done id out of range (re-checksummed)", dict(done=c["done"][:-1] + [done_batch(c, c["batches"])])),
            ("ids out of order (re-checksummed)", dict(done=list(reversed(c["done"])) if len(c["done"]) > 1
                                                       else [first, done_batch(c, 0)])),
            ("a batch's author that is no identity (re-checksummed)",
             dict(done=[first[:4] + (c["identities"],)] + c["done"][1:])),
            ("a path range other than the plan's (re-checksummed)",
             dict(done=[(first[0], first[1], first[2] - 1) + first[3:]] + c["done"][1:])),
            ("a value no batch can deposit (re-checksummed)", dict(value=1 << 62)),
            ("another seed in the identity (re-checksummed)", dict(identity=c["identity"].replace(b"seed = 7",
                                                                                                 b"seed = 8"))),
            ("an identity that is not text (re-checksummed)", dict(identity=b"\xff\xfe" * 10)),
            ("frames written that no batch made final (re-checksummed)",
             dict(first_held=c["first_held"] + c["held"], held=0, values=b"")),
        ]
        for what, change in forged:
            resume_case(what, "refuse", write_checkpoint(dict(c, **change)))
        long_identity = original[:8] + struct.pack("<Q", 1 << 40) + original[16:-32]
        resume_case("an identity length of 2^40 (re-checksummed)", "refuse",
                    long_identity + hashlib.sha256(long_identity).digest())
        resume_case("format 02's magic", "refuse", b"RLCKPT02" + original[8:])
        resume_case("format 04's magic (the whole sum, before frames streamed)", "refuse", b"RLCKPT04" + original[8:])
        resume_case("format 05's magic (no caught keys, authors or open audits)", "refuse", b"RLCKPT05" + original[8:])
        resume_case("format 06's magic (a ledger subtotal per key, not per shard)", "refuse", b"RLCKPT06" + original[8:])
        resume_case("a checkpoint that is /dev/zero", "refuse", "/dev/zero")
        resume_case("not a checkpoint at all", "refuse", b"hello")

        def untouched():
            d = self.folder()
            shutil.copytree(self.checkpoint_out, d / "out")
            (d / "out/checkpoint.bin").write_bytes(original)
            return self.resume_to_the_end(d, job)
        self.cases.append(Case("checkpoint", "the untouched checkpoint resumes to the in-process bits", "accept",
                               untouched))

    def resume_to_the_end(self, d, job):
        """Resumes with a worker; passes (exit 0) only with the in-process render's bits."""
        start = time.monotonic()
        log = open(d / "serve.log", "w+")
        serve = subprocess.Popen(self.serve_argv(d, job, ["--resume"]), stderr=log, preexec_fn=limited)
        address = wait_for_address(log)
        worker = subprocess.Popen([str(self.bin / "relight-worker"), "--coordinator", f"http://{address}",
                                   "--token-file", str(self.tmp / "token"), "--threads", "1", "--quiet"])
        try:
            code = serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
            return None, time.monotonic() - start, 0, "", True
        worker.wait()
        reference = d / "reference"
        subprocess.run([self.relight(), "render", str(job), "--quiet", "--paths", "12000", "--seed", "7", "--out",
                        str(reference)], check=True)
        same = (d / "out/radiosity.npy").read_bytes() == (reference / "radiosity.npy").read_bytes()
        log.seek(0)
        text = log.read()
        return (code if same else 1), time.monotonic() - start, 0, text if same else text + "\nerror: other bits", False

    # --- RPC ----------------------------------------------------------------------------
    def rpcs(self, count):
        me, mine = "me", "mine"
        shape = dict(patches=600, frames=8, values_len=600 * 8 * 3)
        specs = [
            dict(rpc="register", protocol=0), dict(rpc="register", protocol=4294967295),
            dict(rpc="register", protocol=1, engine="0.0.0"), dict(rpc="register", protocol=1, engine=""),
            dict(rpc="register", protocol=1, name_len=1_000_000), dict(rpc="register", protocol=1, name_len=5_000_000),
            dict(rpc="register", protocol=1, threads=4294967295),
            dict(rpc="get_job", worker=0), dict(rpc="get_job", worker=18446744073709551615), dict(rpc="get_job", worker=me),
            dict(rpc="lease", worker=123456789, max_batches=1), dict(rpc="lease", worker=me, max_batches=4294967295),
            dict(rpc="lease", worker=me, max_batches=0, working_on_count=400_000, working_on_value=1),
            dict(rpc="lease", worker=me, max_batches=0, working_on_count=5_000_000, working_on_value=7),
            dict(rpc="lease", worker=me, max_batches=1, working_on_count=3, working_on_value=18446744073709551615),
            dict(rpc="submit", chunks=[]),
            dict(rpc="submit", chunks=[dict(shape, patches=601)]),
            dict(rpc="submit", chunks=[dict(shape, count=0)]),
            dict(rpc="submit", chunks=[dict(shape, count=4294967295)]),
            dict(rpc="submit", chunks=[dict(shape, offset=10**15)]),
            dict(rpc="submit", chunks=[dict(shape, values_len=300_000)]),
            dict(rpc="submit", chunks=[dict(shape, values_len=600_000, fill=1 << 63)]),
            dict(rpc="submit", chunks=[dict(shape, fill=18446744073709551615)]),
            dict(rpc="submit", chunks=[dict(shape, stats=False)]),
            dict(rpc="submit", chunks=[dict(shape, paths=1)]),
            dict(rpc="submit", chunks=[dict(shape, hits=18446744073709551615)]),
            dict(rpc="submit", chunks=[dict(shape, batch=10**9)]),
            dict(rpc="submit", chunks=[dict(shape, worker=424242)]),
            dict(rpc="submit", chunks=[dict(shape, count=2, values_len=100, stats=False),
                                       dict(shape, index=1, count=2, offset=100, batch=0, values_len=100)]),
            dict(rpc="submit", repeat=1000, chunks=[dict(shape, count=1000, values_len=1, stats=False)]),
            dict(rpc="submit", chunks=[dict(shape, frame_offset=7)]),
            dict(rpc="raw", hex=b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".hex()),
            dict(rpc="raw", hex=b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".hex() + "ffffff04" + "00" * 64),
            dict(rpc="raw", hex=b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".hex()[:30]),
            dict(rpc="raw", hex="16030100f4010000f00303" + "00" * 200),
            dict(rpc="raw", hex="00" * 1_000_000),
        ]
        specs.append(dict(rpc="raw", hex=bytes(self.rng.randrange(256) for _ in range(4096)).hex()))
        for auth in ("none", "wrong", "prefix", "long"):
            for rpc in ("register", "get_job", "lease", "submit"):
                specs.append(dict(rpc=rpc, auth=auth, worker=me, chunks=[shape] if rpc == "submit" else []))
        self.rng.shuffle(specs)
        specs = specs[:count]
        for i, spec in enumerate(specs):
            spec["id"] = i
        self.rpc_specs = specs

    def run_rpcs(self):
        """One coordinator, every RPC case through relight-probe, then a real worker to the end."""
        d = self.tmp / "rpc"
        d.mkdir()
        job = ROOT / "scenes/convex_room/job.toml"
        log = open(d / "serve.log", "w+")
        argv = [self.relight(), "serve", str(job), "--quiet", "--paths", "12000", "--batch-size", "1000",
                "--lease-seconds", "2", "--listen", "127.0.0.1:0", "--token-file", str(self.tmp / "token"),
                "--out", str(d / "out")]
        serve = subprocess.Popen(argv, stderr=log, preexec_fn=limited, env=dict(os.environ, RELIGHT_MEMORY_LIMIT=BUDGET))
        address = wait_for_address(log)
        probe = subprocess.Popen([str(self.bin / "relight-probe"), "--coordinator", f"http://{address}",
                                  "--token-file", str(self.tmp / "token")], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True)
        for spec in self.rpc_specs:
            probe.stdin.write(json.dumps(spec) + "\n")
            probe.stdin.flush()
            line = probe.stdout.readline()
            outcome = json.loads(line) if line else {"status": "the probe died", "seconds": 0, "healthy": False}
            case = Case("RPC", describe(spec), "either", None)
            case.code, case.seconds = outcome["status"], outcome["seconds"]
            case.mib = rss_mib(serve.pid)
            alive = serve.poll() is None
            clean = not outcome["status"].startswith(("no answer", "the probe", "cannot"))
            if alive and outcome["healthy"] and clean and case.mib < 1024:
                case.verdict, case.outcome = "pass", f"{outcome['status']}; healthy"
            else:
                case.outcome = f"{outcome['status']}; healthy {outcome['healthy']}; alive {alive}"
            self.cases.append(case)
        probe.stdin.close()
        probe.wait()
        worker = subprocess.Popen([str(self.bin / "relight-worker"), "--coordinator", f"http://{address}",
                                   "--token-file", str(self.tmp / "token"), "--threads", "1", "--quiet"])
        final = Case("RPC", "after every probe, a worker finishes the job with the in-process bits", "accept", None)
        start = time.monotonic()
        try:
            code = serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
            code = None
        worker.wait()
        reference = d / "reference"
        subprocess.run([self.relight(), "render", str(job), "--quiet", "--paths", "12000", "--out", str(reference)],
                       check=True)
        same = code == 0 and (d / "out/radiosity.npy").read_bytes() == (reference / "radiosity.npy").read_bytes()
        final.code, final.seconds = code, time.monotonic() - start
        final.verdict, final.outcome = ("pass", "same bits") if same else ("fail", f"exit {code}, bits differ")
        self.cases.append(final)

    def run(self, skip):
        self.cases = [c for c in self.cases if not any(s in c.what for s in skip)]
        for case in self.cases:
            code, seconds, mib, stderr, timed_out = case.run()
            case.code, case.seconds, case.mib = code, seconds, mib
            case.verdict, case.outcome = judge(case, code, timed_out, stderr)
            case.outcome = case.outcome.replace(str(self.tmp) + "/", "").replace(str(self.tmp), "TMP")
        self.run_rpcs()
        self.cases += self.failed_early


def describe(spec):
    parts = [f"{k}={v if not isinstance(v, str) or len(v) < 24 else v[:20] + '...'}" for k, v in spec.items()
             if k not in ("id", "chunks")]
    if spec.get("chunks"):
        parts.append(f"{len(spec['chunks'])} chunk(s): " + ", ".join(f"{k}={v}" for k, v in spec["chunks"][0].items()
                                                                   if k not in ("patches", "frames", "values_len")
                                                                   or v not in (600, 8, 14400)))
    return " ".join(parts)


def wait_for_address(log):
    for _ in range(1500):
        log.seek(0)
        found = [l.split("listening on ")[1].strip() for l in log if "listening on " in l]
        if found:
            return found[0]
        time.sleep(0.02)
    log.seek(0)
    raise SystemExit("the coordinator did not start: " + log.read()[-2000:])


def rss_mib(pid):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def parse_checkpoint(data):
    """Format RLCKPT07 (coordinator/cluster/src/checkpoint.rs): the identities, open audits and
    ledger (a subtotal per shard and span) are kept as their bytes (`trust`, `audits`, `ledger`),
    the done batches parsed."""
    at = 8
    (length,) = struct.unpack_from("<Q", data, at)
    at += 8
    identity = data[at:at + length]
    at += length
    header = struct.unpack_from("<18Q", data, at)
    at += 18 * 8
    total, size, batches, patches, frames, count, first_held, held, whole, identities, audits, ledger = header[:12]
    start = at
    for _ in range(identities):
        (caught,) = struct.unpack_from("<Q", data, at + 32)
        at += 40
        if caught:
            (reason,) = struct.unpack_from("<Q", data, at)
            at += 8 + reason
    trust = data[start:at]
    done = []
    for _ in range(count):
        b, first, end = struct.unpack_from("<3Q", data, at)
        (author,) = struct.unpack_from("<Q", data, at + 56)
        done.append((b, first, end, data[at + 24:at + 56], author))
        at += 64
    start = at
    for _ in range(audits):
        (claims,) = struct.unpack_from("<Q", data, at + 16)
        at += 24 + 40 * claims
    audit_bytes = data[start:at]
    start = at
    for _ in range(ledger):
        (span,) = struct.unpack_from("<Q", data, at + 16)
        at += 9 * 8 + patches * span * 3 * 8
    ledger_bytes = data[start:at]
    stats = list(struct.unpack_from("<6Q", data, at))
    at += 48
    return dict(identity=identity, total=total, size=size, batches=batches, patches=patches, frames=frames,
                done=done, first_held=first_held, held=held, whole=whole, stats=stats, paths=stats[0],
                identities=identities, audits=audits, ledger=ledger, counters=header[12:], trust=trust,
                audit_bytes=audit_bytes, ledger_bytes=ledger_bytes, values=data[at:len(data) - 32], value=None)


def done_batch(c, b, author=0):
    """Batch `b` of the plan as a checkpoint lists it, by `author`, with a zero digest."""
    return (b, b * c["size"], min((b + 1) * c["size"], c["total"]), b"\0" * 32, author)


def write_checkpoint(c):
    values = bytearray(c["values"])
    if c.get("value") is not None:
        values[:8] = struct.pack("<Q", c["value"])
    stats = [c["paths"]] + c["stats"][1:]
    body = b"RLCKPT07" + struct.pack("<Q", len(c["identity"])) + c["identity"]
    body += struct.pack("<12Q", c["total"], c["size"], c["batches"], c["patches"], c["frames"], len(c["done"]),
                        c["first_held"], c["held"], c["whole"], c["identities"], c["audits"], c["ledger"])
    body += struct.pack("<6Q", *c["counters"]) + c["trust"]
    body += b"".join(struct.pack("<3Q", b, first, end) + digest + struct.pack("<Q", author)
                     for b, first, end, digest, author in c["done"])
    body += c["audit_bytes"] + c["ledger_bytes"]
    body += struct.pack("<6Q", *stats) + bytes(values)
    return body + hashlib.sha256(body).digest()


def table(cases, seed, seconds):
    rows = []
    categories = []
    for case in cases:
        if case.category not in categories:
            categories.append(case.category)
    out = ["## The hostile-input suite", "",
           "Generated by `python3 tests/hostile/run.py --write docs/reliability.md` (seed "
           f"{seed}; CI runs it on every change). Each case runs against the built `relight`, `relight-worker` and "
           f"`relight-probe` with a {TIME_LIMIT:.0f} s time limit and a {MEMORY_LIMIT >> 30} GiB address-space limit "
           f"(`RLIMIT_AS`; relight plans for `RELIGHT_MEMORY_LIMIT={BUDGET}`). Pass: exit code 2 with one line "
           "`error: ...` (a refusal), or 0 where the input is valid; fail: a panic, a signal (an abort on a failed "
           "allocation included), the time limit, a refusal of several lines, exit 1, or the wrong one of refusal "
           "and render where the case says which. RPC cases pass when the coordinator answers with a gRPC status, "
           "still answers health, stays under 1 GiB resident, and finishes the job with the in-process bits after "
           "them all. `exit` is the exit code (RPC: the status), `MiB` the peak resident memory (RPC: the "
           "coordinator's), `s` the wall time. The limits these cases meet are listed in README.md "
           "(\"Limits\").", "",
           "Against relight 0.4.0 before issue #29's changes, this suite (less the case of 100,000 local workers, "
           "which started 1,500 processes there) failed 26 of 196 cases: vectors of four numbers and a 17 MiB job "
           "accepted; `patch_size` 1e-9 panicked, 1e-6, 1e-4 and 1e-50, a 2.2 TiB sum and 16384^2-pixel "
           "pictures ran out of memory; `--threads 100000`, `mtllib /dev/urandom`, `scene = \"/dev/urandom\"` "
           "and a FIFO scene never ended; command-line mistakes took several lines; an unknown MTL statement was "
           "read as a material library; and its checkpoints (format 02) could not be resumed safely. Its RPC "
           "cases passed then too.", "",
           f"{len(cases)} cases in {seconds:.0f} s: {sum(c.verdict == 'pass' for c in cases)} pass, "
           f"{sum(c.verdict != 'pass' for c in cases)} fail.", "",
           "| input | cases | pass | fail | slowest s | most MiB |", "|---|---:|---:|---:|---:|---:|"]
    for cat in categories:
        cs = [c for c in cases if c.category == cat]
        out.append(f"| {cat} | {len(cs)} | {sum(c.verdict == 'pass' for c in cs)} | "
                   f"{sum(c.verdict != 'pass' for c in cs)} | {max(c.seconds or 0 for c in cs):.2f} | "
                   f"{max(c.mib or 0 for c in cs):.0f} |")
    out += ["", "| # | input | case | expected | exit | s | MiB | verdict | outcome |",
            "|---:|---|---|---|---|---:|---:|---|---|"]
    for i, c in enumerate(cases, 1):
        cell = lambda t: str(t).replace("|", "\\|").replace("\n", " ")[:160]
        out.append(f"| {i} | {c.category} | {cell(c.what)} | {c.expect} | {c.code} | {c.seconds or 0:.2f} | "
                   f"{c.mib or 0:.0f} | {c.verdict} | {cell(c.outcome)} |")
    return "\n".join(out) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bin", default=str(ROOT / "target/debug"), help="folder of relight, relight-worker, "
                        "relight-probe")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--write", help="write the table here (e.g. docs/reliability.md)")
    parser.add_argument("--skip", action="append", default=[], help="leave out cases whose description has "
                        "this text (to run the suite against an old build that such a case would take down)")
    args = parser.parse_args()
    for name in ("relight", "relight-worker", "relight-probe"):
        if not (Path(args.bin) / name).exists():
            raise SystemExit(f"{args.bin}/{name} not found: run `cargo test --workspace` (or cargo build) first")
    start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="relight-hostile-") as tmp:
        suite = Suite(args.bin, args.seed, tmp)
        suite.job_keys(45)
        suite.curated_jobs()
        suite.flags(22)
        suite.objs(22)
        suite.mtls(14)
        suite.files()
        suite.checkpoints()
        suite.rpcs(60)
        suite.run(args.skip)
    seconds = time.monotonic() - start
    cases = suite.cases
    text = table(cases, args.seed, seconds)
    if args.write:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
        from doc_section import write_section
        write_section(args.write, "hostile", text)
    failed = [c for c in cases if c.verdict != "pass"]
    print(f"{len(cases)} hostile cases in {seconds:.0f} s: {len(cases) - len(failed)} pass, {len(failed)} fail")
    for c in failed:
        print(f"  FAIL [{c.category}] {c.what[:80]}: {c.outcome[:200]}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
