#!/usr/bin/env python3
"""Paired A/B of relight binaries on one job: alternating single-thread renders, each round's
rate of every binary divided by the first's in the same round (the machine's speed drifts by
±10 % between runs; a round's binaries run seconds apart, so their ratio cancels most of it).

    python3 docs/bench/paired.py ROUNDS BASE_BIN OTHER_BIN... [--job JOB] [--paths N] [--method M]

Prints the base's median rate and, per other binary, the median, quartiles and wins of its
ratio. On a 2-core cloud machine, differences under about 3 % need 20 or more rounds, and even
those medians move by a few percent from one run to the next.
"""
import argparse, json, pathlib, statistics, subprocess, tempfile

root = pathlib.Path(__file__).resolve().parents[2]
parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("rounds", type=int)
parser.add_argument("binaries", nargs="+", help="the first one is the base")
parser.add_argument("--job", default=str(root / "scenes/paper/job.toml"))
parser.add_argument("--paths", default="20000", help="paths per position")
parser.add_argument("--method", default="classical", choices=["classical", "reuse"])
args = parser.parse_args()
if len(args.binaries) < 2:
    parser.error("give a base binary and at least one other")
out = tempfile.mkdtemp(prefix="relight-paired-")


def rate(binary):
    """Nearest-hit rays per trace second of one render."""
    run = subprocess.run([binary, "render", args.job, "--out", out, "--quiet", "--json", "--threads", "1",
                          "--method", args.method, "--paths", args.paths], check=True, capture_output=True, text=True)
    report = json.loads(run.stdout)
    return report["rays_nearest"] / report["wall_seconds"]["trace"]


base, others = args.binaries[0], args.binaries[1:]
base_rates, ratios = [], {b: [] for b in others}
for i in range(args.rounds):
    order = args.binaries if i % 2 == 0 else args.binaries[::-1]
    rates = {b: rate(b) for b in order}
    base_rates.append(rates[base])
    for b in others:
        ratios[b].append(rates[b] / rates[base])
print(f"{base}: median {statistics.median(base_rates) / 1e6:.3f} M rays/s over {args.rounds} rounds")
for b, q in ratios.items():
    q.sort()
    n = len(q)
    print(f"{b} / base: median {statistics.median(q):.3f}, quartiles {q[n // 4]:.3f}-{q[(3 * n) // 4]:.3f}, "
          f"faster in {sum(x > 1 for x in q)} of {n}")
