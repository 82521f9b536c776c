"""The test suite: `python -m pytest -q test_all.py`. Each block tests one file against an independent reference
(MuJoCo's own renderer, a dense all-pairs rasterizer and a literal per-pixel loop, hand-computed losses)."""
import dataclasses
import functools
import glob
import hashlib
import json
import math
import os
import re
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import evaluate
import losses
import model
import sim
import splat
import train


# ==================================================================== sim.py
def run_expert(env, seed):
    env.reset(seed=seed)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        done = terminated or truncated
    return info["success"]


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    return sim.collect(2, seed=123, out_dir=str(tmp_path_factory.mktemp("demos")), verbose=False)


@pytest.fixture(scope="module")
def demo(demo_files):
    return sim.load_demos(demo_files)


def test_sim_determinism():
    a, b = sim.PickPlaceEnv(), sim.PickPlaceEnv()
    for env in (a, b):
        env.reset(seed=7)
        for _ in range(5):
            obs = env.step(env.expert_action())[0]
        env.last = obs
    for k in ("rgb", "depth", "valid", "K", "viewmat", "state"):
        np.testing.assert_array_equal(a.last[k], b.last[k])
    assert a.last["instruction"] == b.last["instruction"]
    c = sim.PickPlaceEnv()
    c.reset(seed=8)
    assert not np.array_equal(c._obs()["rgb"], a.reset(seed=7)[0]["rgb"])


def test_sim_obs_layout():
    obs, info = sim.PickPlaceEnv(image_size=32).reset(seed=0)
    assert obs["rgb"].shape == (2, 32, 32, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (2, 32, 32) and obs["depth"].dtype == np.float32
    assert obs["valid"].dtype == bool and obs["K"].shape == (2, 3, 3) and obs["viewmat"].shape == (2, 4, 4)
    assert obs["state"].shape == (4,) and isinstance(obs["instruction"], str) and info["success"] is False
    assert 0 < obs["valid"][0].mean() < 1                                # the agentview sees some empty sky


def test_fast_renderer_matches_mujoco_renderer():
    mujoco = sim.mujoco
    env = sim.PickPlaceEnv()
    env.reset(seed=3)
    for _ in range(6):
        env.step(env.expert_action())
    rgb, depth, valid, body = env.render(segmentation=True)
    ref = mujoco.Renderer(env.model, 64, 64)
    for v, cam in enumerate(env.cam_ids):
        ref.update_scene(env.data, cam)
        np.testing.assert_array_equal(ref.render(), rgb[v])
        ref.enable_depth_rendering()
        d = ref.render()
        ref.disable_depth_rendering()
        np.testing.assert_allclose(depth[v][valid[v]], d[valid[v]], atol=1e-4)
        ref.enable_segmentation_rendering()
        geom = ref.render()[..., 0]
        ref.disable_segmentation_rendering()
        np.testing.assert_array_equal(np.where(geom >= 0, env.model.geom_bodyid[geom], -1), body[v])
        np.testing.assert_array_equal(geom >= 0, valid[v])


def torch64(*arrays):
    return [torch.from_numpy(np.asarray(x)).double() for x in arrays]


def world_points(depth, K, viewmat):
    """model.unproject of every pixel of numpy images depth (V,H,W), K (V,3,3), viewmat (V,4,4): (V,H,W,3)."""
    return model.unproject(*(x[None] for x in torch64(depth, K, viewmat)), depth.shape[-1])[0].numpy()


def test_camera_conventions_table_plane_and_cross_view_depth():
    env = sim.PickPlaceEnv()
    env.reset(seed=1)
    for _ in range(3):
        env.step(env.expert_action())
    obs = env._obs()
    X = world_points(obs["depth"], obs["K"], obs["viewmat"])             # (V, H, W, 3)
    table = env.model.geom("table").id
    geom = env.renderer.render(env.data, env.cam_ids[0], segmentation=True)[2]
    pts = X[0][geom == table]
    assert len(pts) > 500
    assert np.all(np.abs(pts[:, :2]) < 0.4 + 2e-3) and np.all((pts[:, 2] > -0.05 - 2e-3) & (pts[:, 2] < 2e-3))
    assert np.mean(np.abs(pts[:, 2]) < 1e-3) > 0.8                       # most of it is the top, z = 0
    # wrist table pixels -> world -> agentview pixels: where the agentview sees the same table point (not
    # occluded by the gripper), its depth equals the projected camera z
    wrist_geom = env.renderer.render(env.data, env.cam_ids[1], segmentation=True)[2]
    cam = X[1][wrist_geom == table] @ obs["viewmat"][0, :3, :3].T + obs["viewmat"][0, :3, 3]
    uv = cam @ obs["K"][0].T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    inside = (u >= 0) & (u < 64) & (v >= 0) & (v < 64)
    err = np.abs(obs["depth"][0][v[inside].astype(int), u[inside].astype(int)] - cam[inside, 2])
    assert inside.sum() > 1000 and np.median(err) < 3e-3 and np.mean(err < 5e-3) > 0.75


def rigid_flow(X, pose_t, pose_th):
    """The flow of world points X (n,3) on a body moving from pose_t to pose_th (7,: position, wxyz), by MuJoCo's
    quaternion functions (the reference for losses.scene_flow's rotation matrices)."""
    q_t, q_th = (p[3:].astype(float) / np.linalg.norm(p[3:]) for p in (pose_t, pose_th))
    inv = np.zeros(4)
    sim.mujoco.mju_negQuat(inv, q_t)
    flow = []
    for x in X:
        local, moved = np.zeros(3), np.zeros(3)
        sim.mujoco.mju_rotVecQuat(local, x - pose_t[:3], inv)           # the point in the body's frame at t
        sim.mujoco.mju_rotVecQuat(moved, local, q_th)
        flow.append(pose_th[:3] + moved - x)
    return np.array(flow)


def test_scene_flow_targets(demo):
    ep = demo[0]
    env = sim.PickPlaceEnv()
    cube = env.model.body("red cube").id
    T, h = len(ep["state"]), 4
    speed = np.linalg.norm(ep["poses"][h:, cube, :3] - ep["poses"][:-h, cube, :3], axis=-1)
    t = int(np.argmax(speed))                                            # the cube moves most from t to t+h
    on = (ep["seg"][t] == cube) & ep["valid"][t]                         # (V, H, W)
    assert speed[t] > 0.01 and on.sum() > 10 and t + h < T

    def flow_to(poses_t, poses_th):                                      # flow, static (V, H, W, ...) from t
        return (x[0].numpy() for x in losses.scene_flow(
            *(torch.from_numpy(ep[k][t][None]) for k in ("depth", "K", "viewmat", "seg", "valid")),
            torch.from_numpy(poses_t[None]), torch.from_numpy(poses_th[None]), 64))
    flow, static = flow_to(ep["poses"][t], ep["poses"][t + h])
    disp = ep["poses"][t + h, cube, :3] - ep["poses"][t, cube, :3]
    np.testing.assert_allclose(flow[on].mean(0), disp, atol=5e-3)        # rigid, nearly pure translation
    X = world_points(ep["depth"][t], ep["K"][t], ep["viewmat"][t])[on]
    np.testing.assert_allclose(flow[on], rigid_flow(X, ep["poses"][t, cube], ep["poses"][t + h, cube]), atol=1e-5)
    # The cube here turns by about 180 deg, whose rotation matrix is its own transpose; these poses are not
    # (each turned a further 90 deg about z, at t by 60 deg more), so a transposed rotation shows too.
    poses = [ep["poses"][t].copy(), ep["poses"][t + h].copy()]
    for p, angle in zip(poses, (np.pi * 5 / 6, np.pi / 2)):
        q = np.zeros(4)
        sim.mujoco.mju_mulQuat(q, np.array([np.cos(angle / 2), 0, 0, np.sin(angle / 2)]), p[cube, 3:].astype(float))
        p[cube, 3:] = q
    np.testing.assert_allclose(next(flow_to(*poses))[on], rigid_flow(X, poses[0][cube], poses[1][cube]), atol=1e-5)
    world = (ep["seg"][t] == 0) & ep["valid"][t]                         # table and floor never move
    assert np.all(flow[world] == 0) and np.all(static[world]) and not static[on].any()
    assert np.all(flow[~ep["valid"][t]] == 0) and not static[~ep["valid"][t]].any()


def test_demo_cache_layout(demo):
    ep = demo[0]
    T = len(ep["state"])
    assert ep["rgb"].shape == (T, 2, 64, 64, 3) and ep["seg"].shape == (T, 2, 64, 64)
    assert ep["action"].shape == (T, 4) and ep["poses"].shape[::2] == (T, 7)
    assert ep["instruction"] == "put the red cube on the pink plate"
    assert np.all(np.abs(ep["action"][:, :3]) <= sim.MAX_DELTA + 1e-6)


def test_demo_cache_of_another_format_is_collected_again(tmp_path):
    path = sim.collect(1, seed=7, out_dir=str(tmp_path), verbose=False)[0]
    fresh = dict(np.load(path))
    np.savez(path, **{k: v for k, v in fresh.items() if k != "format"})  # a cache from before DEMO_FORMAT
    assert "format" not in np.load(path).files
    sim.collect(1, seed=7, out_dir=str(tmp_path), verbose=False)
    assert str(np.load(path)["format"]) == f"{sim.DEMO_FORMAT} camera_jitter=1 tasks=1"  # collected again, same ep.
    stamp = os.stat(path).st_mtime_ns
    sim.collect(1, seed=7, out_dir=str(tmp_path), verbose=False)
    assert os.stat(path).st_mtime_ns == stamp                            # a current cache is reused
    np.testing.assert_array_equal(np.load(path)["action"], fresh["action"])
    sim.collect(1, seed=7, out_dir=str(tmp_path), camera_jitter=False, verbose=False)
    assert str(np.load(path)["format"]) == f"{sim.DEMO_FORMAT} camera_jitter=0 tasks=1"  # another camera: again
    sim.collect(1, seed=7, out_dir=str(tmp_path), tasks=2, verbose=False)
    assert str(np.load(path)["format"]) == f"{sim.DEMO_FORMAT} camera_jitter=1 tasks=2"  # another task set: again


def test_training_camera_jitter_moves_the_agentview_only():
    fixed, jittered = sim.PickPlaceEnv(), sim.PickPlaceEnv(camera_jitter=True)
    a, b = (env.reset(seed=3)[0] for env in (fixed, jittered))
    c = jittered.reset(seed=4)[0]
    assert not np.allclose(a["viewmat"][0], b["viewmat"][0]) and not np.allclose(b["viewmat"][0], c["viewmat"][0])
    centre = lambda o: -o["viewmat"][0, :3, :3].T @ o["viewmat"][0, :3, 3]  # noqa: E731
    assert 0.62 * 0.97 - 1e-6 <= np.linalg.norm(centre(b)) <= 0.62 * 1.03 + 1e-6  # within +-3% of the distance
    np.testing.assert_allclose(a["viewmat"][1], b["viewmat"][1], atol=1e-6)  # the wrist camera is not jittered
    np.testing.assert_array_equal(a["state"], b["state"])                # the same layout and gripper


@pytest.mark.parametrize("shift", sim.SHIFTS)
def test_expert_solves_every_shift(shift):
    env = sim.PickPlaceEnv(shift, strength=5)
    assert sum(run_expert(env, 2_000_000 + s) for s in range(4)) == 4


def test_shifts_change_what_they_claim():
    env = sim.PickPlaceEnv()
    base = env.reset(seed=5)[0]
    for shift in ("camera", "light", "background", "noise"):
        obs = env.reset(seed=5, options={"shift": shift, "strength": 3})[0]
        assert np.abs(obs["rgb"][0].astype(int) - base["rgb"][0]).mean() > 2, shift
    cam = env.reset(seed=5, options={"shift": "camera"})[0]
    assert not np.allclose(cam["viewmat"][0], base["viewmat"][0])
    np.testing.assert_allclose(cam["viewmat"][1], base["viewmat"][1], atol=1e-6)  # the wrist camera stays
    noisy = env.reset(seed=5, options={"shift": "noise"})[0]
    np.testing.assert_array_equal(noisy["rgb"][1], base["rgb"][1])      # only the agentview is corrupted
    robot = env.reset(seed=5, options={"shift": "robot", "strength": 5})[0]
    assert np.linalg.norm(robot["state"][:3] - sim.GRIPPER_HOME) > sim.GRIPPER_JITTER * np.sqrt(3)


def test_levels_grow_stronger():
    """Averaged over seeds, a level-5 shift moves the agentview and its image more than a level-1 shift."""
    env, seeds = sim.PickPlaceEnv(), range(2_000_000, 2_000_012)
    base = {s: env.reset(seed=s)[0] for s in seeds}
    for shift in ("camera", "light", "background", "noise"):
        change = [np.mean([np.abs(env.reset(seed=s, options={"shift": shift, "strength": lv})[0]["rgb"][0].astype(int)
                                  - base[s]["rgb"][0]).mean() for s in seeds]) for lv in (1, 5)]
        assert change[1] > 1.5 * change[0], (shift, change)
    on_table = lambda: sum(env.data.xpos[b, 2] > 0 for b in env.confounders)  # noqa: E731
    for lv in range(1, 6):
        counts = []
        for s in seeds:
            env.reset(seed=s, options={"shift": "layout", "strength": lv})
            counts.append(on_table())
        assert set(counts) <= {0, lv} and (lv < 4 or set(counts) == {lv})  # lures, displaced, both from level 4


def test_layout_displacement_grows_with_level_and_stays_reachable():
    env, (x0, x1), (y0, y1) = sim.PickPlaceEnv(), *sim.OBJ_REGION
    beyond = {}
    for level in (1, 5):
        out = []
        for s in range(2_000_000, 2_000_016):
            env.reset(seed=s, options={"shift": "layout", "strength": level})
            for name in sim.TASKS[0]:
                assert np.all(np.abs(env.data.xpos[env.model.body(name).id, :2]) < 0.28)  # inside the workspace
            x, y = env.data.xpos[env.model.body(sim.TASKS[0][0]).id, :2]
            out.append(max(x0 - x, x - x1, y0 - y, y - y1, 0.0))
        beyond[level] = max(out)
    assert 0.005 < beyond[1] < 0.025 and beyond[5] > 0.05


def test_instructions_fit_the_tokenizer_and_level_5_renames():
    limit = model.ModelConfig().max_text_len
    train_words = {w for o, p in sim.TASKS for w in model.Tokenizer.words(sim.TRAIN_TEMPLATE.format(obj=o, plate=p))}
    for level, templates in sim.LANGUAGE_TEMPLATES.items():
        for t in templates:
            for task_obj, task_plate in sim.TASKS:
                for obj in [task_obj, *sim.DESCRIPTIONS[task_obj]]:
                    for plate in [task_plate, *sim.DESCRIPTIONS[task_plate]]:
                        words = model.Tokenizer.words(t.format(obj=obj, plate=plate))
                        assert len(words) <= limit, (level, t)
    for names in sim.DESCRIPTIONS.values():
        assert all(set(model.Tokenizer.words(n)) - train_words for n in names)  # every name has a new word
    env = sim.PickPlaceEnv("language", strength=5)
    said = {env.reset(seed=s)[1]["instruction"] for s in range(12)}
    assert len(said) > 3 and not any("red cube" in x for x in said)


def test_task_and_outcome_are_read_from_where_objects_ended():
    env = sim.PickPlaceEnv()
    _, info = env.reset(seed=2)
    assert info["task"] == ("red cube", "pink plate") and env.outcome() == "timeout"
    body = {n: env.model.body(n).id for n in [*sim.OBJECTS, *sim.PLATES]}

    def put(obj, plate):
        env.reset(seed=2)
        x, y = env.data.xpos[body[plate], :2]
        env._set_free(body[obj], (x, y), 0.0, z=2 * sim.PLATE_HALF_H + sim.OBJ_HALF + 0.002)
        env.data.qpos[:3] = [0.2, -0.25, 0.3]                           # the gripper out of the way
        env.data.ctrl[:3] = env.data.qpos[:3]
        for _ in range(10):
            env.step(np.array([0, 0, 0, -1.0]))
        return env.outcome()

    assert put("red cube", "pink plate") == "success"
    assert put("red cube", "green plate") == "wrong_plate"
    assert put("blue cylinder", "pink plate") == "wrong_object"
    env.reset(seed=2)
    env.lifted = True                                                   # lifted once, now back on the table
    assert env.outcome() == "dropped"
    obs, info = env.reset(seed=2)
    for _ in range(sim.MAX_STEPS):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
    assert truncated and not terminated and info["outcome"] == "timeout"


def test_tasks_are_drawn_per_episode_and_named_by_the_instruction(tmp_path):
    """A scene of n tasks draws one of TASKS[:n] per episode from its own stream: a seed keeps its task under
    every shift; the instruction, the expert, success and the stored target all follow the drawn task."""
    env = sim.PickPlaceEnv(tasks=4)
    drawn = [env.reset(seed=s)[1]["task"] for s in range(40)]
    assert set(drawn) == set(sim.TASKS)
    assert [env.reset(seed=s, options={"shift": "camera"})[1]["task"] for s in range(40)] == drawn
    env.reset(seed=0, options={"shift": "standard"})
    two = sim.PickPlaceEnv(tasks=2)                                      # one scene: each env builds a renderer
    assert {two.reset(seed=s)[1]["task"] for s in range(20)} == set(sim.TASKS[:2])
    for seed in range(8):
        _, info = env.reset(seed=seed)
        obj, plate = info["task"]
        assert info["instruction"] == f"put the {obj} on the {plate}"
        assert run_expert(env, seed) and env.outcome() == "success"
    files = sim.collect(4, seed=1, out_dir=str(tmp_path), tasks=4, verbose=False)
    for f, ep in zip(files, sim.load_demos(files)):                 # demo seed s does TASKS[s % 4]: 50 a task
        seed = int(f[-10:-4])
        env.reset(seed=seed, options={"task": seed % 4})
        assert str(ep["instruction"]) == env.instruction == "put the {} on the {}".format(*sim.TASKS[seed % 4])
        ids = [env.model.body(n).id for n in env.task]
        assert ep["target"].shape == (len(ep["state"]), 2, 3)
        assert np.allclose(ep["target"], ep["poses"][:, ids, :3])    # the named object's and plate's positions
    layout = sim.PickPlaceEnv("layout", tasks=4)
    for i in range(100):                         # a displaced body is placed first, into its narrow band
        layout.reset(seed=evaluate.VAL_SEED + i, options={"strength": 1 + i % 5})
    with pytest.raises(ValueError, match="tasks must be an integer in 1..4"):
        sim.PickPlaceEnv(tasks=5)
    with pytest.raises(ValueError, match=r"task must be an integer in 0..1 \(this scene's tasks\), got 2"):
        two.reset(seed=0, options={"task": 2})


def test_a_strength_between_levels_scales_its_draws_and_mixes_its_discrete_parts():
    """An integer strength is its level, float or not; camera magnitudes scale with the strength (fovy's offset at
    1.5 is 1.5 x the same seed's at 1); layout's lure count at 2.5 is 2 or 3 (or none, displaced), both seen."""
    env, seeds = sim.PickPlaceEnv(), range(2_000_000, 2_000_012)
    fovy = lambda s, x: (env.reset(seed=s, options={"shift": "camera", "strength": x}),  # noqa: E731
                         env.model.cam_fovy[env.cam_ids[0]] - sim.AGENTVIEW["fovy"])[1]
    scaled = [abs(fovy(s, 1.5) - 1.5 * fovy(s, 1)) < 1e-9 for s in seeds]
    assert sum(scaled) >= 10                                             # a redraw (task out of view) may differ
    for shift in ("camera", "layout", "background", "language"):
        a = env.reset(seed=2_000_003, options={"shift": shift, "strength": 2})[0]
        b = env.reset(seed=2_000_003, options={"shift": shift, "strength": 2.0})[0]
        np.testing.assert_array_equal(a["rgb"], b["rgb"])
        assert a["instruction"] == b["instruction"]
    counts = set()
    for s in range(2_000_000, 2_000_030):
        env.reset(seed=s, options={"shift": "layout", "strength": 2.5})
        counts.add(sum(env.data.xpos[b, 2] > 0 for b in env.confounders))
    assert counts <= {0, 2, 3} and {2, 3} <= counts


def test_sim_bad_input():
    env = sim.PickPlaceEnv()
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((4, 1)), np.array([0, 0, np.nan, 0]), np.array([np.inf, 0, 0, 0])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    with pytest.raises(ValueError, match="standard, camera"):
        sim.PickPlaceEnv("fog")
    with pytest.raises(ValueError, match=r"strength must be a number in \(0, 5\]"):
        sim.PickPlaceEnv("camera", strength=9)
    with pytest.raises(ValueError, match="strength"):
        env.reset(seed=0, options={"strength": 0})
    with pytest.raises(ValueError, match="strength"):
        env.reset(seed=0, options={"strength": True})


def test_physics_stable_under_random_actions():
    env = sim.PickPlaceEnv("layout", strength=5)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    free = [env.model.body(n).id for n in sim.OBJECTS] + env.confounders
    for _ in range(150):
        env.step(np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-1, 1)])
        assert np.all(np.isfinite(env.data.qpos))
        assert np.all(env.data.xpos[free, 2] > 0.0)                       # nothing sinks through the table


