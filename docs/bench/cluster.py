#!/usr/bin/env python3
"""Cluster benchmark (issue #24): regenerates docs/cluster-benchmark.md.

1. Runs `relight render --local-workers K` on the 11,115-patch paper scene for K = 1, 2, 4, 8 (one
   run each, same machine, ratios in one run) and reports paths/s, the coordinator's CPU share,
   merge time per batch and bytes per batch result, all read from run.json's `cluster` section,
   which the coordinator measures on its real code path; every K must give the in-process bytes.
2. Coordinator capacity: the load generator (`loadgen`, tests/loadgen.rs) replays real results of
   the paper room from many simulated workers over loopback; results and path ids per coordinator
   CPU-second, divided by one worker thread's paths/s measured in the same run.
3. Where a result's coordinator time goes: `perf record` of the coordinator under the load
   generator (where perf works), its symbols grouped into stages, in ms per result.
4. The network test (tests/netns.rs, as root): wall time over delayed, lossy, partitioned links
   against loopback, leases lost, bytes resent.
5. The long animations of docs/bench/long.py: memory that does not grow with the animation (peak
   RSS of the coordinator, the in-process render and the workers), and the plan of the issue's
   2,000-frame job.

    cargo build --release -p relight -p relight-worker -p relight-tests --bins
    python3 docs/bench/cluster.py [--paths 80000] [--seconds 15] [--bin-dir target/release]
    python3 docs/bench/cluster.py --only local --paths 500000   # re-measure section 1 (and its goal rows) in place

Section 1's runs report the coordinator's CPU split (run.json `cluster`): its start, its results'
receive path, the batches it traced itself to verify results, and the rest.
"""
import argparse, json, pathlib, re, shutil, subprocess, sys, tempfile, time, platform, os

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import long  # noqa: E402

root = pathlib.Path(__file__).resolve().parents[2]
relight = root / "target" / "release" / "relight"
loadgen = root / "target" / "release" / "loadgen"


def use_binaries(folder):
    """Run the binaries of `folder` (e.g. target/debug: the dev profile is optimised as release is, README.md)."""
    global relight, loadgen
    relight, loadgen = folder / "relight", folder / "loadgen"
paper = root / "scenes/paper/job.toml"
# The default batch on the paper room as shipped (N = 50,000) before plans followed the work
# (#24 part 2): max(total / 64, values / 16).
DEFAULT_BATCH = 11115 * 30 * 3 // 16

# A result's coordinator time, by stage: perf symbols (regular expressions) per stage, first match.
STAGES = [
    ("decode (varints / values codec)", r"values::Decoder|prost::encoding|merge_loop|BytesMut::advance"),
    ("plausibility check", r"StepBy|check_plausible"),
    ("digest", r"Partial::digest|blake3"),
    ("overflow check", r"would_overflow"),
    ("merge", r"Partial::merge|try_merge|add_values"),
    ("assembly / receive loop", r"Service as .*submit|Incoming::|Assembly"),
    ("memory copies (memmove, memset)", r"__mem(move|set|cpy)"),
    ("page faults (fresh buffers)", r"page_fault|clear_page|do_anonymous_page|handle_mm_fault|folio|unmap_page|alloc_frozen_pages|free_frozen_pages|memcg"),
    ("allocator", r"_int_malloc|_int_free|_int_realloc|unlink_chunk|malloc|cfree"),
    ("kernel network and scheduling", r"^\[k\]"),
]

# Measured once with the same procedure (loadgen, 64 simulated workers, batch DEFAULT_BATCH,
# perf record -F 499 of the coordinator for 8 s) at commit 30790d2, before the coordinator's
# receive path changed (packed varints, multiply-xorshift digest, assembly copy, separate
# plausibility and overflow passes, merge under both locks): 46.65 results per coordinator
# CPU-second, and perf's shares of its samples.
BEFORE_MS_PER_RESULT = 1000 / 46.65
BEFORE_SHARES = {
    "decode (varints / values codec)": 40.40, "plausibility check": 4.55, "digest": 4.95,
    "overflow check": 4.15, "merge": 2.79, "assembly / receive loop": 2.85,
    "memory copies (memmove, memset)": 12.86, "page faults (fresh buffers)": 5.87, "allocator": 1.76,
    "kernel network and scheduling": 15.65, "other": 4.35,
}

