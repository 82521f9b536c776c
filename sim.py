"""The world the policy lives in: a MuJoCo tabletop pick-and-place scene.

A floating parallel-jaw gripper, two graspable objects (a red cube, a blue cylinder) and two target plates
(pink, green). One task, as the paper's Eggplant-to-Pink-Plate: the red cube onto the pink plate; the blue
cylinder and the green plate are semantic distractors. The scene is built from MJCF primitives only.

What lives here:
  PickPlaceEnv  gymnasium-style env (reset/step) with RGB-D from two cameras, a scripted expert and the seven
                LIBERO-Plus style shifts (camera, robot, language, light, background, noise, layout), levels 1-5.
  collect()     runs the expert and caches demos (npz) with exact supervision: depth, valid mask, per-pixel
                body segmentation and every body's pose, from which scene_flow() computes exact 3D flow.

Conventions (../shared/DESIGN.md): metres, seconds, radians; control at 10 Hz; cameras in the OpenCV convention
(x right, y down, z forward), K in pixels with pixel centres at (j+0.5, i+0.5), viewmat world-to-camera;
depth is camera-frame z in metres and a pixel with no surface is invalid; quaternions wxyz.

    python sim.py --bench        # env steps/s with both views' RGB-D at 64x64
    python sim.py --expert 100   # scripted-expert success rate per shift
"""
import argparse
import os
import sys
import time
import zipfile

import numpy as np

if not os.environ.get("DISPLAY") and "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl"  # headless rendering; must be set before mujoco is imported
import mujoco  # noqa: E402

SHIFTS = ("standard", "camera", "robot", "language", "light", "background", "noise", "layout")
VIEWS = ("agentview", "wrist")
CONTROL_HZ = 10
PHYSICS_DT = 0.004
MAX_DELTA = 0.03        # m, the largest gripper displacement one action may ask for
OPEN_Q = 0.045          # m, each finger's travel when open (gap 0.09 m)
MAX_STEPS = 120         # episode step limit (12 s)
HORIZONS = (2, 4, 6, 8)  # future prediction horizons in control steps, one per World Prediction Token

OBJECTS = {"red cube": ("box", "0.02 0.02 0.02", "0.85 0.1 0.1 1"),
           "blue cylinder": ("cylinder", "0.02 0.02", "0.1 0.25 0.9 1")}
PLATES = {"pink plate": "0.95 0.45 0.7 1", "green plate": "0.2 0.75 0.3 1"}
DISTRACTORS = [("sphere", "0.02", "0.9 0.8 0.1 1"), ("box", "0.015 0.03 0.02", "0.6 0.3 0.8 1"),
               ("cylinder", "0.025 0.015", "0.95 0.55 0.1 1")]
# Teaching scale: one task. Grounding which object and plate the instruction names was what a from-scratch
# policy could not learn in a 30-minute CPU run (a 4-task version: policies went for either object alike).
TASK = ("red cube", "pink plate")
DEMO_FORMAT = "pickplace-demo/2"  # stored in every demo file; a cache of another format is collected again
PLATE_RADIUS, PLATE_HALF_H, OBJ_HALF = 0.05, 0.004, 0.02
# Train-time layout region (x range, y range) in metres; layout shifts place things outside it.
OBJ_REGION = ((-0.14, 0.14), (-0.16, -0.04))
PLATE_REGION = ((-0.14, 0.14), (0.06, 0.16))
GRIPPER_HOME, GRIPPER_JITTER = np.array([0.0, -0.05, 0.2]), 0.03
AGENTVIEW = dict(azimuth=-90.0, elevation=50.0, distance=0.62, lookat=(0.0, 0.0, 0.0), fovy=45.0)

# Language shift, by level: paraphrase, polite, question, irrelevant context, unseen synonyms.
TRAIN_TEMPLATE = "put the {obj} on the {plate}"
LANGUAGE_TEMPLATES = {1: "place the {obj} onto the {plate}", 2: "please put the {obj} on the {plate}",
                      3: "could you put the {obj} on the {plate}?",
                      4: "the lights are on and the room is quiet. put the {obj} on the {plate}",
                      5: "move the {obj} onto the {plate}"}
SYNONYMS = {"red cube": "crimson block", "blue cylinder": "azure can", "pink plate": "rose dish",
            "green plate": "emerald dish"}

