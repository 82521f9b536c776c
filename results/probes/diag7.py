"""Probe (lives only in the commit that ran it): the 7 blue cylinder -> pink plate validation episodes every full seed fails; their layouts against the demos'."""
import json, sys, numpy as np
sys.path.insert(0, "/work/main")
import sim
fail = [2000007, 2000064, 2000145, 2000149, 2000154, 2000172, 2000186]
r = json.load(open("results/validation/steps/full_s0_2000/report.json"))
ok = [e["seed"] for e in r["episodes"] if tuple(e["task"]) == ("blue cylinder", "pink plate") and e["success"]]
env = sim.PickPlaceEnv(tasks=4)
names = ["red cube", "blue cylinder", "pink plate", "green plate"]
def layout(seed, jitter=False, task=None):
    e = env if not jitter else denv
    e.reset(seed=seed, options={} if task is None else {"task": task})
    return np.concatenate([e.data.xpos[e.body[n], :2] for n in names]), e
denv = sim.PickPlaceEnv(camera_jitter=True, tasks=4)
demos = np.array([layout(s, True, s % 4)[0] for s in range(1, 200, 4)])  # the 50 blue -> pink demos
def nearest(seed):
    x, _ = layout(seed)
    return np.sqrt(((demos - x) ** 2).reshape(len(demos), 4, 2).sum(-1)).max(1).min()  # worst body, best demo
print("seed | red cube xy | blue cyl xy | pink xy | green xy | nearest demo (max body dist, cm) | cyl-pink dist | cyl-cube dist")
for tag, seeds in (("FAIL", fail), ("ok", ok[:12])):
    for s in seeds:
        x, _ = layout(s)
        p = x.reshape(4, 2)
        print(tag, s, np.round(p * 100).astype(int).tolist(), f"{nearest(s) * 100:.1f}", f"{np.linalg.norm(p[1]-p[2])*100:.0f}", f"{np.linalg.norm(p[1]-p[0])*100:.0f}")
print("mean nearest: fail", np.mean([nearest(s) for s in fail]) * 100, "ok", np.mean([nearest(s) for s in ok]) * 100)