def run(out, extra):
    cmd = [str(relight), "render", str(root / "scenes/paper/job.toml"), "--out", str(out), "--quiet", "--json"] + extra
    summary = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    return summary, (out / "radiosity.npy").read_bytes()

def stage_shares(report_text, stages=STAGES):
    """perf report --sort symbol lines -> percent per stage."""
    shares = {name: 0.0 for name, _ in stages}
    shares["other"] = 0.0
    for line in report_text.splitlines():
        m = re.match(r"\s+([0-9.]+)%\s+(\[[.k]\])\s+(.*?)\s+-\s+-\s*$", line) or re.match(r"\s+([0-9.]+)%\s+(\[[.k]\])\s+(.*)$", line)
        if not m:
            continue
        share, symbol = float(m.group(1)), f"{m.group(2)} {m.group(3).strip()}"
        stage = next((name for name, pattern in stages if re.search(pattern, symbol)), "other")
        shares[stage] += share
    return shares

def children(pid):
    found = []
    for task in pathlib.Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return found

# Batches a load generator's job has (so that it outlasts every measurement of one run: a few
# thousand results each), and the paths per position it takes when the default plan's batch is
# not known beforehand (the paper room's is about 6 M path ids: 1.2e11 path ids, ~20,000 batches).
LOADGEN_BATCHES = 20_000
DEFAULT_PLAN_PATHS = 4_000_000_000
CAPACITY_WORKERS = [4, 16, 64, 256]

def run_loadgen(batch, seconds, workers=(64,), record=1, profile=None):
    """One loadgen run: one JSON object per simulated worker count (measured in turn against one
    coordinator); with `profile`, perf records the coordinator meanwhile. A batch of None is the
    coordinator's default plan (the pilot's). A row whose workers ever found no batch to lease (the
    job ran out) is refused: its window was partly idle."""
    size = ["--batch-size", str(batch)] if batch else []
    paths = batch * LOADGEN_BATCHES // 30 if batch else DEFAULT_PLAN_PATHS
    cmd = [str(loadgen), str(paper), "--paths", str(paths)] + size + ["--workers", ",".join(map(str, workers)),
           "--record", str(record), "--seconds", str(seconds)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE if profile else subprocess.DEVNULL, text=True)
    if profile:
        # loadgen says when the measured window of its (one) worker count starts.
        for line in proc.stderr:
            if line.startswith("loadgen: measuring"):
                break
        serve = children(proc.pid)
        if serve:
            subprocess.run(["perf", "record", "-e", "cpu-clock", "-F", "499", "-p", str(serve[0]), "-o", profile,
                            "--", "sleep", str(max(2, seconds - 2))], capture_output=True)
    out, _ = proc.communicate()
    loads = [json.loads(line) for line in out.strip().splitlines() if line.startswith("{")]
    for load in loads:
        if load["empty_leases"] or load["unserved"] or load["refused"]:
            sys.exit(f"loadgen {' '.join(cmd[1:])}: the job ran out or results were refused: {json.dumps(load)}")
    return loads

# The default plan's result, by stage (the merge split: the sum's, and the ledger's second merge of
# each result into its identity's subtotal; checkpoints are off in loadgen, --checkpoint-seconds 3600).
CAPACITY_STAGES = [
    ("decode (values codec)", r"values::Decoder|prost::encoding|merge_loop|BytesMut::advance"),
    ("digest (BLAKE3)", r"Partial::digest|blake3"),
    ("merge into the sum", r"try_merge"),
    ("merge into the identity's ledger subtotal", r"Partial::merge|Ledger::"),
    ("memory copies (memmove, memset)", r"__mem(move|set|cpy)"),
    ("page faults (fresh buffers)", STAGES[7][1]),
    ("allocator", STAGES[8][1]),
    ("kernel network and scheduling", r"^\[k\]"),
]
SPLIT_WORKERS = [64, 256]

def capacity_split(seconds):
    """Per simulated worker count of SPLIT_WORKERS: a profiled loadgen run at the default plan, its
    stage shares and ms per result (None where perf does not work)."""
    if not perf_works():
        return None
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="relight-split-"))
    rows = []
    for workers in SPLIT_WORKERS:
        data = str(tmp / f"perf-{workers}.data")
        load = run_loadgen(None, seconds, workers=(workers,), profile=data)[0]
        report = subprocess.run(["perf", "report", "-i", data, "--stdio", "--no-children", "--sort", "symbol"],
                                capture_output=True, text=True).stdout
        rows.append((workers, stage_shares(report, CAPACITY_STAGES), 1000 / load["results_per_coordinator_cpu_second"], load))
    shutil.rmtree(tmp, ignore_errors=True)
    return rows

