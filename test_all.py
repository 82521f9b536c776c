"""The test suite: `python -m pytest -q test_all.py`. Each block tests one file against an independent reference."""
import numpy as np
import pytest

import sim


# ==================================================================== sim.py
def run_expert(env, seed):
    env.reset(seed=seed)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        done = terminated or truncated
    return info["success"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    files = sim.collect(2, seed=123, out_dir=str(tmp_path_factory.mktemp("demos")), verbose=False)
    return sim.load_demos(files)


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


def test_camera_conventions_table_plane_and_cross_view_depth():
    env = sim.PickPlaceEnv()
    env.reset(seed=1)
    for _ in range(3):
        env.step(env.expert_action())
    obs = env._obs()
    X = sim.unproject(obs["depth"], obs["K"], obs["viewmat"])            # (V, H, W, 3)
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

def test_scene_flow_targets(demo):
    ep = demo[0]
    env = sim.PickPlaceEnv()
    cube = env.model.body("red cube").id
    T, h = len(ep["state"]), 4
    speed = np.linalg.norm(ep["poses"][h:, cube, :3] - ep["poses"][:-h, cube, :3], axis=-1)
    t = int(np.argmax(speed))                                            # the cube moves most from t to t+h
    on = (ep["seg"][t] == cube) & ep["valid"][t]                         # (V, H, W)
    if speed[t] < 0.01 or on.sum() < 10:                                 # this episode moved the cylinder
        cube = env.model.body("blue cylinder").id
        speed = np.linalg.norm(ep["poses"][h:, cube, :3] - ep["poses"][:-h, cube, :3], axis=-1)
        t = int(np.argmax(speed))
        on = (ep["seg"][t] == cube) & ep["valid"][t]
    assert speed[t] > 0.01 and on.sum() > 10 and t + h < T
    flow, static = sim.scene_flow(ep["depth"][t], ep["K"][t], ep["viewmat"][t], ep["seg"][t], ep["valid"][t],
                                  ep["poses"][t][None], ep["poses"][t + h][None])
    disp = ep["poses"][t + h, cube, :3] - ep["poses"][t, cube, :3]
    np.testing.assert_allclose(flow[on].mean(0), disp, atol=5e-3)        # rigid, nearly pure translation
    X = sim.unproject(ep["depth"][t], ep["K"][t], ep["viewmat"][t])[on] + flow[on]
    R = sim.quat_to_mat(ep["poses"][t + h, cube, 3:])                    # moved points lie on the object
    local = (X - ep["poses"][t + h, cube, :3]) @ R
    assert np.all(np.linalg.norm(local, axis=-1) < 0.02 * np.sqrt(3) + 2e-3)
    world = (ep["seg"][t] == 0) & ep["valid"][t]                         # table and floor never move
    assert np.all(flow[world] == 0) and np.all(static[world]) and not static[on].any()
    assert np.all(flow[~ep["valid"][t]] == 0) and not static[~ep["valid"][t]].any()


def test_demo_cache_layout(demo):
    ep = demo[0]
    T = len(ep["state"])
    assert ep["rgb"].shape == (T, 2, 64, 64, 3) and ep["seg"].shape == (T, 2, 64, 64)
    assert ep["action"].shape == (T, 4) and ep["poses"].shape[::2] == (T, 7)
    assert ep["instruction"].startswith("put the ")
    assert np.all(np.abs(ep["action"][:, :3]) <= sim.MAX_DELTA + 1e-6)


@pytest.mark.parametrize("shift", sim.SHIFTS)
def test_expert_solves_every_shift(shift):
    env = sim.PickPlaceEnv(shift, level=5)
    assert sum(run_expert(env, 2_000_000 + s) for s in range(4)) == 4


def test_shifts_change_what_they_claim():
    base = sim.PickPlaceEnv().reset(seed=5)[0]
    for shift in ("camera", "light", "background", "noise"):
        obs = sim.PickPlaceEnv(shift, level=3).reset(seed=5)[0]
        assert np.abs(obs["rgb"][0].astype(int) - base["rgb"][0]).mean() > 2, shift
    cam = sim.PickPlaceEnv("camera").reset(seed=5)[0]
    assert not np.allclose(cam["viewmat"][0], base["viewmat"][0])
    np.testing.assert_allclose(cam["viewmat"][1], base["viewmat"][1], atol=1e-6)  # the wrist camera stays
    noisy = sim.PickPlaceEnv("noise").reset(seed=5)[0]
    np.testing.assert_array_equal(noisy["rgb"][1], base["rgb"][1])      # only the agentview is corrupted
    assert sim.PickPlaceEnv("language", level=5).reset(seed=5)[0]["instruction"] != base["instruction"]
    robot = sim.PickPlaceEnv("robot", level=5).reset(seed=5)[0]
    assert np.linalg.norm(robot["state"][:3] - sim.GRIPPER_HOME) > sim.GRIPPER_JITTER * np.sqrt(3)
    assert len(sim.PickPlaceEnv("layout", level=5).distractors) == 3


def test_sim_bad_input():
    env = sim.PickPlaceEnv()
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((4, 1)), np.array([0, 0, np.nan, 0]), np.array([np.inf, 0, 0, 0])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    with pytest.raises(ValueError, match="standard, camera"):
        sim.PickPlaceEnv("fog")
    with pytest.raises(ValueError, match="level"):
        sim.PickPlaceEnv("camera", level=9)


def test_physics_stable_under_random_actions():
    env = sim.PickPlaceEnv("layout", level=5)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(150):
        env.step(np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-1, 1)])
        assert np.all(np.isfinite(env.data.qpos))
        free = [env.model.body(n).id for n in sim.OBJECTS] + env.distractors
        assert np.all(env.data.xpos[free, 2] > 0.0)                       # nothing sinks through the table
