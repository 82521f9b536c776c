"""Probe (lives only in the commit that ran it): bar D_t of each view on the --visualize frame (validation seed, step 20
of the expert): median, min, max, and cells under 1 cm or over 3 m. usage: depthcheck.py <policy.pt>..."""
import sys, torch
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
        print(path, name, "median %.3f m, min %.3f, max %.3f, under 1 cm %d, over 3 m %d / %d"
              % (x.median(), x.min(), x.max(), int((x < 0.01).sum()), int((x > 3).sum()), x.numel()))
