"""Probe (lives only in the commit that ran it): the blue cylinder -> green plate validation episodes every
3000-step full seed fails; their layouts against the 50 demos of that task (largest body offset to the nearest)."""
import json, sys, numpy as np
sys.path.insert(0, ".")
import sim
fail = [2000034, 2000040, 2000047, 2000085, 2000062]
T = ("blue cylinder", "green plate"); ti = [tuple(t) for t in sim.TASKS].index(T)
r = json.load(open("results/validation/steps/full_s1_3000/report.json"))
ok = [e["seed"] for e in r["episodes"] if tuple(e["task"]) == T and e["success"]]
env, denv = sim.PickPlaceEnv(tasks=4), sim.PickPlaceEnv(camera_jitter=True, tasks=4)
names = ["red cube", "blue cylinder", "pink plate", "green plate"]
def layout(e, seed, task=None):
    e.reset(seed=seed, options={} if task is None else {"task": task})
    return np.concatenate([e.data.xpos[e.body[n], :2] for n in names])
demos = np.array([layout(denv, s, ti) for s in range(ti, 200, 4)])
def nearest(x): return np.sqrt(((demos - x) ** 2).reshape(len(demos), 4, 2).sum(-1)).max(1).min()
print("tag seed | cube, cylinder, pink, green xy (cm) | nearest demo (cm) | cylinder-cube (cm)")
for tag, seeds in (("FAIL", fail), ("ok", ok)):
    for s in seeds:
        x = layout(env, s); p = x.reshape(4, 2)
        print(tag, s, np.round(p * 100).astype(int).tolist(), f"{nearest(x) * 100:.1f}", f"{np.linalg.norm(p[1] - p[0]) * 100:.0f}")
