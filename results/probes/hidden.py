"""Probe: splats of the --visualize frame hidden from both views (more than argv[1] metres behind the surface at
their pixel, or outside the image). Usage: python results/probes/hidden.py 0.1 <policy.pt> ..."""
import sys, torch, numpy as np
sys.path.insert(0, '.')
import evaluate, model, sim
for path in sys.argv[2:]:
    policy = model.Policy.from_checkpoint(model.load_checkpoint(path)).eval()
    env = sim.PickPlaceEnv(image_size=policy.cfg.image_size)
    frames = [env.reset(seed=evaluate.VAL_SEED)[0]]
    while len(frames) <= 20:
        frames.append(env.step(env.expert_action())[0])
    o = frames[20]
    batch = evaluate.obs_to_batch([o], "cpu")
    with torch.no_grad():
        w = policy.decode_world(policy.encode(batch), batch, torch.arange(1))
    X = w["means"][0].numpy(); n = len(X) // 2
    hidden = np.ones(len(X), bool)
    for v in range(2):
        cam = (o["viewmat"][v][:3, :3] @ X.T).T + o["viewmat"][v][:3, 3]
        uv = (o["K"][v] @ cam.T).T; u, vv = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        S = o["depth"].shape[-1]
        inside = (cam[:, 2] > 0) & (u >= 0) & (u < S) & (vv >= 0) & (vv < S)
        d = np.full(len(X), np.inf)
        d[inside] = o["depth"][v][vv[inside].astype(int), u[inside].astype(int)]
        seen = inside & (cam[:, 2] <= d + float(sys.argv[1]))
        hidden &= ~seen
    print(path, "hidden from both views: agentview field", int(hidden[:n].sum()), "wrist field", int(hidden[n:].sum()))
