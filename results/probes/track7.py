import sys, numpy as np, torch
sys.path.insert(0, "/work/main")
import evaluate, model, sim
torch.set_num_threads(1)
policy = model.Policy.from_checkpoint(model.load_checkpoint("results/main/full_s0/policy.pt")).deploy()
env = sim.PickPlaceEnv(tasks=4)
for seed in [2000007, 2000064, 2000149, 2000186, 2000001]:
    obs, info = env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    path = []
    for k in range(60):
        noise = torch.randn(1, 8, 4, generator=gen)
        a = policy.sample_actions(evaluate.obs_to_batch([obs], "cpu"), noise)[0, :2].numpy()
        for j, act in enumerate(a):
            obs2, _, term, trunc, info = env.step(act, observe=j == 1)
        obs = obs2 if obs2 is not None else obs
        K, V = env.cameras(); p = np.r_[env.data.qpos[:3], 1]
        c = V[0] @ p; uv = c[:2] / c[2] * K[0][[0, 1], [0, 1]] + K[0][:2, 2]
        path.append((env.steps, *np.round(env.data.qpos[:3] * 100).astype(int), *np.round(uv).astype(int)))
        if term or trunc: break
    print(seed, info.get("outcome"), "start tcp cm", path[0][1:4], "every 10th (step, x, y, z cm, u, v px):", path[::6])
