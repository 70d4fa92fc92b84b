import json, glob, os, sys
sys.path.insert(0, "/work/main/benchmarks")
os.environ.setdefault("HELI_TORCH_ROOT", "/work/main")
from bench_discrepancy import _score
new_dir = sys.argv[1] if len(sys.argv) > 1 else "/work/main/benchmarks/results/discrepancy_relinearised"
old_dir = "/work/main/benchmarks/results/discrepancy"
rows = {}
for p in sorted(glob.glob(new_dir + "/*.json")):
    n = os.path.basename(p); d = json.load(open(p))
    o = json.load(open(os.path.join(old_dir, n))) if os.path.exists(os.path.join(old_dir, n)) else None
    key = (d["effect"], d["mode"], d["flights"])
    rows.setdefault(key, []).append((d, o))
def rat(d): return [v["ratio"] for v in d["improvement"].values() if v.get("ratio") is not None]
print("| case | simulation | flights | seeds | right, nothing wrong: new (old, same seeds) | PySINDy new | 1 s ratio median, worst: new (old) | halved: new (old) | seconds/case new (old) |")
print("|---|---|---|---|---|---|---|---|---|")
tot = [0, 0, 0, 0]
MODE = {"identify": 0, "sim": 1, "env": 2, "file": 3}
for key in sorted(rows, key=lambda k: (k[0].startswith("foreign"), k[0] == "none", k[0].count("+"), MODE.get(k[1], 9), k[2], k[0])):
    rs = rows[key]; n = len(rs)
    okn = sum(_score(d["found"], d["truth"])["correct"] for d, _ in rs)
    oko = sum(_score(o["found"], o["truth"])["correct"] for _, o in rs if o)
    pk = sum(_score(d["sindy_found"], d["truth"])["correct"] for d, _ in rs)
    tot[0] += okn; tot[1] += oko; tot[2] += n; tot[3] += pk
    rn = sorted(x for d, _ in rs for x in rat(d)); ro = sorted(x for _, o in rs if o for x in rat(o))
    f = lambda r: f"{r[len(r)//2]:.2f}, {r[-1]:.2f}" if r else "-"
    h = lambda r: f"{sum(x <= 0.5 for x in r)}/{len(r)}" if r else "-"
    sn = sum(d["seconds"]["recordings"] + d["seconds"]["ours"] for d, _ in rs) / n
    so = sum(o["seconds"]["recordings"] + o["seconds"]["ours"] for _, o in rs if o) / max(1, sum(1 for _, o in rs if o))
    seeds = ",".join(str(d["seed"]) for d, _ in sorted(rs, key=lambda t: t[0]["seed"])) if n < 10 else "0-9"
    lab = "null (no effect)" if key[0] == "none" else key[0]
    print(f"| {lab} | {key[1]} | {key[2]} | {seeds} | {okn}/{n} ({oko}/{n}) | {pk}/{n} | {f(rn)} ({f(ro)}) | {h(rn)} ({h(ro)}) | {sn:.0f} ({so:.0f}) |")
print(f"| **all** | | | {tot[2]} | {tot[0]}/{tot[2]} ({tot[1]}/{tot[2]}) | {tot[3]}/{tot[2]} | | | |")
for key, rs in rows.items():
    for d, o in rs:
        if not _score(d["found"], d["truth"])["correct"]:
            print("WRONG", d["case"], d["found"], [(f["effect"], f["hyper"], {k: round(v["value"], 3) for k, v in f["coefficients"].items()} if len(f["coefficients"]) < 4 else "", [a["effect"] for a in (f.get("indistinguishable_from") or [])]) for f in d["findings"]])
import statistics
on = [d["seconds"]["ours"] for rs in rows.values() for d, _ in rs]
oo = [o["seconds"]["ours"] for rs in rows.values() for _, o in rs if o]
print("discovery seconds median new", round(statistics.median(on), 1), "old", round(statistics.median(oo), 1), "max new", round(max(on), 1), "old", round(max(oo), 1))