# ==================================================================== splat.py
SPLAT_ARGS = ("means", "quats", "scales", "opacities", "colors")


def _quat_rotation(q):
    """Rotation matrix of quaternion q (4,) wxyz, column by column as q e_i q*."""
    w, u = q[0] / q.norm(), q[1:] / q.norm()
    cross = functools.partial(torch.cross, dim=0)
    cols = [e + 2 * w * cross(u, e) + 2 * cross(u, cross(u, e))
            for e in torch.eye(3, dtype=q.dtype)]
    return torch.stack(cols, dim=1)


def _splat_scene(seed, B=2, N=120, W=40, H=28, dtype=torch.float64, spread=2.2, cluster=12):
    """Random Gaussians seen by random cameras: off-centre principal point,
    fx != fy, some Gaussians behind the camera or beside the view (where J is
    clamped), and a cluster of opaque ones that stops pixels early."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=gen, dtype=dtype)  # noqa: E731
    fx, fy, cx, cy = 0.9 * W, 1.1 * H, 0.37 * W, 0.61 * H
    z = 0.3 + 1.7 * rand(B, N)
    x = (2 * rand(B, N) - 1) * spread * 0.5 * W / fx * z
    y = (2 * rand(B, N) - 1) * spread * 0.5 * H / fy * z
    z = torch.where(rand(B, N) < 0.05, -z, z)                       # a few behind the camera
    cluster = min(cluster, N)
    x[:, :cluster], y[:, :cluster] = 0.05 * rand(B, cluster), 0.05 * rand(B, cluster)
    p_cam = torch.stack([x, y, z], -1)
    opacities = 0.05 + 0.9 * rand(B, N)
    opacities[:, :cluster] = 0.9
    viewmats, means = [], []
    for b in range(B):
        R = _quat_rotation(torch.randn(4, generator=gen, dtype=dtype))   # camera to world
        t = torch.randn(3, generator=gen, dtype=dtype)
        means.append(p_cam[b] @ R.T + t)
        V = torch.eye(4, dtype=dtype)
        V[:3, :3], V[:3, 3] = R.T, -R.T @ t
        viewmats.append(V)
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=dtype)
    return dict(means=torch.stack(means), quats=torch.randn(B, N, 4, generator=gen, dtype=dtype),
                scales=torch.exp(math.log(0.005) + math.log(16.0) * rand(B, N, 3)),
                opacities=opacities, colors=rand(B, N, 3), viewmats=torch.stack(viewmats),
                Ks=K.repeat(B, 1, 1), width=W, height=H, background=rand(B, 3))


def _np_rotation(q):
    """Rotation matrix of quaternion q (4,) wxyz: columns q e_i q* (numpy, float64)."""
    q = np.asarray(q, dtype=np.float64)
    w, u = q[0] / np.linalg.norm(q), q[1:] / np.linalg.norm(q)
    cols = [e + 2 * w * np.cross(u, e) + 2 * np.cross(u, np.cross(u, e)) for e in np.eye(3)]
    return np.stack(cols, axis=1)


def _gsplat_project(means, quats, scales, opacities, viewmat, K, width, height, box="cuda"):
    """Projection of one image as gsplat 1.5.3 does it, one Gaussian at a time.

    box="cuda": projection_ewa_3dgs_fused_fwd_kernel (gsplat/cuda/csrc/
    ProjectionEWA3DGSFused.cu, with persp_proj and add_blur of
    gsplat/cuda/include/Utils.cuh), which `rasterization` calls with the
    opacities: cull z < near or z > far, det <= 0 after the blur, o < 1/255;
    k = min(3.33, sqrt(2 ln(255 o))); cull radii both <= 0 and boxes off the
    image.  box="torch_impl": _fully_fused_projection of gsplat/cuda/
    _torch_impl.py: k = 3.33, near < z < far, no opacity cull.
    Returns {n: (z, mean2d, conic, radii, clamped)} for the kept Gaussians."""
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    Rv, tv = viewmat[:3, :3], viewmat[:3, 3]
    kept = {}
    for n in range(len(means)):
        x, y, z = Rv @ means[n] + tv
        if (z < 0.01 or z > 1e10) if box == "cuda" else not (0.01 < z < 1e10):
            continue
        R = _np_rotation(quats[n])
        cov_c = Rv @ R @ np.diag(scales[n] ** 2) @ R.T @ Rv.T
        tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy      # persp_proj
        lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
        lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
        tx = z * min(lim_x_pos, max(-lim_x_neg, x / z))
        ty = z * min(lim_y_pos, max(-lim_y_neg, y / z))
        clamped = not (-lim_x_neg <= x / z <= lim_x_pos and -lim_y_neg <= y / z <= lim_y_pos)
        J = np.array([[fx / z, 0, -fx * tx / z ** 2], [0, fy / z, -fy * ty / z ** 2]])
        cov = J @ cov_c @ J.T + 0.3 * np.eye(2)                    # add_blur, eps2d = 0.3
        det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
        if det <= 0:
            continue
        conic = (cov[1, 1] / det, -cov[0, 1] / det, cov[0, 0] / det)
        k = 3.33
        if box == "cuda":
            if opacities[n] < 1 / 255:
                continue
            k = min(k, math.sqrt(2 * math.log(opacities[n] * 255)))
        rx, ry = math.ceil(k * math.sqrt(cov[0, 0])), math.ceil(k * math.sqrt(cov[1, 1]))
        if rx <= 0 and ry <= 0:                                     # radius_clip = 0
            continue
        mx, my = fx * x / z + cx, fy * y / z + cy
        if mx + rx <= 0 or mx - rx >= width or my + ry <= 0 or my - ry >= height:
            continue
        kept[n] = (z, (mx, my), conic, (rx, ry), clamped)
    return kept


def _gsplat_tile_lists(kept, width, height, tile=16):
    """intersect_tile_kernel (gsplat/cuda/csrc/IntersectTile.cu; _isect_tiles in
    _torch_impl.py): a Gaussian goes to tiles [floor(m/16 - r/16), ceil(m/16 +
    r/16)) per axis, clamped to the image's tiles; each tile's list sorted by
    depth, ties in Gaussian order (a stable sort of (tile, depth) keys)."""
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    lists = {}
    for n, (z, (mx, my), _, (rx, ry), _) in kept.items():
        if rx <= 0 or ry <= 0:
            continue
        x0 = min(max(0, math.floor(mx / tile - rx / tile)), tiles_x)
        x1 = min(max(0, math.ceil(mx / tile + rx / tile)), tiles_x)
        y0 = min(max(0, math.floor(my / tile - ry / tile)), tiles_y)
        y1 = min(max(0, math.ceil(my / tile + ry / tile)), tiles_y)
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                lists.setdefault((ty, tx), []).append(n)
    return {key: sorted(ns, key=lambda n: (kept[n][0], n)) for key, ns in lists.items()}


def _gsplat_reference(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                      background=None, box="cuda", tile=16):
    """gsplat 1.5.3's `rasterization` (gsplat/rendering.py; classic, packed=False,
    render_mode "RGB+ED"), transcribed in float64: _gsplat_project, then
    _gsplat_tile_lists, then rasterize_to_pixels_3dgs_fwd_kernel (gsplat/cuda/
    csrc/RasterizeToPixels3DGSFwd.cu): per tile, the pixels of the tile at
    once, the tile's Gaussians one by one near to far, each pixel as the
    kernel's thread does it; depth rides along as a colour channel (background
    0) and is divided by max(alpha, 1e-10) at the end, alpha = 1 - T.
    Returns rgb, depth, alpha (float64) and counts: pixels stopped early,
    drawn pairs with a clamped Jacobian, tile-list entries."""
    f64 = lambda x: x.detach().double().numpy()                    # noqa: E731
    means, quats, scales, opacities, colors, viewmats, Ks = map(
        f64, (means, quats, scales, opacities, colors, viewmats, Ks))
    B = len(means)
    out = np.zeros((B, 5, height, width))                           # rgb, sum w z, alpha
    stats = {"stopped": 0, "clamped": 0, "listed": 0}
    for b in range(B):
        kept = _gsplat_project(means[b], quats[b], scales[b], opacities[b], viewmats[b], Ks[b],
                               width, height, box)
        bg = np.zeros(4) if background is None else np.append(f64(background)[b], 0.0)
        out[b, :4] = bg[:, None, None]                              # tiles with empty lists
        for (ty, tx), ns in _gsplat_tile_lists(kept, width, height, tile).items():
            stats["listed"] += len(ns)
            rows = slice(ty * tile, min(ty * tile + tile, height))
            cols = slice(tx * tile, min(tx * tile + tile, width))
            py = np.arange(rows.start, rows.stop)[:, None] + 0.5      # (Ht, 1) pixel centres
            px = np.arange(cols.start, cols.stop)[None, :] + 0.5      # (1, Wt)
            T = np.ones((py.size, px.size))
            done = np.zeros(T.shape, dtype=bool)
            pix = np.zeros((4,) + T.shape)                          # rgb, z
            for n in ns:                                            # the kernel's inner loop
                z, (mx, my), (ca, cb, cc), _, clamped = kept[n]
                dx, dy = mx - px, my - py
                sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                alpha = np.minimum(0.999, opacities[b, n] * np.exp(-sigma))
                skip = (sigma < 0) | (alpha < 1 / 255) | done
                next_T = T * (1 - alpha)
                stop = ~skip & (next_T <= 1e-4)                     # exclusive: not drawn
                done |= stop
                stats["stopped"] += int(stop.sum())
                draw = ~skip & ~stop
                vis = np.where(draw, alpha * T, 0.0)
                pix += vis * np.append(colors[b, n], z)[:, None, None]
                stats["clamped"] += int(draw.sum()) * clamped
                T = np.where(draw, next_T, T)
            out[b, :4, rows, cols] = pix + T * bg[:, None, None]
            out[b, 4, rows, cols] = 1 - T
    out = torch.from_numpy(out)
    return out[:, :3], out[:, 3:4] / out[:, 4:5].clamp_min(1e-10), out[:, 4:5], stats


def _splat_grads(render, scene, cotangents, names=SPLAT_ARGS):
    """Gradients of sum(output * cotangent) with respect to scene[names]."""
    leaves = {k: scene[k].detach().clone().requires_grad_(k in names) for k in SPLAT_ARGS}
    out = render(**{**scene, **leaves})
    loss = sum((o * c).sum() for o, c in zip(out, cotangents))
    return out, torch.autograd.grad(loss, [leaves[k] for k in names])


def bench_scene(batch, n, size, seed=0):
    """n Gaussians of 1-3 cm at 0.5-1 m depth, spread a little wider than a 60 degree view."""
    gen = torch.Generator().manual_seed(seed)
    rand = functools.partial(torch.rand, generator=gen)
    z = 0.5 + 0.5 * rand(batch, n, 1)
    f = 0.5 * size / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    return dict(means=torch.cat([(2 * rand(batch, n, 2) - 1) * 0.6 * z, z], -1),
                quats=torch.randn(batch, n, 4, generator=gen),
                scales=0.01 + 0.02 * rand(batch, n, 3),
                opacities=0.1 + 0.8 * rand(batch, n), colors=rand(batch, n, 3),
                viewmats=torch.eye(4).repeat(batch, 1, 1), Ks=K.repeat(batch, 1, 1),
                width=size, height=size)


def _one_gaussian(p_cam, scale, opacity, W=13, H=9, fx=10.0, fy=11.0, cx=6.3, cy=4.1,
            dtype=torch.float64, quat=(1.0, 0.0, 0.0, 0.0)):
    """One Gaussian at camera-frame point p_cam, identity camera pose."""
    scale = torch.as_tensor(scale, dtype=dtype).expand(3)
    return dict(means=torch.tensor([[p_cam]], dtype=dtype),
                quats=torch.tensor([[quat]], dtype=dtype), scales=scale.reshape(1, 1, 3).clone(),
                opacities=torch.tensor([[opacity]], dtype=dtype),
                colors=torch.tensor([[[0.2, 0.5, 0.9]]], dtype=dtype),
                viewmats=torch.eye(4, dtype=dtype)[None],
                Ks=torch.tensor([[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]], dtype=dtype),
                width=W, height=H, background=torch.tensor([[0.1, 0.3, 0.7]], dtype=dtype))


# Semantics: gsplat 1.5.3 ---------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_splat_matches_gsplat_transcription(seed):
    scene = _splat_scene(seed)
    *ref, stats = _gsplat_reference(**scene)
    out = splat.rasterize(**scene)
    for o, r in zip(out, ref):
        assert (o - r).abs().max() < 1e-10
    assert stats["stopped"] > 0 and stats["clamped"] > 0            # the scene exercises both rules
    assert ref[2].max() > 0.9 and ref[2].min() < 0.1


def _issue_scene(name, dtype):
    if name == "2048 at 64x64":
        scene = bench_scene(1, 2048, 64, seed=0)
    else:                                                           # "500 at 96x72, off-axis"
        scene = _splat_scene(9, B=1, N=500, W=96, H=72, dtype=torch.float32)
    return {k: v.to(dtype) if torch.is_tensor(v) else v for k, v in scene.items()}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["2048 at 64x64", "500 at 96x72, off-axis"])
def test_splat_matches_gsplat_transcription_on_larger_scenes(name, dtype):
    scene = _issue_scene(name, dtype)
    *ref, stats = _gsplat_reference(**scene)
    out = splat.rasterize(**scene)
    for o, r in zip(out, ref):
        assert (o.double() - r).abs().max() < (1e-4 if dtype == torch.float32 else 1e-10)
    assert stats["stopped"] > 0


def test_splat_projection_and_culling_match_gsplat_at_the_edges():
    """Sweeps across each image edge (the box just reaching in or not), the near
    and far planes and the 1/255 opacity cut: valid, radii, mean2d and conic as gsplat."""
    W, H, fx, fy, cx, cy = 40, 28, 30.0, 33.0, 17.0, 12.0
    f64 = functools.partial(torch.tensor, dtype=torch.float64)
    s = torch.linspace(-10, 1, 45, dtype=torch.float64)            # px: radii are 5 to 8 here
    sweep_x = torch.cat([(s - cx) / fx, (W - s - cx) / fx])        # mean2d x from -10 to 1, ...
    sweep_y = torch.cat([(s - cy) / fy, (H - s - cy) / fy])
    zero, one = torch.zeros_like(sweep_x), torch.ones_like(sweep_x)
    z = f64([0.0099, 0.01, 0.0101, 1e10, 1.01e10] + [1.0] * 9)
    p = torch.cat([torch.stack([sweep_x, zero, one], -1), torch.stack([zero, sweep_y, one], -1),
                   torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], -1)])
    n = len(p)
    o = torch.full((1, n), 0.8, dtype=torch.float64)
    o[0, -9:] = f64([0.0, 1e-3, 1 / 255 - 1e-9, 1 / 255, 1 / 255 + 1e-6, 0.01, 0.1, 1.0, 7.0])
    gen = torch.Generator().manual_seed(0)
    scene = dict(means=p[None], quats=torch.randn(1, n, 4, generator=gen, dtype=torch.float64),
                 scales=0.04 + 0.02 * torch.rand(1, n, 3, generator=gen, dtype=torch.float64),
                 opacities=o, viewmats=torch.eye(4, dtype=torch.float64)[None],
                 Ks=f64([[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]]))
    mean2d, conic, depth, radii, valid = splat.project_gaussians(
        scene["means"], scene["quats"], scene["scales"], scene["viewmats"], scene["Ks"], W, H,
        scene["opacities"])
    kept = _gsplat_project(*(scene[k][0].numpy() for k in ("means", "quats", "scales", "opacities",
                                                            "viewmats", "Ks")), W, H)
    assert valid[0].tolist() == [i in kept for i in range(n)]
    for part in (valid[0, :45], valid[0, 45:90], valid[0, 90:135], valid[0, 135:180]):
        assert part[0] == 0 and part[-1] == 1                       # both sides of each edge
    assert valid[0, -14:].tolist() == [0, 1, 1, 1, 0] + [0, 0, 0, 0, 1, 1, 1, 1, 1]
    for i, (z, m, c, rad, _) in kept.items():
        assert radii[0, i].tolist() == list(rad)
        assert torch.allclose(mean2d[0, i], torch.tensor(m, dtype=torch.float64), atol=1e-9)
        assert torch.allclose(conic[0, i], torch.tensor(c, dtype=torch.float64), rtol=1e-9)
    assert (radii[0, ~valid[0]] == 0).all()


def test_splat_16x16_tile_lists_decide_where_a_bright_gaussian_reaches():
    """With o > 1 (gsplat does not forbid it) the box, k = 3.33, no longer holds
    every pixel where o exp(-sigma) >= 1/255: the Gaussian is drawn at every
    pixel of the tiles its box touches and nowhere else."""
    scene = _one_gaussian((0.0, 0.0, 1.0), 0.1, 50.0, W=32, H=16, fx=10.0, fy=10.0, cx=11.9, cy=8.0)
    rgb, depth, alpha = splat.rasterize(**scene)                    # mean (11.9, 8), r = 4
    *ref, _ = _gsplat_reference(**scene)
    for render in (splat.rasterize, splat.rasterize_dense):
        for o, r in zip(render(**scene), ref):
            assert (o - r).abs().max() < 1e-12
    var = 1.0 + 0.3                                                 # (f s / z)^2 + blur
    reach = lambda dx, dy: 50.0 * math.exp(-0.5 * (dx * dx + dy * dy) / var)  # noqa: E731
    assert reach(16.5 - 11.9, 0.5) > 1 / 255 and alpha[0, 0, 8, 16] == 0   # tile column 1
    assert alpha[0, 0, 8, 7] > 1 / 255 and 11.9 - 7.5 > 4           # outside the box, tile 0
    assert alpha[0, 0, 3, 12] > 1 / 255 and 8 - 3.5 > 4


def test_gsplat_box_rules_give_the_same_image_when_opacity_is_at_most_one():
    """gsplat's CUDA projection (k = min(3.33, sqrt(2 ln(255 o)))) and its
    _torch_impl.py (k = 3.33) list different tiles, yet for o <= 1 draw the
    same image, since sqrt(2 ln 255) < 3.33: the tiles only one of them lists
    hold pixels with alpha < 1/255, which are skipped."""
    scene = _splat_scene(8)
    *cuda, stats_cuda = _gsplat_reference(**scene)
    *torch_impl, stats_torch = _gsplat_reference(**scene, box="torch_impl")
    assert stats_torch["listed"] > stats_cuda["listed"]
    for a, b, o in zip(cuda, torch_impl, splat.rasterize(**scene)):
        assert torch.equal(a, b) and (o - a).abs().max() < 1e-10


# Behaviour against independent references ----------------------------------------

@pytest.mark.parametrize("seed", [0, 1])
def test_splat_matches_dense_forward_and_gradients(seed):
    scene = bench_scene(3, 300, 40, seed=seed)
    scene["height"] = 28
    scene["Ks"][:, 0, 2], scene["Ks"][:, 1, 2] = 17.3, 11.8
    scene["opacities"][:, :20], scene["scales"][:, :20] = 1.0, 0.1  # alpha clamped at 0.999
    scene["opacities"][:, 20:30] *= 40                              # o > 1: whole tiles
    scene["background"] = torch.rand(3, 3)
    gen = torch.Generator().manual_seed(seed)
    cot = [torch.randn(3, c, 28, 40, generator=gen) for c in (3, 1, 1)]
    out_t, g_t = _splat_grads(splat.rasterize, scene, cot, SPLAT_ARGS)
    out_d, g_d = _splat_grads(splat.rasterize_dense, scene, cot, SPLAT_ARGS)
    for a, b in zip(out_t, out_d):
        assert (a - b).abs().max() <= 1e-5
    assert out_d[2].max() > 0.99 and out_d[2].min() < 0.9
    for name, a, b in zip(SPLAT_ARGS, g_t, g_d):
        scale = b.abs().max()
        assert scale > 0, name
        assert (a - b).abs().max() <= 1e-4 * scale, name


def test_splat_images_in_a_batch_are_independent():
    scene = _splat_scene(5, B=3, N=30, W=20, H=18)
    batched = splat.rasterize(**scene)
    for b in range(3):
        alone = splat.rasterize(**{k: v[b:b + 1] if torch.is_tensor(v) else v
                                   for k, v in scene.items()})
        for a, c in zip(alone, batched):
            assert torch.allclose(a[0], c[b], atol=1e-12, rtol=0)


def test_splat_gradcheck():
    scene = _one_gaussian((0.05, -0.02, 1.0), 0.1, 0.6, W=12, H=10)
    extra = _one_gaussian((1.65, 0.33, 1.1), (0.5, 0.3, 0.4), 0.5, W=12, H=10,
                          quat=(0.8, 0.1, -0.3, 0.2))
    scene = {k: torch.cat([v, extra[k]], 1) if k in SPLAT_ARGS else v for k, v in scene.items()}
    gen = torch.Generator().manual_seed(0)
    more = {"means": torch.tensor([[[-0.1, 0.15, 1.5], [0.2, 0.1, 2.0], [-0.3, -0.2, 1.8]]]),
            "quats": torch.randn(1, 3, 4, generator=gen),
            "scales": torch.tensor([[[0.05, 0.1, 0.08], [0.2, 0.06, 0.1], [0.1, 0.1, 0.3]]]),
            "opacities": torch.tensor([[0.7, 0.4, 0.8]]),
            "colors": torch.rand(1, 3, 3, generator=gen)}
    scene = {k: torch.cat([v, more[k].double()], 1) if k in SPLAT_ARGS else v
             for k, v in scene.items()}
    # The second Gaussian lies beside the view, where J is clamped, and reaches in.
    mean2d = splat.project_gaussians(scene["means"], scene["quats"], scene["scales"],
                                     scene["viewmats"], scene["Ks"], 12, 10)[0]
    assert mean2d[0, 1, 0] > 12 + 0.3 * 6
    inputs = tuple(scene[k].clone().requires_grad_() for k in SPLAT_ARGS + ("background",))

    def f(*xs):
        return splat.rasterize(**{**scene, **dict(zip(SPLAT_ARGS + ("background",), xs))})

    without = splat.rasterize(**{k: v[:, [0, 2, 3, 4]] if k in SPLAT_ARGS else v
                                 for k, v in scene.items()})
    assert (f(*inputs)[2] - without[2]).abs().max() > 0.02
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_splat_gradient_is_zero_where_alpha_is_clamped():
    for render in (splat.rasterize, splat.rasterize_dense):
        grads = []
        for o in (1.0, 0.9):                                        # centred on pixel (4, 6)
            scene = _one_gaussian((0.02, 0.04, 1.0), 0.2, o, cx=6.3, cy=4.06)
            scene["opacities"].requires_grad_()
            render(**scene)[2][0, 0, 4, 6].backward()
            grads.append(scene["opacities"].grad.item())
        assert grads[0] == 0 and grads[1] > 0.5


def test_splat_isotropic_gaussian_closed_form():
    z, s, o, f = 2.0, 0.1, 0.7, 10.0
    scene = _one_gaussian((0.0, 0.0, z), s, o, fx=f, fy=f, W=37, H=21)
    rgb, depth, alpha = splat.rasterize(**scene)
    var = (f * s / z) ** 2 + 0.3                                    # sigma_2d^2
    i, j = torch.meshgrid(torch.arange(21.0, dtype=torch.float64) + 0.5,
                          torch.arange(37.0, dtype=torch.float64) + 0.5, indexing="ij")
    d_x, d_y = 6.3 - j, 4.1 - i
    expect = o * torch.exp(-0.5 * (d_x ** 2 + d_y ** 2) / var)
    drawn = expect >= 1 / 255                                       # no other cut-off
    expect = torch.where(drawn, expect, 0.0)
    assert alpha[0, 0, 4, 6] == alpha.max()                         # (6.5, 4.5) nearest (6.3, 4.1)
    assert abs(alpha[0, 0, 4, 6] - o * math.exp(-0.5 * (0.2 ** 2 + 0.4 ** 2) / var)) < 1e-12
    assert torch.allclose(alpha[0, 0], expect, atol=1e-12, rtol=0)
    assert torch.allclose(depth[0, 0][drawn], torch.full_like(depth[0, 0][drawn], z))
    colour = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)[:, None, None]
    background = scene["background"][0, :, None, None]
    assert torch.allclose(rgb[0], expect * colour + (1 - expect) * background)
    radii = splat.project_gaussians(*(scene[k] for k in ("means", "quats", "scales", "viewmats",
                                                         "Ks")), 37, 21, scene["opacities"])[3]
    k = math.sqrt(2 * math.log(255 * o))                            # o exp(-k^2 / 2) = 1/255
    assert radii[0, 0].tolist() == [math.ceil(k * math.sqrt(var))] * 2
    assert (d_x.abs() <= k * math.sqrt(var))[drawn].all()           # the box holds every drawn pixel


def test_splat_projection_matches_autograd_jacobian():
    scene = _one_gaussian((0.15, -0.1, 1.3), (0.05, 0.12, 0.2), 0.5, quat=(0.9, 0.2, -0.4, 0.3))
    R = torch.tensor([[0.8, -0.6, 0.0], [0.36, 0.48, -0.8], [0.48, 0.64, 0.6]], dtype=torch.float64)
    V = torch.eye(4, dtype=torch.float64)
    V[:3, :3], V[:3, 3] = R, torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    p_world = R.T @ (scene["means"][0, 0] - V[:3, 3])               # lands at p_cam again
    mean2d, conic, depth, _, valid = splat.project_gaussians(
        p_world.reshape(1, 1, 3), scene["quats"], scene["scales"], V[None], scene["Ks"], 13, 9)
    fx, fy, cx, cy = 10.0, 11.0, 6.3, 4.1
    pixel = lambda p: torch.stack([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])  # noqa: E731
    p_cam = R @ p_world + V[:3, 3]
    J = torch.autograd.functional.jacobian(pixel, p_cam)            # (2, 3)
    Rq, S = _quat_rotation(scene["quats"][0, 0]), torch.diag(scene["scales"][0, 0])
    cov = J @ R @ Rq @ S @ S @ Rq.T @ R.T @ J.T + 0.3 * torch.eye(2, dtype=torch.float64)
    inv = torch.linalg.inv(cov)
    assert valid.all() and torch.allclose(depth[0, 0], p_cam[2])
    assert torch.allclose(mean2d[0, 0], pixel(p_cam))
    assert torch.allclose(conic[0, 0], torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]]))


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_splat_jacobian_is_clamped_beside_the_view(side):
    fx, cx, W = 10.0, 3.0, 13                                       # principal point off-centre
    p = torch.tensor([side * 2.5, 0.2, 1.0], dtype=torch.float64)
    scene = _one_gaussian(tuple(p.tolist()), (0.3, 0.1, 0.2), 0.5, fx=fx, cx=cx, W=W)
    _, conic, _, _, _ = splat.project_gaussians(scene["means"], scene["quats"], scene["scales"],
                                                scene["viewmats"], scene["Ks"], W, 9)
    lim = (W - cx) / fx + 0.3 * 0.5 * W / fx if side > 0 else -(cx / fx + 0.3 * 0.5 * W / fx)

    def conic_with(u):
        J = torch.tensor([[fx, 0, -fx * u], [0, 11.0, -11.0 * 0.2]], dtype=torch.float64)
        cov = J @ torch.diag(torch.tensor([0.09, 0.01, 0.04], dtype=torch.float64)) @ J.T
        inv = torch.linalg.inv(cov + 0.3 * torch.eye(2, dtype=torch.float64))
        return torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]])

    assert torch.allclose(conic[0, 0], conic_with(lim))
    assert not torch.allclose(conic[0, 0], conic_with(p[0].item()), rtol=1e-3)


def test_splat_non_square_image_and_principal_point():
    for (x, y), (row, col) in (((0.6, -0.1), (3, 11)), ((-0.2, 0.3), (6, 3))):
        scene = _one_gaussian((x, y, 1.0), 0.01, 0.9, W=17, H=10, fx=9.0, fy=8.0, cx=5.7, cy=4.2)
        alpha = splat.rasterize(**scene)[2][0, 0]
        assert col == math.floor(9.0 * x + 5.7) and row == math.floor(8.0 * y + 4.2)
        assert alpha.argmax() == row * 17 + col


# Exactness: nothing is dropped ---------------------------------------------------

def _gaussians_on_one_pixel(n, opacity, dtype=torch.float64):
    """n tiny Gaussians centred exactly on pixel (row 2, column 5), at distinct depths."""
    z = torch.linspace(1.0, 3.0, n, dtype=dtype)
    gen = torch.Generator().manual_seed(n)
    zero = torch.zeros(n, dtype=dtype)
    return dict(means=torch.stack([zero, zero, z], -1)[None],
                quats=torch.tensor([1.0, 0, 0, 0], dtype=dtype).repeat(1, n, 1),
                scales=torch.full((1, n, 3), 1e-4, dtype=dtype),
                opacities=torch.full((1, n), opacity, dtype=dtype),
                colors=torch.rand(1, n, 3, generator=gen, dtype=dtype),
                viewmats=torch.eye(4, dtype=dtype)[None],
                Ks=torch.tensor([[[10.0, 0, 5.5], [0, 10.0, 2.5], [0, 0, 1]]], dtype=dtype),
                width=11, height=6)


def test_splat_many_gaussians_on_one_pixel_are_all_drawn():
    n, o = 600, 0.01
    scene = _gaussians_on_one_pixel(n, o)
    rgb, depth, alpha = splat.rasterize(**scene)
    w = o * (1 - o) ** torch.arange(n, dtype=torch.float64)         # no early stop: T > 1e-4
    assert abs(alpha[0, 0, 2, 5] - (1 - (1 - o) ** n)) < 1e-12
    assert torch.allclose(rgb[0, :, 2, 5], w @ scene["colors"][0], atol=1e-12, rtol=0)
    assert abs(depth[0, 0, 2, 5] - (w @ scene["means"][0, :, 2]) / w.sum()) < 1e-12
    for a, b in zip(splat.rasterize(**scene), splat.rasterize_dense(**scene)):
        assert torch.allclose(a, b, atol=1e-12, rtol=0)


def test_splat_pixel_stops_before_transmittance_reaches_1e_4():
    scene = _gaussians_on_one_pixel(30, 0.5)
    rgb, _, alpha = splat.rasterize(**scene)
    drawn = 13                                                      # 0.5^13 > 1e-4 >= 0.5^14
    w = 0.5 ** torch.arange(1, drawn + 1, dtype=torch.float64)
    assert abs(alpha[0, 0, 2, 5] - (1 - 0.5 ** drawn)) < 1e-12
    assert torch.allclose(rgb[0, :, 2, 5], w @ scene["colors"][0, :drawn], atol=1e-12, rtol=0)
    for o2, T_after in ((0.9905, 0.95e-4), (0.9895, 1.05e-4)):      # just below / above 1e-4
        scene = _gaussians_on_one_pixel(3, 0.5)
        scene["opacities"][0, :2] = torch.tensor([0.99, o2], dtype=torch.float64)
        rgb, _, alpha = splat.rasterize(**scene)
        drawn = 1 if T_after <= 1e-4 else 2                         # the third never is
        assert abs(alpha[0, 0, 2, 5] - (0.99 if drawn == 1 else 1 - T_after)) < 1e-12
        w = torch.tensor([0.99, 0.01 * o2], dtype=torch.float64)[:drawn]
        assert torch.allclose(rgb[0, :, 2, 5], w @ scene["colors"][0, :drawn], atol=1e-12, rtol=0)


# Degenerate input ------------------------------------------------------------------

def test_splat_degenerate_gaussians_are_finite_and_culled_ones_get_zero_gradient():
    p = [(0.0, 0.0, -1.0), (0.0, 0.0, 0.01), (0.05, 0.0, 0.005), (0.1, 0.0, 1.0),
         (-0.1, 0.05, 1.0), (0.0, 0.1, 1.0), (1e6, 0.0, 1.0), (0.02, -0.03, 0.8), (0.0, 0.0, 1e11)]
    s = [0.05, 0.05, 0.05, 1e-8, 1e3, 0.05, 0.05, 0.04, 0.05]
    o = [0.5, 0.5, 0.5, 0.5, 0.3, 0.0, 0.5, 0.6, 0.5]
    culled = [0, 2, 5, 6, 8]                                  # behind, near, o = 0, aside, far
    for dtype in (torch.float32, torch.float64):
        parts = [_one_gaussian(pi, si, oi, dtype=dtype) for pi, si, oi in zip(p, s, o)]
        scene = {k: torch.cat([part[k] for part in parts], 1) if k in SPLAT_ARGS else v
                 for k, v in parts[0].items()}
        scene["quats"][0, 3] = 0.0                                  # zero quaternion: identity
        cot = [torch.ones(1, c, 9, 13, dtype=dtype) for c in (3, 1, 1)]
        for render in (splat.rasterize, splat.rasterize_dense):
            out, grads = _splat_grads(render, scene, cot)
            assert all(torch.isfinite(x).all() for x in (*out, *grads))
            assert out[2].max() > 0.3                               # the live ones are drawn
            for name, g in zip(SPLAT_ARGS, grads):
                assert (g[0, culled] == 0).all(), name
            assert grads[0][0, 7].abs().sum() > 0 and grads[3][0, 7] != 0


def test_splat_needle_whose_2d_determinant_rounds_to_zero_is_culled():
    needle = _one_gaussian((0.0, 0.0, 1.0), (1e3, 1e-6, 1e-6), 0.5, dtype=torch.float32,
                     quat=(math.cos(0.35), 0.0, 0.0, math.sin(0.35)))
    other = _one_gaussian((0.1, 0.1, 1.2), 0.05, 0.5, dtype=torch.float32)
    scene = {k: torch.cat([needle[k], other[k]], 1) if k in SPLAT_ARGS else v
             for k, v in needle.items()}
    valid = splat.project_gaussians(scene["means"], scene["quats"], scene["scales"],
                                    scene["viewmats"], scene["Ks"], 13, 9)[-1]
    assert valid.tolist() == [[False, True]]                        # det(Sigma_2d) <= 0 in float32
    for render in (splat.rasterize, splat.rasterize_dense):
        out, grads = _splat_grads(render, scene, [torch.ones(1, c, 9, 13) for c in (3, 1, 1)])
        assert all(torch.isfinite(x).all() for x in (*out, *grads)) and out[2].max() > 0.3
        assert all((g[0, 0] == 0).all() and (g[0, 1] != 0).any() for g in grads)


@pytest.mark.parametrize("n_live", [0, None])
def test_splat_empty_scene_is_background(n_live):
    scene = _splat_scene(6, B=2, N=5, W=16, H=12)
    if n_live == 0:
        scene = {k: v[:, :0] if k in SPLAT_ARGS else v for k, v in scene.items()}
    else:                                                           # all behind the cameras
        scene["viewmats"] = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        scene["means"][..., 2] = -scene["means"][..., 2].abs() - 0.1
    for render in (splat.rasterize, splat.rasterize_dense):
        out, grads = _splat_grads(render, scene, [torch.ones(2, c, 12, 16, dtype=torch.float64)
                                            for c in (3, 1, 1)])
        rgb, depth, alpha = out
        assert (alpha == 0).all() and (depth == 0).all()
        assert torch.equal(rgb, scene["background"][:, :, None, None].expand(-1, -1, 12, 16))
        assert all((g == 0).all() for g in grads)
    black = splat.rasterize(**{**scene, "background": None})[0]
    assert torch.equal(black, torch.zeros(2, 3, 12, 16, dtype=torch.float64))


# Spherical harmonics and cameras --------------------------------------------------------

def test_sh_degree_zero_ignores_direction():
    gen = torch.Generator().manual_seed(0)
    sh = torch.zeros(2, 50, 4, 3)
    sh[:, :, 0] = 4 * torch.randn(2, 50, 3, generator=gen)
    means, centres = torch.randn(2, 50, 3, generator=gen), torch.randn(2, 3, generator=gen)
    expect = (splat.SH_C0 * sh[:, :, 0] + 0.5).clamp_min(0)
    assert (expect == 0).any() and (expect > 1).any()
    assert torch.allclose(splat.sh_to_color(sh, means, centres), expect)


def test_sh_degree_one_by_hand():
    sh = torch.tensor([0.3, -0.2, 0.5, 0.7])[None, None, :, None].repeat(1, 4, 1, 3)
    sh[..., 1] *= -1
    centre = torch.tensor([[1.0, 2.0, 3.0]])
    d = torch.tensor([[0, 0, 2.0], [3.0, 0, 0], [0, -5.0, 0], [1.0, 2.0, -2.0]])
    c0, c1 = 0.28209479177387814, 0.4886025119029199
    expect = torch.tensor([c0 * 0.3 + c1 * 0.5,                     # (0, 0, 1): + z sh2
                           c0 * 0.3 - c1 * 0.7,                     # (1, 0, 0): - x sh3
                           c0 * 0.3 - c1 * 0.2,                     # (0, -1, 0): - y sh1
                           c0 * 0.3 + c1 * (0.2 * 2 - 0.5 * 2 - 0.7) / 3]) + 0.5
    out = splat.sh_to_color(sh, (centre + d)[None], centre)
    assert torch.allclose(out[0, :, 0], expect)
    assert torch.allclose(out[0, :, 1], (1 - expect).clamp_min(0))  # negated coefficients


def test_camera_centers():
    R = _quat_rotation(torch.tensor([0.3, -0.5, 0.2, 0.8], dtype=torch.float64))
    V = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    V[:, :3, :3], V[:, :3, 3] = R, torch.tensor([[0.5, -1.0, 2.0], [0.0, 0.0, 0.0]])
    c = splat.camera_centers(V)
    in_camera = (V[:, :3, :3] @ c[..., None]).squeeze(-1) + V[:, :3, 3]
    assert torch.allclose(in_camera, torch.zeros(2, 3, dtype=torch.float64))
    assert c[0].norm() > 1 and torch.equal(c[1], torch.zeros(3, dtype=torch.float64))


# Bad input -----------------------------------------------------------------------------

def test_splat_bad_input_raises_value_error_naming_the_argument():
    good = _splat_scene(7, B=2, N=4)
    cases = [("quats", {"quats": good["quats"][..., :3]}),
             ("viewmats", {"viewmats": good["viewmats"][:1]}),
             ("means", {"means": good["means"].index_fill(1, torch.tensor([1]), math.nan)}),
             ("Ks", {"Ks": good["Ks"].index_fill(1, torch.tensor([0]), 0.0)}),
             ("width", {"width": 0}), ("height", {"height": -3}), ("width", {"width": 4.5}),
             ("opacities", {"opacities": good["opacities"][..., None]}),
             ("background", {"background": good["background"][:, :2]}),
             ("colors", {"colors": good["colors"].long()})]
    for render in (splat.rasterize, splat.rasterize_dense):
        render(**good)
        for name, change in cases:
            with pytest.raises(ValueError, match=name):
                render(**{**good, **change})
    zeros = functools.partial(torch.zeros, dtype=torch.float64)
    splat.sh_to_color(zeros(2, 4, 4, 3), good["means"], zeros(2, 3))
    with pytest.raises(ValueError, match="sh"):
        splat.sh_to_color(zeros(2, 4, 3, 3), good["means"], zeros(2, 3))
    with pytest.raises(ValueError, match="cam_centers"):
        splat.sh_to_color(zeros(2, 4, 4, 3), good["means"], zeros(3, 3))
    with pytest.raises(ValueError, match="viewmats"):               # float32 next to float64
        splat.rasterize(**{**good, "viewmats": good["viewmats"].float()})


# ==================================================================== model.py
INSTRUCTIONS = ["Pick up the red block.", "place the blue block on the plate", "push the green block left"]
VOCAB = model.Tokenizer.build(INSTRUCTIONS)
HEAD_VARIANTS = ("current", "uncoupled", "coupled", "full")
TOKEN_VARIANTS = ("tokens",) + HEAD_VARIANTS


def tiny_cfg(variant="full", **kw):
    sizes = dict(image_size=16, stem_layers=2, stem_channels=8, d_model=32, n_layers=2, n_heads=2, head_dim=16,
                 d_expert=32, max_text_len=8, n_state_tokens=4, n_pred_tokens=2, horizons=(2, 4), field_size=8,
                 field_dim=16, chunk=4)
    return model.ModelConfig(variant=variant, vocab=VOCAB, **{**sizes, **kw})


def random_rigid(gen, dtype=torch.float32):
    """A world-to-camera matrix with a random rotation and a camera ~1 m from the origin."""
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=dtype))
    q = q * torch.sign(torch.linalg.det(q))  # proper rotation
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = q
    T[:3, 3] = torch.tensor([0.0, 0.0, 1.0], dtype=dtype) + 0.1 * torch.randn(3, generator=gen, dtype=dtype)
    return T


def make_batch(cfg, B=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    K = torch.tensor([[1.1 * s, 0, s / 2], [0, 0.9 * s, s / 2], [0, 0, 1.0]])
    return {"rgb": torch.rand(B, cfg.n_views, 3, s, s, generator=gen),
            "state": 0.1 * torch.randn(B, cfg.state_dim, generator=gen),
            "instruction": [INSTRUCTIONS[b % len(INSTRUCTIONS)] for b in range(B)],
            "K": K.expand(B, cfg.n_views, 3, 3).clone(),
            "viewmat": torch.stack([torch.stack([random_rigid(gen) for _ in range(cfg.n_views)]) for _ in range(B)]),
            "actions": torch.randn(B, cfg.chunk, cfg.action_dim, generator=gen)}


def make_policy(cfg, seed=0):
    """A Policy whose zero-initialised weights (adaRMSNorm modulation, future residual) are made random, so that every
    pathway is live from the start: with zero gates the expert would ignore the prefix and no test could see it."""
    torch.manual_seed(seed)
    policy = model.Policy(cfg)
    zero_init = [b.mod for b in policy.expert.layers] + [policy.expert.final_mod]
    if policy.head is not None and hasattr(policy.head, "delta"):
        zero_init.append(policy.head.delta[-1])
    with torch.no_grad():
        for m in zero_init:
            assert bool((m.weight == 0).all()), "the model's zero init changed; update this helper"
            m.weight.normal_(0, 0.1), m.bias.normal_(0, 0.1)
    return policy


def flat_gaussians(gaussians):
    """Every tensor of a head output, in a fixed order."""
    out = [v for k, v in sorted(gaussians.items()) if torch.is_tensor(v)]
    return out + [v for k, v in sorted(gaussians.get("future", {}).items()) if v is not None]


@pytest.mark.parametrize("variant", model.VARIANTS)
def test_shapes_every_variant(variant):
    cfg = tiny_cfg(variant)
    policy, batch = make_policy(cfg), make_batch(cfg, B=3)
    B, Ha, A, V, f, Hn = 3, cfg.chunk, cfg.action_dim, cfg.n_views, cfg.field_size, cfg.n_pred_tokens
    N = V * f * f
    out = policy(batch)
    assert out["v"].shape == out["u"].shape == (B, Ha, A)
    assert policy.sample_actions(batch).shape == (B, Ha, A)
    if not cfg.has_head:
        assert out["gaussians"] is None and policy.head is None
        return
    w = out["gaussians"]
    assert w["means"].shape == (B, N, 3) and w["quats"].shape == (B, N, 4) and w["scales"].shape == (B, N, 3)
    assert w["opacities"].shape == (B, N) and w["sh"].shape == (B, N, 4, 3) and w["depth"].shape == (B, V, f, f)
    assert bool((w["depth"] > 0).all() and w["depth"].isfinite().all())
    assert torch.allclose(w["quats"].norm(dim=-1), torch.ones(B, N), atol=1e-5)
    assert bool((w["opacities"] > 0).all() and (w["opacities"] < 1).all() and (w["scales"] > 0).all())
    if not cfg.has_future:
        assert "future" not in w
        return
    fut = w["future"]
    assert fut["means"].shape == (B, Hn, N, 3) and fut["quats"].shape == (B, Hn, N, 4)
    assert fut["scales"].shape == (B, Hn, N, 3) and fut["opacities"].shape == (B, Hn, N)
    assert fut["sh"].shape == (B, Hn, N, 4, 3)
    if variant == "uncoupled":
        assert fut["delta"] is None and fut["gate"] is None
        assert not torch.allclose(fut["scales"][:, 0], w["scales"])  # its own Gaussians, not inherited
        return
    assert fut["delta"].shape == (B, Hn, N, 3)
    gate = fut["gate"]
    if variant == "coupled":                                             # no gate: m = 1
        assert gate is None
        gate = torch.ones(B, Hn, N)
    else:
        assert gate.shape == (B, Hn, N) and bool((gate > 0).all() and (gate < 1).all()) and gate.std() > 0
    # Eq. 12 (eq:future_center)
    assert torch.allclose(fut["means"], w["means"][:, None] + gate[..., None] * fut["delta"])
    assert not torch.allclose(fut["means"][:, 0], w["means"])
    for k in ("quats", "scales", "opacities", "sh"):  # Eq. 13 (eq:future_world): inherited
        assert torch.equal(fut[k], w[k][:, None].expand_as(fut[k]))


def test_stem_coordinates_and_open_expert_gates():
    policy = model.Policy(model.ModelConfig(variant="pi05"))
    x, y = policy.backbone.coords                                         # (H, W) each
    assert x[0, 0] == -1 and x[0, -1] == 1 and torch.all(x[:, 5] == x[0, 5])  # x runs along the width
    assert y[0, 0] == -1 and y[-1, 0] == 1 and torch.all(y[5] == y[5, 0])
    pos = policy.backbone.img_pos.view(4, 4, -1)                          # (row, col, d)
    half = pos.shape[-1] // 2
    assert torch.equal(pos[0, :, :half], pos[0, :1, :half].expand(4, -1))  # first half: the row only
    assert torch.equal(pos[:, 0, half:], pos[:1, 0, half:].expand(4, -1))  # second half: the column only
    for block in policy.expert.layers:                                    # scale/shift 0, gates g1 = g2 = 1
        bias = block.mod.bias.view(6, -1)
        assert torch.all(bias[[2, 5]] == 1) and torch.all(bias[[0, 1, 3, 4]] == 0) and not block.mod.weight.any()


def test_unknown_variant_raises():
    with pytest.raises(ValueError, match="pi05"):
        tiny_cfg("gaussiandream")


@pytest.mark.parametrize("variant", ("pi05", "tokens", "full"))
def test_prefix_never_sees_expert_tokens(variant):
    cfg = tiny_cfg(variant)
    policy, batch = make_policy(cfg), make_batch(cfg)
    captured = []
    policy.backbone.norm.register_forward_hook(lambda m, i, o: captured.append(o.detach().clone()))
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    out1 = policy(batch, noise=noise, time=torch.tensor([0.3, 0.7]))
    out2 = policy(batch, noise=noise + 1.0, time=torch.tensor([0.9, 0.1]))  # other noisy actions and times
    assert not torch.allclose(out1["v"], out2["v"])
    assert len(captured) == 2 and torch.equal(captured[0], captured[1])  # H^VL, H^S, H^P unchanged
    if cfg.has_head:
        assert all(torch.equal(a, b) for a, b in zip(flat_gaussians(out1["gaussians"]),
                                                     flat_gaussians(out2["gaussians"])))
    prefix = policy.encode(batch)
    kv = [(k.clone(), v.clone()) for k, v in prefix.kv]
    policy.velocity(prefix, noise, torch.tensor([0.5, 0.5]))
    assert all(torch.equal(k, k0) and torch.equal(v, v0) for (k, v), (k0, v0) in zip(prefix.kv, kv))  # cache intact


@pytest.mark.parametrize("variant", TOKEN_VARIANTS)
def test_world_tokens_condition_the_expert(variant):
    cfg = tiny_cfg(variant)
    policy, batch = make_policy(cfg), make_batch(cfg)
    noise, t = torch.randn(2, cfg.chunk, cfg.action_dim), torch.tensor([0.4, 0.8])
    v0 = policy(batch, noise=noise, time=t)["v"]
    for param in (policy.world.state, policy.world.pred):
        with torch.no_grad():
            param.add_(1.0)
        assert not torch.allclose(policy(batch, noise=noise, time=t)["v"], v0, atol=1e-5)
        with torch.no_grad():
            param.sub_(1.0)
    moved = dict(batch, viewmat=batch["viewmat"].clone())
    moved["viewmat"][:, 0, :3, 3] += 0.2  # calibrated ray embedding of the agentview
    assert not torch.allclose(policy(moved, noise=noise, time=t)["v"], v0, atol=1e-5)


def test_detached_image_features_keep_the_head_out_of_the_stem():
    """sg[f^img]: the colours (all that RGB supervises besides geometry) send no gradient into the stem, while
    the geometry (through the world tokens) does reach the backbone."""
    cfg = tiny_cfg("current")
    policy, batch = make_policy(cfg), make_batch(cfg)
    gaussians = policy(batch)["gaussians"]
    gaussians["sh"].sum().backward(retain_graph=True)                    # H_app(sg[F^geo], f^img)
    assert all(p.grad is None or (p.grad == 0).all() for p in policy.backbone.stem.parameters())
    gaussians["means"].sum().backward()
    assert any(p.grad is not None and (p.grad != 0).any() for p in policy.backbone.layers.parameters())


def test_image_features_are_the_stems_map_at_the_field_resolution():
    """f^img is the stem's map where it reaches the field's size (one cell per Gaussian), not the token grid."""
    fine = make_policy(tiny_cfg("full"))
    batch, cfg = make_batch(fine.cfg), fine.cfg
    with torch.no_grad():
        p_f = fine.encode(batch)
        B, V = batch["rgb"].shape[:2]
        pix = torch.cat([batch["rgb"].flatten(0, 1) * 2 - 1, fine.backbone.coords.expand(B * V, -1, -1, -1)], 1)
        want = fine.backbone.stem[:2](pix).unflatten(0, (B, V))          # one stride-2 conv: 16 px -> the 8 field
    assert p_f.img_feat.shape == (B, V, cfg.stem_channels, cfg.field_size, cfg.field_size)
    assert torch.allclose(p_f.img_feat, want)
    with pytest.raises(ValueError, match="image_size must be field_size"):
        tiny_cfg("full", field_size=16)


def test_pi05_has_no_world_tokens_and_ignores_calibration():
    cfg = tiny_cfg("pi05")
    policy, batch = make_policy(cfg), make_batch(cfg)
    assert policy.world is None and policy.param_counts()["world tokens"] == 0
    prefix = policy.encode(batch)
    assert prefix.h_s is None and prefix.h_p is None
    assert prefix.mask.shape[1] == 2 * (16 // 4) ** 2 + policy.tokenizer.encode(batch["instruction"])[0].shape[1]
    moved = dict(batch, viewmat=batch["viewmat"] + 0.1)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    assert torch.equal(policy.sample_actions(batch, noise), policy.sample_actions(moved, noise))


@pytest.mark.parametrize("variant", ("pi05", "full"))
def test_kv_cached_sampling_equals_uncached(variant):
    cfg = tiny_cfg(variant)
    policy, obs = make_policy(cfg), make_batch(cfg)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    cached = policy.sample_actions(obs, noise=noise, num_steps=7)
    with torch.no_grad():  # reference: recompute the whole prefix at every Euler step, t from 1 down to 0
        x, dt = noise.clone(), -1.0 / 7
        for i in range(7):
            x = x + dt * policy.velocity(policy.encode(obs), x, torch.full((2,), 1.0 + i * dt))
    assert torch.allclose(cached, x, atol=1e-5, rtol=0)
    assert not torch.allclose(cached, policy.sample_actions(obs, noise=noise, num_steps=3), atol=1e-4)


@pytest.mark.parametrize("variant", ("current", "full"))
def test_deploy_drops_head_and_keeps_actions(variant):
    cfg = tiny_cfg(variant)
    policy, obs = make_policy(cfg), make_batch(cfg)
    policy.set_normalization([0.1, 0, 0.3, 0.02], [0.2, 0.1, 0.1, 0.01], [0, 0.01, 0, 0], [0.01, 0.02, 0.01, 1])
    deployed = policy.deploy()
    assert any(k.startswith("head.") for k in policy.state_dict())
    assert not any("head" in k for k in deployed.state_dict())
    assert deployed.head is None and not deployed.training and not deployed.cfg.has_head
    assert deployed.param_counts()["head"] == 0 < policy.param_counts()["head"]
    assert deployed.world is not None and deployed(dict(obs))["gaussians"] is None
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    assert torch.equal(policy.sample_actions(obs, noise), deployed.sample_actions(obs, noise))
    rebuilt = model.Policy(model.ModelConfig(**dataclasses.asdict(deployed.cfg)))  # checkpoint round trip
    rebuilt.load_state_dict(deployed.state_dict())
    assert torch.equal(rebuilt.sample_actions(obs, noise), deployed.sample_actions(obs, noise))


def test_target_readout_reads_the_words_and_is_dropped_at_deployment():
    """The grounding auxiliary: positions (B, 2, 3) read from the words' states; its loss trains the backbone's
    words and stem; deploy() drops it and the actions stay the same."""
    cfg = tiny_cfg("full", target_readout=True, d_model=48, n_layers=3)  # 48 != the 32 image tokens
    policy, obs = make_policy(cfg), make_batch(cfg)
    entering = []
    policy.backbone.layers[-1].register_forward_pre_hook(lambda m, args: entering.append(args[0]))
    ids, real = policy.tokenizer.encode(obs["instruction"])
    out = policy(dict(obs))
    words = entering[0][:, 32:32 + ids.shape[1]]                         # (B, L, d) the words entering the last layer
    mean = (words * real[..., None]).sum(1) / real.sum(1, keepdim=True)
    torch.testing.assert_close(policy.target_head(mean).unflatten(1, (2, 3)) / 10, out["readout"])
    assert out["readout"].shape == (2, 2, 3)
    positions = torch.rand(2, 2, 3) * 0.2
    loss, terms = losses.total_loss(out, {"positions": positions}, losses.LossWeights(target=2.0))
    assert abs(terms["target"] - float(((out["readout"].detach() - positions) * 10).pow(2).mean())) < 1e-5
    assert abs(float(loss.detach()) - terms["act"] - 2.0 * terms["target"]) < 1e-4
    policy.zero_grad()
    ((out["readout"] - positions) ** 2).sum().backward()
    assert policy.backbone.text_emb.weight.grad.abs().sum() > 0 and policy.backbone.stem[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in [*policy.expert.parameters(),
                                                                    *policy.head.parameters()])
    with pytest.raises(ValueError, match="target_readout needs n_layers >= 2"):
        tiny_cfg("pi05", target_readout=True, n_layers=1)
    deployed = policy.deploy()
    assert deployed.target_head is None and not any("target_head" in k for k in deployed.state_dict())
    assert deployed(dict(obs))["readout"] is None
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    assert torch.equal(policy.eval().sample_actions(obs, noise), deployed.sample_actions(obs, noise))


def test_unprojection_inverts_pinhole_projection():
    gen = torch.Generator().manual_seed(1)
    B, V, h, w, size = 2, 2, 8, 8, 64
    K = torch.zeros(B, V, 3, 3, dtype=torch.float64)
    K[..., 0, 0], K[..., 1, 1] = 60 + 10 * torch.rand(B, V, generator=gen), 50 + 10 * torch.rand(B, V, generator=gen)
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = 31.0, 33.5, 1.0
    viewmat = torch.stack([torch.stack([random_rigid(gen, torch.float64) for _ in range(V)]) for _ in range(B)])
    depth = 0.2 + 1.5 * torch.rand(B, V, h, w, generator=gen, dtype=torch.float64)
    X = model.unproject(depth, K, viewmat, size)  # (B, V, h, w, 3) world
    cam = torch.einsum("bvij,bvhwj->bvhwi", viewmat, F.pad(X, (0, 1), value=1.0))[..., :3]
    pix = torch.einsum("bvij,bvhwj->bvhwi", K, cam)
    u, v = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
    cols = torch.arange(w, dtype=torch.float64) * 8 + 4.5  # centre of pixel c*s + s//2, s = 64 / 8
    rows = torch.arange(h, dtype=torch.float64) * 8 + 4.5
    assert torch.allclose(cam[..., 2], depth, atol=1e-5, rtol=0)
    assert torch.allclose(u, cols.expand_as(u), atol=1e-5, rtol=0)
    assert torch.allclose(v, rows[:, None].expand_as(v), atol=1e-5, rtol=0)
    assert not torch.allclose(X[:, 0], X[:, 1], atol=1e-2)  # each view's extrinsics are used


def test_flow_matching_overfits_tiny_batch():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny model is overhead-bound: one thread beats two busy shared cores
    try:
        cfg = tiny_cfg("pi05")
        torch.manual_seed(0)
        policy, batch = model.Policy(cfg), make_batch(cfg, B=4, seed=3)
        gen, reps = torch.Generator().manual_seed(7), 8  # fixed evaluation draws of noise and time
        eval_batch = {k: v * reps if isinstance(v, list) else v.repeat(reps, *[1] * (v.dim() - 1))
                      for k, v in batch.items()}
        eval_noise = torch.randn(4 * reps, cfg.chunk, cfg.action_dim, generator=gen)
        eval_time = torch.rand(4 * reps, generator=gen)

        def eval_loss():
            with torch.no_grad():
                out = policy(eval_batch, noise=eval_noise, time=eval_time)
            return F.mse_loss(out["v"], out["u"]).item()

        before, steps = eval_loss(), 500
        opt = torch.optim.AdamW(policy.parameters(), lr=5e-3)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, 5e-3, total_steps=steps, pct_start=0.1)
        for _ in range(steps):
            out = policy(batch)  # random noise and Beta time: the real flow-matching objective
            loss = F.mse_loss(out["v"], out["u"])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        after = eval_loss()
    finally:
        torch.set_num_threads(threads)
    assert after < before / 10, (before, after)


def test_the_prefix_computes_only_what_is_read():
    """encode's two savings change no number that is read: the last layer's outputs for the world tokens only
    (against every token's), and words padded to the batch's longest instruction (against padding to max_len)."""
    cfg = tiny_cfg("full")
    policy, batch = make_policy(cfg), make_batch(cfg)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    with torch.no_grad():
        short, every = policy.encode(batch), policy.encode(batch, vl=True)
        actions = policy.sample_actions(batch, noise)
    assert short.h_vl is None and every.h_vl.shape[1] == every.mask.shape[1] - cfg.n_state_tokens - cfg.n_pred_tokens
    assert torch.allclose(short.h_s, every.h_s, atol=1e-6) and torch.allclose(short.h_p, every.h_p, atol=1e-6)
    assert all(torch.equal(a, b) for kv, kv0 in zip(short.kv, every.kv) for a, b in zip(kv, kv0))
    encode = policy.tokenizer.encode
    ids, real = encode(batch["instruction"])
    assert ids.shape[1] < cfg.max_text_len
    pad = (0, cfg.max_text_len - ids.shape[1])
    policy.tokenizer.encode = lambda texts: (F.pad(encode(texts)[0], pad), F.pad(encode(texts)[1], pad))
    with torch.no_grad():
        padded = policy.encode(batch)
        assert padded.mask.shape[1] == short.mask.shape[1] + pad[1]
        assert torch.allclose(padded.h_s, short.h_s, atol=1e-5)
        assert torch.allclose(policy.sample_actions(batch, noise), actions, atol=1e-5)


def test_tokenizer_unseen_words_and_truncation():
    assert VOCAB[:2] == ("<pad>", "<unk>") and "pick" in VOCAB and "block." not in VOCAB and "Pick" not in VOCAB
    tok = model.Tokenizer(VOCAB, max_len=4)
    ids, mask = tok.encode(["PICK up, the zorblax!", "", "place the blue block on the plate"])
    assert ids.shape == mask.shape == (3, 4) and ids.dtype == torch.long
    assert ids[0].tolist() == [VOCAB.index("pick"), VOCAB.index("up"), VOCAB.index("the"), 1]  # unseen -> unk
    assert mask[0].all() and not mask[1].any() and ids[1].tolist() == [0, 0, 0, 0]
    assert ids[2].tolist() == [VOCAB.index(w) for w in ("place", "the", "blue", "block")]  # truncated
    ids, mask = tok.encode(["pick up", "the"])                          # padded to the longest, not to max_len
    assert ids.shape == (2, 2) and mask.tolist() == [[True, True], [True, False]]
    assert tok.encode([""])[0].tolist() == [[0]]                         # one pad token when no word at all
    cfg = tiny_cfg("tokens")
    policy, batch = make_policy(cfg), make_batch(cfg)
    batch["instruction"] = ["stack the purple cube", "?!"]
    assert torch.isfinite(policy.sample_actions(batch)).all()


def test_sampling_deterministic_given_noise():
    cfg = tiny_cfg("full")
    policy, obs = make_policy(cfg), make_batch(cfg)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    a = policy.sample_actions(obs, noise=noise)
    assert torch.equal(a, policy.sample_actions(obs, noise=noise.clone()))
    assert not torch.allclose(a, policy.sample_actions(obs, noise=noise + 0.5))


def test_future_keys_never_enter_the_policy():
    cfg = tiny_cfg("full")
    policy, obs = make_policy(cfg), make_batch(cfg)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    extra = dict(obs, future_rgb=torch.rand(2, 2, 2, 3, 16, 16), future_depth=torch.rand(2, 2, 2, 16, 16),
                 future_K=obs["K"][:, None].repeat(1, 2, 1, 1, 1) * 2, future_viewmat=torch.rand(2, 2, 2, 4, 4),
                 flow=torch.rand(2, 2, 2, 16, 16, 3), static=torch.ones(2, 2, 2, 16, 16, dtype=torch.bool))
    assert torch.equal(policy.sample_actions(obs, noise), policy.sample_actions(extra, noise))
    t = torch.tensor([0.2, 0.6])
    out, out_extra = policy(obs, noise=noise, time=t), policy(extra, noise=noise, time=t)
    assert torch.equal(out["v"], out_extra["v"])
    assert all(torch.equal(a, b) for a, b in zip(flat_gaussians(out["gaussians"]),
                                                 flat_gaussians(out_extra["gaussians"])))


def test_normalization_lives_in_the_policy():
    cfg = tiny_cfg("tokens")
    policy, obs = make_policy(cfg), make_batch(cfg)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    base = policy.sample_actions(obs, noise)
    mean, std = torch.tensor([0.1, -0.2, 0.3, 0.0]), torch.tensor([0.01, 0.02, 0.03, 1.0])
    policy.set_normalization(torch.zeros(4), torch.ones(4), mean, std)
    assert torch.allclose(policy.sample_actions(obs, noise), base * std + mean, atol=1e-6)  # raw units out
    assert torch.equal(policy.state_dict()["action_std"], std)
    policy.set_normalization(torch.full((4,), 0.5), torch.full((4,), 0.05), mean, std)  # state normalised inside
    assert not torch.allclose((policy.sample_actions(obs, noise) - mean) / std, base, atol=1e-4)
    with pytest.raises(ValueError):
        policy.set_normalization(torch.zeros(4), torch.zeros(4), mean, std)


def test_config_validation_and_round_trip():
    cfg = tiny_cfg("coupled")
    assert model.ModelConfig(**{**dataclasses.asdict(cfg), "vocab": list(cfg.vocab)}) == cfg
    assert (cfg.has_world_tokens, cfg.has_head, cfg.has_future, cfg.gating) == (True, True, True, False)
    assert not tiny_cfg("pi05").has_world_tokens and tiny_cfg("full").gating and not tiny_cfg("tokens").has_head
    with pytest.raises(ValueError, match="perfect square"):
        tiny_cfg(n_state_tokens=5)
    with pytest.raises(ValueError, match="horizons"):
        tiny_cfg(horizons=(1, 2, 3))

# ==================================================================== losses.py


def test_ssim_identity_and_symmetry():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(2, 3, 24, 24, generator=g), torch.rand(2, 3, 24, 24, generator=g)
    assert abs(float(losses.ssim(x, x)) - 1) < 1e-6
    assert float(losses.ssim(x, y)) < 0.5 and abs(float(losses.ssim(x, y) - losses.ssim(y, x))) < 1e-6
    w = losses.gaussian_window()
    assert w.shape == (11,) and abs(float(w.sum()) - 1) < 1e-6 and w[5] == w.max()


def test_ssim_separable_blur_equals_the_dense_11x11_window():
    g = torch.Generator().manual_seed(3)
    x, y = torch.rand(2, 3, 20, 20, generator=g), torch.rand(2, 3, 20, 20, generator=g)
    w = losses.gaussian_window()
    win = (w[:, None] * w[None, :])[None, None].expand(3, 1, 11, 11)    # the 2D window of 3DGS's ssim
    blur = lambda img: torch.nn.functional.conv2d(img, win, padding=5, groups=3)  # noqa: E731
    mu_x, mu_y = blur(x), blur(y)
    var_x, var_y, cov = blur(x * x) - mu_x ** 2, blur(y * y) - mu_y ** 2, blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ref = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    assert abs(float(losses.ssim(x, y)) - float(ref.mean())) < 1e-6


def test_masked_terms_ignore_invalid_pixels():
    g = torch.Generator().manual_seed(1)
    pred, target = torch.rand(2, 1, 8, 8, generator=g), torch.rand(2, 1, 8, 8, generator=g)
    valid = torch.rand(2, 1, 8, 8, generator=g) > 0.3
    ref = losses.masked_mean((pred - target).abs(), valid)
    changed = target.clone()
    changed[~valid] = 100.0                                              # missing depth: never read
    assert torch.equal(losses.masked_mean((pred - changed).abs(), valid), ref)
    by_hand = sum(abs(float(p - t)) for p, t, v in zip(pred.flatten(), target.flatten(), valid.flatten()) if v)
    assert abs(float(ref) - by_hand / int(valid.sum())) < 1e-6
    assert float(losses.masked_mean(pred, torch.zeros_like(valid))) == 0.0


def fake_gaussians(R=1, N=30, Hn=4, S=8, V=1, slots=(2,), seed=5):
    """A Current World of R samples, its gated residual futures and random targets for V views at size S."""
    g = torch.Generator().manual_seed(seed)
    sc = bench_scene(R, N, S, seed=seed)
    gaussians = {"means": sc["means"], "quats": sc["quats"], "scales": sc["scales"] * 3,
                 "opacities": sc["opacities"], "sh": torch.rand(R, N, 4, 3, generator=g) - 0.5,
                 "depth": torch.rand(R, 2, 3, 5, generator=g)}
    delta, gate = torch.randn(R, Hn, N, 3, generator=g) * 0.01, torch.rand(R, Hn, N, generator=g)
    gaussians["future"] = {**{k: gaussians[k][:, None].expand(R, Hn, *gaussians[k].shape[1:])
                              for k in losses.GAUSS}, "delta": delta, "gate": gate, "motion": gate[..., None] * delta}
    gaussians["future"]["means"] = gaussians["means"][:, None] + gate[..., None] * delta
    images = lambda M: {"rgb": torch.rand(M, 3, S, S, generator=g),  # noqa: E731
                        "depth": torch.rand(M, 1, S, S, generator=g),
                        "valid": torch.rand(M, 1, S, S, generator=g) > 0.3,
                        "K": sc["Ks"][:1].expand(M, 3, 3), "viewmat": sc["viewmats"][:1].expand(M, 4, 4)}
    Hr = len(slots)
    targets = {"cur": {**images(R * V), "gauss_depth": torch.rand(R, 2, 3, 5, generator=g),  # bar D_t's targets
                       "gauss_valid": torch.rand(R, 2, 3, 5, generator=g) > 0.3},
               "fut": {**images(R * Hr * V), "slot": torch.tensor(slots),
                       "horizon_valid": torch.ones(R, Hr, dtype=torch.bool),
                       "flow": torch.randn(R, Hr, N, 3, generator=g) * 0.01,
                       "flow_valid": torch.rand(R, Hr, N, generator=g) > 0.2,
                       "static": torch.rand(R, Hr, N, generator=g) > 0.5}}
    return gaussians, targets


def test_flow_and_static_terms_against_hand_computed_values():
    gaussians, targets = fake_gaussians(R=2, slots=(1, 3))
    fut, tgt, w = gaussians["future"], targets["fut"], losses.LossWeights()
    motion = fut["motion"][:, [1, 3]]                                    # (R, Hr, N, 3) m * delta_mu
    tgt["flow"] = motion.clone()
    assert float(losses.future_loss(fut, tgt, w)[1]["flow"]) == 0        # m * delta_mu equals the exact flow
    tgt["flow"] = motion + 0.02
    _, terms, _ = losses.future_loss(fut, tgt, w)
    assert abs(float(terms["flow"]) - 0.12) < 1e-5                       # over xyz: 3 x (2 cm = 0.2 dm)^2
    pick = tgt["flow_valid"] & tgt["static"]
    stat = lambda: float((motion * 10).pow(2).sum(-1)[pick].mean())     # noqa: E731  dm^2
    assert abs(float(terms["stat"]) - stat()) < 1e-6
    tgt["horizon_valid"][0, 0] = False                                   # t+h past the episode: not supervised
    _, terms, _ = losses.future_loss(fut, tgt, w)
    pick[0, 0] = False
    assert abs(float(terms["stat"]) - stat()) < 1e-6
    tgt["horizon_valid"][:] = False                                      # no valid horizon: nothing rendered
    loss, terms, images = losses.future_loss(fut, tgt, w)
    assert images is None and set(terms) == {"flow", "stat"} and float(loss) == 0
    tgt["horizon_valid"][:] = True
    coupled = {**fut, "gate": None, "motion": fut["delta"]}              # m = 1: no static consistency
    assert set(losses.future_loss(coupled, tgt, w)[1]) == {"rgb", "depth", "flow"}
    uncoupled = {**fut, "delta": None, "gate": None, "motion": None}     # regenerated Gaussians: no residual
    assert set(losses.future_loss(uncoupled, tgt, w)[1]) == {"rgb", "depth"}


def test_current_loss_renders_each_view_of_the_shared_world():
    """A perfect target gives zero L1 and depth error; two views render the same world from their own cameras,
    and the invalid pixels of a target are never read."""
    gaussians, targets = fake_gaussians(R=1, V=2)
    tgt = targets["cur"]
    tgt["viewmat"] = tgt["viewmat"].clone()
    tgt["viewmat"][1, 0, 3] += 0.05                                      # the second view looks from elsewhere
    with torch.no_grad():
        rgb, depth, alpha = losses.render(losses.per_view(gaussians, 2), tgt)
    assert not torch.allclose(rgb[0], rgb[1])
    perfect = {**tgt, "rgb": rgb, "depth": depth, "valid": alpha > 0.5}
    _, terms, _ = losses.current_loss(gaussians, perfect, losses.LossWeights(ssim=0))
    assert float(terms["rgb"]) < 1e-6 and float(terms["depth"]) < 1e-6 and float(terms["alpha"]) < 0.5
    perfect["depth"] = torch.where(perfect["valid"], perfect["depth"], 100.0)
    assert float(losses.current_loss(gaussians, perfect, losses.LossWeights())[1]["depth"]) < 1e-6


def test_depth_map_term_supervises_every_views_decoded_depth():
    """bar D_t (Eq. 6, eq:gaussian_attributes) is compared with the depth at each Gaussian's pixel, for every view,
    rendered or not: L1 in metres over the valid cells only, by hand."""
    gaussians, targets = fake_gaussians(R=1, V=1)
    gaussians["depth"].requires_grad_(True)
    tgt, valid = targets["cur"], targets["cur"]["gauss_valid"]
    tgt["gauss_depth"] = gaussians["depth"].detach() + 0.03
    _, terms, _ = losses.current_loss(gaussians, tgt, losses.LossWeights())
    assert abs(terms["depth_map"].item() - 0.03) < 1e-6
    tgt["gauss_depth"][~valid] = 100.0                                   # no surface: never read
    _, terms, _ = losses.current_loss(gaussians, tgt, losses.LossWeights())
    assert abs(terms["depth_map"].item() - 0.03) < 1e-6
    terms["depth_map"].backward()
    assert bool((gaussians["depth"].grad[:, 1][valid[:, 1]] != 0).all())  # the view not rendered is placed too
    assert bool((gaussians["depth"].grad[~valid] == 0).all())


def decoder_and_inputs():
    """A tiny GaussianDecoder and one sample's field, image features and cameras (both views)."""
    torch.manual_seed(0)
    cfg = tiny_cfg()
    B, V, f, C = 1, cfg.n_views, cfg.field_size, cfg.field_dim
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]).expand(B, V, 3, 3)
    return model.GaussianDecoder(cfg), (torch.randn(B, V, C, f, f), torch.randn(B, V, C, f, f), K,
                                        torch.eye(4).expand(B, V, 4, 4))