XML = """<mujoco model="pickplace">
  <option timestep="{dt}" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="256" offheight="256"/></visual>
  <asset>
    <texture name="checker" type="2d" builtin="checker" rgb1=".8 .8 .8" rgb2=".3 .3 .3" width="64" height="64"/>
    <material name="checker" texture="checker" texrepeat="8 8"/>
    <material name="plain"/>
  </asset>
  <default><geom friction="1.5 0.01 0.001" solref="0.01 1"/></default>
  <worldbody>
    <light name="key" pos="0.3 -0.3 1.2" dir="-0.25 0.25 -1" diffuse="0.7 0.7 0.7" ambient="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="1.0 1.0 0.1" pos="0 0 -0.4" rgba="0.45 0.4 0.35 1" material="plain"/>
    <geom name="table" type="box" size="0.4 0.4 0.025" pos="0 0 -0.025" rgba="0.6 0.5 0.4 1" material="plain"/>
    <camera name="agentview" pos="0 -1 1" fovy="{fovy}"/>
    <body name="gripper" gravcomp="1">
      <joint name="gx" type="slide" axis="1 0 0" range="-0.3 0.3" damping="5"/>
      <joint name="gy" type="slide" axis="0 1 0" range="-0.3 0.3" damping="5"/>
      <joint name="gz" type="slide" axis="0 0 1" range="0.003 0.4" damping="5"/>
      <geom name="palm" type="box" size="0.02 0.06 0.01" pos="0 0 0.07" rgba="0.3 0.3 0.32 1" mass="0.4"/>
      <camera name="wrist" pos="-0.06 0 0.1" xyaxes="0 -1 0 0.857 0 0.514" fovy="70"/>
      <body name="finger_l" pos="0 0 0.03" gravcomp="1">
        <joint name="fl" type="slide" axis="0 1 0" range="0 {open_q}" damping="2"/>
        <geom type="box" size="0.012 0.006 0.03" pos="0 0.006 0" rgba="0.2 0.2 0.22 1" mass="0.05"/>
      </body>
      <body name="finger_r" pos="0 0 0.03" gravcomp="1">
        <joint name="fr" type="slide" axis="0 -1 0" range="0 {open_q}" damping="2"/>
        <geom type="box" size="0.012 0.006 0.03" pos="0 -0.006 0" rgba="0.2 0.2 0.22 1" mass="0.05"/>
      </body>
    </body>
{bodies}  </worldbody>
  <actuator>
    <position joint="gx" kp="1500" kv="60" forcerange="-40 40"/>
    <position joint="gy" kp="1500" kv="60" forcerange="-40 40"/>
    <position joint="gz" kp="1500" kv="60" forcerange="-40 40"/>
    <position joint="fl" kp="600" kv="10" forcerange="-12 12"/>
    <position joint="fr" kp="600" kv="10" forcerange="-12 12"/>
  </actuator>
</mujoco>"""


def _body_xml(n_distractors):
    lines = []
    for name, (shape, size, rgba) in OBJECTS.items():
        lines.append(f'    <body name="{name}" pos="0 0 0.1"><freejoint/><geom type="{shape}" size="{size}" '
                     f'rgba="{rgba}" mass="0.05"/></body>')
    for name, rgba in PLATES.items():
        lines.append(f'    <body name="{name}"><geom type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_H}" '
                     f'pos="0 0 {PLATE_HALF_H}" rgba="{rgba}"/></body>')
    for i, (shape, size, rgba) in enumerate(DISTRACTORS[:n_distractors]):
        lines.append(f'    <body name="distractor{i}" pos="0 0 0.1"><freejoint/><geom type="{shape}" '
                     f'size="{size}" rgba="{rgba}" mass="0.05"/></body>')
    return "".join(line + "\n" for line in lines)


def look_at(azimuth, elevation, distance, lookat):
    """Camera position and MuJoCo quaternion (wxyz; camera looks along its -z, y up) orbiting `lookat`."""
    az, el = np.radians(azimuth), np.radians(elevation)
    pos = np.asarray(lookat) + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    back = (pos - np.asarray(lookat)) / distance                     # camera +z points away from the scene
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([right, up, back], axis=1).ravel())
    return pos, quat


