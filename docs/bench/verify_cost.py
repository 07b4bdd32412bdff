#!/usr/bin/env python3
"""Verified results (issue #25 part 1): what the verification costs on a healthy cluster, and
how soon it catches a corrupting worker. Writes the "verification-cost" section of
docs/reliability.md.

1. Cost: `relight serve` with W workers of their own keys (one thread each), the verification at
   its defaults against it switched off (`--probation 0 --audit-rate 0 --audit-budget 0`), in
   alternating pairs; wall time of each run and, from run.json, the batches traced a second time
   (audits confirmed by workers and traced by the coordinator). Both give the in-process bits.
2. Detection: one worker with RELIGHT_FAULT_CORRUPT_EVERY=K among two healthy ones, defaults:
   how many of its results were merged before it was caught (all taken back out), how long after
   the start, and whether radiosity.npy is the in-process render's.

    cargo build -p relight -p relight-worker
    python3 docs/bench/verify_cost.py [--paths 100000] [--pairs 3] [--write docs/reliability.md]
"""
import argparse, json, pathlib, re, shutil, statistics, subprocess, sys, tempfile, time

root = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(root / "tests"))
from doc_section import write_section  # noqa: E402

JOB = root / "scenes/convex_room/job.toml"
TOKEN = "bench-token-0123456789abcdef"
OFF = ["--probation", "0", "--audit-rate", "0", "--audit-budget", "0"]


def binary(args, name):
    return str(pathlib.Path(args.bin) / name)


def in_process(args, work):
    out = work / "reference"
    subprocess.run([binary(args, "relight"), "render", str(JOB), "--paths", str(args.paths), "--out", str(out),
                    "--quiet"], check=True)
    return (out / "radiosity.npy").read_bytes()


def serve(args, work, name, extra, workers):
    """One `relight serve` run with `workers` (a list of (key, env)); returns (seconds, run.json,
    radiosity bytes, coordinator log lines, worker exit codes)."""
    folder = work / name
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    (folder / "token").write_text(TOKEN)
    cmd = [binary(args, "relight"), "serve", str(JOB), "--quiet", "--paths", str(args.paths), "--listen",
           "127.0.0.1:0", "--token-file", str(folder / "token"), "--out", str(folder / "out")] + extra
    start = time.monotonic()
    coordinator = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    lines = []
    while True:
        line = coordinator.stderr.readline()
        if not line:
            raise SystemExit(f"the coordinator ended before listening: {lines}")
        lines.append((time.monotonic() - start, line.rstrip()))
        if line.startswith("relight: listening on "):
            address = line.split()[-1]
            break
    children = []
    for key, env in workers:
        cmd = [binary(args, "relight-worker"), "--coordinator", f"http://{address}", "--threads", "1", "--quiet",
               "--token-file", str(folder / "token"), "--key-file", str(folder / f"{key}.key")]
        children.append(subprocess.Popen(cmd, env=env, stderr=subprocess.DEVNULL))
    for line in coordinator.stderr:
        lines.append((time.monotonic() - start, line.rstrip()))
    coordinator.wait()
    seconds = time.monotonic() - start
    codes = [c.wait() for c in children]
    if coordinator.returncode != 0:
        raise SystemExit(f"relight serve failed: {lines}")
    run = json.loads((folder / "out/run.json").read_text())
    data = (folder / "out/radiosity.npy").read_bytes()
    shutil.rmtree(folder, ignore_errors=True)
    return seconds, run, data, lines, codes


def healthy_env():
    import os
    env = dict(os.environ)
    env.pop("RELIGHT_FAULT_CORRUPT_EVERY", None)
    return env


def cost(args, work, reference):
    rows, ratios = [], []
    workers = [(f"w{i}", healthy_env()) for i in range(args.workers)]
    for pair in range(args.pairs):
        times = {}
        order = [("on", []), ("off", OFF)] if pair % 2 == 0 else [("off", OFF), ("on", [])]
        for label, extra in order:
            seconds, run, data, _, codes = serve(args, work, f"cost-{pair}-{label}", extra, workers)
            assert data == reference, f"{label}: radiosity.npy differs from the in-process render"
            assert codes == [0] * len(workers), f"{label}: worker exits {codes}"
            v, c = run["cluster"]["verification"], run["cluster"]
            retraced = v["confirmed_by_workers"] + v["traced_by_coordinator"]
            times[label] = seconds
            rows.append((pair, label, seconds, c["batches"], v["audits"], v["confirmed_by_workers"],
                         v["traced_by_coordinator"], retraced / c["batches"]))
        ratios.append(times["on"] / times["off"])
    return rows, ratios