def capacity_split_lines(rows):
    if not rows:
        return ["(perf unavailable: no split.)"]
    head = "| stage | " + " | ".join(f"{w} workers: % of samples | ms / result" for w, *_ in rows) + " |"
    lines = [head, "|---|" + "---|---|" * len(rows)]
    for name in [n for n, _ in CAPACITY_STAGES] + ["other"]:
        lines.append(f"| {name} | " + " | ".join(f"{shares[name]:.1f} | {shares[name] / 100 * ms:.2f}" for _, shares, ms, _ in rows) + " |")
    lines.append("| **total** | " + " | ".join(f"100 | **{ms:.2f}**" for _, _, ms, _ in rows) + " |")
    return lines

def perf_works():
    if not shutil.which("perf"):
        return False
    probe = subprocess.run(["perf", "record", "-e", "cpu-clock", "-o", "/dev/null", "--", "true"], capture_output=True)
    return probe.returncode == 0

def breakdown(seconds, tmp):
    """The after column: stage shares of a profiled loadgen run, in ms per result."""
    if not perf_works():
        return None
    data = str(tmp / "perf.data")
    load = run_loadgen(DEFAULT_BATCH, seconds, profile=data)
    report = subprocess.run(["perf", "report", "-i", data, "--stdio", "--no-children", "--sort", "symbol"],
                            capture_output=True, text=True).stdout
    return stage_shares(report), 1000 / load[0]["results_per_coordinator_cpu_second"]

def netns_run():
    """The network test's summary line (None where it skipped or failed)."""
    test = subprocess.run(["cargo", "test", "-q", "-p", "relight-tests", "--test", "netns", "--", "--nocapture"],
                          cwd=root, capture_output=True, text=True)
    for line in (test.stdout + test.stderr).splitlines():
        if line.startswith("netns-summary: "):
            return json.loads(line[len("netns-summary: "):])
    return None

def local_worker_rows(args, tmp, reference):
    rows = []
    for k in (1, 2, 4, 8):
        # One tracing thread per worker, so 1 -> 2 workers shows scaling on a 2-core machine.
        load = pathlib.Path("/proc/loadavg").read_text().split()[0]
        s, npy = run(tmp / f"w{k}", ["--paths", args.paths, "--local-workers", str(k), "--threads", "1"])
        c = s["cluster"]
        coord, workers = c["coordinator_cpu_seconds"], c["local_workers_cpu_seconds"]
        rows.append((k, s["total_paths"] / c["trace_seconds"], coord / (coord + workers), c["merge_seconds_per_batch"] * 1e3,
                     c["bytes_per_batch"], c["merged_batches"], c["duplicate_results"], npy == reference, s["plan"],
                     coord, workers, s["total_paths"], split_of(c), load, c["verification"]))
    return rows


def split_of(c):
    """The coordinator's CPU seconds by part (run.json `cluster`): its start, its results' receive
    path, the batches it traced to verify results, and the rest (the serving loop, leases and
    heartbeats, the RPC framing and the kernel's network, the frames' outputs)."""
    start, results, audits = c.get("startup_cpu_seconds") or 0.0, c.get("results_cpu_seconds", 0.0), c.get("audit_cpu_seconds", 0.0)
    return {"start": start, "results": results, "audits": audits,
            "rest": max(c["coordinator_cpu_seconds"] - start - results - audits, 0.0)}


