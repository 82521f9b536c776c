"""Probe (lives only in the commit that ran it): the decoded depth map bar D_t of each view on the --visualize frame, and how many cells sit at the
sigmoid's ends (within 1 mm of depth_min or depth_max). usage: depthsat.py <policy.pt>..."""
import sys, torch, numpy as np
sys.path.insert(0, ".")
import evaluate, model, sim
for path in sys.argv[1:]:
    policy = model.Policy.from_checkpoint(model.load_checkpoint(path)).eval(); c = policy.cfg
    env = sim.PickPlaceEnv(image_size=c.image_size); o = env.reset(seed=evaluate.VAL_SEED)[0]
    for _ in range(20): o = env.step(env.expert_action())[0]
    b = evaluate.obs_to_batch([o], "cpu")
    with torch.no_grad(): w = policy.decode_world(policy.encode(b), b, torch.arange(1))
    d = w["depth"][0]                                                    # (V, f, f) metres
    for v, name in enumerate(sim.VIEWS):
        x = d[v].flatten()
        print(path, name, "median %.3f m, min %.3f, max %.3f, at depth_min %d / %d" % (x.median(), x.min(), x.max(), int((x < c.depth_min + 1e-3).sum()), x.numel()))
