#!/usr/bin/env python3
"""The randomized fault matrix (issue #25 part 2): from a seed, runs of `relight serve` with 1-8
`relight-worker`s (their own key files), thread counts and batch sizes drawn per run, and faults
drawn per run: worker SIGKILL (and a restart) and SIGSTOP at random moments, coordinator SIGKILL
then `--resume` (checkpoints every 0.1 s, so kills land while one is written), a worker in its own
network namespace partitioned and healed, added latency, stalls and resets through the delaying
proxy (`netproxy`), a full disk under the output folder (a small tmpfs), and a worker that alters
results (RELIGHT_FAULT_CORRUPT_EVERY). Every run must end with radiosity.npy byte-identical to the
in-process render, or fail with a clear one-line message and then complete with `--resume` (the
disk made larger) to the same bytes. Namespaces and tmpfs need root; without root those faults
are not drawn.

    cargo build --workspace
    python3 tests/faults/matrix.py [--seed 1] [--runs 50] [--write docs/reliability.md]

CI runs a short slice (`--runs 6`). Exit status 1 if any run fails.
"""
import argparse, os, random, signal, shutil, socket, subprocess, sys, tempfile, time
from pathlib import Path

root = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(root / "tests"))
from doc_section import write_section  # noqa: E402

JOB = root / "scenes/convex_room/job.toml"
TOKEN = "matrix-token-0123456789abcdef"
RUN_SECONDS = 240
IS_ROOT = os.geteuid() == 0

# How each drawn fault reads in the table.
DESCRIBE = {
    "kill-worker": lambda v: f"kill worker at {v[0]:.1f}s{' + restart' if v[1] else ''}",
    "stop-worker": lambda v: f"SIGSTOP worker {v[1]:.1f}s at {v[0]:.1f}s",
    "kill-coordinator": lambda v: f"kill coordinator at {v:.1f}s + resume",
    "partition": lambda v: f"partition {v[1]:.1f}s at {v[0]:.1f}s",
    "proxy": lambda v: f"proxy {v} ms, stalls, resets",
    "full-disk": lambda v: f"disk {v} KiB",
    "corrupt": lambda v: f"corrupt every {v}",
}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sh(*args):
    return subprocess.run(args, capture_output=True, text=True)


