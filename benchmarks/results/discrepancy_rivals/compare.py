"""The table of this directory's cases beside the previous code's on the same seeds:
discrepancy_relinearised (commit bc8a775) where it holds the case, else discrepancy
(commit ffcbe8a).  python benchmarks/results/discrepancy_rivals/compare.py"""
import glob
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", ".."))
os.environ.setdefault("HELI_TORCH_ROOT", os.path.join(HERE, "..", "..", ".."))
from bench_discrepancy import _score  # noqa: E402

PREV = [os.path.join(HERE, "..", "discrepancy_relinearised"), os.path.join(HERE, "..", "discrepancy")]
rows = {}
for p in sorted(glob.glob(HERE + "/*.json")):
    n = os.path.basename(p)
    d = json.load(open(p))
    o = next((json.load(open(os.path.join(q, n))) for q in PREV if os.path.exists(os.path.join(q, n))), None)
    rows.setdefault((d["effect"], d["mode"], d["flights"]), []).append((d, o))


def rat(d):
    return [v["ratio"] for v in d["improvement"].values() if v.get("ratio") is not None]


print("| case | simulation | flights | seeds | right, nothing wrong: new (previous, same seeds) | PySINDy | 1 s ratio median, worst: new (previous) | halved: new (previous) | seconds/case |")
print("|---|---|---|---|---|---|---|---|---|")
tot = [0, 0, 0, 0]
MODE = {"identify": 0, "sim": 1, "env": 2, "file": 3}
for key in sorted(rows, key=lambda k: (k[0].startswith("foreign"), k[0] == "none", k[0].count("+"), MODE.get(k[1], 9), k[2], k[0])):
    rs = rows[key]
    n = len(rs)
    okn = sum(_score(d["found"], d["truth"])["correct"] for d, _ in rs)
    oko = sum(_score(o["found"], o["truth"])["correct"] for _, o in rs if o)
    no = sum(1 for _, o in rs if o)
    pk = sum(_score(d["sindy_found"], d["truth"])["correct"] for d, _ in rs)
    tot[0] += okn; tot[1] += oko; tot[2] += n; tot[3] += pk  # noqa: E702
    rn = sorted(x for d, _ in rs for x in rat(d))
    ro = sorted(x for _, o in rs if o for x in rat(o))
    f = lambda r: f"{r[len(r) // 2]:.2f}, {r[-1]:.2f}" if r else "-"  # noqa: E731
    h = lambda r: f"{sum(x <= 0.5 for x in r)}/{len(r)}" if r else "-"  # noqa: E731
    sn = sum(d["seconds"]["recordings"] + d["seconds"]["ours"] for d, _ in rs) / n
    seeds = "0-9" if n == 10 else ",".join(str(d["seed"]) for d, _ in sorted(rs, key=lambda t: t[0]["seed"]))
    lab = "null (no effect)" if key[0] == "none" else key[0]
    print(f"| {lab} | {key[1]} | {key[2]} | {seeds} | {okn}/{n} ({oko}/{no}) | {pk}/{n} | {f(rn)} ({f(ro)}) | {h(rn)} ({h(ro)}) | {sn:.0f} |")
print(f"| **all** | | | {tot[2]} | {tot[0]}/{tot[2]} ({tot[1]}) | {tot[3]}/{tot[2]} | | | |")