def detection(args, work, reference):
    rows = []
    for every in args.corrupt:
        for repeat in range(args.repeats):
            env = healthy_env()
            env["RELIGHT_FAULT_CORRUPT_EVERY"] = str(every)
            workers = [("a", healthy_env()), ("b", healthy_env()), ("bad", env)]
            seconds, run, data, lines, codes = serve(args, work, f"detect-{every}-{repeat}", [], workers)
            caught = [(t, l) for t, l in lines if "returned a wrong result" in l]
            taken = None
            if caught:
                m = re.search(r"(\d+) of its merged results taken back", caught[0][1])
                taken = int(m.group(1)) if m else None
            rows.append((every, repeat, bool(caught), caught[0][0] if caught else None, taken, codes[2],
                         data == reference, seconds, run["cluster"]["batches"]))
    return rows


def section(args, cost_rows, ratios, detect_rows):
    batches = cost_rows[0][3]
    out = ["### Measured: the cost on a healthy cluster and the detection delay", "",
           f"Generated by `python3 docs/bench/verify_cost.py --paths {args.paths} --pairs {args.pairs} --write "
           f"docs/reliability.md` on {time.strftime('%Y-%m-%d')} (2 shared cores, other work running: wall times "
           "are noisy; the re-traced share is exact). Job: `scenes/convex_room` at "
           f"{args.paths:,} paths per position, {batches} batches (the default batch size), {args.workers} workers "
           "of their own keys with one thread each; `on` is the defaults (probation 1, audit rate 0.04, budget "
           "0.05), `off` is `--probation 0 --audit-rate 0 --audit-budget 0`. Every run gave the in-process "
           "bytes.", "",
           "| pair | verification | wall s | batches | audits | confirmed by workers | traced by coordinator | re-traced share |",
           "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for pair, label, seconds, batches, audits, confirmed, coord, share in cost_rows:
        out.append(f"| {pair} | {label} | {seconds:.2f} | {batches} | {audits} | {confirmed} | {coord} | {100 * share:.1f} % |")
    on = [r[7] for r in cost_rows if r[1] == "on"]
    out += ["", f"Re-traced share with the defaults: {100 * statistics.mean(on):.1f} % of the batches (at most the "
            f"budget, 5 %); wall time on / off per pair: {', '.join(f'{r:.3f}' for r in ratios)} (median "
            f"{statistics.median(ratios):.3f}).", "",
            "Detection: one worker with `RELIGHT_FAULT_CORRUPT_EVERY=K` among two healthy ones, the defaults. "
            "`merged before caught` is how many of its results had entered the sum when it was caught (all taken "
            "back out exactly and traced again).", "",
            "| K | run | caught | after s | merged before caught | its exit | same bits | wall s |",
            "|---:|---:|---|---:|---:|---:|---|---:|"]
    for every, repeat, caught, at, taken, code, same, seconds, _ in detect_rows:
        at_text = f"{at:.2f}" if at is not None else "-"
        out.append(f"| {every} | {repeat} | {'yes' if caught else 'no'} | {at_text} | {taken if taken is not None else '-'} | {code} | {'yes' if same else 'NO'} | {seconds:.2f} |")
    return "\n".join(out) + "\n"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bin", default=str(root / "target/debug"))
    parser.add_argument("--paths", type=int, default=100_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--corrupt", type=int, nargs="*", default=[1, 4, 16])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--write")
    args = parser.parse_args()
    work = pathlib.Path(tempfile.mkdtemp(prefix="relight-verify-cost-"))
    try:
        reference = in_process(args, work)
        cost_rows, ratios = cost(args, work, reference)
        detect_rows = detection(args, work, reference)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = section(args, cost_rows, ratios, detect_rows)
    print(text)
    if args.write:
        write_section(args.write, "verification-cost", text)


if __name__ == "__main__":
    main()