class Run:
    """One drawn run: its parameters, faults and the processes it started."""

    def __init__(self, args, index, work):
        self.args, self.index = args, index
        rng = self.rng = random.Random(args.seed * 1_000_003 + index)
        self.workers = rng.randint(1, 8)
        self.threads = rng.choice([1, 2])
        self.batch = rng.choice([None, 1000, 3000, 10000])
        self.paths = rng.choice([60000, 120000])
        f = self.faults = {}
        if rng.random() < 0.35:
            f["kill-worker"] = (rng.uniform(0.2, 2.0), rng.random() < 0.5)
        if rng.random() < 0.3:
            f["stop-worker"] = (rng.uniform(0.2, 2.0), rng.uniform(0.5, 3.0))
        if rng.random() < 0.3:
            f["kill-coordinator"] = rng.uniform(0.3, 2.0)
        if IS_ROOT and rng.random() < 0.25:
            f["partition"] = (rng.uniform(0.2, 1.5), rng.uniform(1.0, 4.0))
        if rng.random() < 0.3:
            f["proxy"] = rng.choice([5, 15, 25])
        if IS_ROOT and rng.random() < 0.15:
            f["full-disk"] = rng.choice([64, 256, 1024])  # KiB of tmpfs under the output folder
        # A corrupting worker needs a healthy one beside it. It is drawn with coordinator kills too:
        # checkpoint format 07 keeps the caught keys, each batch's author, the open audits and the
        # ledger (docs/reliability.md, "Verified results").
        if self.workers >= 2 and rng.random() < 0.25:
            f["corrupt"] = rng.choice([1, 2, 3])
        self.dir = work / f"run{index}"
        self.procs, self.worker_procs = [], []
        self.netns = None
        self.applied = set()

    def describe(self):
        """The faults, each timed one marked if the job ended before it came."""
        parts = []
        for name, value in self.faults.items():
            text = DESCRIBE[name](value)
            timed = name in ("kill-worker", "stop-worker", "kill-coordinator", "partition")
            parts.append(text + (" (after the end)" if timed and name not in self.applied else ""))
        return "; ".join(parts) or "none"

    # --- processes -------------------------------------------------------------------------
    def serve_command(self, resume):
        cmd = [str(self.args.bin / "relight"), "serve", str(JOB), "--quiet", "--paths", str(self.paths),
               "--listen", self.listen, "--token-file", str(self.dir / "token"), "--out", str(self.out),
               "--lease-seconds", "2", "--checkpoint-seconds", "0.1" if "kill-coordinator" in self.faults else "1"]
        if self.batch:
            cmd += ["--batch-size", str(self.batch)]
        if "corrupt" in self.faults:
            cmd += ["--probation", "8", "--audit-budget", "1"]
        return cmd + (["--resume"] if resume else [])

    def start_coordinator(self, resume=False):
        log = open(self.dir / f"serve{'-resume' if resume else ''}-{len(self.procs)}.log", "w")
        self.coordinator = subprocess.Popen(self.serve_command(resume), stderr=log, stdout=subprocess.DEVNULL)
        self.coordinator_log = log.name
        self.procs.append(self.coordinator)

    def worker_command(self, k):
        url = f"http://127.0.0.1:{self.proxy_port if 'proxy' in self.faults else self.port}"
        prefix = []
        if self.netns and k == self.partitioned:
            url, prefix = f"http://{self.netns_address}:{self.port}", ["ip", "netns", "exec", self.netns]
        return prefix + [str(self.args.bin / "relight-worker"), "--coordinator", url, "--threads", str(self.threads),
                         "--quiet", "--connect-timeout", "60", "--token-file", str(self.dir / "token"),
                         "--key-file", str(self.dir / f"w{k}.key")]

    def start_worker(self, k):
        env = dict(os.environ)
        env.pop("RELIGHT_FAULT_CORRUPT_EVERY", None)
        if "corrupt" in self.faults and k == self.corrupting:
            env["RELIGHT_FAULT_CORRUPT_EVERY"] = str(self.faults["corrupt"])
        log = open(self.dir / f"worker{k}-{len(self.procs)}.log", "w")
        p = subprocess.Popen(self.worker_command(k), env=env, stderr=log, stdout=subprocess.DEVNULL)
        self.procs.append(p)
        self.worker_procs[k] = p
        return p

    def setup(self):
        self.dir.mkdir(parents=True)
        (self.dir / "token").write_text(TOKEN)
        self.out = self.dir / "out"
        self.out.mkdir()
        self.port = free_port()
        self.listen = f"127.0.0.1:{self.port}"
        self.corrupting = self.workers - 1  # never the victim of kills and stops (worker 0)
        self.partitioned = None
        if "full-disk" in self.faults:
            r = sh("mount", "-t", "tmpfs", "-o", f"size={self.faults['full-disk']}k", "tmpfs", str(self.out))
            if r.returncode != 0:
                raise RuntimeError(f"mount tmpfs: {r.stderr.strip()}")
        if "partition" in self.faults:
            self.make_netns()
        if "proxy" in self.faults:
            self.proxy_port = free_port()
            cmd = [str(self.args.bin / "netproxy"), "--to", f"127.0.0.1:{self.port}", "--listen",
                   f"127.0.0.1:{self.proxy_port}", "--delay-ms", str(self.faults["proxy"]), "--seed",
                   str(self.index + 1), "--stall-share", "0.2", "--reset-share", "0.2"]
            self.procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))

    def make_netns(self):
        """One worker in its own namespace behind a veth pair; the coordinator listens on all
        addresses. The partition takes the root side of the pair down."""
        name = f"rlfm{os.getpid() % 10000}x{self.index}"
        self.veth, subnet = f"rf{os.getpid() % 1000}x{self.index}", 100 + self.index % 150
        steps = [("netns", "add", name), ("-n", name, "link", "set", "lo", "up"),
                 ("link", "add", self.veth, "type", "veth", "peer", "name", "w0", "netns", name),
                 ("addr", "add", f"10.79.{subnet}.1/24", "dev", self.veth), ("link", "set", self.veth, "up"),
                 ("-n", name, "addr", "add", f"10.79.{subnet}.2/24", "dev", "w0"), ("-n", name, "link", "set", "w0", "up")]
        self.netns = name
        for step in steps:
            r = sh("ip", *step)
            if r.returncode != 0:
                raise RuntimeError(f"ip {' '.join(step)}: {r.stderr.strip()}")
        self.netns_address = f"10.79.{subnet}.1"
        self.listen = f"0.0.0.0:{self.port}"
        self.partitioned = 0 if self.workers == 1 else 1 % self.workers

    def cleanup(self):
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)
                    p.kill()
                except ProcessLookupError:
                    pass
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        if self.netns:
            sh("ip", "link", "del", self.veth)
            sh("ip", "netns", "del", self.netns)
        if "full-disk" in self.faults:
            sh("umount", "-l", str(self.out))
        shutil.rmtree(self.dir, ignore_errors=True)

    # --- the run ---------------------------------------------------------------------------
    def timeline(self):
        events = []
        f = self.faults
        if "kill-worker" in f:
            events.append((f["kill-worker"][0], "kill-worker"))
        if "stop-worker" in f:
            events.append((f["stop-worker"][0], "stop-worker"))
            events.append((f["stop-worker"][0] + f["stop-worker"][1], "cont-worker"))
        if "kill-coordinator" in f:
            events.append((f["kill-coordinator"], "kill-coordinator"))
        if "partition" in f:
            events.append((f["partition"][0], "partition"))
            events.append((f["partition"][0] + f["partition"][1], "heal"))
        return sorted(events)

    def act(self, what):
        victim = self.worker_procs[0]
        if what == "kill-worker":
            victim.kill()
            victim.wait()
            if self.faults["kill-worker"][1]:
                self.start_worker(0)
        elif what == "stop-worker":
            victim.send_signal(signal.SIGSTOP)
            self.stopped = victim
        elif what == "cont-worker" and self.stopped is not None:
            self.stopped.send_signal(signal.SIGCONT)
        elif what == "kill-coordinator":
            self.coordinator.kill()
            self.coordinator.wait()
            time.sleep(0.3)
            self.start_coordinator(resume=True)
        elif what == "partition":
            sh("ip", "link", "set", self.veth, "down")
        elif what == "heal":
            sh("ip", "link", "set", self.veth, "up")

    def wait_coordinator(self):
        """The coordinator's exit code (None after RUN_SECONDS). Workers that exited while it
        runs (told the job was done by a coordinator killed before its outputs) are started
        again after 3 s, as an operator would."""
        deadline, idle_since = time.monotonic() + RUN_SECONDS, None
        while self.coordinator.poll() is None:
            if time.monotonic() > deadline:
                return None
            gone = [k for k, p in enumerate(self.worker_procs) if p.poll() is not None
                    and not ("corrupt" in self.faults and k == self.corrupting) and p is not self.stopped]
            if len(gone) == len(self.worker_procs) - ("corrupt" in self.faults):
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 3:
                    self.restarted = True
                    for k in gone:
                        self.start_worker(k)
                    idle_since = None
            else:
                idle_since = None
            time.sleep(0.05)
        return self.coordinator.returncode

    def last_error(self):
        lines = [l for l in Path(self.coordinator_log).read_text().splitlines() if l.startswith("error:")]
        return lines[-1] if lines else ""

    def execute(self, reference):
        start = time.monotonic()
        self.setup()
        self.stopped, self.restarted = None, False
        self.start_coordinator()
        self.worker_procs = [None] * self.workers
        for k in range(self.workers):
            self.start_worker(k)
        for at, what in self.timeline():
            while time.monotonic() - start < at and self.coordinator.poll() is None:
                time.sleep(0.02)
            if self.coordinator.poll() is not None and what != "heal" and what != "cont-worker":
                continue
            self.act(what)
            self.applied.add({"cont-worker": "stop-worker", "heal": "partition"}.get(what, what))
        code = self.wait_coordinator()
        if code is None:
            return "FAIL: the coordinator did not finish in time", time.monotonic() - start
        outcome = ""
        if code != 0:
            message = self.last_error()
            # Clear: one line naming the command that goes on, or (nothing summed yet: no
            # checkpoint) naming the cause; either way a rerun with --resume completes it.
            nothing_yet = not (self.out / "checkpoint.bin").exists()
            if not message or ("--resume" not in message and not nothing_yet):
                return f"FAIL: exit {code} without a clear message ({message[:120]!r})", time.monotonic() - start
            outcome = f"failed ({short(message)}), then --resume: "
            if "full-disk" in self.faults:
                sh("mount", "-o", "remount,size=64m", str(self.out))
            for k, p in enumerate(self.worker_procs):
                if p.poll() is not None and not ("corrupt" in self.faults and k == self.corrupting):
                    self.start_worker(k)
            self.start_coordinator(resume=True)
            code = self.wait_coordinator()
            if code is None:
                return outcome + "FAIL: the resumed coordinator did not finish", time.monotonic() - start
            if code != 0:
                return outcome + f"FAIL: exit {code}: {self.last_error()[:120]}", time.monotonic() - start
        data = (self.out / "radiosity.npy").read_bytes()
        if data != reference:
            return outcome + "FAIL: radiosity.npy differs from the in-process render", time.monotonic() - start
        if "corrupt" in self.faults:
            p = self.worker_procs[self.corrupting]
            try:
                worker_code = p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                worker_code = None
            caught = any("returned a wrong result" in log.read_text() for log in self.dir.glob("serve*.log"))
            if worker_code != 5 and caught:
                return outcome + f"FAIL: the caught worker exited {worker_code}, not 5", time.monotonic() - start
            outcome += "caught, " if caught else "not caught (its wrong results were never sent), "
        if self.restarted:
            outcome += "workers started again, "
        return outcome + "same bits", time.monotonic() - start


