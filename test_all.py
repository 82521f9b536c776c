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


# ==================================================================== losses.py
import torch  # noqa: E402

import losses  # noqa: E402


def test_ssim_identity_closed_form_and_symmetry():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(2, 3, 24, 24, generator=g), torch.rand(2, 3, 24, 24, generator=g)
    assert abs(float(losses.ssim(x, x)) - 1) < 1e-6
    assert float(losses.ssim(x, y)) < 0.5 and abs(float(losses.ssim(x, y) - losses.ssim(y, x))) < 1e-6
    a, b = torch.full((1, 1, 32, 32), 0.3), torch.full((1, 1, 32, 32), 0.6)  # constant: no variance, no structure
    c1 = 0.01 ** 2
    centre = losses.ssim(a, b, reduce=False)[0, 0, 16, 16]               # away from the zero-padded border
    assert abs(float(centre) - (2 * 0.3 * 0.6 + c1) / (0.3 ** 2 + 0.6 ** 2 + c1)) < 1e-4  # float32 var
    w = losses.gaussian_window()
    assert w.shape == (11, 11) and abs(float(w.sum()) - 1) < 1e-6 and w[5, 5] == w.max()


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


def fake_world(B=2, N=6, Hn=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    delta = torch.randn(B, Hn, N, 3, generator=g) * 0.01
    gate = torch.rand(B, Hn, N, generator=g)
    return {"future": {"delta": delta, "gate": gate}}, delta, gate


def test_flow_and_static_terms_zero_for_perfect_prediction():
    world, delta, gate = fake_world()
    motion = gate[..., None] * delta
    static = motion.abs().sum(-1) < 0.004
    tgt = {"index": torch.arange(2), "slot": torch.tensor([1, 3]), "K": torch.zeros(2 * 2 * 2, 3, 3),
           "horizon_valid": torch.zeros(2, 2, dtype=torch.bool), "flow": motion[:, [1, 3]],
           "flow_valid": torch.ones(2, 2, 6, dtype=torch.bool), "static": static[:, [1, 3]]}
    tgt["horizon_valid"][:] = True
    w = losses.LossWeights(rgb=0, depth=0, alpha=0)
    with pytest.raises(KeyError):                                        # images are required when horizons exist
        losses.future_loss(world, tgt, w)
    tgt["horizon_valid"][:] = False                                      # no valid horizon: nothing is supervised
    _, terms, _ = losses.future_loss(world, tgt, w)
    assert float(terms["fut_flow"]) == 0 and float(terms["fut_stat"]) == 0
    tgt["horizon_valid"][0, 0] = True
    tgt["rgb"], tgt["depth"] = torch.zeros(8, 3, 4, 4), torch.zeros(8, 1, 4, 4)
    tgt["valid"], tgt["viewmat"] = torch.zeros(8, 1, 4, 4, dtype=torch.bool), torch.eye(4).expand(8, 4, 4)
    tgt["K"] = torch.tensor([[4.0, 0, 2], [0, 4, 2], [0, 0, 1]]).expand(8, 3, 3)
    world["future"].update({k: torch.zeros(2, 4, 6, *s) for k, s in (("means", (3,)), ("quats", (4,)),
                                                                      ("scales", (3,)), ("opacities", ()),
                                                                      ("sh", (4, 3)))})
    world["future"]["quats"][..., 0] = 1
    _, terms, _ = losses.future_loss(world, tgt, w)
    assert float(terms["fut_flow"]) == 0                                 # m * delta_mu equals the exact flow
    tgt["flow"] = tgt["flow"] + 0.01
    _, terms, _ = losses.future_loss(world, tgt, w)
    assert abs(float(terms["fut_flow"]) - 0.03) < 1e-6                   # L1 over xyz: 3 x 1 cm
    stat_motion = (motion[0, 1].abs().sum(-1))[static[0, 1]]
    expect = float(stat_motion.mean()) if len(stat_motion) else 0.0
    assert abs(float(terms["fut_stat"]) - expect) < 1e-7


def test_terms_switch_off_and_nonfinite_loss_is_loud():
    out = {"v": torch.zeros(2, 8, 4), "u": torch.ones(2, 8, 4), "world": None}
    loss, terms, _ = losses.total_loss(out, {}, losses.LossWeights())
    assert float(loss) == 1.0 and set(terms) == {"act"}
    out["v"] = torch.full((2, 8, 4), float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite"):
        losses.total_loss(out, {}, losses.LossWeights())


# ==================================================================== train.py and evaluate.py
import json  # noqa: E402
import os  # noqa: E402

import evaluate  # noqa: E402
import model  # noqa: E402
import train  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    data, out = str(root / "demos"), str(root / "full")
    train.main(["--tiny", "--out", out, "--data-dir", data])
    return data, out


def test_train_smoke_writes_checkpoint_and_figure(tiny_run):
    data, out = tiny_run
    ckpt = train.load_checkpoint(os.path.join(out, "ckpt.pt"))
    assert ckpt["step"] == 4 and ckpt["model_config"]["variant"] == "full"
    assert {"model", "ema", "optimizer", "train_config", "loss_weights", "rng"} <= set(ckpt)
    assert "red" in ckpt["model_config"]["vocab"] and "action_std" in ckpt["model"]  # vocabulary, normalisation
    assert not any(f.endswith(".tmp") for f in os.listdir(out))
    assert os.path.getsize(os.path.join(out, "world.png")) > 1000
    policy = train.build_policy(ckpt)
    assert torch.equal(policy.state_dict()["action_std"], ckpt["ema"]["action_std"])


def test_evaluate_every_shift_from_the_checkpoint(tiny_run, tmp_path):
    _, out = tiny_run
    rc = evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--shift", "all", "--episodes", "1",
                        "--videos", "1", "--out", str(tmp_path)])
    report = json.load(open(tmp_path / "report.json"))
    assert rc == 0 and set(report["rates"]) == {*sim.SHIFTS, "overall"}
    assert len(report["episodes"]) == len(sim.SHIFTS) and report["rates"]["overall"]["episodes"] == 8
    assert all(os.path.getsize(tmp_path / f"{s}_{evaluate.EVAL_SEED}.mp4") > 0 for s in sim.SHIFTS)


