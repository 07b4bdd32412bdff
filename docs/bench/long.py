#!/usr/bin/env python3
"""Long animations (issue #24): memory that does not grow with the animation, plans that fit the farm.

Run by docs/bench/cluster.py (which writes its section into docs/cluster-benchmark.md), or alone:

    cargo build --release && python3 docs/bench/long.py

Jobs, all windowed reuse (W = 4) on the paper room, light moving across the room, no camera, small N
(memory tests: the sums' sizes follow patches x frames, the trace time N):
- 10,000 frames of the 11,115-patch room, N = 2: in-process, and through `relight serve` with two
  1-thread workers; peak RSS of each process (`/usr/bin/time -f %M`, the kernel's high-water mark);
  radiosity.npy compared between the two.
- 2,000 frames of a 42k-patch room (patch_size 0.065), N = 10: the default plan (how many batches),
  and the batches each of two workers traced (each worker's closing line).
- 1,000 frames of a 1.07M-patch room (patch_size 0.0126), N = 1, whose whole sum (25 GB) exceeds
  this machine's memory: through `relight serve` and two 1-thread workers; peaks and wall time.
"""
import json, os, pathlib, re, shutil, subprocess, sys, tempfile, threading, time

root = pathlib.Path(__file__).resolve().parents[2]
relight = root / "target" / "release" / "relight"
worker_binary = root / "target" / "release" / "relight-worker"


def use_binaries(folder):
    """Run the binaries of `folder` (cluster.py --bin-dir)."""
    global relight, worker_binary
    relight, worker_binary = folder / "relight", folder / "relight-worker"
TOKEN = "relight-long-benchmark-token"


def job(folder, name, frames, patch_size, paths):
    """The paper room with `frames` positions across it, W = 4, no camera, in `folder`."""
    text = (root / "scenes/paper/job.toml").read_text()
    text = text[: text.index("[camera]")]
    text = re.sub(r"^path = .*$", f"path = {{ from = [0.5, 2.999, 0.5], to = [5.5, 2.999, 4.5], frames = {frames} }}", text, flags=re.M)
    text = re.sub(r"^patch_size = .*$", f"patch_size = {patch_size}", text, flags=re.M)
    text = re.sub(r"^paths = .*$", f"paths = {paths}", text, flags=re.M)
    text = text.replace('method = "reuse"', 'method = "reuse"\nreuse_window = 4')
    for f in ("room.obj", "room.mtl"):
        shutil.copy(root / "scenes/paper" / f, folder / f)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def timed(cmd, rss_file, **kw):
    """Starts `cmd` under /usr/bin/time, its peak RSS (KiB) written to `rss_file`."""
    return subprocess.Popen(["/usr/bin/time", "-f", "%M", "-o", str(rss_file)] + [str(c) for c in cmd], **kw)


def peak_mib(rss_file):
    return int(pathlib.Path(rss_file).read_text().split()[-1]) / 1024


def in_process(folder, job_path):
    out = folder / "inproc"
    start = time.time()
    p = timed([relight, "render", job_path, "--out", out, "--quiet", "--json"], folder / "inproc.rss", stdout=subprocess.PIPE, text=True)
    stdout, _ = p.communicate()
    assert p.returncode == 0, "in-process render failed"
    return json.loads(stdout), peak_mib(folder / "inproc.rss"), time.time() - start, out