def test_decoded_depth_learns_cells_nearer_than_any_start():
    """bar D_t is a softplus, with no end where its gradient vanishes: started near 1 m, a map asked for 3 cm
    (nearer than the wrist's nearest valid cells) gets there under the depth-map L1 alone."""
    dec, inputs = decoder_and_inputs()
    opt = torch.optim.Adam(dec.parameters(), lr=3e-3)
    for _ in range(600):
        depth = dec(*inputs)["depth"]  # (B, V, f, f) metres
        opt.zero_grad()
        (depth - 0.03).abs().mean().backward()
        opt.step()
    assert float((depth.detach() - 0.03).abs().mean()) < 2e-3  # a sigmoid from 5 cm to 2 m stops 2 cm short
    depth = dec(*inputs)["depth"]
    bias = dec.geo_out.bias
    grad, = torch.autograd.grad(depth.sum(), bias)
    assert torch.allclose(grad[0], (1 - torch.exp(-depth)).sum())  # softplus' = 1 - exp(-softplus): > 0, -> 1 far


def test_gaussian_scale_is_the_footprint_of_its_depth_gradient_included():
    """A Gaussian's scale is proportional to its own depth, through the gradient too: one that nears its camera
    shrinks and covers the same pixels (with the footprint detached, L_alpha pulled Gaussians onto their camera)."""
    dec, inputs = decoder_and_inputs()
    w = dec(*inputs)
    depth = w["depth"].reshape(1, -1)                                    # (B, N) in the Gaussians' order
    grad, = torch.autograd.grad(w["scales"].sum(), dec.geo_out.bias)
    # d scale / d bias of the depth channel = scale / depth * softplus' = scale / depth * (1 - exp(-depth))
    assert torch.allclose(grad[0], (w["scales"].sum(-1) / depth * (1 - torch.exp(-depth))).sum().detach())