def test_resume_continues_exactly(tiny_run, tmp_path):
    data, _ = tiny_run
    cfg = train.tiny(train.TrainConfig(data_dir=data, out=str(tmp_path / "a")))
    overrides = {"d_model": 32, "d_expert": 16, "n_layers": 1, "n_heads": 2, "head_dim": 16}
    full = train.train(cfg, losses.LossWeights(), model_overrides=overrides)
    cut = train.TrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "b"), "steps": 2})
    train.train(cut, losses.LossWeights(), model_overrides=overrides)  # "interrupted" after step 2
    resumed = train.train(train.TrainConfig(**{**cut.__dict__, "steps": 4}), losses.LossWeights(), resume=True)
    a, b = train.load_checkpoint(full), train.load_checkpoint(resumed)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6), k


def test_nonfinite_loss_stops_and_keeps_checkpoint(tiny_run, tmp_path, monkeypatch):
    data, _ = tiny_run
    cfg = train.tiny(train.TrainConfig(data_dir=data, out=str(tmp_path)))
    overrides = {"d_model": 32, "d_expert": 16, "n_layers": 1, "n_heads": 2, "head_dim": 16}
    real, calls = train.Demos.policy_batch, []

    def poisoned(self, idx, rng, pad):
        batch = real(self, idx, rng, pad)
        calls.append(1)
        if len(calls) == 3:
            batch["actions"] = batch["actions"] * float("nan")
        return batch

    monkeypatch.setattr(train.Demos, "policy_batch", poisoned)
    with pytest.raises(SystemExit, match=r"step 3: non-finite.*step 2"):
        train.train(cfg, losses.LossWeights(), model_overrides=overrides)
    assert train.load_checkpoint(os.path.join(str(tmp_path), "ckpt.pt"))["step"] == 2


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
    other = train.load_checkpoint(os.path.join(out, "ckpt.pt"))
    other["model_config"]["d_model"] = 48                                 # weights of another config
    torch.save(other, tmp_path / "other.pt")
    assert evaluate.main(["--ckpt", str(tmp_path / "other.pt")]) == 2 and "match" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--ckpt", os.path.join(out, "ckpt.pt"), "--shift", "fog"])
    assert "standard, camera" in capsys.readouterr().err


def test_wilson_interval():
    lo, hi = evaluate.wilson(45, 50)
    assert abs(lo - 0.786) < 2e-3 and abs(hi - 0.957) < 2e-3              # the textbook values for 45/50
    assert evaluate.wilson(0, 10)[0] == 0.0 and evaluate.wilson(10, 10)[1] == 1.0


def test_gaussian_source_pixels_agree_between_model_and_sim(demo):
    ep, s, f = demo[0], 4, 16
    depth = ep["depth"][5][:, s // 2::s, s // 2::s]                      # (V, f, f) each Gaussian's pixel
    K, viewmat = ep["K"][5], ep["viewmat"][5]
    a = sim.unproject(depth, K, viewmat, stride=s)
    b = model.unproject(torch.from_numpy(depth)[None].double(), torch.from_numpy(K)[None].double(),
                        torch.from_numpy(viewmat)[None].double(), 64)[0]
    assert a.shape == (2, f, f, 3) and np.allclose(a, b.numpy(), atol=1e-5)
