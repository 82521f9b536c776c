"""The world the policy lives in: a MuJoCo tabletop pick-and-place scene, built from MJCF primitives only.

A floating parallel-jaw gripper, two graspable objects (a red cube, a blue cylinder) and two plates (pink, green);
the instruction names the task, one of TASKS: "put the {object} on the {plate}". PickPlaceEnv is a gymnasium-style
env (reset/step) with RGB-D from two cameras, a scripted expert and the seven LIBERO-Plus style shifts at a
strength in (0, 5]; collect() runs the expert and caches demos with exact supervision (depth, valid mask, per-pixel
body segmentation, every body's pose), from which losses.scene_flow computes the exact 3D flow.

Conventions (README.md, "Conventions"): metres, seconds, radians; control at 10 Hz; cameras in the OpenCV convention
(x right, y down, z forward), K in pixels with pixel centres at (j+0.5, i+0.5), viewmat world-to-camera; depth is
camera-frame z in metres and a pixel with no surface is invalid; quaternions wxyz; views ordered VIEWS, images uint8
(V,H,W,3). Episode seeds: demos 0+ (fine-tuning) and 500,000+ (the base's), test 1,000,000+, validation 2,000,000+.
This file knows nothing of the model or the losses (numpy, mujoco and cv2 only).
"""
import os
import sys
import time
import zipfile

import numpy as np

if not os.environ.get("DISPLAY") and "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl"  # headless rendering; must be set before mujoco is imported
import mujoco  # noqa: E402

SHIFTS = ("standard", "camera", "robot", "language", "light", "background", "noise", "layout")
OUTCOMES = ("success", "wrong_object", "wrong_plate", "dropped", "timeout")
VIEWS = ("agentview", "wrist")
CONTROL_HZ = 10
PHYSICS_DT = 0.004
MAX_DELTA = 0.03        # m, the largest gripper displacement one action may ask for
OPEN_Q = 0.045          # m, each finger's travel when open (gap 0.09 m)
MAX_STEPS = 120         # episode step limit (12 s)

OBJECTS = {"red cube": ("box", "0.02 0.02 0.02", "0.85 0.1 0.1 1"),
           "blue cylinder": ("cylinder", "0.02 0.02", "0.1 0.25 0.9 1")}
PLATES = {"pink plate": "0.95 0.45 0.7 1", "green plate": "0.2 0.75 0.3 1"}
CONFOUNDERS = [("sphere", "0.02", "0.9 0.8 0.1 1"), ("box", "0.015 0.03 0.02", "0.6 0.3 0.8 1"),
               ("cylinder", "0.025 0.015", "0.95 0.55 0.1 1"), ("capsule", "0.015 0.015", "0.9 0.9 0.9 1"),
               ("box", "0.025 0.015 0.015", "0.1 0.7 0.7 1")]  # layout lures, one more per level
# (object body, plate body) as named in the MJCF. A scene of n tasks draws one of TASKS[:n] per episode: the
# first two ask "which object", all four also "which plate".
TASKS = (("red cube", "pink plate"), ("blue cylinder", "pink plate"), ("red cube", "green plate"),
         ("blue cylinder", "green plate"))
DEMO_FORMAT = "pickplace-demo/5"  # stored in every demo file; a cache of another format is collected again
PLATE_RADIUS, PLATE_HALF_H, OBJ_HALF = 0.05, 0.004, 0.02
# Train-time layout region (x range, y range) in metres; the layout shift displaces the task out of it.
OBJ_REGION = ((-0.14, 0.14), (-0.16, -0.04))
PLATE_REGION = ((-0.14, 0.14), (0.06, 0.16))
GRIPPER_HOME, GRIPPER_JITTER = np.array([0.0, -0.05, 0.2]), 0.03
AGENTVIEW = dict(azimuth=-90.0, elevation=50.0, distance=0.62, lookat=(0.0, 0.0, 0.0), fovy=45.0)
# Training randomisation of the agentview (degrees, degrees, fraction of the distance): LIBERO's camera is fixed,
# but a fixed camera makes the World State Tokens' ray embedding a constant that any camera shift takes out of
# distribution. collect(camera_jitter=False) gives LIBERO's fixed camera.
CAMERA_JITTER = dict(azimuth=3.0, elevation=2.0, distance=0.03)
# Nominal magnitude of each shift at strength 1, drawn as PickPlaceEnv's docstring says (_draw; noise's unsigned).
CAMERA_SHIFT = dict(azimuth=15.0, elevation=4.0, farther=0.15, nearer=0.05, pan=0.03, fovy=3.0)  # deg deg x x m deg
LIGHT_SHIFT = dict(azimuth=15.0, elevation=5.0, diffuse=0.18, ambient=0.22, tint=0.12, fill=0.25)  # deg deg x x x
NOISE_SHIFT = dict(blur=1.0, motion=2.0, zoom=0.06, fog=0.18, pixel=12.0)  # sigma px, half-length px, zoom, share, std
LAYOUT_SHIFT = 0.012  # m beyond the training region per unit of strength
ROBOT_SHIFT = 0.03  # m: the gripper starts 0.03 (1 + s) m from home, in a random direction
MAX_STRENGTH = 5  # the strongest shift calibrated (level 5)