def test_total_loss_weights_every_term_of_the_joint_objective():
    """Eq. 16 (eq:joint_objective): L = L_act + lambda_cur L_cur + lambda_fut L_fut; L_cur (Eq. 10) has RGB, depth,
    alpha and the scale regulariser, L_fut (Eq. 15) RGB, depth, flow and static consistency, no alpha; each weight
    multiplies its own term."""
    gaussians, targets = fake_gaussians()
    out = {"v": torch.zeros(1, 8, 4), "u": torch.ones(1, 8, 4), "gaussians": gaussians}
    w = losses.LossWeights(cur=0.5, fut=2.0, rgb=1.5, depth=0.7, alpha=0.3, reg=0.2, flow=4.0, stat=3.0)
    loss, t = losses.total_loss(out, targets, w)
    assert set(t) == {"act", "cur_rgb", "cur_depth", "cur_depth_map", "cur_alpha", "cur_reg", "fut_rgb", "fut_depth",
                      "fut_flow", "fut_stat"}
    cur = 1.5 * t["cur_rgb"] + 0.7 * (t["cur_depth"] + t["cur_depth_map"]) + 0.3 * t["cur_alpha"] + 0.2 * t["cur_reg"]
    expect = t["act"] + 0.5 * cur \
        + 2.0 * (1.5 * t["fut_rgb"] + 0.7 * t["fut_depth"] + 4.0 * t["fut_flow"] + 3.0 * t["fut_stat"])
    assert t["act"] == 1.0 and abs(float(loss) - expect) < 1e-5
    off, t_off = losses.total_loss(out, targets, dataclasses.replace(w, rgb=0.0))  # the no-rgb ablation
    assert t_off == t and abs(float(off) - (expect - 0.5 * 1.5 * t["cur_rgb"] - 2.0 * 1.5 * t["fut_rgb"])) < 1e-5


