import sys, numpy as np
sys.path.insert(0, "/work/main")
import sim
env = sim.PickPlaceEnv(tasks=4)
fail = [2000007, 2000064, 2000145, 2000149, 2000154, 2000172, 2000186]
ok = [2000001, 2000003, 2000006, 2000009, 2000011, 2000016, 2000020, 2000021, 2000022, 2000035, 2000044, 2000048]
for tag, seeds in (("fail", fail), ("ok", ok)):
    px = []
    for s in seeds:
        env.reset(seed=s)
        o = env._obs(segmentation=True)
        px.append([(o["seg"][0] == env.body[n]).sum() for n in ("pink plate", "blue cylinder", "red cube")])
    print(tag, "agentview pixels at t=0 (pink plate, blue cylinder, red cube):", np.array(px).tolist())
