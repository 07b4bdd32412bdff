#!/usr/bin/env python3
"""Keeps deploy/ from rotting: launches the coordinator and workers with exactly the commands,
arguments and environment that the Compose file, the Kubernetes manifests and the Slurm script
use (container paths and host names mapped onto this machine), and checks that each run
finishes with radiosity.npy byte-identical to the in-process render of the same job.

    cargo build && python3 deploy/check.py          (needs PyYAML; .ci/run installs it)
Prints one line per check and a closing 'N passed, M failed'.
"""
import os, pathlib, shutil, socket, subprocess, sys, tempfile, time
import yaml

root = pathlib.Path(__file__).resolve().parents[1]
bin_dir = root / "target" / "debug"
results = []


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def reference(job):
    out = pathlib.Path(tempfile.mkdtemp(prefix="relight-deploy-ref-"))
    subprocess.run([bin_dir / "relight", "render", job, "--out", out, "--quiet"], check=True)
    return (out / "radiosity.npy").read_bytes()


class Mapping:
    """Container paths and service names -> this machine."""

    def __init__(self, work, port, token_paths, hosts):
        self.work, self.port = work, port
        self.token = work / "token"
        self.token.write_text(os.urandom(16).hex())
        self.rules = [("/scenes/", str(root / "scenes") + "/"), ("0.0.0.0:7878", f"127.0.0.1:{port}"), ("0.0.0.0:9100", "127.0.0.1:0")]
        self.rules += [(p, str(self.token)) for p in token_paths]
        self.rules += [(f"http://{h}:7878", f"http://127.0.0.1:{port}") for h in hosts]

    def arg(self, a):
        a = str(a)
        if a == "/out":
            return str(self.work / "out")
        for old, new in self.rules:
            a = a.replace(old, new)
        return a

    def command(self, cmd):
        exe = bin_dir / cmd[0]
        assert exe.exists(), f"{exe} missing: run cargo build"
        return [str(exe)] + [self.arg(a) for a in cmd[1:]]


def run_cluster(name, coordinator_cmd, worker_cmd, mapping, workers=2, env=None):
    job = next(a for a in mapping.command(coordinator_cmd) if a.endswith(".toml"))
    expected = reference(job)
    environment = dict(os.environ, **(env or {}))
    coordinator = subprocess.Popen(mapping.command(coordinator_cmd), env=environment, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    procs = [subprocess.Popen(mapping.command(worker_cmd), env=environment, stderr=subprocess.PIPE, text=True) for _ in range(workers)]
    try:
        code = coordinator.wait(timeout=300)
        worker_codes = [p.wait(timeout=60) for p in procs]
        got = (mapping.work / "out" / "radiosity.npy").read_bytes()
        ok = code == 0 and all(c == 0 for c in worker_codes) and got == expected
        detail = f"coordinator exit {code}, workers {worker_codes}, radiosity.npy {'identical' if got == expected else 'DIFFERS'}"
    except Exception as e:  # noqa: BLE001 - reported as a failed check
        ok, detail = False, f"{type(e).__name__}: {e}; coordinator said: {coordinator.stderr.read() if coordinator.poll() is not None else ''}"
    finally:
        for p in procs + [coordinator]:
            if p.poll() is None:
                p.kill()
    results.append((name, ok, detail))


def compose():
    spec = yaml.safe_load((root / "deploy/compose/compose.yaml").read_text())
    services = spec["services"]
    work = pathlib.Path(tempfile.mkdtemp(prefix="relight-deploy-compose-"))
    secret_paths = [f"/run/secrets/{name}" for name in spec["secrets"]]
    mapping = Mapping(work, free_port(), secret_paths, ["coordinator"])
    run_cluster("compose: coordinator + workers", services["coordinator"]["command"], services["worker"]["command"], mapping,
                env=services["worker"].get("environment"))


def kubernetes():
    docs = list(yaml.safe_load_all((root / "deploy/kubernetes/relight.yaml").read_text()))
    containers = {}
    for d in docs:
        if d["kind"] in ("Job", "Deployment"):
            c = d["spec"]["template"]["spec"]["containers"][0]
            mounts = {m["name"]: m["mountPath"] for m in c.get("volumeMounts", [])}
            containers[d["kind"]] = (c["command"] + c.get("args", []), mounts)
    (coord_cmd, coord_mounts), (worker_cmd, _) = containers["Job"], containers["Deployment"]
    service = next(d for d in docs if d["kind"] == "Service")["metadata"]["name"]
    work = pathlib.Path(tempfile.mkdtemp(prefix="relight-deploy-k8s-"))
    mapping = Mapping(work, free_port(), [coord_mounts["token"] + "/token"], [service])
    run_cluster("kubernetes: Job + Service + worker Deployment", coord_cmd, worker_cmd, mapping)


def slurm():
    """Runs the sbatch script itself, with stand-ins for srun and scontrol on one node."""
    work = pathlib.Path(tempfile.mkdtemp(prefix="relight-deploy-slurm-"))
    shims = work / "shims"
    shims.mkdir()
    (shims / "scontrol").write_text("#!/usr/bin/env bash\necho localhost\n")
    # srun: drop its own options, run the command once (one task per node, one node here).
    (shims / "srun").write_text('#!/usr/bin/env bash\nwhile [[ "$1" == --* ]]; do shift; done\nexec "$@"\n')
    for s in shims.iterdir():
        s.chmod(0o755)
    port = free_port()
    env = dict(os.environ, PATH=f"{shims}:{os.environ['PATH']}", RELIGHT_BIN=str(bin_dir), RELIGHT_PORT=str(port), SLURM_JOB_NODELIST="localhost")
    job = str(root / "scenes/cornell/job.toml")
    out = work / "out"
    expected = reference(job)
    p = subprocess.run(["bash", str(root / "deploy/slurm/relight.sbatch"), job, str(out)], env=env, capture_output=True, text=True, timeout=300)
    got = (out / "radiosity.npy").read_bytes() if (out / "radiosity.npy").exists() else b""
    results.append(("slurm: sbatch script with srun/scontrol stand-ins", p.returncode == 0 and got == expected,
                    f"exit {p.returncode}, radiosity.npy {'identical' if got == expected else 'DIFFERS'} {p.stderr[-300:] if p.returncode else ''}"))


for check in (compose, kubernetes, slurm):
    try:
        check()
    except Exception as e:  # noqa: BLE001
        results.append((check.__name__, False, f"{type(e).__name__}: {e}"))
for name, ok, detail in results:
    print(f"{'ok  ' if ok else 'FAIL'} {name}: {detail}")
failed = sum(1 for _, ok, _ in results if not ok)
print(f"deploy: {len(results) - failed} passed, {failed} failed")
sys.exit(1 if failed else 0)