def test_total_loss_without_head_and_nonfinite_loss_is_loud():
    out = {"v": torch.zeros(2, 8, 4), "u": torch.ones(2, 8, 4), "gaussians": None}
    loss, terms = losses.total_loss(out, {}, losses.LossWeights())
    assert float(loss) == 1.0 and set(terms) == {"act"}
    out["v"] = torch.full((2, 8, 4), float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite"):
        losses.total_loss(out, {}, losses.LossWeights())


# ==================================================================== train.py and evaluate.py


def test_head_gradient_is_clipped_apart_from_the_policy():
    """A huge head gradient is clipped to the bound without shrinking the policy's (smaller) gradient."""
    policy = make_policy(tiny_cfg("full"))
    head = {id(p) for p in policy.head.parameters()}
    for p in policy.parameters():
        p.grad = torch.full_like(p, 100.0 if id(p) in head else 1e-4)
    rest = [p.grad.clone() for p in policy.parameters() if id(p) not in head]
    train.clip_gradients(policy, 1.0)
    norm = lambda ps: float(torch.sqrt(sum((p.grad ** 2).sum() for p in ps)))  # noqa: E731
    others = lambda: [p for p in policy.parameters() if id(p) not in head]  # noqa: E731
    assert norm(policy.head.parameters()) == pytest.approx(1.0, rel=1e-5)
    assert all(torch.equal(a, p.grad) for a, p in zip(rest, others()))
    for p in policy.parameters():                                        # both groups large: each clipped to 1
        p.grad = torch.full_like(p, 100.0)
    train.clip_gradients(policy, 1.0)
    assert norm(policy.head.parameters()) == pytest.approx(1.0, rel=1e-5)
    assert norm(others()) == pytest.approx(1.0, rel=1e-5)
    big = make_policy(tiny_cfg("pi05"))
    for p in big.parameters():
        p.grad = torch.full_like(p, 100.0)
    train.clip_gradients(big, 1.0)                                       # no head: one group, clipped to the bound
    assert norm(big.parameters()) == pytest.approx(1.0, rel=1e-5)


def tiny_args(data, out, *more):
    return ["--tiny", "--data-dir", data, "--out", out, *more]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    data, out = str(root / "demos"), str(root / "full")
    train.main(tiny_args(data, out))
    return data, out


@pytest.fixture(scope="module")
def tiny_base(tmp_path_factory):
    """Stage 1 at smoke size: (demo folder, base path, its SHA-256, fine-tuning flags that load it)."""
    root = tmp_path_factory.mktemp("base")
    data, path = str(root / "demos"), str(root / "base.pt")
    train.main(["--make-base", "--tiny", "--n-layers", "2", "--data-dir", data, "--base", path,
                "--out", str(root / "run"), "--eval-episodes", "0"])
    sha = hashlib.sha256(open(path, "rb").read()).hexdigest()
    return data, path, sha, ["--no-from-scratch", "--n-layers", "2", "--base", path, "--base-sha256", sha]


def test_fine_tuning_starts_from_the_base_and_paired_arms_draw_the_same_batches(tiny_base, tmp_path, monkeypatch):
    data, path, sha, flags = tiny_base
    base = train.load_base(path, sha)
    assert base["command"].startswith("python train.py --make-base") and "optimizer" not in base
    assert base["model_config"]["variant"] == "pi05" and base["model_config"]["target_readout"]
    for variant in model.VARIANTS:                                       # every arm fine-tunes the same base
        policy = model.Policy(train.fine_tune_config(base, variant, {}))
        fresh = train.load_base_weights(policy, base)
        mine = policy.state_dict()
        assert all(torch.equal(mine[k], v) for k, v in base["ema"].items() if k in mine)
        assert all(k.startswith(("world.", "head.")) for k in fresh) and (variant == "pi05") == (not fresh)
        assert not policy.cfg.target_readout and "backbone.stem.0.weight" in mine   # the read-out stays off
    seen = {}
    real = train.Demos.policy_batch

    def spy(self, idx, rng, augment, plain=0):
        batch = real(self, idx, rng, augment, plain)
        seen.setdefault(run, []).append((idx.copy(), batch["rgb"].clone()))
        return batch

    monkeypatch.setattr(train.Demos, "policy_batch", spy)
    loaded, load = [], train.load_base_weights
    monkeypatch.setattr(train, "load_base_weights", lambda p, b: loaded.append(p.cfg.variant) or load(p, b))
    noise, torch_randn = {}, torch.randn_like
    for run in ("pi05", "full"):
        monkeypatch.setattr(torch, "randn_like", lambda x, _r=run: noise.setdefault(_r, []).append(torch_randn(x))
                            or noise[_r][-1])
        train.main(tiny_args(data, str(tmp_path / run), "--variant", run, "--eval-episodes", "0", *flags,
                             *(("--fresh-lr-scale", "10") if run == "full" else ())))
    assert loaded == ["pi05", "full"] and len(seen["pi05"]) == len(seen["full"]) == train.TINY["steps"]
    for (i0, r0), (i1, r1) in zip(seen["pi05"], seen["full"]):         # same samples, same augmentation
        assert np.array_equal(i0, i1) and torch.equal(r0, r1)
    assert len(noise["pi05"]) == len(noise["full"]) == train.TINY["steps"]
    assert all(torch.equal(a, b) for a, b in zip(noise["pi05"], noise["full"]))  # and the same flow noise
    ckpt = model.load_checkpoint(str(tmp_path / "full" / "ckpt.pt"))
    assert ckpt["train_config"]["base_sha256"] == sha and not ckpt["train_config"]["from_scratch"]
    policy = model.Policy.from_checkpoint(ckpt)
    rest, own = ckpt["optimizer"]["param_groups"]                       # the new parts learn in a group of their own
    assert len(own["params"]) == len([k for k, _ in policy.named_parameters() if k.startswith(("world.", "head."))])
    assert len(rest["params"]) + len(own["params"]) == len(list(policy.parameters())) and policy.head is not None
    assert all(torch.equal(ckpt["ema"][k], v) for k, v in ckpt["model"].items() if k.startswith("head."))
    assert not all(torch.equal(ckpt["ema"][k], v) for k, v in ckpt["model"].items() if not k.startswith("head."))
    assert own["peak"] == pytest.approx(10 * rest["peak"]) and own["lr"] == pytest.approx(10 * rest["lr"])
    assert evaluate.report_meta(ckpt, "x")["base_sha256"] == sha


def test_a_changed_truncated_or_misfit_base_is_refused_in_one_line(tiny_base, tmp_path, capsys):
    data, path, sha, flags = tiny_base
    blob, policy = open(path, "rb").read(), os.path.join(os.path.dirname(path), "run", "policy.pt")
    changed = bytearray(blob)
    changed[len(blob) // 2] ^= 1
    for name, content in (("truncated.pt", blob[:len(blob) // 2]), ("changed.pt", bytes(changed))):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SystemExit) as e:
            train.main(tiny_args(data, str(tmp_path / "run"), *flags, "--base", str(tmp_path / name)))
        err = capsys.readouterr().err
        assert e.value.code == 2 and "changed or truncated" in err and len(err.strip().splitlines()) == 1, err
    for more, message in ((["--base", str(tmp_path / "none.pt")], "no base at"),
                          (["--d-model", "48"], "--d-model is fixed by the base (32)"),
                          (["--base", policy, "--base-sha256", hashlib.sha256(open(policy, "rb").read()).hexdigest()],
                           "a policy, not a base")):
        with pytest.raises(SystemExit) as e:
            train.main(tiny_args(data, str(tmp_path / "run"), *flags, *more))
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()                              # refused before any work
    other = train.load_base(path, sha)
    other["model_config"]["d_expert"] = 24                               # the architecture changed since
    with pytest.raises(ValueError, match="re-make it with: python train.py --make-base"):
        train.load_base_weights(model.Policy(train.fine_tune_config(other, "full", {})), other)


@pytest.mark.parametrize("variant", ["pi05", "full"])
def test_the_shipped_seed_0_policies_evaluate_right_after_cloning(variant):
    """results/main/<variant>_s0/policy.pt: EMA weights fine-tuned from the shipped base, at most 8 MB; `full`
    keeps its head so that --visualize works."""
    path = f"results/main/{variant}_s0/policy.pt"
    assert os.path.getsize(path) <= 8 * 2 ** 20
    ckpt = model.load_checkpoint(path)
    policy = model.Policy.from_checkpoint(ckpt)
    assert ckpt["train_config"]["base_sha256"] == train.BASE_SHA256 and ckpt["train_config"]["seed"] == 0
    assert policy.cfg.variant == variant and (policy.head is not None) == (variant == "full")
    obs = evaluate.obs_to_batch([sim.PickPlaceEnv(tasks=ckpt["train_config"]["tasks"]).reset(seed=0)[0]], "cpu")
    assert torch.isfinite(policy.deploy().sample_actions(obs)).all()


def test_the_shipped_base_loads_into_this_code():
    """The base in the repository fits today's ModelConfig and every variant; if the architecture changed, this
    fails naming the command that re-makes it."""
    assert os.path.getsize(train.BASE_PATH) <= 8 * 2 ** 20
    base = train.load_base(train.BASE_PATH, train.BASE_SHA256)
    assert base["command"].startswith(train.REMAKE_BASE) and base["step"] == train.BASE["steps"]
    for variant in model.VARIANTS:
        train.load_base_weights(model.Policy(train.fine_tune_config(base, variant, {})), base)


def test_every_config_field_is_a_flag_and_tiny_is_a_preset():
    cfg, model_fields, w, _ = train.parse_args(["--render-size", "16", "--lambda-rgb", "0", "--d-model", "48",
                                                "--horizons", "1", "2", "3", "4", "--lr", "3e-4"])
    assert (cfg.render_size, cfg.lr, w.rgb, w.depth) == (16, 3e-4, 0.0, losses.LossWeights().depth)
    assert model_fields == {"d_model": 48, "horizons": (1, 2, 3, 4)}
    cfg, model_fields, _, _ = train.parse_args(["--tiny", "--steps", "7"])
    assert cfg.steps == 7 and cfg.batch_size == train.TINY["batch_size"] and model_fields["d_model"] == 32
    assert train.parse_args([]) [0] == train.TrainConfig()
    help_text = train.field_help(train.TrainConfig)
    assert help_text["render_batch"].startswith("samples of the batch whose worlds")
    assert set(help_text) == {f.name for f in dataclasses.fields(train.TrainConfig)}
    assert set(train.field_help(model.ModelConfig)) == {f.name for f in dataclasses.fields(model.ModelConfig)}
    assert set(train.field_help(losses.LossWeights)) == {f.name for f in dataclasses.fields(losses.LossWeights)}


def test_bench_trains_with_the_model_flags_and_loss_weights_given(tiny_run, monkeypatch):
    data, _ = tiny_run
    cfg, model_fields, w, _ = train.parse_args(tiny_args(data, "unused", "--field-dim", "32",
                                                         "--lambda-flow", "0"))
    seen = []
    monkeypatch.setattr(train, "train_step", lambda policy, opt, demos, cfg, weights, *a, rasterize: seen.append(
        (policy.cfg.variant, policy.cfg.field_dim, policy.cfg.d_model, weights.flow, rasterize)))
    train.bench(cfg, w, model_fields, ["pi05", "full"], steps=1)
    d, tiled, dense = train.TINY["d_model"], splat.rasterize, splat.rasterize_dense
    assert seen == [("pi05", 32, d, 0.0, tiled), ("full", 32, d, 0.0, tiled), ("full", 32, d, 0.0, dense)] * 4


@pytest.mark.parametrize("argv, message", [
    (["--steps", "-5"], "steps must be >= 1, got -5"), (["--batch-size", "0"], "batch_size must be >= 1"),
    (["--episodes", "0"], "episodes must be >= 1"), (["--render-batch", "40"], "render_batch must be in 1..32"),
    (["--render-views", "3"], "render_views must be in 1..2"), (["--render-size", "30"], "render_size must divide"),
    (["--variant", "gd"], "variant must be one of pi05"), (["--lambda-rgb", "-1"], "lambda_rgb must be"),
    (["--lr", "0"], "lr must be a finite number > 0"), (["--ema", "nan"], "ema must be in 0..1"),
    (["--n-state-tokens", "15"], "perfect square"),
    (["--steps", "many"], "invalid int value")])
def test_train_bad_numbers_are_refused_in_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        train.parse_args(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_train_smoke_writes_checkpoint_and_figure(tiny_run):
    data, out = tiny_run
    ckpt = model.load_checkpoint(os.path.join(out, "ckpt.pt"))
    assert ckpt["step"] == 4 and ckpt["model_config"]["variant"] == "full" and ckpt["run"].startswith("full (")
    assert {"model", "ema", "optimizer", "train_config", "loss_weights", "rng"} <= set(ckpt)
    assert "red" in ckpt["model_config"]["vocab"] and "action_std" in ckpt["model"]  # vocabulary, normalisation
    assert not any(f.endswith(".tmp") for f in os.listdir(out))
    assert os.path.getsize(os.path.join(out, "world.png")) > 1000
    policy = model.Policy.from_checkpoint(ckpt)
    assert torch.equal(policy.state_dict()["action_std"], ckpt["ema"]["action_std"])
    shipped = model.load_checkpoint(os.path.join(out, "policy.pt"))           # the file to ship: EMA weights only
    assert not {"model", "optimizer", "rng"} & set(shipped) and shipped["run"] == ckpt["run"]
    assert all(torch.equal(shipped["ema"][k], v) for k, v in ckpt["ema"].items())
    assert os.path.getsize(os.path.join(out, "policy.pt")) < os.path.getsize(os.path.join(out, "ckpt.pt")) / 2


def test_run_label_names_what_a_run_changed_of_the_recipe():
    cfg, mcfg, w = train.TrainConfig(), model.ModelConfig(), losses.LossWeights()
    assert train.run_label(cfg, mcfg, w) == "full"
    assert train.run_label(cfg, mcfg, dataclasses.replace(w, flow=0.0)) == "full no-flow"
    assert train.run_label(dataclasses.replace(cfg, render_views=2, seed=3, out="x"), mcfg, w) == \
        "full (render_views=2)"                                          # seed and folder are not the recipe
    pi05 = dataclasses.replace(cfg, variant="pi05")
    assert train.run_label(pi05, model.ModelConfig(variant="pi05", vocab=VOCAB), w) == "pi05"
    pi05_cfg = model.ModelConfig(variant="pi05", vocab=VOCAB, field_dim=32, n_pred_tokens=2, horizons=(2, 4))
    assert train.run_label(dataclasses.replace(pi05, render_batch=1), pi05_cfg, w) == "pi05"  # settings it never reads
    tokens_cfg = model.ModelConfig(variant="tokens", vocab=VOCAB, field_dim=32, n_pred_tokens=2, horizons=(2, 4))
    assert train.run_label(dataclasses.replace(cfg, variant="tokens"), tokens_cfg, w) == \
        "tokens (n_pred_tokens=2, horizons=(2, 4))"
    ground = model.ModelConfig(variant="pi05", vocab=VOCAB, target_readout=True)
    assert train.run_label(dataclasses.replace(pi05, tasks=1), ground, dataclasses.replace(w, target=0.5)) == \
        "pi05 lambda_target=0.5 (target_readout=True, tasks=1)"
    assert train.run_label(pi05, pi05_cfg, dataclasses.replace(w, target=0.5)) == "pi05"  # no readout: unread


@pytest.fixture
def short_episodes(monkeypatch):
    """Closed-loop plumbing at a 30-step limit: the smoke-size policy times out anyway, and 120 steps cost 4x."""
    monkeypatch.setattr(sim, "MAX_STEPS", 30)


def test_evaluate_every_shift_from_the_checkpoint(tiny_run, tmp_path, short_episodes):
    _, out = tiny_run
    rc = evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--shift", "all", "--episodes", "2",
                        "--videos", "1", "--out", str(tmp_path)])
    report = json.load(open(tmp_path / "report.json"))
    assert rc == 0 and set(report["rates"]) == {*sim.SHIFTS, "overall"} and report["levels"] == [1, 2, 3, 4, 5]
    eps = report["episodes"]
    assert len(eps) == 2 * len(sim.SHIFTS) and report["rates"]["overall"]["episodes"] == 14  # shifts only
    assert [e["strength"] for e in eps if e["shift"] == "camera"] == [1, 2]  # episode i at level 1 + i % 5
    assert all(tuple(e["task"]) in sim.TASKS and e["outcome"] in sim.OUTCOMES for e in eps)
    assert all(os.path.getsize(tmp_path / f"{s}_{evaluate.EVAL_SEED}.mp4") > 0 for s in sim.SHIFTS)


def test_a_multi_task_run_reads_its_targets_and_is_evaluated_on_its_tasks(tmp_path, capsys, monkeypatch):
    data, out = str(tmp_path / "demos"), str(tmp_path / "run")
    train.main(tiny_args(data, out, "--variant", "pi05", "--tasks", "2", "--target-readout", "--n-layers", "2",
                         "--episodes", "4", "--eval-episodes", "0"))
    assert " target " in capsys.readouterr().out                        # the grounding term is in the log line
    monkeypatch.setattr(sim, "MAX_STEPS", 30)                            # after the expert's demos: short_episodes
    rc = evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--episodes", "6", "--videos", "0",
                        "--out", str(tmp_path / "eval")])
    report = json.load(open(tmp_path / "eval" / "report.json"))
    assert rc == 0 and report["tasks"] == 2 and {tuple(e["task"]) for e in report["episodes"]} == set(sim.TASKS[:2])
    printed = capsys.readouterr().out
    assert all(f"| {' -> '.join(t)} | " in printed for t in sim.TASKS[:2])  # each task's outcome shares


def test_batched_evaluation_equals_one_episode_at_a_time(tiny_run, short_episodes):
    """The same per-episode seeds, levels and flow noise whether episodes are stepped together or one by one: the
    untrained policy's actions differ with the noise, so where each episode's gripper ended tells them apart."""
    _, out = tiny_run
    policy = model.Policy.from_checkpoint(model.load_checkpoint(os.path.join(out, "ckpt.pt"))).deploy()
    runs = []
    for batch in (1, 2):                                                 # 3 episodes: envs are reused in both
        envs = [sim.PickPlaceEnv() for _ in range(batch)]
        runs.append(evaluate.run_condition(envs, policy, "camera", 3, evaluate.VAL_SEED, evaluate.LEVELS, 2))
    for a, b in zip(*runs):
        assert (a.seed, a.strength, a.steps, a.info["outcome"]) == (b.seed, b.strength, b.steps, b.info["outcome"])
        np.testing.assert_allclose(a.final_state, b.final_state, atol=1e-4)
    assert [e.strength for e in runs[0]] == [1, 2, 3]
    assert np.abs(runs[0][0].final_state - runs[0][1].final_state).max() > 1e-3  # the episodes differ


def test_feature_change_is_zero_without_a_shift_and_positive_with_one(tiny_run):
    _, out = tiny_run
    policy = model.Policy.from_checkpoint(model.load_checkpoint(os.path.join(out, "ckpt.pt"))).deploy()
    change = evaluate.feature_change(policy, shifts=("standard", "background", "camera"), episodes=2)
    assert set(change["standard"].values()) == {0.0}
    assert min(change["background"][k] for k in ("stem change", "backbone change", "path change (cm)")) > 0
    assert change["flow noise"]["path change (cm)"] > 0
    assert change["camera"]["path change (cm)"] > 0


def test_attention_shares_are_the_weights_the_expert_attends_with(monkeypatch):
    """attention_shares recomputes each layer's weights from its queries and keys; against the weights formed from
    the very q, k and mask that scaled_dot_product_attention receives in the expert's layers."""
    cfg = model.ModelConfig(vocab=VOCAB, n_layers=2)
    policy, seen, sdpa = model.Policy(cfg).eval(), [], model.F.scaled_dot_product_attention
    for p in policy.parameters():                                        # non-uniform attention
        p.data += 0.3 * torch.randn_like(p)

    def recording(q, k, v, attn_mask=None):
        if q.shape[2] == 1 + cfg.chunk:                                  # the expert's suffix queries
            w = (q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])).masked_fill(~attn_mask, -math.inf).softmax(-1)
            seen.append(w[:, :, 1:].mean((0, 1, 2)))
        return sdpa(q, k, v, attn_mask=attn_mask)
    monkeypatch.setattr(model.F, "scaled_dot_product_attention", recording)
    rows = evaluate.attention_shares(policy, conditions=(("standard", 1),), episodes=2)
    mass = torch.stack(seen).unflatten(0, (-1, cfg.n_layers)).mean(0)    # (layers, keys): mean over flow steps
    words = mass.shape[1] - sum(evaluate.prefix_groups(cfg, 0).values()) - (1 + cfg.chunk)  # the padded words
    sizes = [*evaluate.prefix_groups(cfg, words).values(), 1 + cfg.chunk]
    for layer, row in enumerate(rows):
        expected = [float(m.sum()) for m in mass[layer].split(sizes)]
        assert [row[g] for g in ("image", "words", "Z^S", "Z^P", "suffix")] == pytest.approx(expected, abs=1e-5)
        assert sum(expected) == pytest.approx(1.0, abs=1e-5) and min(expected[2:4]) > 0