TRAIN_TEMPLATE = "put the {obj} on the {plate}"
LANGUAGE_TEMPLATES = {  # level: templates (one drawn per episode); level 5 also renames the object and plate
    1: ["place the {obj} onto the {plate}", "move the {obj} to the {plate}", "set the {obj} on the {plate}"],
    2: ["please put the {obj} on the {plate}", "kindly place the {obj} on the {plate}",
        "put the {obj} on the {plate} please"],
    3: ["could you put the {obj} on the {plate}?", "can you place the {obj} onto the {plate}?",
        "would you move the {obj} to the {plate}?"],
    4: ["the room is quiet. put the {obj} on the {plate}", "after lunch, put the {obj} on the {plate}",
        "it is sunny today; please put the {obj} on the {plate}"],
    5: ["put the {obj} on the {plate}", "place the {obj} onto the {plate}", "could you move the {obj} to the {plate}?"]}
DESCRIPTIONS = {"red cube": ["crimson block", "small red box", "red square block"],
                "blue cylinder": ["navy drum", "small blue can", "blue tube"],
                "pink plate": ["rose dish", "pink dish", "pinkish round plate"],
                "green plate": ["lime dish", "green dish", "greenish round plate"]}

XML = """<mujoco model="pickplace">
  <option timestep="{dt}" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="256" offheight="256"/></visual>
  <asset>
{textures}    <material name="plain"/>
  </asset>
  <default><geom friction="1.5 0.01 0.001" solref="0.01 1"/></default>
  <worldbody>
    <light name="key" pos="0.3 -0.3 1.2" dir="-0.25 0.25 -1" diffuse="0.7 0.7 0.7" ambient="0.3 0.3 0.3"/>
    <light name="fill" pos="-0.4 0.3 1.0" dir="0.4 -0.3 -1" diffuse="0 0 0" ambient="0 0 0"/>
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
CHECKERS = {4: (0.8, 2), 5: (0.6, 4)}  # background level: (dark square brightness, texrepeat)


def _scene_xml():
    """The MJCF: every body of every shift and level; confounders unused at reset are parked under the table."""
    tex = "".join(f'    <texture name="checker{lv}" type="2d" builtin="checker" rgb1="1 1 1" rgb2="{k} {k} {k}" '
                  f'width="64" height="64"/>\n    <material name="checker{lv}" texture="checker{lv}" '
                  f'texrepeat="{r} {r}"/>\n' for lv, (k, r) in CHECKERS.items())
    bodies = [f'<body name="{name}" pos="0 0 0.1"><freejoint/><geom type="{shape}" size="{size}" rgba="{rgba}" '
              f'mass="0.05"/></body>' for name, (shape, size, rgba) in OBJECTS.items()]
    bodies += [f'<body name="{name}"><geom type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_H}" '
               f'pos="0 0 {PLATE_HALF_H}" rgba="{rgba}"/></body>' for name, rgba in PLATES.items()]
    bodies += [f'<body name="confounder{i}" pos="0 0 -0.2"><freejoint/><geom type="{shape}" size="{size}" '
               f'rgba="{rgba}" mass="0.05"/></body>' for i, (shape, size, rgba) in enumerate(CONFOUNDERS)]
    return XML.format(dt=PHYSICS_DT, fovy=AGENTVIEW["fovy"], open_q=OPEN_Q, textures=tex,
                      bodies="".join(f"    {b}\n" for b in bodies))


def _draw(rng, nominal):
    """A shift magnitude: U(0.8, 1.2) x nominal with a random sign."""
    return rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.2) * nominal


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
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.near, self.far = (model.vis.map.znear * model.stat.extent, model.vis.map.zfar * model.stat.extent)

    def close(self):
        """Free the MuJoCo render context inside its own GL context (else a later context gets its textures)."""
        if getattr(self, "context", None) is not None:
            self.gl.make_current()
            self.context.free()
            self.context = None
            self.gl.free()

    def __del__(self, is_finalizing=sys.is_finalizing):                  # bound now: at exit sys may be None
        if not is_finalizing():                                          # EGL is gone at interpreter exit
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
        rgb, z = self._pass(data, cam_id, False)                         # z-buffer: 0 near, 1 far
        depth = (self.near / (1 - z.astype(np.float64) * (1 - self.near / self.far))).astype(np.float32)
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
    """Pick the object the instruction names, place it on the plate it names (one of TASKS[:tasks] per episode).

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
    reset -> (obs, info) with info["task"] = (object body, plate body); step -> (obs, reward, terminated,
    truncated, info). Success: the named object's centre lies within 0.04 m (xy) of the named plate's centre, its
    bottom within 0.01 m of the plate top, it moves slower than 0.05 m/s and no finger touches it; terminated =
    success, truncated after 120 steps, reward 1.0 on success. The last step's info["outcome"] is one of OUTCOMES,
    read from where the objects ended: success, wrong_plate (the object rests on another plate), wrong_object
    (another object rests on a plate), dropped (the object was lifted 2 cm, then let go elsewhere), timeout.

    Shifts (never in training) at a strength s in (0, 5], each named with its LIBERO-Plus counterpart; the integer
    strengths are the levels L = 1..5. A magnitude is a draw of U(0.8, 1.2) x s x its nominal value (CAMERA_SHIFT
    etc.) with a random sign (noise's without), so a camera, light or noise magnitude at s is s x the same
    episode's at strength 1.
    The discrete parts (layout's lures and mode, language's templates, background's kind and which surfaces are
    tinted) take a level k = floor(s), or floor(s) + 1 with probability s - floor(s), drawn first from the shift's
    stream only when s is fractional, so an integer s draws exactly its level's values; k = 0 is the training case
    (no lure, the training template, the plain table). A reset that would take the task object or plate out of
    the agentview (3-pixel margin) is drawn again, which trims the strongest camera and layout draws:
      camera      (camera viewpoints) the agentview orbits (azimuth, elevation), moves farther or nearer, pans and
                  changes its fov; the wrist camera never moves
      robot       (robot initial states) the gripper starts 0.03 (1 + s) m from home in a random direction
                  (training: within +-0.03 m per axis; so s -> 0 is still 0.03 m, not standard)
      language    (language variations) 1 paraphrase, 2 polite, 3 question, 4 irrelevant context, 5 descriptive
                  names of object and plate ("crimson block", "rose dish")
      light       (light conditions) the key light turned and tilted, its diffuse and ambient scaled and tinted; a
                  second, coloured light of 0.25 (s - 3) from s > 3
      background  (background textures) 1-2 table (and floor) tinted, 3 random colours none close to a task colour,
                  4-5 checkers of 0.2 and 0.1 m squares
      noise       (sensor noise, agentview only) one of Gaussian, motion or zoom blur, fog with depth, pixel noise
      layout      (layout) k confounders as lures in the object region, or the object (and half the time its
                  plate) moved 0.012 s m beyond its training region; both from k = 4
    Calibrated on validation seeds against the fine-tuned pi05 (results/README.md).
    """

    def __init__(self, shift="standard", strength=3, image_size=64, camera_jitter=False, tasks=1):
        if not (isinstance(tasks, int) and 1 <= tasks <= len(TASKS)):
            raise ValueError(f"tasks must be an integer in 1..{len(TASKS)} (the scene's TASKS), got {tasks!r}")
        self.size, self.camera_jitter, self.tasks = int(image_size), camera_jitter, TASKS[:tasks]
        self._configure(shift, strength)
        self.model = m = mujoco.MjModel.from_xml_string(_scene_xml())
        self.data = mujoco.MjData(m)
        self.renderer = RGBDRenderer(m, self.size)
        self.cam_ids = [m.camera(v).id for v in VIEWS]
        self.body = {n: m.body(n).id for n in [*OBJECTS, *PLATES]}
        self.fingers = {m.body("finger_l").id, m.body("finger_r").id}
        self.confounders = [m.body(f"confounder{i}").id for i in range(len(CONFOUNDERS))]
        shifted = ("light_dir", "light_diffuse", "light_ambient", "geom_rgba", "geom_matid")  # what shifts change
        self.defaults, self.corruption = {k: getattr(m, k).copy() for k in shifted}, None

    def _configure(self, shift, strength):
        if shift not in SHIFTS:
            raise ValueError(f"unknown shift {shift!r}; valid shifts: {', '.join(SHIFTS)}")
        if isinstance(strength, bool) or not (isinstance(strength, (int, float, np.integer, np.floating))
                                              and 0 < strength <= MAX_STRENGTH):
            raise ValueError(f"strength must be a number in (0, {MAX_STRENGTH}] (the levels are 1..{MAX_STRENGTH}), "
                             f"got {strength!r}")
        self.shift, self.strength = shift, strength

    def reset(self, seed=None, options=None):
        """options: {"shift": ..., "strength": ...} to change them for this and later episodes, {"task": i} to take
        TASKS[i] for this episode instead of the seed's draw; seed None: a random one."""
        options, seed = options or {}, seed if seed is not None else int(np.random.default_rng().integers(2**31))
        self._configure(options.get("shift", self.shift), options.get("strength", self.strength))
        # Four streams: the layout draws from rng, the shift from shift_rng, the training jitter and the task from
        # their own ([seed, 2] is collect's action noise), so a seed gives the same task and layout under every
        # shift and the conditions compare episode by episode.
        self.shift_rng, jitter_rng = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 3])
        task = options.get("task", np.random.default_rng([seed, 4]).integers(len(self.tasks)))
        if isinstance(task, bool) or not (isinstance(task, (int, np.integer)) and 0 <= task < len(self.tasks)):
            raise ValueError(f"task must be an integer in 0..{len(self.tasks) - 1} (this scene's tasks), got {task!r}")
        self.task = self.tasks[task]
        for _ in range(100):                                             # until the task is in view: the same
            self.rng = np.random.default_rng(seed)                       # layout draws, new shift draws
            self._sample(jitter_rng)
            if self._task_visible():
                break
        else:
            raise RuntimeError(f"no {self.shift} strength {self.strength} layout of seed {seed} keeps the task in view")
        mujoco.mj_step(self.model, self.data, nstep=10)                  # let objects settle on the table
        self.steps, self.phase, self.phase_steps, self.lifted = 0, "reach", 0, False
        info = {"success": False, "instruction": self.instruction, "task": self.task, "shift": self.shift,
                "strength": self.strength}
        return self._obs(), info

    def _sample(self, jitter_rng):
        m, d, rng, srng, strength = self.model, self.data, self.rng, self.shift_rng, self.strength
        level = int(np.floor(strength))                                  # of the discrete parts (class docstring)
        if self.shift in ("language", "background", "layout") and level != strength:  # those with discrete parts
            level += int(srng.random() < strength - level)
        mujoco.mj_resetData(m, d)
        for k, v in self.defaults.items():
            getattr(m, k)[:] = v
        self._agentview(jitter_rng, srng, strength)
        if self.shift == "light":
            self._light(srng, strength)
        if self.shift == "background":
            self._background(srng, strength, level)
        self.corruption = None
        if self.shift == "noise":                                        # (kind, strength, motion blur's angle)
            kind = str(srng.choice(list(NOISE_SHIFT)))
            self.corruption = kind, NOISE_SHIFT[kind] * strength * srng.uniform(0.8, 1.2), srng.uniform(0, np.pi)
        self._place_layout(level)
        home = GRIPPER_HOME + rng.uniform(-GRIPPER_JITTER, GRIPPER_JITTER, 3)
        if self.shift == "robot":
            direction = srng.normal(size=3)
            home = GRIPPER_HOME + ROBOT_SHIFT * (1 + strength) * direction / np.linalg.norm(direction)
        d.qpos[:3] = np.clip(home, [-0.3, -0.3, 0.06], [0.3, 0.3, 0.35])
        d.qpos[3:5] = OPEN_Q
        d.ctrl[:3], d.ctrl[3:5] = d.qpos[:3], OPEN_Q
        mujoco.mj_forward(m, d)
        template, names = TRAIN_TEMPLATE, self.task
        if self.shift == "language" and level > 0:
            template = srng.choice(LANGUAGE_TEMPLATES[level])
            names = [srng.choice(DESCRIPTIONS[n]) for n in self.task] if level == 5 else names
        self.instruction = template.format(obj=names[0], plate=names[1])

    def _agentview(self, jitter_rng, srng, strength):
        """Pose and fov of the agentview: nominal, jittered in training, moved by the camera shift."""
        m, cam, c = self.model, dict(AGENTVIEW), self.cam_ids[0]
        if self.camera_jitter:                                           # training only, see CAMERA_JITTER
            j = {k: jitter_rng.uniform(-v, v) for k, v in CAMERA_JITTER.items()}
            cam.update(azimuth=cam["azimuth"] + j["azimuth"], elevation=cam["elevation"] + j["elevation"],
                       distance=cam["distance"] * (1 + j["distance"]))
        if self.shift == "camera":
            s, pan = CAMERA_SHIFT, srng.uniform(0, 2 * np.pi)
            cam["azimuth"] += _draw(srng, s["azimuth"] * strength)
            cam["elevation"] += _draw(srng, s["elevation"] * strength)
            far, size = srng.random() < 0.5, abs(_draw(srng, strength))
            cam["distance"] *= 1 + s["farther"] * size if far else 1 - s["nearer"] * size
            r = abs(_draw(srng, s["pan"] * strength))
            cam["lookat"] = (r * np.cos(pan), r * np.sin(pan), 0.0)
            cam["fovy"] += _draw(srng, s["fovy"] * strength)
        m.cam_pos[c], m.cam_quat[c] = look_at(cam["azimuth"], cam["elevation"], cam["distance"], cam["lookat"])
        m.cam_fovy[c] = cam["fovy"]

    def _light(self, srng, strength):
        m, s = self.model, LIGHT_SHIFT
        az, el = np.radians(_draw(srng, s["azimuth"] * strength)), np.radians(_draw(srng, s["elevation"] * strength))
        x, y, z = m.light_dir[0]
        r, heading = np.hypot(x, y), np.arctan2(y, x) + az
        tilt = np.arctan2(-z, r) + el                                    # the light's angle below the horizon
        m.light_dir[0] = [np.cos(tilt) * np.cos(heading), np.cos(tilt) * np.sin(heading), -np.sin(tilt)]
        tint = 1 + s["tint"] * strength * srng.uniform(-1, 1, 3)
        m.light_diffuse[0] = np.clip(m.light_diffuse[0] * (1 + _draw(srng, s["diffuse"] * strength)) * tint, 0, 1)
        m.light_ambient[0] = np.clip(m.light_ambient[0] * (1 + _draw(srng, s["ambient"] * strength)), 0, 1)
        if strength > 3:                                                      # a second, coloured light
            m.light_diffuse[1] = s["fill"] * (strength - 3) * srng.uniform(0.5, 1.0, 3)

    def _background(self, srng, strength, level):
        m, table, floor = self.model, self.model.geom("table").id, self.model.geom("floor").id
        if level <= 2:                                                   # the table (level 1), the floor too, tinted
            tint = 0.2 * strength
            for g in (table, floor)[:level]:
                m.geom_rgba[g, :3] = np.clip(m.geom_rgba[g, :3] * srng.uniform(1 - tint, 1 + tint, 3), 0, 1)
            return
        dark = CHECKERS[level][0] if level in CHECKERS else 1.0          # the checker's darker squares
        scene = [np.array(c.split()[:3], float) for c in [*(o[2] for o in OBJECTS.values()), *PLATES.values()]]
        for g in (table, floor):
            for _ in range(1000):                                        # no colour that camouflages the task
                c = srng.uniform(0.1, 0.9, 3)
                if all(np.linalg.norm(k * c - o) > 0.3 for o in scene for k in (1.0, dark)):
                    break
            m.geom_rgba[g, :3] = c
        if level in CHECKERS:
            m.geom_matid[table] = m.material(f"checker{level}").id

    def _place_layout(self, level):
        """Objects and plates at random non-overlapping spots of their training regions; under the layout shift
        `level` lures join the object region and/or the task object (and plate) move beyond theirs."""
        rng, srng, strength, placed = self.rng, self.shift_rng, self.strength, []
        lures, displaced = 0, False
        if self.shift == "layout":
            mode = "both" if level >= 4 else srng.choice(["lures", "displaced"])
            lures, displaced = (level if mode != "displaced" else 0), mode != "lures"

        def sample(region, clearance, gen=rng):
            for _ in range(1000):
                p = np.array([gen.uniform(*region[0]), gen.uniform(*region[1])])
                if all(np.linalg.norm(p - q) > clearance + c for q, c in placed):
                    placed.append((p, clearance))
                    return p
            raise RuntimeError("could not place the layout without overlaps")

        regions = {name: PLATE_REGION for name in PLATES} | {name: OBJ_REGION for name in OBJECTS}
        if displaced:                                                    # beyond the training region by d
            d, (ox, oy), (px, py) = abs(_draw(srng, LAYOUT_SHIFT * strength)), OBJ_REGION, PLATE_REGION

            def band(edge, out):                                         # 1 cm wide, d beyond edge (out: +-1)
                return (edge + out * d, edge + out * (d + 0.01))[::out]
            sides = [(band(ox[0], -1), oy), (band(ox[1], 1), oy), (ox, band(oy[0], -1)), (ox, band(oy[1], 1))]
            regions[self.task[0]] = sides[srng.choice(4)]                # left, right, front, the gap to the plates
            if srng.random() < 0.5:                                      # the plate too, sideways
                regions[self.task[1]] = (band(px[1], 1) if srng.random() < 0.5 else band(px[0], -1), py)

        # The displaced first, into their narrow band; the others in a fixed order, whatever the task.
        for name in sorted(PLATES, key=lambda n: regions[n] is PLATE_REGION):
            self.model.body_pos[self.body[name]] = [*sample(regions[name], PLATE_RADIUS + 0.005), 0.0]
        for name in sorted(OBJECTS, key=lambda n: regions[n] is OBJ_REGION):
            self._set_free(self.body[name], sample(regions[name], 0.04), rng.uniform(-np.pi, np.pi))
        for i, b in enumerate(self.confounders):                         # lures draw from the shift's stream,
            if i < lures:                                                # so the layout stays the seed's
                self._set_free(b, sample(OBJ_REGION, 0.03, srng), srng.uniform(-np.pi, np.pi))
            else:                                                        # parked, out of every view
                self._set_free(b, (0.1 * i - 0.2, 0.0), 0.0, z=-0.35)

    def _set_free(self, body_id, xy, yaw, z=0.03):
        adr = self.model.jnt_qposadr[self.model.body_jntadr[body_id]]
        self.data.qpos[adr:adr + 7] = [*xy, z, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

    def _task_visible(self, margin=3):
        """The task object's centre and the plate's rim project inside the agentview image."""
        K, viewmat = self.cameras()
        obj, plate = (self.data.xpos[self.body[n]] for n in self.task)
        angle = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        pts = np.vstack([obj, plate + PLATE_RADIUS * np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1)])
        cam = pts @ viewmat[0, :3, :3].T + viewmat[0, :3, 3]
        uv = cam[:, :2] / cam[:, 2:] * K[0, [0, 1], [0, 1]] + K[0, :2, 2]
        return bool((cam[:, 2] > 0).all() and (uv >= margin).all() and (uv <= self.size - margin).all())

    def step(self, action, observe=True):
        """One control step. observe=False skips rendering (obs None): an env step's cost is mostly the render,
        and a policy that executes several actions of a chunk reads only the last observation."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 4 finite numbers (dx, dy, dz, grip), got shape {action.shape}: {action}")
        d = self.data
        target = d.qpos[:3] + np.clip(action[:3], -MAX_DELTA, MAX_DELTA)
        d.ctrl[:3] = np.clip(target, self.model.jnt_range[:3, 0], self.model.jnt_range[:3, 1])
        d.ctrl[3:5] = OPEN_Q * (1 - np.clip(action[3], -1, 1)) / 2
        mujoco.mj_step(self.model, d, nstep=round(1.0 / CONTROL_HZ / PHYSICS_DT))
        self.steps += 1
        self.lifted |= bool(d.xpos[self.body[self.task[0]], 2] - OBJ_HALF > 0.02)
        success = self.success()
        truncated = self.steps >= MAX_STEPS and not success
        info = {"success": success, **({"outcome": self.outcome()} if success or truncated else {})}
        return (self._obs() if observe else None), float(success), success, truncated, info

    def state(self):
        return np.array([*self.data.qpos[:3], self.data.qpos[3] + self.data.qpos[4]], dtype=np.float32)

    def _touching_fingers(self, body_id):
        """Whether a contact joins body_id and a finger."""
        pairs = ({int(self.model.geom_bodyid[c.geom1]), int(self.model.geom_bodyid[c.geom2])}
                 for c in self.data.contact[:self.data.ncon])
        return any(body_id in pair and pair & self.fingers for pair in pairs)

    def _rests_on(self, body_id, plate, tol=0.04):
        d = self.data
        xy_err = np.linalg.norm(d.xpos[body_id, :2] - d.xpos[self.body[plate], :2])
        low = d.xpos[body_id, 2] < 2 * PLATE_HALF_H + 0.04                # resting on the plate top, not held above
        return bool(xy_err < tol and low and np.linalg.norm(d.cvel[body_id, 3:]) < 0.05)

    def success(self):
        obj = self.body[self.task[0]]
        height_err = abs(self.data.xpos[obj, 2] - OBJ_HALF - 2 * PLATE_HALF_H)
        return self._rests_on(obj, self.task[1]) and height_err < 0.01 and not self._touching_fingers(obj)

    def outcome(self):
        """Where the objects ended (one of OUTCOMES)."""
        obj = self.body[self.task[0]]
        others = [self.body[o] for o in OBJECTS if o != self.task[0]] + self.confounders
        if self.success():
            return "success"
        if any(self._rests_on(obj, p, PLATE_RADIUS) for p in PLATES if p != self.task[1]):
            return "wrong_plate"
        if any(self._rests_on(b, p, PLATE_RADIUS) for b in others for p in PLATES):
            return "wrong_object"
        return "dropped" if self.lifted and not self._touching_fingers(obj) else "timeout"

    def cameras(self):
        """K (V,3,3) and viewmat (V,4,4) of both views at the current step."""
        mats = [camera_matrices(self.data.cam_xpos[c], self.data.cam_xmat[c], self.model.cam_fovy[c],
                                self.size, self.size) for c in self.cam_ids]
        return np.stack([k for k, _ in mats]), np.stack([v for _, v in mats])

    def render(self, segmentation=False):
        """RGB (V,H,W,3) uint8, depth (V,H,W) float32, valid (V,H,W) bool and optionally body ids (V,H,W) int16."""
        views = [self.renderer.render(self.data, cam, segmentation) for cam in self.cam_ids]
        rgb, depth, *geom = (np.stack(v) for v in zip(*views))          # geom: [] or [(V, H, W) ids, -1 none]
        valid = depth < 0.99 * self.renderer.far                         # nothing hit: the far clipping plane
        if self.corruption is not None:
            rgb[0] = corrupt(rgb[0], depth[0], *self.corruption, self.shift_rng)
        body = [np.where(g >= 0, self.model.geom_bodyid[np.maximum(g, 0)], -1).astype(np.int16) for g in geom]
        return rgb, depth, valid, *body

    def _obs(self, segmentation=False):
        rendered = self.render(segmentation)
        K, viewmat = self.cameras()
        obs = {"rgb": rendered[0], "depth": rendered[1], "valid": rendered[2], "K": K, "viewmat": viewmat,
               "state": self.state(), "instruction": self.instruction}
        if segmentation:
            obs["seg"] = rendered[3]
            obs["poses"] = np.concatenate([self.data.xpos, self.data.xquat], 1).astype(np.float32)  # (nbody, 7)
            obs["target"] = self.data.xpos[[self.body[n] for n in self.task]].astype(np.float32)  # (2, 3)
        return obs

    def expert_action(self):
        """Next expert action, from privileged state: reach above the object, descend, close, lift, carry, lower,
        release, retreat. A phase is (goal, grip, done): once done(goal) holds, the next takes over within the step.
        done is a function: close and release count phase_steps from their entry (0), so they never end on their first
        step. Release's grip None keeps the grip chosen this step (lower's, closed, as it is entered; then open)."""
        d = self.data
        tcp, gap = d.qpos[:3].copy(), d.qpos[3] + d.qpos[4]
        obj, plate = (d.xpos[self.body[n]].copy() for n in self.task)
        self.phase_steps += 1

        def near(goal, tol=0.006):
            return np.linalg.norm(goal - tcp) < tol
        phases = {"reach": (obj + [0, 0, 0.08], -1.0, lambda g: near(g, 0.01)),
                  "descend": (obj - [0, 0, 0.002], -1.0, near),
                  "close": (obj - [0, 0, 0.002], 1.0, lambda g: self.phase_steps >= 4),
                  "lift": (np.array([*tcp[:2], 0.12]), 1.0, lambda g: tcp[2] > 0.1),
                  "carry": (np.array([*plate[:2], 0.12]), 1.0, lambda g: near(g, 0.01)),
                  "lower": (plate + [0, 0, 2 * PLATE_HALF_H + OBJ_HALF + 0.006], 1.0, near),
                  "release": (tcp, None, lambda g: self.phase_steps >= 3),
                  "retreat": (np.array([*tcp[:2], 0.15]), -1.0, lambda g: False)}  # until the episode ends
        grasped = gap < 2 * OBJ_HALF + 0.004 and np.linalg.norm(obj - tcp) < 0.03
        if self.phase in ("lift", "carry", "lower") and not grasped and self.phase_steps > 3:
            self.phase = "reach"                                         # dropped it: start over
        names, grip = list(phases), -1.0
        while True:
            goal, phase_grip, done = phases[self.phase]
            grip = grip if phase_grip is None else phase_grip
            if not done(goal):
                return np.array([*np.clip(goal - tcp, -MAX_DELTA, MAX_DELTA), grip])
            self.phase = names[names.index(self.phase) + 1]
            if self.phase in ("close", "lift", "release"):
                self.phase_steps = 0


def corrupt(rgb, depth, kind, strength, angle, rng):
    """One view's sensor corruption (the noise shift): kind in NOISE_SHIFT at `strength`; angle: motion blur's."""
    import cv2
    img = rgb.astype(np.float32)
    if kind == "blur":                                                   # Gaussian blur, sigma in pixels
        img = cv2.GaussianBlur(img, (0, 0), strength)
    elif kind == "motion":                                               # a line kernel of 2 * strength + 1 px
        n = 2 * int(round(strength)) + 1
        kernel = np.zeros((n, n), np.float32)
        c, r = n // 2, n // 2 * np.array([np.cos(angle), np.sin(angle)])
        cv2.line(kernel, (int(c - r[0]), int(c - r[1])), (int(c + r[0]), int(c + r[1])), 1.0, 1)
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    elif kind == "zoom":                                                 # the mean of zooms up to 1 + strength
        h, w = img.shape[:2]
        zooms = [cv2.resize(img, None, fx=z, fy=z)[int((z - 1) * h / 2):, int((z - 1) * w / 2):][:h, :w]
                 for z in np.linspace(1, 1 + strength, 5)]
        img = np.mean(zooms, 0)
    elif kind == "fog":                                                  # toward grey, more with depth
        fog = np.clip(strength * depth / max(float(depth.max()), 1e-6), 0, 1)[..., None]
        img = img * (1 - fog) + 180.0 * fog
    else:                                                                # pixel noise, std in 0-255 units
        img = img + rng.normal(0, strength, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def collect(n_episodes, seed=0, out_dir="data/demos", image_size=64, action_noise=0.004, camera_jitter=True,
            tasks=1, verbose=True, shift="standard", strength=1):
    """Run the expert (executing its action plus Gaussian noise, storing the clean action, DART style) and cache
    one npz per successful episode (seeds seed, seed+1, ...) under out_dir; returns the episode files. The episode
    of seed s does TASKS[s % tasks], so 50 * tasks episodes give 50 demos a task, as in LIBERO; camera_jitter: see
    CAMERA_JITTER; shift, strength: the episodes' shift (evaluate.world_metrics); failed expert episodes are skipped.

    Per step t (T steps): rgb (T,V,H,W,3) uint8, depth (T,V,H,W) float32 m, valid (T,V,H,W) bool, seg (T,V,H,W)
    int16 body id (-1 none), K (T,V,3,3), viewmat (T,V,4,4), state (T,4), action (T,4), poses (T,nbody,7)
    world pos + quat wxyz of every body, target (T,2,3) world positions of the named object and plate (metres);
    instruction str.
    """
    os.makedirs(out_dir, exist_ok=True)
    env = PickPlaceEnv(shift, strength, image_size=image_size, camera_jitter=camera_jitter, tasks=tasks)
    files, failed, t0 = [], 0, time.time()
    fmt = f"{DEMO_FORMAT} camera_jitter={int(camera_jitter)} tasks={tasks}"
    fmt += f" {shift}={strength:g}" if shift != "standard" else ""
    for ep in range(n_episodes):
        path = os.path.join(out_dir, f"ep_{seed + ep:06d}.npz")
        if _demo_format(path) == fmt:                                    # None for a missing or broken file
            files.append(path)
            continue
        obs, _ = env.reset(seed=seed + ep, options={"task": (seed + ep) % tasks})
        obs = env._obs(segmentation=True)
        noise_rng = np.random.default_rng([seed + ep, 2])                # per episode: caching never shifts it
        steps, done = [], False
        while not done:
            action = env.expert_action()
            steps.append({**obs, "action": action.astype(np.float32)})
            _, _, terminated, truncated, info = env.step(action + np.r_[noise_rng.normal(0, action_noise, 3), 0.0])
            obs = env._obs(segmentation=True)
            done = terminated or truncated
        if not info["success"]:
            failed += 1
            continue
        steps.append({**obs, "action": np.array([0, 0, 0, -1], np.float32)})  # resting frame: hold, open
        arrays = {k: np.stack([s[k] for s in steps]) for k in steps[0] if k != "instruction"}
        tmp = path + ".tmp.npz"
        np.savez(tmp, instruction=obs["instruction"], format=fmt, **arrays)
        os.replace(tmp, path)                                            # an interrupted run leaves no half file
        files.append(path)
        if verbose and ((ep + 1) % 20 == 0 or ep + 1 == n_episodes):
            rate = (ep + 1) / (time.time() - t0)
            print(f"collect: {ep + 1}/{n_episodes} episodes, {failed} expert failures skipped, "
                  f"{rate:.1f} ep/s, eta {(n_episodes - ep - 1) / rate:.0f} s", flush=True)
    return files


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
