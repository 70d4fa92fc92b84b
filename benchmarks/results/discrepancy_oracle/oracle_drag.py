"""Oracle floor for quadratic_drag: the simulator's own crude params + exact drag, same
held-out rollouts and regime mask as the benchmark (scoring only)."""
import sys, torch, json
torch.set_num_threads(1)
sys.path.insert(0, '/work/main')
from heli_torch.discrepancy import discover
from heli_torch.discrepancy.augmented import AugmentedModel
from heli_torch.discrepancy.evaluate import prediction_rmse
from heli_torch.discrepancy.discover import _contribution_frames
from heli_torch.workflows.scenarios import scenario_config, make_recordings
cfg = scenario_config(('quadratic_drag',))
base = dict(cfg.base)
for k in ('A_x', 'A_y', 'A_z'): base[k] = 0.0
kd = [0.5 * cfg.rotor.air_density * a / cfg.mass for a in cfg.quadratic_drag.drag_area]
out = []
for seed in map(int, sys.argv[1:]):
    rec = make_recordings(['quadratic_drag'], seed=seed, episodes=4, duration_s=20.0, low_hover=2)
    r = discover(rec.states, rec.actions, rec.dt, rec.lengths, holdout=0.25)
    f = next(f for f in r.findings if f['effect'] == 'quadratic_drag')
    a = f['affected_axis']
    x, u, ls = rec.states[r.test], rec.actions[r.test], rec.lengths[r.test]
    oracle = AugmentedModel(base, [{'effect': 'quadratic_drag', 'eta': None, 'coefs': kd}], r.augmented.consts)
    i = [n for n, _ in r.selection.terms].index('quadratic_drag')
    cf = _contribution_frames(r.augmented, i, x, u, rec.dt).norm(dim=-1)
    H = 50
    ahead = torch.nn.functional.avg_pool1d(torch.nn.functional.pad(cf[:, None], (0, H), mode='replicate'), H + 1, 1)[:, 0, : cf.shape[1]]
    valid = torch.arange(cf.shape[1])[None] < ls[:, None]
    mask = (ahead >= torch.quantile(ahead[valid], 0.8)) & valid
    o = prediction_rmse(oracle, x, u, rec.dt, ls, 1.0, mask)['multi_step_rmse'][a]
    b, g = f['fit_in_regime']['baseline'][a], f['fit_in_regime']['augmented'][a]
    row = {'seed': seed, 'axis': a, 'baseline': b, 'augmented': g, 'oracle': o, 'ratio': g / b, 'oracle_ratio': o / b}
    print(json.dumps(row)); out.append(row)
json.dump(out, open('/tmp/disc/oracle_drag.json', 'w'))