def test_visualize_and_probe_print_their_tables(tiny_run, tmp_path, monkeypatch, capsys):
    _, out = tiny_run
    monkeypatch.chdir(tmp_path)                                          # the held-out frames' cache: data/world_val
    ckpt, before = os.path.join(out, "ckpt.pt"), sorted(os.listdir(out))
    assert evaluate.main(["--ckpt", ckpt, "--visualize", "--out", "vis"]) == 0
    assert evaluate.main(["--ckpt", ckpt, "--probe"]) == 0
    text = capsys.readouterr().out
    assert "| current |" in text and "| future t+8 |" in text and "| background |" in text
    assert "| standard | 0 |" in text and "| camera 1.5 | 0 |" in text     # the expert's attention shares
    assert os.path.getsize(tmp_path / "vis" / "world.png") > 1000 and sorted(os.listdir(out)) == before
    rows = json.load(open(tmp_path / "vis" / "world.json"))["rows"]
    assert [r["render"] for r in rows] == ["current"] + [f"future t+{h}" for h in (2, 4, 6, 8)]
    assert evaluate.main(["--ckpt", ckpt, "--visualize", "--sweep", "camera", "--strengths", "0,2",
                          "--out", "vis"]) == 0
    along = json.load(open(tmp_path / "vis" / "world_camera.json"))["rows"]  # the decoded world along the sweep
    assert [(r["strength"], r["render"]) for r in along][::len(rows)] == [(0, "current"), (2, "current")]
    views = [sim.load_demos(sorted(glob.glob(f"data/world_val{d}/*.npz"))[:1])[0]["viewmat"][0, 0]
             for d in ("", "_camera2")]
    assert not np.allclose(*views)                                        # seen through the shifted camera
    assert evaluate.main(["--ckpt", ckpt, "--visualize"]) == 0                # default: runs/<folder>/world
    assert os.path.exists(tmp_path / "runs" / os.path.basename(out) / "world" / "world.png")