def camera_matrices(pos, xmat, fovy, width, height):
    """OpenCV K (3,3) and world-to-camera viewmat (4,4) from a MuJoCo camera's world pose and vertical fov."""
    fy = 0.5 * height / np.tan(np.radians(fovy) / 2)
    K = np.array([[fy, 0, width / 2], [0, fy, height / 2], [0, 0, 1]], dtype=np.float32)
    R_c2w = xmat.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])         # MuJoCo (y up, -z fwd) -> OpenCV
    viewmat = np.eye(4)
    viewmat[:3, :3] = R_c2w.T
    viewmat[:3, 3] = -R_c2w.T @ pos
    return K, viewmat.astype(np.float32)


class RGBDRenderer:
    """RGB, metric depth and (optionally) geom ids of a model camera from ONE OpenGL pass per view.

    mujoco.Renderer needs a pass for RGB and another for depth; reading both buffers of one pass halves the
    rendering cost, which dominates an env step. A test checks RGB, depth and ids against mujoco.Renderer.
    """

    def __init__(self, model, size):
        self.model, self.size = model, size
        self.gl = mujoco.GLContext(size, size)
        self.gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        self.option, self.camera = mujoco.MjvOption(), mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.near, self.far = (model.vis.map.znear * model.stat.extent, model.vis.map.zfar * model.stat.extent)

    def close(self):
        """Free the MuJoCo render context inside its own GL context (else a later context gets its textures)."""
        if getattr(self, "context", None) is not None:
            self.gl.make_current()
            self.context.free()
            self.context = None
            self.gl.free()

    def __del__(self):
        if not sys.is_finalizing():                                      # EGL is gone at interpreter exit
            self.close()

    def _pass(self, data, cam_id, segmentation):
        self.gl.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.camera.fixedcamid = cam_id
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation  # colour = id instead of shading
        self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self.rect, self.scene, self.context)
        colour = np.empty((self.size, self.size, 3), np.uint8)
        z = np.empty((self.size, self.size), np.float32)
        mujoco.mjr_readPixels(colour, z, self.rect, self.context)
        return colour[::-1], z[::-1]                                     # OpenGL rows run bottom-up

    def render(self, data, cam_id, segmentation=False):
        """(rgb (H,W,3) uint8, depth (H,W) float32 metres[, geom id (H,W) int64, -1 where nothing was hit])."""
        rgb, z = self._pass(data, cam_id, False)
        n, f = self.near, self.far
        depth = (n / (1 - z.astype(np.float64) * (1 - n / f))).astype(np.float32)  # z-buffer: 0 near, 1 far
        if not segmentation:
            return rgb, depth
        colour, _ = self._pass(data, cam_id, True)
        segid = colour.astype(np.int64) @ np.array([1, 256, 65536])     # segid 0 is the background
        lut = np.full(self.scene.ngeom + 1, -1, np.int64)
        for g in self.scene.geoms[:self.scene.ngeom]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return rgb, depth, lut[np.minimum(segid, self.scene.ngeom)]