def served(folder, job_path, name, workers=2, threads=1):
    """`relight serve` with `workers` local-loopback workers of `threads` threads each; returns the
    run summary, peak MiB of the coordinator and of each worker, wall seconds, the batches each
    worker traced, and the output folder."""
    out = folder / name
    token = folder / "token"
    token.write_text(TOKEN + "\n")
    start = time.time()
    serve = timed([relight, "serve", job_path, "--out", out, "--listen", "127.0.0.1:0", "--token-file", token, "--quiet", "--json"],
                  folder / f"{name}-serve.rss", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    address = None
    for line in serve.stderr:
        if line.startswith("relight: listening on "):
            address = line.split()[-1]
            break
    assert address, "the coordinator did not listen"
    said = []  # the coordinator's last lines, for a failure's message
    threading.Thread(target=lambda: [said.append(l) for l in serve.stderr], daemon=True).start()
    ws = [timed([worker_binary, "--coordinator", f"http://{address}", "--token-file", token, "--threads", threads],
                folder / f"{name}-worker{i}.rss", stderr=subprocess.PIPE, text=True) for i in range(workers)]
    stdout = serve.stdout.read()
    serve.wait()
    wall = time.time() - start
    assert serve.returncode == 0, "relight serve failed: " + "".join(said[-20:])
    traced = []
    for w in ws:
        _, err = w.communicate()
        if w.returncode != 0:
            print(f"a worker exited {w.returncode}: {err[-2000:]}", file=sys.stderr)
        m = re.search(r"(\d+) batches traced and accepted", err)
        traced.append(int(m.group(1)) if m else 0)
    worker_peaks = [peak_mib(folder / f"{name}-worker{i}.rss") for i in range(workers)]
    return json.loads(stdout), peak_mib(folder / f"{name}-serve.rss"), worker_peaks, wall, traced, out


def section(measured=None):
    """Runs the three jobs; returns the markdown lines of their section (and puts the peaks into
    `measured`, a dict, if given)."""
    folder = pathlib.Path(tempfile.mkdtemp(prefix="relight-long-"))
    lines = ["## Long animations: memory that does not grow with the animation", ""]
    lines += ["Generated by `docs/bench/long.py` (run by `cluster.py`): windowed reuse (W = 4) on the paper room, the light "
              "crossing it, no camera, small N (these are memory tests). Peak RSS is the kernel's high-water mark of each "
              "process (`/usr/bin/time -f %M`). Workers: `relight-worker --threads 1` on loopback.", ""]

    # 1. 10,000 frames x 11k patches: in-process and served.
    ten = job(folder, "ten", 10_000, 0.13, 2)
    summary, inproc_peak, inproc_wall, inproc_out = in_process(folder, ten)
    s2, coord_peak, worker_peaks, serve_wall, traced, serve_out = served(folder, ten, "ten-served")
    same = (inproc_out / "radiosity.npy").read_bytes() == (serve_out / "radiosity.npy").read_bytes()
    npy_mb = (inproc_out / "radiosity.npy").stat().st_size / 1e6
    whole_gib = summary["patches"] * summary["frames"] * 24 / 2**30
    plan_in, plan_cl = summary["plan"], s2["plan"]
    lines += [f"### {summary['frames']} frames x {summary['patches']} patches, N = {summary['paths']} "
              f"(radiosity.npy {npy_mb:.0f} MB; the whole sum would be {whole_gib:.2f} GiB)", "",
              "| run | peak RSS MiB | goal | wall s | batches (size, bound) | most frames held |", "|---|---|---|---|---|---|",
              f"| in-process, 2 threads | {inproc_peak:.0f} | <= 256 | {inproc_wall:.1f} | {plan_in['batches']} ({plan_in['batch_size']}, {plan_in['bound']}) | - |",
              f"| coordinator (`relight serve`) | {coord_peak:.0f} | <= 256 | {serve_wall:.1f} | {plan_cl['batches']} ({plan_cl['batch_size']}, {plan_cl['bound']}) | {s2['cluster']['peak_frames_held']} |",
              f"| workers (each) | {' / '.join(f'{p:.0f}' for p in worker_peaks)} | <= 256 | - | traced {' + '.join(map(str, traced))} | - |",
              "", f"radiosity.npy served == in-process: {'yes' if same else 'NO'}.", ""]
    shutil.rmtree(inproc_out)
    shutil.rmtree(serve_out)

    # 2. The 2,000-frame 42k-patch job of the issue: the plan and who traced.
    two = job(folder, "two", 2_000, 0.065, 10)
    s3, coord3, workers3, wall3, traced3, out3 = served(folder, two, "two-served")
    p3 = s3["plan"]
    lines += [f"### {s3['frames']} frames x {s3['patches']} patches, N = {s3['paths']} (the issue's job that became one batch)", "",
              f"The default plan: **{p3['batches']} batches** of {p3['batch_size']} path ids (bound: {p3['bound']}; a batch's span at "
              f"most {p3['max_span']} frames; pilot {p3['pilot_path_seconds'] * 1e6:.1f} µs per path on one thread, the "
              f"coordinator's measured {p3['value_seconds'] * 1e9:.1f} ns per value). The two workers traced "
              f"{traced3[0]} and {traced3[1]} batches; peaks: coordinator {coord3:.0f} MiB, workers "
              f"{workers3[0]:.0f} / {workers3[1]:.0f} MiB; {wall3:.1f} s. (Before streaming: one batch, one worker tracing all "
              "2,000 frames, 3.9 GB peaks.)", ""]
    shutil.rmtree(out3)

    # 3. 1,000 frames x 1.07M patches: more than this machine's memory as a whole sum. Its
    # radiosity.npy is 12.8 GB: where the disk has less free, it goes to /dev/null through a link
    # (the same writes, discarded; the coordinator's memory does not depend on where they go).
    big = job(folder, "big", 1_000, 0.0126, 1)
    (folder / "big-served").mkdir()
    discarded = shutil.disk_usage(folder).free < 20e9
    if discarded:
        (folder / "big-served" / "radiosity.npy").symlink_to("/dev/null")
    s4, coord4, workers4, wall4, traced4, out4 = served(folder, big, "big-served")
    p4 = s4["plan"]
    whole4 = s4["patches"] * s4["frames"] * 24 / 2**30
    mem = next((int(l.split()[1]) / 2**20 for l in open("/proc/meminfo") if l.startswith("MemTotal:")), float("nan"))
    lines += [f"### {s4['frames']} frames x {s4['patches']} patches, N = {s4['paths']}: a whole sum of {whole4:.1f} GiB, "
              f"this machine has {mem:.1f} GiB", "",
              f"Through `relight serve` and two workers: coordinator peak **{coord4:.0f} MiB** (goal <= 2048), workers "
              f"{workers4[0]:.0f} / {workers4[1]:.0f} MiB, {wall4:.0f} s wall ({p4['batches']} batches of {p4['batch_size']} path ids, "
              f"bound: {p4['bound']}, spans of at most {p4['max_span']} frames; the coordinator held at most "
              f"{s4['cluster']['peak_frames_held']} frames' sums; the workers traced {traced4[0]} and {traced4[1]} batches; "
              f"{s4['cluster']['received_bytes'] / 1e9:.0f} GB of results received). With N this small the job is all result "
              "traffic: each frame's sums travel in about (batch positions + 2W) / batch positions results."
              + (" Its radiosity.npy (12.8 GB) went to /dev/null through a link: this disk had less than 20 GB free." if discarded else ""),
              ""]
    shutil.rmtree(folder)
    if measured is not None:
        measured.update(ten_inproc=inproc_peak, ten_coordinator=coord_peak, ten_workers=max(worker_peaks),
                        big_coordinator=coord4, big_wall=wall4)
    return lines


if __name__ == "__main__":
    print("\n".join(section()))