def read_ply(path):
    """An independent reader of a binary little-endian PLY of float vertex properties: (property names, (N, P))."""
    with open(path, "rb") as f:
        lines = []
        while not lines or lines[-1] != "end_header":
            lines.append(f.readline().decode("ascii").strip())
        names = [line.split()[2] for line in lines if line.startswith("property float ")]
        n = int(next(line.split()[2] for line in lines if line.startswith("element vertex ")))
        assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
        return names, np.frombuffer(f.read(), dtype="<f4").reshape(n, len(names))


def test_decoded_world_exports_as_inria_ply_that_round_trips(tmp_path):
    cfg = tiny_cfg("full")
    policy, batch = make_policy(cfg), make_batch(cfg, B=1)
    with torch.no_grad():
        gaussians = policy.decode_world(policy.encode(batch), batch, torch.arange(1))
    paths = evaluate.export_world(gaussians, cfg, batch["viewmat"][0, 0], str(tmp_path))
    assert [os.path.basename(p) for p in paths] == ["world_current.ply"] + [f"world_t+{h}.ply" for h in cfg.horizons]
    inria = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
             "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]                # INRIA's save_ply at SH degree 0
    eye = splat.camera_centers(batch["viewmat"][:, 0])
    for path, g in zip(paths, [gaussians] + [{k: gaussians["future"][k][:, s] for k in losses.GAUSS}
                                             for s in range(len(cfg.horizons))]):
        names, data = read_ply(path)
        col = {n: torch.from_numpy(data[:, i].copy()).double() for i, n in enumerate(names)}
        assert names == inria and data.shape[0] == g["means"].shape[1]
        back = lambda *keys: torch.stack([col[k] for k in keys], -1)  # noqa: E731
        rgb = splat.sh_to_color(g["sh"], g["means"], eye)[0].double()
        close = lambda a, b: torch.allclose(a, b.double(), atol=1e-6, rtol=1e-6)  # noqa: E731
        assert close(back("x", "y", "z"), g["means"][0]) and (back("nx", "ny", "nz") == 0).all()
        assert close(back("f_dc_0", "f_dc_1", "f_dc_2") * splat.SH_C0 + 0.5, rgb)
        assert close(torch.sigmoid(col["opacity"]), g["opacities"][0])
        assert close(back("scale_0", "scale_1", "scale_2").exp(), g["scales"][0])
        assert close(back("rot_0", "rot_1", "rot_2", "rot_3"), g["quats"][0])


def test_evaluate_defaults_to_the_shipped_policy_until_a_run_exists(tiny_run, tmp_path, monkeypatch, capsys,
                                                                    short_episodes):
    _, out = tiny_run
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(evaluate, "SHIPPED_CKPT", os.path.join(os.path.dirname(__file__), evaluate.SHIPPED_CKPT))
    args = ["--shift", "layout", "--episodes", "1", "--videos", "0"]
    assert evaluate.main(args) == 0
    said = capsys.readouterr().out
    assert f"no {evaluate.DEFAULT_CKPT} yet: evaluating the shipped" in said and "python train.py" in said
    report = json.load(open(tmp_path / "runs" / "full_s0" / "eval_layout" / "report.json"))
    assert report["ckpt"] == evaluate.SHIPPED_CKPT and report["run"] == "full"
    os.makedirs("runs/full")
    os.symlink(os.path.join(out, "ckpt.pt"), evaluate.DEFAULT_CKPT)      # a run of one's own: nothing changes
    assert evaluate.main(args) == 0 and "shipped" not in capsys.readouterr().out
    assert json.load(open("runs/full/eval_layout/report.json"))["ckpt"] == evaluate.DEFAULT_CKPT


@pytest.mark.parametrize("tasks, episodes", [(1, 5), (4, 15)])
def test_the_expert_solves_every_level_of_the_layout_shift(tmp_path, tasks, episodes):
    report = evaluate.evaluate(None, ["layout"], episodes, evaluate.VAL_SEED, evaluate.LEVELS, 1, str(tmp_path),
                               videos=0, progress=False, tasks=tasks)
    assert report["rates"]["layout"]["levels"] == {str(lv): 1.0 for lv in evaluate.LEVELS}
    assert report["rates"]["layout"]["outcomes"]["success"] == episodes


def test_resume_continues_exactly(tiny_run, tmp_path):
    data, _ = tiny_run
    cfg, fields_, w, _ = train.parse_args(tiny_args(data, str(tmp_path / "a")))
    full, _ = train.train(cfg, w, fields_)
    cut = dataclasses.replace(cfg, out=str(tmp_path / "b"), steps=2)
    train.train(cut, w, fields_)                                         # "interrupted" after step 2
    resumed, _ = train.train(dataclasses.replace(cut, steps=4), w, resume=True)
    a, b = model.load_checkpoint(full), model.load_checkpoint(resumed)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6), k


def test_resume_keeps_the_runs_own_settings_to_the_end(tiny_run, tmp_path):
    """--resume continues as the run was configured, its closing evaluation included (eval_episodes 0: none)."""
    data, _ = tiny_run
    out = str(tmp_path / "r")
    train.main(tiny_args(data, out, "--steps", "2", "--eval-episodes", "0"))
    train.main(tiny_args(data, out, "--steps", "4", "--resume"))           # --tiny's eval_episodes=1 is not used
    assert model.load_checkpoint(os.path.join(out, "ckpt.pt"))["step"] == 4
    assert not os.path.exists(os.path.join(out, "eval"))


def test_nonfinite_loss_stops_and_keeps_checkpoint(tiny_run, tmp_path, monkeypatch):
    data, _ = tiny_run
    cfg, fields_, w, _ = train.parse_args(tiny_args(data, str(tmp_path)))
    real, calls = train.Demos.policy_batch, []

    def poisoned(self, idx, rng, augment, plain=0):
        batch = real(self, idx, rng, augment, plain)
        calls.append(1)
        if len(calls) == 3:
            batch["actions"] = batch["actions"] * float("nan")
        return batch

    monkeypatch.setattr(train.Demos, "policy_batch", poisoned)
    with pytest.raises(SystemExit, match=r"step 3: non-finite.*step 2"):
        train.train(cfg, w, fields_)
    assert model.load_checkpoint(os.path.join(str(tmp_path), "ckpt.pt"))["step"] == 2


def _ddp_rank(rank, n_ranks, port, cfg, fields_, out):
    """One torchrun-style process: the environment torchrun would set, then the unchanged train()."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(n_ranks), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    _, policy = train.train(cfg, losses.LossWeights(), fields_)
    torch.save(policy.state_dict(), os.path.join(out, f"rank{rank}.pt"))


def test_ddp_two_processes_end_with_identical_weights(tiny_run, tmp_path):
    import socket
    import torch.multiprocessing as mp
    data, _ = tiny_run
    cfg, fields_, _, _ = train.parse_args(tiny_args(data, str(tmp_path / "ddp"), "--steps", "3", "--device", "cpu"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_rank, args=(2, port, cfg, fields_, str(tmp_path)), nprocs=2, join=True)
    a, b = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    ckpt = model.load_checkpoint(os.path.join(cfg.out, "ckpt.pt"))
    torch.manual_seed(cfg.seed)                                           # train()'s initialisation on rank 0
    start = model.Policy(model.ModelConfig(**ckpt["model_config"])).state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k                                 # gradients were averaged every step
        assert torch.equal(a[k], ckpt["model"][k]), k                     # rank 0 checkpointed those weights
    assert ckpt["step"] == 3 and not torch.equal(a["expert.out.weight"], start["expert.out.weight"])  # trained
    assert sorted(os.listdir(cfg.out)) == ["ckpt.pt"]                     # one writer


class _Payload:
    """A pickle that runs code when loaded: it creates the file `path`."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_evaluate_bad_input(tiny_run, tmp_path, capsys):
    _, out = tiny_run
    missing = str(tmp_path / "nope" / "ckpt.pt")
    assert evaluate.main(["--ckpt", missing]) == 2
    err = capsys.readouterr().err
    assert missing in err and "python train.py" in err and len(err.strip().splitlines()) == 1
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    assert evaluate.main(["--ckpt", str(corrupt)]) == 2 and "corrupt" in capsys.readouterr().err
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "something-else/0"}, foreign)
    assert evaluate.main(["--ckpt", str(foreign)]) == 2 and "format" in capsys.readouterr().err
    other = model.load_checkpoint(os.path.join(out, "ckpt.pt"))
    other["model_config"]["d_model"] = 48                                 # weights of another config
    torch.save(other, tmp_path / "other.pt")
    assert evaluate.main(["--ckpt", str(tmp_path / "other.pt")]) == 2 and "match" in capsys.readouterr().err
    assert evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--exec-steps", "9"]) == 2
    assert "--exec-steps must be in 1..8" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--shift", "fog"])
    assert "standard, camera" in capsys.readouterr().err