class PickPlaceEnv:
    """Pick the red cube, place it on the pink plate (TASK); the instruction names both.

    Action (4,) float, one per control step (10 Hz):
      [0:3] dx, dy, dz  gripper (tool centre point) displacement asked for this step, world frame, metres,
                        clipped to [-0.03, 0.03]; the target is clipped to the workspace x,y in [-0.3, 0.3],
                        z in [0.003, 0.4] (tool centre point height above the table top, z = 0).
      [3]   grip        in [-1, 1]: -1 fully open (finger gap 0.09 m), +1 fully closed; position-controlled
                        fingers with a 12 N force limit, so closing on an object squeezes it.
    State (4,) float32:
      [0:3] x, y, z     tool centre point (between the fingertips) in the world frame, metres
      [3]   gap         distance between the finger inner faces, metres (0 closed .. 0.09 open)
    Observation dict: "rgb" (V,H,W,3) uint8, "depth" (V,H,W) float32 camera z in metres, "valid" (V,H,W) bool
    (a surface was hit), "K" (V,3,3), "viewmat" (V,4,4) world-to-camera OpenCV, "state" (4,), "instruction" str;
    V = 2 views ("agentview", "wrist"); the wrist camera moves with the gripper, so its viewmat changes per step.
    Success: the named object's centre lies within 0.04 m (xy) of the named plate's centre, its bottom within
    0.01 m of the plate top, it moves slower than 0.05 m/s and no finger touches it. terminated = success;
    truncated after 120 steps. reward = 1.0 on success else 0.0.
    Shifts (zero-shot, never in training), `level` 1-5 scales their strength:
      camera      agentview orbits by +-6*level deg azimuth, +-3*level deg elevation, distance *(1 +- 0.06*level)
      robot       initial gripper offset of 0.03 + 0.02*level m from home (training: within +-0.03 m)
      language    level 1 paraphrase, 2 polite, 3 question, 4 irrelevant context, 5 unseen synonyms
      light       key light rotated 12-18 deg per level about z, intensity *(1 +- 0.12*level), colour tint 0.1*level
      background  table and floor colours resampled; level >= 3 puts a checker texture on the table
      noise       agentview RGB only: Gaussian noise std 4*level, blur 2*level-1 px, fog 0.1*level toward grey
      layout      objects and plates outside the training region (regions swapped and widened by 0.02*level m),
                  plus min(3, level // 2 + 1) extra distractor objects
    """

    def __init__(self, shift="standard", level=3, image_size=64):
        if shift not in SHIFTS:
            raise ValueError(f"unknown shift {shift!r}; valid shifts: {', '.join(SHIFTS)}")
        if not (isinstance(level, int) and 1 <= level <= 5):
            raise ValueError(f"level must be an integer in 1..5, got {level!r}")
        self.shift, self.level, self.size = shift, level, int(image_size)
        n_distractors = min(3, level // 2 + 1) if shift == "layout" else 0
        xml = XML.format(dt=PHYSICS_DT, fovy=AGENTVIEW["fovy"], open_q=OPEN_Q, bodies=_body_xml(n_distractors))
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.renderer = RGBDRenderer(self.model, self.size)
        self.n_substeps = round(1.0 / CONTROL_HZ / PHYSICS_DT)
        m, name2id = self.model, lambda kind, n: mujoco.mj_name2id(self.model, kind, n)
        self.cam_ids = [name2id(mujoco.mjtObj.mjOBJ_CAMERA, v) for v in VIEWS]
        self.body = {n: name2id(mujoco.mjtObj.mjOBJ_BODY, n) for n in [*OBJECTS, *PLATES, "finger_l", "finger_r"]}
        self.distractors = [name2id(mujoco.mjtObj.mjOBJ_BODY, f"distractor{i}") for i in range(n_distractors)]
        self.finger_geoms = {int(g) for g in np.flatnonzero(np.isin(m.geom_bodyid,
                                                                    [self.body["finger_l"], self.body["finger_r"]]))}
        self.geom = {n: name2id(mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("table", "floor")}
        self.mat = {n: name2id(mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in ("plain", "checker")}
        self.defaults = {"light_dir": m.light_dir.copy(), "light_diffuse": m.light_diffuse.copy(),
                         "geom_rgba": m.geom_rgba.copy()}
        self.rng = self.shift_rng = np.random.default_rng(0)
        self.steps = 0

    # ---------------------------------------------------------------- reset: sample a layout and a shift
    def reset(self, seed=None):
        # Two streams: the layout draws from rng, the shift from shift_rng, so a seed gives the same layout
        # under every appearance shift and the conditions compare episode by episode.
        self.rng, self.shift_rng = np.random.default_rng(seed), np.random.default_rng([seed or 0, 1])
        m, d, rng, srng, lvl = self.model, self.data, self.rng, self.shift_rng, self.level
        mujoco.mj_resetData(m, d)
        m.light_dir[:], m.light_diffuse[:], m.geom_rgba[:] = (self.defaults[k] for k in
                                                              ("light_dir", "light_diffuse", "geom_rgba"))
        m.geom_matid[self.geom["table"]] = self.mat["plain"]
        self.target_obj, self.target_plate = TASK

        cam = dict(AGENTVIEW)
        if self.shift == "camera":
            cam["azimuth"] += srng.choice([-1, 1]) * 6.0 * lvl
            cam["elevation"] += srng.choice([-1, 1]) * 3.0 * lvl
            cam["distance"] *= 1 + srng.choice([-1, 1]) * 0.06 * lvl
        m.cam_pos[self.cam_ids[0]], m.cam_quat[self.cam_ids[0]] = look_at(
            cam["azimuth"], cam["elevation"], cam["distance"], cam["lookat"])
        if self.shift == "light":
            rot = np.radians(srng.uniform(12, 18) * lvl)
            c, s = np.cos(rot), np.sin(rot)
            m.light_dir[0] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ m.light_dir[0]
            tint = 1 + 0.1 * lvl * srng.uniform(-1, 1, 3)
            m.light_diffuse[0] = np.clip(m.light_diffuse[0] * (1 + srng.choice([-1, 1]) * 0.12 * lvl) * tint, 0, 1)
        if self.shift == "background":
            for g in ("table", "floor"):
                m.geom_rgba[self.geom[g], :3] = srng.uniform(0.1, 0.9, 3)
            if lvl >= 3:
                m.geom_matid[self.geom["table"]] = self.mat["checker"]

        self._place_layout()
        home = GRIPPER_HOME + rng.uniform(-GRIPPER_JITTER, GRIPPER_JITTER, 3)
        if self.shift == "robot":
            direction = srng.normal(size=3)
            home = GRIPPER_HOME + (0.03 + 0.02 * lvl) * direction / np.linalg.norm(direction)
        d.qpos[:3] = np.clip(home, [-0.3, -0.3, 0.06], [0.3, 0.3, 0.35])
        d.qpos[3:5] = OPEN_Q
        d.ctrl[:3], d.ctrl[3:5] = d.qpos[:3], OPEN_Q
        mujoco.mj_forward(m, d)
        for _ in range(10):                                              # let objects settle on the table
            mujoco.mj_step(m, d)

        template = LANGUAGE_TEMPLATES[lvl] if self.shift == "language" else TRAIN_TEMPLATE
        words = SYNONYMS if self.shift == "language" and lvl == 5 else {}
        self.instruction = template.format(obj=words.get(self.target_obj, self.target_obj),
                                           plate=words.get(self.target_plate, self.target_plate))
        self.steps, self.phase, self.phase_steps = 0, "reach", 0
        return self._obs(), {"success": False, "instruction": self.instruction}

    def _place_layout(self):
        """Objects and plates at random non-overlapping spots (training region, or outside it under layout)."""
        rng, obj_region, plate_region = self.rng, OBJ_REGION, PLATE_REGION
        if self.shift == "layout":                                       # swap the halves and widen them
            w = 0.02 * self.level
            obj_region = ((-0.16 - w, 0.16 + w), (0.06, 0.16 + w))
            plate_region = ((-0.16 - w, 0.16 + w), (-0.18 - w, -0.06))
        placed = []

        def sample(region, clearance):
            for _ in range(1000):
                p = np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
                if all(np.linalg.norm(p - q) > clearance + c for q, c in placed):
                    placed.append((p, clearance))
                    return p
            raise RuntimeError("could not place the layout without overlaps")

        for name in PLATES:
            self.model.body_pos[self.body[name]] = [*sample(plate_region, PLATE_RADIUS + 0.005), 0.0]
        for name in OBJECTS:
            self._set_free(self.body[name], sample(obj_region, 0.04), rng.uniform(-np.pi, np.pi))
        free_region = ((-0.25, 0.25), (-0.2, 0.2))
        for b in self.distractors:
            self._set_free(b, sample(free_region, 0.04), rng.uniform(-np.pi, np.pi))

    def _set_free(self, body_id, xy, yaw):
        adr = self.model.jnt_qposadr[self.model.body_jntadr[body_id]]
        self.data.qpos[adr:adr + 7] = [*xy, 0.03, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

    # ---------------------------------------------------------------- step
    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,) = (dx, dy, dz, grip), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        d = self.data
        target = d.qpos[:3] + np.clip(action[:3], -MAX_DELTA, MAX_DELTA)
        d.ctrl[:3] = np.clip(target, self.model.jnt_range[:3, 0], self.model.jnt_range[:3, 1])
        d.ctrl[3:5] = OPEN_Q * (1 - np.clip(action[3], -1, 1)) / 2
        for _ in range(self.n_substeps):
            mujoco.mj_step(self.model, d)
        self.steps += 1
        success = self.success()
        return self._obs(), float(success), success, self.steps >= MAX_STEPS and not success, {"success": success}

    def state(self):
        return np.array([*self.data.qpos[:3], self.data.qpos[3] + self.data.qpos[4]], dtype=np.float32)

    def _touching_fingers(self, body_id):
        d, m = self.data, self.model
        for c in d.contact[:d.ncon]:
            pair = {int(c.geom1), int(c.geom2)}
            if pair & self.finger_geoms and any(m.geom_bodyid[g] == body_id for g in pair):
                return True
        return False

    def success(self):
        d, obj, plate = self.data, self.body[self.target_obj], self.body[self.target_plate]
        xy_err = np.linalg.norm(d.xpos[obj, :2] - d.xpos[plate, :2])
        height_err = abs(d.xpos[obj, 2] - OBJ_HALF - 2 * PLATE_HALF_H)
        speed = np.linalg.norm(d.cvel[obj, 3:])
        return bool(xy_err < 0.04 and height_err < 0.01 and speed < 0.05 and not self._touching_fingers(obj))

    # ---------------------------------------------------------------- rendering
    def cameras(self):
        """K (V,3,3) and viewmat (V,4,4) of both views at the current step."""
        mats = [camera_matrices(self.data.cam_xpos[c], self.data.cam_xmat[c], self.model.cam_fovy[c],
                                self.size, self.size) for c in self.cam_ids]
        return np.stack([k for k, _ in mats]), np.stack([v for _, v in mats])

    def render(self, segmentation=False):
        """RGB (V,H,W,3) uint8, depth (V,H,W) float32, valid (V,H,W) bool and optionally body ids (V,H,W) int16."""
        views = [self.renderer.render(self.data, cam, segmentation) for cam in self.cam_ids]
        rgb, depth = np.stack([v[0] for v in views]), np.stack([v[1] for v in views])
        valid = depth < 0.99 * self.renderer.far                         # nothing hit: the far clipping plane
        if self.shift == "noise":
            rgb[0] = corrupt(rgb[0], depth[0], self.level, self.shift_rng)
        if not segmentation:
            return rgb, depth, valid
        geom = np.stack([v[2] for v in views])                           # (V, H, W) geom id, -1 where none
        body = np.where(geom >= 0, self.model.geom_bodyid[np.maximum(geom, 0)], -1).astype(np.int16)
        return rgb, depth, valid, body

    def _obs(self, segmentation=False):
        rendered = self.render(segmentation)
        K, viewmat = self.cameras()
        obs = {"rgb": rendered[0], "depth": rendered[1], "valid": rendered[2], "K": K, "viewmat": viewmat,
               "state": self.state(), "instruction": self.instruction}
        if segmentation:
            obs["seg"] = rendered[3]
            obs["poses"] = np.concatenate([self.data.xpos, self.data.xquat], 1).astype(np.float32)  # (nbody, 7)
        return obs

    # ---------------------------------------------------------------- scripted expert (privileged state)
    def expert_action(self):
        """Next expert action: reach above the object, descend, close, lift, carry, lower, release, retreat."""
        d = self.data
        tcp, gap = d.qpos[:3].copy(), d.qpos[3] + d.qpos[4]
        obj = d.xpos[self.body[self.target_obj]].copy()
        plate = d.xpos[self.body[self.target_plate]].copy()
        grip, self.phase_steps = -1.0, self.phase_steps + 1
        near = lambda goal, tol=0.006: np.linalg.norm(goal - tcp) < tol  # noqa: E731
        grasped = gap < 2 * OBJ_HALF + 0.004 and np.linalg.norm(obj - tcp) < 0.03
        if self.phase in ("lift", "carry", "lower") and not grasped and self.phase_steps > 3:
            self.phase = "reach"                                         # dropped it: start over
        if self.phase == "reach":
            goal = obj + [0, 0, 0.08]
            if near(goal, 0.01):
                self.phase = "descend"
        if self.phase == "descend":
            goal = obj - [0, 0, 0.002]
            if near(goal):
                self.phase, self.phase_steps = "close", 0
        if self.phase == "close":
            goal, grip = obj - [0, 0, 0.002], 1.0
            if self.phase_steps >= 4:
                self.phase, self.phase_steps = "lift", 0
        if self.phase == "lift":
            goal, grip = np.array([*tcp[:2], 0.12]), 1.0
            if tcp[2] > 0.1:
                self.phase = "carry"
        if self.phase == "carry":
            goal, grip = np.array([*plate[:2], 0.12]), 1.0
            if near(goal, 0.01):
                self.phase = "lower"
        if self.phase == "lower":
            goal, grip = plate + [0, 0, 2 * PLATE_HALF_H + OBJ_HALF + 0.006], 1.0
            if near(goal):
                self.phase, self.phase_steps = "release", 0
        if self.phase == "release":
            goal = tcp
            if self.phase_steps >= 3:
                self.phase = "retreat"
        if self.phase == "retreat":
            goal = np.array([*tcp[:2], 0.15])
        return np.array([*np.clip(goal - tcp, -MAX_DELTA, MAX_DELTA), grip])


def corrupt(rgb, depth, level, rng):
    """Sensor corruption of one view (the noise shift): fog toward grey with depth, blur, Gaussian noise."""
    import cv2
    img = rgb.astype(np.float32)
    fog = np.clip(0.1 * level * depth / max(float(depth.max()), 1e-6), 0, 1)[..., None]
    img = img * (1 - fog) + 180.0 * fog
    k = 2 * level - 1
    img = cv2.GaussianBlur(img, (k, k), 0) if k > 1 else img
    img = img + rng.normal(0, 4.0 * level, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


# -------------------------------------------------------------------- demos with exact supervision targets
def collect(n_episodes, seed=0, out_dir="data/demos", image_size=64, action_noise=0.004, verbose=True):
    """Run the expert (executing its action plus Gaussian noise, storing the clean action, DART style) and cache
    one npz per successful episode under out_dir. Returns the list of episode files. Seeds seed, seed+1, ...

    Per step t (T steps): rgb (T,V,H,W,3) uint8, depth (T,V,H,W) float32 m, valid (T,V,H,W) bool, seg (T,V,H,W)
    int16 body id (-1 none), K (T,V,3,3), viewmat (T,V,4,4), state (T,4), action (T,4), poses (T,nbody,7)
    world pos + quat wxyz of every body; instruction str. Failed expert episodes are skipped (and counted).
    """
    os.makedirs(out_dir, exist_ok=True)
    env, files, failed, t0 = PickPlaceEnv("standard", image_size=image_size), [], 0, time.time()
    for ep in range(n_episodes):
        path = os.path.join(out_dir, f"ep_{seed + ep:06d}.npz")
        if os.path.exists(path) and _demo_format(path) == DEMO_FORMAT:
            files.append(path)
            continue
        obs, _ = env.reset(seed=seed + ep)
        obs = env._obs(segmentation=True)
        noise_rng = np.random.default_rng([seed + ep, 2])                # per episode: caching never shifts it
        steps, done = [], False
        while not done:
            action = env.expert_action()
            steps.append({**obs, "action": action.astype(np.float32)})
            noisy = action + np.r_[noise_rng.normal(0, action_noise, 3), 0.0]
            _, _, terminated, truncated, info = env.step(noisy)
            obs = env._obs(segmentation=True)
            done = terminated or truncated
        if not info["success"]:
            failed += 1
            continue
        steps.append({**obs, "action": np.array([0, 0, 0, -1], np.float32)})  # resting frame: hold, open
        arrays = {k: np.stack([s[k] for s in steps]) for k in steps[0] if k != "instruction"}
        tmp = path + ".tmp.npz"
        np.savez(tmp, instruction=obs["instruction"], format=DEMO_FORMAT, **arrays)
        os.replace(tmp, path)                                            # an interrupted run leaves no half file
        files.append(path)
        if verbose and ((ep + 1) % 20 == 0 or ep + 1 == n_episodes):
            rate = (ep + 1) / (time.time() - t0)
            print(f"collect: {ep + 1}/{n_episodes} episodes, {failed} expert failures skipped, "
                  f"{rate:.1f} ep/s, eta {(n_episodes - ep - 1) / rate:.0f} s", flush=True)
    return files


def quat_to_mat(q):
    """(..., 4) wxyz -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                    -1).reshape(*q.shape[:-1], 3, 3)


def unproject(depth, K, viewmat, stride=1):
    """Pixel centres with camera-z depth -> world points. depth (...,H,W), K (...,3,3), viewmat (...,4,4).

    With stride s, depth is a subsampled image x[..., s//2::s, s//2::s]: entry (i, j) is pixel (i*s + s//2, j*s + s//2).
    """
    H, W = depth.shape[-2:]
    j, i = np.meshgrid(np.arange(W) * stride + stride // 2 + 0.5, np.arange(H) * stride + stride // 2 + 0.5)
    pix = np.stack([j, i, np.ones_like(j)], -1)                          # (H, W, 3)
    rays = pix @ np.swapaxes(np.linalg.inv(K), -1, -2)[..., None, :, :]  # (..., H, W, 3) with z = 1
    cam = rays * depth[..., None]
    R, t = viewmat[..., None, :3, :3], viewmat[..., None, :3, 3]
    return (cam - t[..., None, :]) @ R                                   # R^T (x - t), row-vector form


def scene_flow(depth, K, viewmat, seg, valid, poses_t, poses_th, static_tol=1e-3, stride=1):
    """Exact 3D scene flow of every pixel from t to t+h, and a static mask.

    depth/seg/valid (...,H,W), K (...,3,3), viewmat (...,4,4) at time t; poses_t / poses_th (..., nbody, 7) of
    every body at t and t+h. Each valid pixel is unprojected at t, assigned its body by segmentation, and moved
    rigidly with that body's pose change. Returns flow (...,H,W,3) metres (zero where invalid) and static
    (...,H,W) bool: valid pixels whose body moved less than static_tol (metres at the pixel's point). stride: the
    images are subsampled as in unproject (only the pixels that supervise Gaussians are computed).
    """
    X = unproject(depth, K, viewmat, stride)                             # (..., H, W, 3)
    body = np.maximum(seg, 0).astype(np.int64).reshape(*seg.shape[:-2], -1, 1)  # (..., H*W, 1)
    p_t = np.take_along_axis(poses_t, body, axis=-2).reshape(*seg.shape, 7)     # (..., H, W, 7) pose per pixel
    p_th = np.take_along_axis(poses_th, body, axis=-2).reshape(*seg.shape, 7)
    R_t, R_th = quat_to_mat(p_t[..., 3:]), quat_to_mat(p_th[..., 3:])  # (..., H, W, 3, 3)
    local = np.einsum("...ji,...j->...i", R_t, X - p_t[..., :3])       # the point in its body's frame at t
    moved = np.einsum("...ij,...j->...i", R_th, local) + p_th[..., :3]  # the same material point at t+h
    ok = valid & (seg >= 0)
    flow = np.where(ok[..., None], moved - X, 0.0).astype(np.float32)
    static = ok & (np.linalg.norm(flow, axis=-1) < static_tol)
    return flow, static


def _demo_format(path):
    try:
        with np.load(path) as f:
            return str(f["format"]) if "format" in f.files else None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):          # truncated or not an npz: collect again
        return None


def load_demos(files):
    """Episodes as a list of dicts of arrays (see collect), loaded into memory."""
    return [{k: (str(v) if k == "instruction" else v) for k, v in np.load(f).items() if k != "format"}
            for f in files]


def _bench(image_size, n_steps=300):
    env = PickPlaceEnv("standard", image_size=image_size)
    env.reset(seed=0)
    rng, t0 = np.random.default_rng(0), time.perf_counter()
    for i in range(n_steps):
        _, _, term, trunc, _ = env.step(np.r_[rng.uniform(-0.02, 0.02, 3), rng.uniform(-1, 1)])
        if term or trunc:
            env.reset(seed=i)
    dt = (time.perf_counter() - t0) / n_steps
    t0 = time.perf_counter()
    for _ in range(n_steps):
        env.render(segmentation=True)
    seg_dt = (time.perf_counter() - t0) / n_steps
    print(f"| {image_size}x{image_size} | {1 / dt:8.0f} | {dt * 1e3:8.2f} | {seg_dt * 1e3:8.2f} |")


def _expert_rates(n_episodes, level):
    print(f"| shift | expert success ({n_episodes} episodes, level {level}) | mean steps |\n|---|---|---|")
    for shift in SHIFTS:
        env, wins, lengths = PickPlaceEnv(shift, level=level), 0, []
        for ep in range(n_episodes):
            env.reset(seed=1_000_000 + ep)
            done = False
            while not done:
                _, _, term, trunc, info = env.step(env.expert_action())
                done = term or trunc
            wins += info["success"]
            lengths.append(env.steps)
        print(f"| {shift} | {wins / n_episodes:.0%} | {np.mean(lengths):.1f} |", flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bench", action="store_true", help="env steps/s with both views' RGB-D")
    parser.add_argument("--expert", type=int, default=0, metavar="N", help="expert success over N episodes per shift")
    parser.add_argument("--level", type=int, default=3, help="shift level 1-5 for --expert")
    args = parser.parse_args()
    if args.bench:
        print("| image | env steps/s (physics + RGB-D, 2 views) | ms/step | ms RGB-D + segmentation |")
        print("|---|---|---|---|")
        for size in (64, 128):
            _bench(size)
    if args.expert:
        _expert_rates(args.expert, args.level)