def short(message):
    text = message.removeprefix("error: ")
    return text.split(" (the ")[0][:90]


def reference_of(args, paths, work, cache={}):
    if paths not in cache:
        out = work / f"reference-{paths}"
        subprocess.run([str(args.bin / "relight"), "render", str(JOB), "--paths", str(paths), "--out", str(out),
                        "--quiet"], check=True)
        cache[paths] = (out / "radiosity.npy").read_bytes()
        shutil.rmtree(out, ignore_errors=True)
    return cache[paths]


def table(args, rows, seconds):
    failed = sum(1 for r in rows if "FAIL" in r[-2])
    out = ["## The fault matrix", "",
           f"Generated by `python3 tests/faults/matrix.py --seed {args.seed} --runs {args.runs} --write "
           f"docs/reliability.md` on {time.strftime('%Y-%m-%d')} ({'as root' if IS_ROOT else 'not root: no namespaces or tmpfs'}); "
           "CI runs its first 6 runs (`.ci/run`). Each run: `relight serve` of `scenes/convex_room` with the "
           "drawn paths per position, a lease of 2 s, and 1-8 `relight-worker`s (their own key files, "
           "`--connect-timeout 60`); the faults drawn for it, at the times given from the start; the outcome "
           "against the in-process render of the same job. A run that fails must say so in one line naming "
           "`--resume`; it is then resumed (the disk made larger) and must end with the same bytes. A worker "
           "that alters results (`RELIGHT_FAULT_CORRUPT_EVERY=K`) runs with `--probation 8 --audit-budget 1`, "
           "so that its wrong results fall in its probation; it is drawn with coordinator kills too (checkpoint "
           "format 07 keeps the caught keys, each batch's author, the open audits and the ledger: see "
           "\"Verified results\").", "",
           f"{len(rows)} runs in {seconds:.0f} s: {len(rows) - failed} end with the in-process bytes, {failed} fail.", "",
           "| seed/run | workers | threads | batch | paths | faults | outcome | s |",
           "|---|---:|---:|---:|---:|---|---|---:|"]
    for seed_run, workers, threads, batch, paths, faults, outcome, s in rows:
        out.append(f"| {seed_run} | {workers} | {threads} | {batch or 'default'} | {paths:,} | {faults} | {outcome} | {s:.1f} |")
    return "\n".join(out) + "\n"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--first", type=int, default=0, help="the first run's index (to repeat one)")
    parser.add_argument("--bin", type=Path, default=root / "target/debug")
    parser.add_argument("--write")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="relight-faults-"))
    rows, start = [], time.monotonic()
    try:
        for index in range(args.first, args.first + args.runs):
            run = Run(args, index, work)
            reference = reference_of(args, run.paths, work)
            try:
                outcome, seconds = run.execute(reference)
            except Exception as e:  # a setup step that failed is the run's failure, said plainly
                outcome, seconds = f"FAIL: {e}", 0.0
            finally:
                run.cleanup()
            rows.append((f"{args.seed}/{index}", run.workers, run.threads, run.batch, run.paths, run.describe(),
                         outcome, seconds))
            print(f"run {index}: {run.workers} workers x {run.threads} threads, batch {run.batch or 'default'}, "
                  f"{run.describe()}: {outcome} ({seconds:.1f} s)", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = table(args, rows, time.monotonic() - start)
    if args.write:
        write_section(args.write, "fault-matrix", text)
    failed = [r for r in rows if "FAIL" in r[-2]]
    print(f"{len(rows)} runs: {len(rows) - len(failed)} same bits, {len(failed)} fail")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