@pytest.mark.parametrize("script, argv, message", [
    ("evaluate", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("evaluate", ["--out", "{tmp}/file"], "/file is a file, not a folder"),
    ("evaluate", ["--out", "{tmp}/file/sub"], "/file is a file, not a folder"),
    ("evaluate", ["--compare", "{tmp}/other.json"], "is not an evaluation report (it lacks run"),
    ("evaluate", ["--device", "tpu"], "unknown device 'tpu'; valid: cpu, cuda"),
    ("evaluate", ["--device", "cuda"], "this machine has no CUDA device; valid here: cpu"),
    ("train", ["--out", "{tmp}/file"], "/file is a file, not a folder"),
    ("train", ["--out", "{tmp}/file/sub"], "/file is a file, not a folder"),
    ("train", ["--device", "tpu"], "unknown device 'tpu'; valid: cpu, cuda"),
    ("train", ["--device", "cuda"], "this machine has no CUDA device; valid here: cpu"),
    ("train", ["--resume", "--out", "{tmp}/none"], "no checkpoint at"),
    ("evaluate", ["--expert", "--out", "/proc/x"], "output folder /proc/x cannot be made"),
    ("train", ["--tiny", "--out", "/proc/x"], "output folder /proc/x cannot be made"),
    ("train", ["--base", "{tmp}/cut.pt", "--base-sha256", "{cut}"], "is not a torch file this code reads")])
def test_every_bad_input_ends_in_one_line_and_writes_nothing(script, argv, message, tmp_path, monkeypatch, capsys):
    if "cuda" in argv and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    blob = open(train.BASE_PATH, "rb").read()[:100_000]                   # the shipped base, truncated
    (tmp_path / "cut.pt").write_bytes(blob)
    (tmp_path / "file").write_text("")
    (tmp_path / "other.json").write_text('{"levels": 1}')
    argv = [a.format(tmp=tmp_path, cut=hashlib.sha256(blob).hexdigest()) for a in argv]
    before = sorted(glob.glob(str(tmp_path / "**"), recursive=True))
    monkeypatch.chdir(tmp_path)                                          # runs/ and data/ would land here
    try:
        code = {"evaluate": evaluate, "train": train}[script].main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert sorted(glob.glob(str(tmp_path / "**"), recursive=True)) == before


def test_a_finished_run_survives_tiny_and_another_run_into_its_folder(tiny_run, tmp_path, monkeypatch, capsys):
    data, out = tiny_run
    shutil.copytree(out, tmp_path / "runs" / "full")
    monkeypatch.chdir(tmp_path)
    digest = lambda: {f: hashlib.sha256(open(f, "rb").read()).hexdigest()  # noqa: E731
                      for f in glob.glob("runs/full/**", recursive=True) if os.path.isfile(f)}
    kept = digest()
    train.main(["--tiny", "--data-dir", data, "--eval-episodes", "0"])   # writes runs/tiny
    assert os.path.exists("runs/tiny/ckpt.pt") and digest() == kept
    for more in (["--variant", "pi05"], []):                             # another configuration, and the same
        with pytest.raises(SystemExit) as e:
            train.main(tiny_args(data, "runs/full", *more))
        err = capsys.readouterr().err
        assert e.value.code == 2 and "--resume" in err and "--overwrite" in err and len(err.splitlines()) == 1
        assert digest() == kept
    train.main(tiny_args(data, "runs/full", "--variant", "pi05", "--overwrite", "--eval-episodes", "0"))
    assert model.load_checkpoint("runs/full/ckpt.pt")["run"].startswith("pi05")  # asked for: replaced


def test_make_base_writes_its_own_folder_and_the_sha_it_prints_is_accepted(tmp_path, capsys):
    shipped = hashlib.sha256(open(train.BASE_PATH, "rb").read()).hexdigest()
    out = tmp_path / "base"
    flags = ["--make-base", "--tiny", "--n-layers", "2", "--data-dir", str(tmp_path / "demos"), "--out", str(out),
             "--eval-episodes", "0"]
    train.main(flags)
    printed = capsys.readouterr().out
    assert hashlib.sha256(open(train.BASE_PATH, "rb").read()).hexdigest() == shipped == train.BASE_SHA256
    sha = re.search(r"--base-sha256 (\w+)", printed).group(1)
    assert f"--base {out / 'base.pt'}" in printed and train.load_base(str(out / "base.pt"), sha)["command"]
    with pytest.raises(SystemExit) as e:                                  # not again over itself, unasked
        train.main([*flags, "--base", str(out / "base.pt")])
    assert e.value.code == 2 and "already exists" in capsys.readouterr().err


def _write(kind, path, version, ckpt):
    """Write file `kind` at path with the given version through the writer the product uses for it."""
    if kind == "checkpoint":
        model.save_checkpoint(path, step=version)
    elif kind == "policy":
        model.write_policy(ckpt, path, note=version)
    elif kind in ("report", "world.json"):
        evaluate.write_json(path, {"version": version})
    elif kind == "figure":
        evaluate.write_png(path, np.full((4, 4, 3), version, np.uint8))
    elif kind == "ply":
        n = torch.ones(2, 1, dtype=torch.float64)
        splat.write_ply(path, n * version, n.repeat(1, 4), n.repeat(1, 3) / 10, n[:, 0] / 2, n.repeat(1, 3) / 2)
    else:                                                                # a demo: one expert episode
        sim.collect(1, seed=version, out_dir=os.path.dirname(path), verbose=False)


def test_a_report_or_picture_into_a_new_folder_makes_it(tmp_path):
    """--visualize --sweep writes world_<shift>.json into --out, which nothing before it creates."""
    evaluate.write_json(str(tmp_path / "new" / "world_camera.json"), {"rows": []})
    evaluate.write_png(str(tmp_path / "other" / "chart.png"), np.zeros((4, 4, 3), np.uint8))
    assert json.load(open(tmp_path / "new" / "world_camera.json")) == {"rows": []}
    assert (tmp_path / "other" / "chart.png").stat().st_size > 0


@pytest.mark.parametrize("kind", ["checkpoint", "policy", "report", "figure", "ply", "demo", "world.json"])
def test_a_write_cut_off_before_its_rename_leaves_the_previous_file(kind, tiny_run, tmp_path, monkeypatch):
    """Every file the two commands write goes to a temp file, then os.replace: a process killed while writing
    (here, cut off at the rename) leaves the previous complete file, or none."""
    ckpt = os.path.join(tiny_run[1], "ckpt.pt")
    path = str(tmp_path / ("ep_000001.npz" if kind == "demo" else f"file.{kind}"))
    if kind != "demo":
        _write(kind, path, 1, ckpt)
    before = open(path, "rb").read() if os.path.exists(path) else None

    def killed(*args):
        raise KeyboardInterrupt("killed")
    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        _write(kind, path, 2 if kind != "demo" else 1, ckpt)
    assert (open(path, "rb").read() if os.path.exists(path) else None) == before
    monkeypatch.undo()
    _write(kind, path, 2 if kind != "demo" else 1, ckpt)                 # and the next write completes
    assert os.path.exists(path) and open(path, "rb").read() != before


def test_a_checkpoint_that_would_run_code_is_refused(tiny_run, tmp_path, capsys):
    _, out = tiny_run
    marker = tmp_path / "pwned"
    crafted = model.load_checkpoint(os.path.join(out, "ckpt.pt"))
    crafted["train_config"]["out"] = _Payload(str(marker))                # a valid checkpoint, one object added
    torch.save(crafted, tmp_path / "crafted.pt")
    assert evaluate.main(["--ckpt", str(tmp_path / "crafted.pt")]) == 2
    err = capsys.readouterr().err
    assert not marker.exists() and "refused" in err and len(err.strip().splitlines()) == 1
    make, args = _Payload(str(marker)).__reduce__()                       # what unpickling it would call
    make(*args).close()
    assert marker.exists()                                                # the payload is real


def _project(K, viewmat, X):
    """(B, 3, 3), (B, 4, 4), (B, 3) world points -> (B, 2) pixel coordinates (pixel centres at j + 0.5)."""
    cam = (viewmat[:, :3, :3] @ X[..., None])[..., 0] + viewmat[:, :3, 3]
    pix = (K @ cam[..., None])[..., 0]
    return pix[:, :2] / pix[:, 2:]


def test_augmentation_crop_and_rotation_are_the_camera_it_returns(demo, monkeypatch):
    """A blob drawn where a world point projects lands, after the agentview's crop-resize-rotate, where the
    returned K and viewmat project that point; the wrist view keeps its image geometry and camera."""
    monkeypatch.setitem(train.AUGMENT, "brightness", 0.0)                 # geometry alone
    monkeypatch.setitem(train.AUGMENT, "contrast", 0.0)
    monkeypatch.setitem(train.AUGMENT, "saturation", 0.0)
    B, H = 16, 64
    K = torch.from_numpy(np.stack([demo[0]["K"][0]] * B)).double()       # (B, V, 3, 3)
    viewmat = torch.from_numpy(np.stack([demo[0]["viewmat"][0]] * B)).double()
    X = torch.from_numpy(demo[0]["target"][0, 0]).double().expand(B, 3) + torch.randn(B, 3, dtype=torch.float64) * 0.03
    p = _project(K[:, 0], viewmat[:, 0], X)                               # (B, 2) where the point is seen
    jj, ii = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    blob = torch.exp(-((jj - p[:, 0, None, None]) ** 2 + (ii - p[:, 1, None, None]) ** 2) / (2 * 2.0 ** 2))
    rgb = blob[:, None, None].expand(B, 2, 3, H, H).float()              # (B, V, 3, H, W)
    out, K2, view2 = train.augment_images(rgb, K.float(), viewmat.float(), np.random.default_rng(0))
    plain = train.augment_images(rgb, K.float(), viewmat.float(), np.random.default_rng(0), plain=3)
    assert torch.allclose(plain[0][:3], rgb[:3], atol=1e-6) and torch.equal(plain[1][:3], K[:3].float())
    assert torch.equal(plain[2][:3], viewmat[:3].float())                 # rendered rows: geometry kept
    assert all(torch.equal(a[3:], b[3:]) for a, b in zip(plain, (out, K2, view2)))  # the others: the same draws
    w = out[:, 0, 0].double()                                            # (B, H, W)
    centroid = torch.stack([(w * jj).sum((1, 2)), (w * ii).sum((1, 2))], -1) / w.sum((1, 2))[:, None]
    expect = _project(K2[:, 0].double(), view2[:, 0].double(), X)
    assert (centroid - expect).norm(dim=-1).max() < 0.05                  # pixels
    assert (expect - p).norm(dim=-1).max() > 1                           # and the augmentation did move it
    assert torch.allclose(out[:, 1], rgb[:, 1], atol=1e-6) and torch.equal(K2[:, 1], K[:, 1].float())
    assert torch.equal(view2[:, 1], viewmat[:, 1].float())
    assert torch.allclose(view2[:, 0, :3, :3] @ view2[:, 0, :3, :3].transpose(1, 2), torch.eye(3), atol=1e-6)


def test_augmentation_colour_jitter_within_openpi_ranges(demo, monkeypatch):
    """With no crop and no rotation the image geometry is the identity; brightness alone scales each image by
    one factor in [0.7, 1.3]; saturation leaves grey pixels grey; the targets of the world stay the frames."""
    monkeypatch.setitem(train.AUGMENT, "crop", 1.0)
    monkeypatch.setitem(train.AUGMENT, "rotate_deg", 0.0)
    for k in ("contrast", "saturation"):
        monkeypatch.setitem(train.AUGMENT, k, 0.0)
    rgb = torch.from_numpy(demo[0]["rgb"][:8]).permute(0, 1, 4, 2, 3).float() / 255 * 0.7  # below any clamp
    K, viewmat = torch.from_numpy(demo[0]["K"][:8]), torch.from_numpy(demo[0]["viewmat"][:8])
    out, K2, view2 = train.augment_images(rgb, K, viewmat, np.random.default_rng(1))
    assert torch.allclose(K2, K) and torch.allclose(view2, viewmat, atol=1e-7)
    ratio = out / rgb.clamp_min(1e-3)
    lit = rgb > 0.05
    per_image = torch.stack([ratio[b, v][lit[b, v]].median() for b in range(8) for v in range(2)])
    assert per_image.min() >= 0.7 and per_image.max() <= 1.3 and per_image.std() > 0.02
    assert torch.allclose(out, rgb * per_image.reshape(8, 2, 1, 1, 1), atol=1e-5)
    monkeypatch.setitem(train.AUGMENT, "brightness", 0.0)
    monkeypatch.setitem(train.AUGMENT, "saturation", 0.5)
    grey = rgb.mean(2, keepdim=True).expand_as(rgb)
    out, _, _ = train.augment_images(grey, K, viewmat, np.random.default_rng(2))
    assert torch.allclose(out, grey, atol=1e-6)


def test_free_cores_leave_out_the_cores_other_programs_keep_busy(tmp_path, monkeypatch):
    stat = tmp_path / "stat"

    def threads(busy_share):                                             # of 1000 jiffies over both cores
        stat.write_text("cpu 100 0 100 800 0 0 0 0 0 0\n")
        b = int(1000 * busy_share)
        monkeypatch.setattr(evaluate.time, "sleep", lambda _: stat.write_text(
            f"cpu {100 + b} 0 100 {1800 - b} 0 0 0 0 0 0\n"))
        return evaluate.free_cores(stat=str(stat))
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert (threads(0.0), threads(0.1), threads(0.5), threads(1.0)) == (2, 2, 1, 1)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")                           # pinned: the load is not asked
    assert threads(1.0) == 2


def test_wilson_interval():
    lo, hi = evaluate.wilson(45, 50)
    assert abs(lo - 0.786) < 2e-3 and abs(hi - 0.957) < 2e-3              # the textbook values for 45/50
    assert evaluate.wilson(0, 10)[0] == 0.0 and evaluate.wilson(10, 10)[1] == 1.0


def test_s50_interpolates_where_success_first_halves():
    xs = np.array([0, 1, 2, 3])
    assert evaluate.s50(xs, np.array([0.8, 0.6, 0.2, 0.5])) == pytest.approx(1.5)  # 0.4 between 1 and 2
    assert evaluate.s50(xs, np.array([0.8, 0.4, 0.1, 0.0])) == pytest.approx(1.0)  # exactly half at a point
    assert evaluate.s50(xs, np.array([0.8, 0.7, 0.6, 0.5])) == 3.0       # never: the largest strength
    assert math.isnan(evaluate.s50(xs, np.zeros(4)))                     # no standard success: undefined


def test_two_nearly_equal_curves_keep_their_labels_apart_and_off_the_lines():
    """The chart's labels never meet each other or the plot, and every pixel of a series' colour (its line, its dots)
    lies in the plot or in its own label; ticks fall on 1-2-5 steps, also for a data-scaled axis."""
    xs, mean = np.array([0, 1, 1.25, 1.5, 2, 3.0]), np.linspace(0.9, 0.3, 6)
    img, boxes = evaluate.draw_curves(xs, [("full", mean, mean * 0 + 0.02), ("pi05", mean + 0.004, mean * 0 + 0.02)],
                                      "camera strength", "success")
    meet = lambda a, b: a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]  # noqa: E731
    assert len(boxes) == 3 and not any(meet(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    for j, box in enumerate(boxes[1:]):
        rows, cols = np.nonzero((img == evaluate.COLOURS[j]).all(-1))
        assert len(rows) > 20 and all(any(b[0] <= c <= b[2] and b[1] <= r <= b[3] for b in (boxes[0], box))
                                      for r, c in zip(rows, cols))
    assert evaluate.nice_ticks(0, 1) == [0, 0.2, 0.4, 0.6, 0.8, 1] and evaluate.nice_ticks(0, 3, 6)[1] == 0.5
    assert evaluate.nice_ticks(0, 21.3) == [0, 5, 10, 15, 20, 25] and evaluate.nice_ticks(0, 4, 6) == [0, 1, 2, 3, 4]


def test_a_sweep_runs_each_strength_on_the_same_episodes_and_its_curves_pair_by_seed(tiny_run, tmp_path,
                                                                                      short_episodes, capsys):
    _, out = tiny_run
    ckpt = os.path.join(out, "ckpt.pt")
    for seed in (0, 1):
        assert evaluate.main(["--ckpt", ckpt, "--sweep", "camera", "--strengths", "0,1.5", "--episodes", "2",
                              "--seed", str(evaluate.EVAL_SEED + 1000 * seed), "--videos", "0",
                              "--out", str(tmp_path / f"s{seed}")]) == 0
    report = json.load(open(tmp_path / "s0" / "report.json"))
    assert report["sweep"] == "camera" and report["strengths"] == [0, 1.5] and set(report["rates"]) == {"0", "1.5"}
    assert [(e["shift"], e["strength"], e["seed"] - evaluate.EVAL_SEED) for e in report["episodes"]] == \
        [("standard", 0, 0), ("standard", 0, 1), ("camera", 1.5, 0), ("camera", 1.5, 1)]
    assert evaluate.main(["--ckpt", ckpt, "--shift", "camera", "--strength", "1.25", "--episodes", "1", "--videos",
                          "0", "--out", str(tmp_path / "one")]) == 0
    assert [e["strength"] for e in json.load(open(tmp_path / "one" / "report.json"))["episodes"]] == [1.25]
    capsys.readouterr()
    twice = [str(tmp_path / "s0" / "report.json"), str(tmp_path / "s1" / "report.json")]
    assert evaluate.main(["--compare", *twice]) == 2 and "two reports of one training seed" in capsys.readouterr().err
    seed1 = json.load(open(twice[1]))
    evaluate.write_json(twice[1], {**seed1, "train_seed": 1})            # as a run of training seed 1
    chart = tmp_path / "curves" / "camera.png"
    assert evaluate.main(["--compare", *twice, "--chart", str(chart)]) == 0
    text = capsys.readouterr().out
    assert "| camera strength |" in text and "| s50 |" in text and "| normalised area |" in text
    assert chart.stat().st_size > 1000
    mixed = evaluate.main(["--compare", str(tmp_path / "s0" / "report.json"), str(tmp_path / "one" / "report.json")])
    assert mixed == 2 and "one grid" in capsys.readouterr().err


def test_compare_pools_seeds_and_pairs_the_difference_by_seed(tmp_path):
    def report(run, seed, wins):  # wins: successes out of 10 per condition; episode i does task i % 2, the last
        eps = [{"shift": sh, "success": i < wins[sh], "task": sim.TASKS[i % 2],    # a failure goes to the wrong plate
                "outcome": "success" if i < wins[sh] else "wrong_plate" if i == 9 else "timeout"}
               for sh in ("standard", "camera") for i in range(10)]
        rates = {sh: {"success": wins[sh] / 10} for sh in ("standard", "camera")}
        rates["overall"] = {"success": wins["camera"] / 10}
        path = tmp_path / f"{run}_{seed}.json"
        path.write_text(json.dumps({"run": run, "train_seed": seed, "episodes": eps, "rates": rates,
                                    "levels": [1, 2, 3, 4, 5], "exec_steps": 2}))
        return str(path)
    paths = [report("pi05", 0, {"standard": 8, "camera": 2}), report("pi05", 1, {"standard": 6, "camera": 4}),
             report("full", 0, {"standard": 9, "camera": 7}), report("full", 1, {"standard": 6, "camera": 6}),
             report("full", 2, {"standard": 10, "camera": 10})]              # seed 2 has no pi05 to pair with
    table = evaluate.compare(paths, str(tmp_path / "chart.png")).splitlines()
    assert table[0] == "| condition | pi05 (2 seeds) | full (3 seeds) | full - pi05 (paired, 2 seeds) |"
    lo, hi = evaluate.wilson(6, 20)                                       # camera, pi05: 2 + 4 of 20 pooled
    flo, fhi = evaluate.wilson(23, 30)
    # camera pairs: 70 - 20 = 50 and 60 - 40 = 20 -> 35 +- 15 (standard error of 2 pairs)
    assert table[3] == f"| camera | 30.0 ({100 * lo:.0f}-{100 * hi:.0f}, n=20) | 76.7 ({100 * flo:.0f}-" \
                       f"{100 * fhi:.0f}, n=30) | +35.0 +- 15.0 |"
    assert table[4].startswith("| **Overall** | 30.0") and table[2].endswith("| +5.0 +- 5.0 |")
    assert table[table.index("| standard, seeds pooled | pi05 | full |") + 2:] == [
        f"| {' -> '.join(sim.TASKS[0])} | 70% (7/10) | 87% (13/15) |",  # pi05 4 + 3, full 5 + 3 + 5
        f"| {' -> '.join(sim.TASKS[1])} | 70% (7/10) | 80% (12/15) |",
        "| wrong object or plate | 10% (2/20) | 7% (2/30) |"]
    assert os.path.getsize(tmp_path / "chart.png") > 500
    rows = evaluate.compare(paths + [report("tokens", 1, {"standard": 7, "camera": 1})]).splitlines()
    at = rows.index("| minus pi05, paired by seed | seeds | standard | camera | overall |")
    assert rows[at + 2:at + 4] == ["| full | 2 | +5.0 +- 5.0 | +35.0 +- 15.0 | +35.0 +- 15.0 |",
                                   "| tokens | 1 | +10.0 | -30.0 | -30.0 |"]         # the ablation table
    assert evaluate.main(["--compare", str(tmp_path / "missing.json")]) == 2
    with pytest.raises(ValueError, match="share no training seed"):
        evaluate.compare([paths[0], paths[4]])


def test_each_gaussians_decoded_depth_is_compared_with_its_own_pixel(demo_files):
    """world_targets' bar D_t targets: for every view (one is rendered), the depth of the pixel that the camera ray
    of each field cell (model.camera_rays, the ray its Gaussian is unprojected along) passes through."""
    demos, f = train.Demos(demo_files, 8, (2, 4, 6, 8), 16), 16
    idx = np.array([3, 11])
    cur = demos.world_targets(idx, np.random.default_rng(0), train.TrainConfig(), future=False)["cur"]
    assert cur["gauss_depth"].shape == cur["gauss_valid"].shape == (2, 2, f, f) and len(cur["K"]) == 2
    K, viewmat = (torch.from_numpy(demos.arrays[k][idx]).double() for k in ("K", "viewmat"))
    origin, direction = model.camera_rays(K, viewmat, f, f, 64)         # (2, 2, f, f, 3), 1 m of camera z
    R, t = viewmat[:, :, None, None, :3, :3], viewmat[:, :, None, None, :3, 3]
    pix = (K[:, :, None, None] @ ((R @ (origin + direction)[..., None])[..., 0] + t)[..., None])[..., 0]
    u, v = (pix[..., 0] / pix[..., 2]).long(), (pix[..., 1] / pix[..., 2]).long()  # (2, 2, f, f) pixel hit
    b, view = torch.meshgrid(torch.arange(2), torch.arange(2), indexing="ij")
    depth = torch.from_numpy(demos.arrays["depth"][idx])                # (2, V, 64, 64)
    assert torch.equal(cur["gauss_depth"], depth[b[..., None, None], view[..., None, None], v, u])


class TrueWorldPolicy:
    """Stands in for a policy whose head decodes the exact world: one Gaussian per field pixel at its true depth
    and colour, moved by the exact 3D flow (the best a pixel-aligned field can do); `wrong`: grey, 20% too far."""

    def __init__(self, data_dir, wrong=False):
        self.cfg, self.head, self.data_dir, self.calls, self.wrong = model.ModelConfig(), True, data_dir, 0, wrong

    def eval(self):
        return self

    def encode(self, batch):
        return batch

    def decode_world(self, prefix, batch, rows):
        cfg, s = self.cfg, self.cfg.image_size // self.cfg.field_size
        ep = sim.load_demos(sorted(glob.glob(os.path.join(self.data_dir, "*.npz"))))[self.calls]
        self.calls += 1
        ts = np.arange(0, len(ep["state"]), 4)[rows.numpy()]
        src = lambda x, t: x[t][:, :, s // 2::s, s // 2::s]  # noqa: E731  (rgb's last axis: channels)
        depth = src(ep["depth"], ts)
        means = model.unproject(*torch64(depth * (1.2 if self.wrong else 1.0), ep["K"][ts], ep["viewmat"][ts]),
                                cfg.image_size).numpy()
        focal = ep["K"][ts][:, :, 0, 0][:, :, None, None]
        sh = np.zeros((*depth.shape, 4, 3), np.float32)
        sh[..., 0, :] = 0.0 if self.wrong else (src(ep["rgb"], ts) / 255.0 - 0.5) / splat.SH_C0
        flat = lambda x: torch.from_numpy(np.ascontiguousarray(x, np.float32)).flatten(1, 3)  # noqa: E731
        gaussians = {"means": flat(means), "quats": flat(np.broadcast_to([1.0, 0, 0, 0], (*depth.shape, 4))),
                     "scales": flat(np.repeat((0.6 * depth * s / focal)[..., None], 3, -1)),
                     "opacities": flat(np.where(src(ep["valid"], ts), 0.99, 0.0)), "sh": flat(sh)}
        future = {k: [] for k in (*losses.GAUSS, "motion")}
        for h in cfg.horizons:
            th = np.minimum(ts + h, len(ep["state"]) - 1)
            flow = losses.gaussian_flow(ep, ts, th, s)[0].numpy()
            for k in losses.GAUSS:
                future[k].append(gaussians[k] + flat(flow) if k == "means" else gaussians[k])
            future["motion"].append(flat(flow))
        gaussians["future"] = {k: torch.stack(v, 1) for k, v in future.items()}  # (n, Hn, N, ...)
        return gaussians


def test_world_metrics_tell_the_true_world_from_a_wrong_one(tmp_path):
    """`pytest -k true_world -s` prints the exact world's figures: the ceiling of a 16 x 16 pixel-aligned field."""
    true, wrong = (evaluate.world_metrics(TrueWorldPolicy(str(tmp_path), w), episodes=1, data_dir=str(tmp_path))
                   for w in (False, True))
    print(evaluate.markdown(true))
    assert [r["render"] for r in true] == ["current"] + [f"future t+{h}" for h in model.ModelConfig().horizons]
    for t, w in zip(true, wrong):
        for region in ("object", "table"):
            assert t[f"PSNR {region} (dB)"] > w[f"PSNR {region} (dB)"] + 3, (t, w)
            assert t[f"depth L1 {region} (cm)"] < min(3, w[f"depth L1 {region} (cm)"] / 2), (t, w)
        if t["render"] != "current":                                    # the exact flow, against no motion
            assert t["flow EPE (cm)"] < 1e-3 and t["no-motion EPE (cm)"] > 1
