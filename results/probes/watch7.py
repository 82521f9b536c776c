"""Probe (lives only in the commit that ran it): full_s0 on the 7 always-failed validation episodes, a frame strip per episode (every 8th step)."""
import sys, json, numpy as np, cv2, torch
sys.path.insert(0, "/work/main")
import evaluate, model, sim
torch.set_num_threads(1)
policy = model.Policy.from_checkpoint(model.load_checkpoint("results/main/full_s0/policy.pt")).deploy()
fail = [2000007, 2000064, 2000145, 2000149, 2000154, 2000172, 2000186]
env = sim.PickPlaceEnv(tasks=4)
rows = []
for seed in fail:
    eps = evaluate.run_condition([env], policy, "standard", 1, seed, [None], evaluate.EXEC_STEPS, videos=1)
    ep = eps[0]
    frames = ep.frames
    pick = frames[::max(1, len(frames) // 10)][:10]
    strip = np.concatenate([f[:, :64] for f in pick], 1)  # agentview only
    wrist = np.concatenate([f[:, 64:] for f in pick], 1)
    rows.append(np.concatenate([strip, wrist], 0))
    print(seed, ep.info["outcome"], ep.steps, "instruction:", ep.obs["instruction"], flush=True)
img = np.concatenate(rows, 0)
cv2.imwrite("logs/watch7.png", cv2.resize(img[..., ::-1], None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST))
