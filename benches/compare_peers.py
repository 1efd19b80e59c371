#!/usr/bin/env python3
"""Side-by-side latency of EdgeLPR and its peers (../shared/bench/peers.py: PyTorch,
ONNX Runtime, ncnn) on the same fixture weights, input size and thread count.

The runtimes are run interleaved, round after round; each configuration keeps its best
median over the rounds (on a shared machine interference only ever slows a run down,
so the best median is the least disturbed), and ratios are taken between those. The
last column gives the spread of the f32 ratio taken within each round (EdgeLPR and ORT
run minutes apart at most), lowest to highest: how far one sitting's ratio can be
trusted on a noisy machine.

Usage (peers need the venv described in peers.py's header):
  python3 benches/compare_peers.py --venv /path/to/peers-venv [--rounds 3] [--threads 1,2]
With --quantised DIR, EdgeLPR runs DIR/<model>.int8.safetensors (`edgelpr calibrate`
output, which also holds the float weights), so --precisions may include int8 and
--peers ort-int8,torch-int8.
Prints a Markdown table (and the raw JSON lines to stderr).
"""
import argparse, json, os, subprocess, sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(ROOT, "..", "shared")
MODELS = ["shufflenet_v2_x1_0", "mobilenet_v3_large", "resnet18"]


def run_json(cmd):
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    rows = [json.loads(l) for l in out.splitlines() if l.startswith("{")]
    for r in rows:
        print(json.dumps(r), file=sys.stderr)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--venv", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batches", default="1,32")
    ap.add_argument("--peers", default="ort-f32,torch-f32,ncnn-f32")
    ap.add_argument("--precisions", default="f32,f16")
    ap.add_argument("--edgelpr", default=os.path.join(ROOT, "target", "release", "edgelpr"))
    ap.add_argument("--quantised", help="directory of <model>.int8.safetensors files for EdgeLPR")
    a = ap.parse_args()
    best, rounds = {}, []
    def keep(key, ms):
        best[key] = min(best.get(key, float("inf")), ms)
        rounds[-1][key] = ms
    for _ in range(a.rounds):
        rounds.append({})
        for t in a.threads.split(","):
            for m in MODELS:
                w = os.path.join(SHARED, "fixtures", m + ".safetensors")
                ours = os.path.join(a.quantised, m + ".int8.safetensors") if a.quantised else w
                for r in run_json([a.edgelpr, "bench", "--model", ours, "--threads", t, "--batch", a.batches,
                                   "--precision", a.precisions, "--seconds", "2", "--json"]):
                    keep((m, "edgelpr-" + r["precision"], r["batch"], int(t)), r["latency_ms"])
                for r in run_json([os.path.join(a.venv, "bin", "python"), os.path.join(SHARED, "bench", "peers.py"),
                                   "--weights", w, "--threads", t, "--batches", a.batches, "--only", a.peers]):
                    keep((m, r["runtime"], r["batch"], int(t)), r["latency_ms"])
    runtimes = ["edgelpr-" + p for p in a.precisions.split(",")] + a.peers.split(",")
    int8 = "edgelpr-int8" in runtimes and "ort-int8" in runtimes
    print("| model | threads | batch | " + " | ".join(f"{r} ms" for r in runtimes) + " | edgelpr-f32 / ort-f32 |"
          + (" edgelpr-int8 / ort-int8 |" if int8 else "") + " f32 ratio per round |")
    print("|---" * (5 + len(runtimes) + int8) + "|")
    for m in MODELS:
        for t in [int(x) for x in a.threads.split(",")]:
            for b in [int(x) for x in a.batches.split(",")]:
                vals = [best.get((m, r, b, t)) for r in runtimes]
                ours, ort = best.get((m, "edgelpr-f32", b, t)), best.get((m, "ort-f32", b, t))
                ratio = f"{ours / ort:.2f}" if ours and ort else "-"
                cells = " | ".join(f"{v:.2f}" if v else "-" for v in vals)
                row = f"| {m} | {t} | {b} | {cells} | {ratio} |"
                if int8:
                    q, o = best.get((m, "edgelpr-int8", b, t)), best.get((m, "ort-int8", b, t))
                    row += f" {q / o:.2f} |" if q and o else " - |"
                per = sorted(r[(m, "edgelpr-f32", b, t)] / r[(m, "ort-f32", b, t)] for r in rounds
                             if (m, "edgelpr-f32", b, t) in r and (m, "ort-f32", b, t) in r)
                row += f" {per[0]:.2f}-{per[-1]:.2f} |" if per else " - |"
                print(row)


if __name__ == "__main__":
    main()