def split_lines(rows):
    """The local-worker runs' coordinator CPU, split, as shares of all CPU (coordinator + workers)."""
    lines = ["| local workers | all CPU-s | coordinator CPU-s | share | start | results (ms each) | verification traces (audits) | rest | share without the verification traces | audits: by local workers / by the coordinator (of at most) | plan | load average at its start |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, _, share, _, _, merged, _, _, plan, coord, workers, _, split, load, verified in rows:
        total = coord + workers
        pct = lambda x: f"{100 * x / total:.2f} %"
        lines.append(f"| {k} | {total:.1f} | {coord:.2f} | **{share * 100:.2f} %** | {pct(split['start'])} | {pct(split['results'])} "
                     f"({1e3 * split['results'] / max(merged, 1):.1f}) | {pct(split['audits'])} | {pct(split['rest'])} | "
                     f"**{100 * (coord - split['audits']) / (total - split['audits']):.2f} %** | "
                     f"{verified['confirmed_by_workers']} / {verified['traced_by_coordinator']} ({verified['max_audits']}) | {plan['batches']} x {plan['batch_size']:,} ({plan['bound']}) | {load} |")
    return lines


def local_section(args, base, single, rows):
    """The local-worker section: the runs' table, the coordinator's CPU split, how it was measured."""
    one = rows[0][1]
    lines = [
        "## Local workers",
        "",
        f"Measured by `python3 docs/bench/cluster.py{' --only local' if args.only else ''} --paths {args.paths}` on {time.strftime('%Y-%m-%d')}: "
        f"`relight render scenes/paper/job.toml --paths {args.paths} --local-workers K --threads 1` ({base['patches']} patches, "
        f"{base['frames']} frames, full reuse, {base['total_paths']:,} path ids, the default plan and verification), "
        f"{rows[0][10]:.0f} CPU-s of the workers' trace with one worker. In-process: "
        f"{base['total_paths'] / base['wall_seconds']['trace']:.0f} paths/s on all cores, "
        f"{single['total_paths'] / single['wall_seconds']['trace']:.0f} paths/s on one thread (wall, on a shared machine).",
        "",
        "| local workers (1 thread each) | paths/s | vs 1 worker | coordinator CPU share | merge ms / batch | bytes / batch result | results merged | duplicates dropped | radiosity.npy == in-process |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, rate, share, merge, size, merged, dups, same, *_ in rows:
        lines.append(f"| {k} | {rate:.0f} | {rate / one:.2f}x | {share * 100:.2f} % | {merge:.2f} | {size / 1e6:.2f} MB | {merged} | {dups} | {'yes' if same else 'NO'} |")
    lines += [
        "",
        "Coordinator CPU share = coordinator process CPU / (coordinator + local workers' CPU), from /proc, the whole",
        "run (its start and its outputs included). Merge time is the wall time of the exact integer merge of one batch",
        "into the sum. Bytes per batch are the encoded `ResultChunk` messages of one result.",
        "",
        "The coordinator's CPU, split (run.json `cluster`: `startup_cpu_seconds`, `results_cpu_seconds`,",
        "`audit_cpu_seconds`), each as a share of all CPU: *start*, the process's CPU before it serves (job, scene,",
        "BVH, the pilot and the cost probe, the outputs' headers); *results*, the receiving threads' CPU on the",
        "results' path (decode, digest, checks, merge); *verification traces*, the batches the coordinator traced",
        "itself to verify results. Each local worker is an identity of its own (docs/reliability.md, \"Local",
        "workers\"): another local worker audits its first result (its probation: one audit per worker, whatever",
        "`--audit-budget`) and the sampled ones (`--audit-rate`, within the budget, 5 % of the batches); the",
        "coordinator traces disputes, audits no other worker took within two batches' trace time, and every audit of a",
        "lone local worker (no other identity);",
        "*rest*, everything else (serving loop, leases and heartbeats, the RPC framing and the kernel's network,",
        "the frames' outputs).",
        "",
    ] + split_lines(rows) + [""]
    return lines


def splice(doc, title, section):
    """`doc` with its section `## title` (up to the next `## `) replaced by `section`."""
    lines = doc.split("\n")
    begin = next(i for i, line in enumerate(lines) if line.startswith(f"## {title}"))
    end = next((i for i in range(begin + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(lines[:begin] + section + lines[end:])


def share_goal_rows(rows):
    """The goal's rows of the local-worker runs, and what they show."""
    mark = lambda ok: "met" if ok else "**missed**"
    lines = []
    for k, _, share, _, _, merged, _, _, plan, coord, workers, _, split, *_ in rows:
        without = (coord - split["audits"]) / (coord + workers - split["audits"])
        lines.append(f"| coordinator CPU share with {k} local workers <= 1 % | {share * 100:.2f} % with its verification traces "
                     f"({100 * split['audits'] / (coord + workers):.2f} %); {without * 100:.2f} % without them (start "
                     f"{100 * split['start'] / (coord + workers):.2f} %, results {100 * split['results'] / (coord + workers):.2f} %) "
                     f"| {mark(share <= 0.01)} with, {mark(without <= 0.01)} without |")
    return lines


def share_paragraph(rows, partial=True):
    """What the local-worker runs show of the coordinator's share, from their own numbers (`partial`:
    the rest of the document is an earlier run's)."""
    one, last = rows[0], rows[-1]
    plan = one[8]
    total = lambda row: row[9] + row[10]
    pct = lambda row, part: 100 * row[12][part] / total(row)
    return (f"Why the misses, as this run shows them{' (the coordinator-share rows; the other rows are an earlier run' + chr(39) + 's)' if partial else ''}. "
            f"First, verification: a lone local worker has no other identity to audit it, so the coordinator "
            f"traces its audits itself (the first result's probation and the sampled ones, at most `--audit-budget` "
            f"5 % of the batches but at least one, here {one[14]['traced_by_coordinator']} of {plan['batches']}: "
            f"{100 * one[14]['traced_by_coordinator'] / plan['batches']:.1f} % of the trace): {pct(one, 'audits'):.2f} % of all CPU; "
            f"with 2 or more, each an identity, the local workers traced {min(r[14]['confirmed_by_workers'] for r in rows[1:])}-"
            f"{max(r[14]['confirmed_by_workers'] for r in rows[1:])} audits and the coordinator "
            f"{max(r[14]['traced_by_coordinator'] for r in rows[1:])} at most "
            f"({min(pct(r, 'audits') for r in rows[1:]):.2f}-{max(pct(r, 'audits') for r in rows[1:]):.2f} % of all CPU). "
            f"Without it the coordinator took {min(100 * (r[9] - r[12]['audits']) / (total(r) - r[12]['audits']) for r in rows):.2f}-"
            f"{max(100 * (r[9] - r[12]['audits']) / (total(r) - r[12]['audits']) for r in rows):.2f} % of a "
            f"{one[10]:.0f} CPU-s job: its start, {one[12]['start']:.2f} s (the pilot {plan['pilot_cpu_seconds']:.2f} s and the "
            f"cost probe {plan['probe_cpu_seconds']:.2f} s of it, the scene and the BVH), is fixed; its results' receive path "
            f"({1e3 * one[12]['results'] / max(one[5], 1):.1f} ms each with one worker, {plan['batches']} results, bound: "
            f"{plan['bound']}; the plan's least batch for 0.5 % comes from the pilot's {plan['pilot_path_seconds'] * 1e6:.2f} us per path against the worker's "
            f"{one[10] / one[11] * 1e6:.2f} us of CPU, and the probe's {plan['value_seconds'] * 1e9:.1f} ns per value) is "
            f"{pct(one, 'results'):.2f} %; the rest, {one[12]['rest']:.2f} s ({pct(one, 'rest'):.2f} %), is the RPC framing "
            f"and the kernel's network for each result, the frames' EXR and PNG pictures and radiosity.npy (fixed per frame), "
            f"the checkpoints (every 30 s, each the whole held sum hashed and written) and the serving loop, leases and "
            f"heartbeats (per second of the run). The fixed parts are a smaller share of a longer job, the per-result "
            f"part a smaller share of larger batches"
            + ("; at this length they do not fit in 1 %." if any(r[9] - r[12]['audits'] > 0.01 * (total(r) - r[12]['audits']) for r in rows) else "."))


def only_local(args):
    """Re-measures the local-worker section and the goal's share rows of docs/cluster-benchmark.md, keeping the rest."""
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="relight-bench-"))
    base, reference = run(tmp / "inproc", ["--paths", args.paths])
    single, _ = run(tmp / "inproc1", ["--paths", args.paths, "--threads", "1"])
    rows = local_worker_rows(args, tmp, reference)
    shutil.rmtree(tmp, ignore_errors=True)
    path = root / "docs" / "cluster-benchmark.md"
    doc = splice(path.read_text(), "Local workers", local_section(args, base, single, rows))
    kept = [line for line in doc.split("\n") if not line.startswith("| coordinator CPU share with ")]
    at = next(i for i, line in enumerate(kept) if line.startswith("| worker threads one coordinator core")) + 1
    kept[at:at] = share_goal_rows(rows)
    why = next(i for i, line in enumerate(kept) if line.startswith("Why the misses"))
    kept[why] = share_paragraph(rows)
    path.write_text("\n".join(kept))
    print("\n".join(local_section(args, base, single, rows) + share_goal_rows(rows)))

DEFAULT_PLAN = "**the default plan now**"

def capacity_lines(loads):
    lines = [
        "| batch (path ids) | simulated workers | results/s | coordinator cores busy | results / coordinator CPU-s | ms per result | path ids / coordinator CPU-s | one worker thread, paths/s | worker threads per coordinator core | coordinator share of all CPU | bytes / result |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, load in loads:
        threads = load['worker_threads_per_coordinator_core']
        head = f"| {load['batch_size']:,} ({label}) | {load['workers']} |"
        if not load['results_per_coordinator_cpu_second']:
            lines.append(f"{head} no result merged in the window: {json.dumps(load)} | | | | | | | | |")
            continue
        lines.append(f"{head} {load['results_per_second']:.1f} | {load['coordinator_cores_busy']:.2f} | "
                     f"{load['results_per_coordinator_cpu_second']:.1f} | {1000 / load['results_per_coordinator_cpu_second']:.2f} | "
                     f"{load['path_ids_per_coordinator_cpu_second']:,.0f} | {load['worker_thread_paths_per_second']:,.0f} | "
                     f"**{threads:,.0f}** | {100 / (1 + threads):.2f} % | {load['bytes_per_result'] / 1e6:.2f} MB |")
    return lines

def default_plan_threads(loads):
    """The fewest worker threads per coordinator core over the default plan's rows (every count)."""
    return min(load["worker_threads_per_coordinator_core"] for label, load in loads if label == DEFAULT_PLAN)

def breakdown_lines(after):
    lines = ["| stage | before: % of samples | before: ms / result | after: % of samples | after: ms / result |", "|---|---|---|---|---|"]
    names = [name for name, _ in STAGES] + ["other"]
    for name in names:
        b = BEFORE_SHARES.get(name, 0.0)
        row = f"| {name} | {b:.1f} | {b / 100 * BEFORE_MS_PER_RESULT:.2f} |"
        if after:
            a = after[0].get(name, 0.0)
            row += f" {a:.1f} | {a / 100 * after[1]:.2f} |"
        else:
            row += " (perf unavailable) | |"
        lines.append(row)
    total_after = f"{after[1]:.2f}" if after else "?"
    lines.append(f"| **total** | 100 | **{BEFORE_MS_PER_RESULT:.2f}** | 100 | **{total_after}** |")
    return lines

def netns_lines(net):
    if not net:
        return ["The network test did not run here (it needs root and `ip netns`; see tests/netns.rs)."]
    p = net.get("proxy", {})
    return [
        "| wall time over the network | on loopback | ratio | leases lost | bytes received | bytes resent | duplicates dropped | proxy: connections / stalls / resets |",
        "|---|---|---|---|---|---|---|---|",
        f"| {net['wall_seconds']:.1f} s | {net['loopback_seconds']:.1f} s | {net['wall_seconds'] / net['loopback_seconds']:.1f}x | {net['leases_lost']} | "
        f"{net['received_bytes']:,} | {net['resent_bytes']:,} | {net['duplicates']} | {p.get('connections', '?')} / {p.get('stalls', '?')} / {p.get('resets', '?')} |",
    ]

def goal_lines(rows, loads, measured):
    """The issue's goals against this run's numbers; a miss says by how much, and what the run shows of why."""
    mark = lambda ok: "met" if ok else "**missed**"
    old_ms = 1000 / max(loads[0][1]["results_per_coordinator_cpu_second"], 1e-9)
    new_ms = 1000 / max(next(load for label, load in loads if label == DEFAULT_PLAN)["results_per_coordinator_cpu_second"], 1e-9)
    lines = ["## Goals of #24 (this run)", "",
             "| goal | measured | |", "|---|---|---|"]
    for key, what in [("ten_coordinator", "10,000 frames: coordinator peak RSS <= 256 MiB"),
                      ("ten_inproc", "10,000 frames: in-process peak RSS <= 256 MiB"),
                      ("ten_workers", "10,000 frames: worker peak RSS <= 256 MiB")]:
        lines.append(f"| {what} | {measured[key]:.0f} MiB | {mark(measured[key] <= 256)} |")
    big = measured["big_coordinator"]
    lines.append(f"| 1,000 frames x 1.07M patches: coordinator peak <= 2 GiB | {big:.0f} MiB ({measured['big_wall']:.0f} s) | {mark(big <= 2048)} |")
    lines.append(threads_goal_row(loads))
    lines += share_goal_rows(rows)
    lines += ["", share_paragraph(rows, partial=False) + " Worker threads per core: at the default plan's batch a result "
              f"cost the coordinator {new_ms:.1f} ms ({old_ms:.1f} ms at the old default batch), and one worker thread's rate "
              "in the same run varied between the load generator's runs (column above); the machine was shared (load average above)."]
    return lines

def capacity_section(args, loads):
    """The load generator's section: how it was run, and its table."""
    return [
        "## Coordinator capacity (load generator)",
        "",
        "`loadgen` (tests/loadgen.rs): `relight serve` on the paper room, its job long enough to outlast every",
        f"measurement ({LOADGEN_BATCHES:,} batches of a given size; N = {DEFAULT_PLAN_PATHS:,} at the default plan, about",
        "20,000 of its batches: at N = 20,000,000 the default plan had 97 batches, which the simulated workers merged",
        "within the warm-up, so the measured window saw none; a run whose workers ever find no batch to lease is refused).",
        "Verification off: a replayed result belongs to a traced batch, not the leased one, so every audit would",
        "find it wrong; audits are verification's cost, measured in docs/reliability.md.",
        "Real results of the job's first batch (and of its first batch of the widest span, if wider) traced on one",
        "thread; each leased batch answered with a traced result's values over the frames of its span, so the",
        f"coordinator accepts every one (a row with a refusal is refused). Each worker count in turn against the same",
        f"coordinator, warmed up 2 s, then {args.seconds:g} s measured; the coordinator's CPU from /proc (user + system),",
        "results/s on the wall clock (coordinator cores busy = its CPU-s / wall s: the load it ran at).",
        "Worker threads per coordinator core = path ids per coordinator CPU-second / one worker",
        "thread's paths/s (the traced batches' own trace rate, same run). The coordinator's cost is per result",
        "(its values: 1,000,350 for the paper room), the worker's per path, so the ratio grows with the batch:",
        f"{DEFAULT_BATCH:,} was the default batch on the paper room as shipped before #24 part 2 (N = 50,000: one path per",
        "16 values); the default plan now is the pilot's (about 20 s of one worker thread: docs/reference.md, Default batch size); "
        f"{args.large_batch:,} is 40 times the old default.",
        "The coordinator's share of all CPU at that batch is 1 / (1 + worker threads per coordinator core): what the",
        "local-worker table's share would read with batches that size.",
        "",
    ] + capacity_lines(loads)


def capacity_split_section(rows):
    """The default plan's coordinator CPU by stage, from perf, per simulated worker count."""
    batch = f"{rows[0][3]['batch_size']:,}" if rows else "?"
    return ["", f"The coordinator's CPU per result at the default plan (batch {batch} in this profiled run), by stage: "
            "`perf record -e cpu-clock` of `relight serve` during the measured window of a loadgen run of its own per "
            "worker count, the samples grouped by symbol, times that run's CPU per result. Each unkeyed simulated "
            "worker is an identity of its own, so the ledger merges every result a second time into its identity's "
            "subtotal (a full-reuse subtotal is a whole sum: 8 MB per identity here, cold in cache once there are "
            "many); checkpoints are off (`--checkpoint-seconds 3600`).", ""] + capacity_split_lines(rows)


def capacity_loads(args):
    """The load generator at the old default batch, the default plan now, and a large batch."""
    rows = [("the default before #24 part 2", load) for load in run_loadgen(DEFAULT_BATCH, args.seconds)]
    rows += [(DEFAULT_PLAN, load) for load in run_loadgen(None, args.seconds, workers=CAPACITY_WORKERS)]
    return rows + [("40x the old default", load) for load in run_loadgen(args.large_batch, args.seconds)]


def threads_goal_row(loads):
    """The goal's row of worker threads one coordinator core keeps busy at the default plan."""
    mark = lambda ok: "met" if ok else "**missed**"
    threads = default_plan_threads(loads)
    return (f"| worker threads one coordinator core keeps busy at the default plan >= 1,000 | {threads:,.0f} (the fewest over {', '.join(map(str, CAPACITY_WORKERS))} simulated workers) | "
            f"{mark(threads >= 1000)}{'' if threads >= 1000 else f' by {100 * (1 - threads / 1000):.0f} %'} |")


def only_capacity(args):
    """Re-measures the load generator's section and the goal's worker-threads row in place."""
    load_at_start = " ".join(pathlib.Path("/proc/loadavg").read_text().split()[:3])
    loads = capacity_loads(args)
    section = capacity_section(args, loads) + capacity_split_section(capacity_split(args.seconds)) + ["", f"(Re-measured alone by `python3 docs/bench/cluster.py --only capacity --seconds "
                                                    f"{args.seconds:g}` on {time.strftime('%Y-%m-%d')}; load average at its start: {load_at_start}.)", ""]
    path = root / "docs" / "cluster-benchmark.md"
    doc = splice(path.read_text(), "Coordinator capacity", section).split("\n")
    at = next(i for i, line in enumerate(doc) if line.startswith("| worker threads one coordinator core"))
    doc[at] = threads_goal_row(loads)
    path.write_text("\n".join(doc))
    print("\n".join(section + [doc[at]]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--paths", default="20000")
    ap.add_argument("--seconds", type=float, default=15)
    ap.add_argument("--large-batch", type=int, default=DEFAULT_BATCH * 40)
    ap.add_argument("--bin-dir", default=str(root / "target" / "release"), help="where relight, relight-worker and loadgen are")
    ap.add_argument("--only", choices=["local", "capacity"], help="re-measure only this section (and its goal rows), keeping the rest")
    args = ap.parse_args()
    use_binaries(pathlib.Path(args.bin_dir))
    long.use_binaries(pathlib.Path(args.bin_dir))
    if args.only == "local":
        return only_local(args)
    if args.only == "capacity":
        return only_capacity(args)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="relight-bench-"))
    load_at_start = " ".join(pathlib.Path("/proc/loadavg").read_text().split()[:3])
    base, reference = run(tmp / "inproc", ["--paths", args.paths])
    single, _ = run(tmp / "inproc1", ["--paths", args.paths, "--threads", "1"])
    rows = local_worker_rows(args, tmp, reference)
    loads = capacity_loads(args)
    after = breakdown(args.seconds, tmp)
    net = netns_run()
    one = rows[0][1]
    lines = [
        "# Cluster benchmark",
        "",
        f"Generated by `python3 docs/bench/cluster.py --paths {args.paths} --seconds {args.seconds:g}` on {os.cpu_count()} cores ({platform.machine()}).",
        f"Scene: `scenes/paper` ({base['patches']} patches, {base['frames']} frames, reuse, N = {args.paths}, "
        f"{base['total_paths']} path ids, default batch size). One run per row, all in one session: compare ratios, not seconds.",
        f"Load average when it started: {load_at_start}.",
        f"In-process render: {base['total_paths'] / base['wall_seconds']['trace']:.0f} paths/s on all cores, "
        f"{single['total_paths'] / single['wall_seconds']['trace']:.0f} paths/s on one thread.",
        "",
    ] + local_section(args, base, single, rows) + [
    ] + capacity_section(args, loads) + [
        "",
        "## Where a result's coordinator time goes",
        "",
        "`perf record` (cpu-clock) of the coordinator under the load generator at the old default batch, its samples",
        "grouped by symbol into stages, times the coordinator CPU per result of the same run. *Before*: measured",
        "once the same way at commit 30790d2 (packed varints decoded by prost, an assembly copy into a fresh",
        "zeroed array, a multiply-xorshift digest, plausibility and overflow checks as passes of their own, the",
        "merge under the scheduler and sum locks). *After*: this run.",
        "",
    ] + breakdown_lines(after) + [
        "",
        "## The network test (tests/netns.rs)",
        "",
        "Coordinator and two one-thread workers each in a network namespace of its own, through netproxy in a",
        "middle namespace (every chunk delayed 25 ms each way, a seeded share of connections stalled 1.5 s or reset);",
        "one worker's link down 5 s with 2 s leases, then healed. The loopback column is the same job, coordinator",
        "and workers on 127.0.0.1. radiosity.npy is byte-identical to the in-process render in both (the test fails",
        "otherwise).",
        "",
    ] + netns_lines(net) + [""]
    began = time.time()
    measured = {}
    lines += long.section(measured)
    lines += [f"(The long animations took {(time.time() - began) / 60:.0f} minutes in all.)", ""]
    lines += goal_lines(rows, loads, measured)
    shutil.rmtree(tmp, ignore_errors=True)
    (root / "docs" / "cluster-benchmark.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

if __name__ == "__main__":
    main()
