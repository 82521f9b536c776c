"""Probe (lives only in the commit that ran it): what sim.RGBDRenderer buys over mujoco.Renderer in an env step and in demo collection."""
import time, sys
import numpy as np
sys.path.insert(0, "/work/main")
import sim, mujoco

class MujocoRenderer:  # the plain way: one mujoco.Renderer pass for RGB, one for depth, one for segmentation
    def __init__(self, model, size):
        self.r = mujoco.Renderer(model, size, size)
        self.far = model.vis.map.zfar * model.stat.extent
    def render(self, data, cam_id, segmentation=False):
        r = self.r
        r.update_scene(data, camera=cam_id); rgb = r.render().copy()
        r.enable_depth_rendering(); r.update_scene(data, camera=cam_id); depth = r.render().copy(); r.disable_depth_rendering()
        if not segmentation:
            return rgb, depth
        r.enable_segmentation_rendering(); r.update_scene(data, camera=cam_id); seg = r.render()[..., 0].astype(np.int64).copy(); r.disable_segmentation_rendering()
        return rgb, depth, np.where(seg >= 0, seg, -1)
    def close(self):
        self.r.close()

def time_steps(env, n=60, seg=False):
    env.reset(seed=2_000_000)
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(env.expert_action(), observe=False)
        env._obs(segmentation=seg)
    return (time.perf_counter() - t0) / n * 1e3

envs = {"RGBDRenderer": sim.PickPlaceEnv(), "mujoco.Renderer": sim.PickPlaceEnv()}
envs["mujoco.Renderer"].renderer = MujocoRenderer(envs["mujoco.Renderer"].model, 64)
res = {k: {"eval": [], "collect": []} for k in envs}
for rep in range(5):
    for k, env in envs.items():
        res[k]["eval"].append(time_steps(env))
        res[k]["collect"].append(time_steps(env, seg=True))
print("| renderer | ms / env step + observation (evaluation) | ms / step with segmentation (collect) |\n|---|---|---|")
for k, v in res.items():
    print(f"| {k} | {np.median(v['eval']):.2f} | {np.median(v['collect']):.2f} |")
