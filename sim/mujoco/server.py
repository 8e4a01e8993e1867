"""MuJoCo peg-in-hole simulator for tacfilm, driven over stdin/stdout.

The Rust side (src/io/mujoco.rs) starts this process and speaks a line protocol: one JSON
request per line on stdin; one JSON reply per line on stdout, followed by the raw bytes of the
blobs it lists (`"blobs": [n0, n1, ...]`, RGB8 images row-major). Diagnostics go to stderr.

Requests:
  {"cmd": "reset", "scene": "round-1mm", "seed": 3}      new episode (base pose from the seed;
                                                         "jitter_mm": F narrows its offset);
                                                         blobs: the DIGIT's bare-gel background,
                                                         then its frame of the settled grasp
  {"cmd": "step", "target": [16 floats], "dt": 0.1}      track the Cartesian target for dt s;
                                                         returns the DIGIT frames due meanwhile
  {"cmd": "render", "camera": "third_person", "width": 224, "height": 224}
  {"cmd": "outcome"}                                     inserted to depth? touched the top?
  {"cmd": "quit"}

Scene: the FR3 model (its collision meshes) with a peg held in a compliant grasp between the
fingers (six stiff joints: touch at the base shifts and tilts it in the grasp, as a gel grasp
does), and a base with a hole built from boxes (exact box/box and box/cylinder collisions; no
convex hull closes the hole). The arm is driven by a Cartesian impedance controller on its
seven joints, computed every physics step (1 kHz).
"""

import argparse
import json
import math
import os
import sys
import time
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

TIMESTEP = 0.001
TABLE_Z = 0.03          # table surface (m, base frame of the arm)
BASE_H = 0.06           # height of the base block
BASE_HALF = 0.05        # half-size of the base block's footprint
BASE_XY = (0.50, 0.0)   # nominal position of the hole
BASE_JITTER_M = 0.005   # ± per axis
BASE_JITTER_RAD = math.radians(4.0)
PEG_HALF = 0.010        # peg radius (round) or half-side (square)
PEG_LEN = 0.056         # peg length; its top edge is 6 mm above the pad centre
PEG_TOP = -0.006        # peg top in the grasp frame (z towards the tip)
GOAL_DEPTH = 0.020      # inserted: peg tip this far below the base top, inside the hole
SQUEEZE = 0.0006        # how far the grasped peg presses into the undeformed gel
DIGIT_W, DIGIT_H = 320, 240
DIGIT_FPS = 60.0
DIGIT_DIST = 0.025      # DIGIT camera behind the gel surface
DIGIT_VIEW_H = 0.019    # gel height the DIGIT image spans
START_TCP = (0.50, 0.0, 0.20)
HOME_Q = [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]

CLEARANCES = {"2mm": 0.002, "1mm": 0.001, "0.5mm": 0.0005}
SHAPES = ("round", "square")


def parse_scene(name):
    try:
        shape, clr = name.split("-", 1)
        if shape in SHAPES and clr in CLEARANCES:
            return shape, CLEARANCES[clr]
    except ValueError:
        pass
    tasks = ", ".join(f"{s}-{c}" for s in SHAPES for c in CLEARANCES)
    raise ValueError(f"unknown scene {name!r}: expected one of {tasks}")


def lookat_xyaxes(pos, target, up):
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return " ".join(f"{v:.6f}" for v in (*r, *u))


def fmt(v):
    return " ".join(f"{x:.6g}" for x in v)


def quat_rotate(q, v):
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(v, float)


def build_xml(fr3_path, shape, clearance):
    """The scene's MJCF: the shared FR3 model edited in memory (the shared file is not touched)."""
    tree = ET.parse(fr3_path)
    root = tree.getroot()
    mesh_dir = os.path.join(os.path.dirname(os.path.abspath(fr3_path)), "meshes")
    root.find("compiler").set("meshdir", mesh_dir + "/")
    root.set("model", f"fr3-peg-{shape}")
    ET.SubElement(root, "option", timestep=str(TIMESTEP), integrator="implicitfast",
                  cone="elliptic", impratio="2")
    flags = root.find("option")
    ET.SubElement(flags, "flag", multiccd="enable", warmstart="enable")
    vis = ET.SubElement(root, "visual")
    ET.SubElement(vis, "global", offwidth="640", offheight="480")
    ET.SubElement(vis, "quality", shadowsize="0")
    ET.SubElement(vis, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5")
    ET.SubElement(vis, "map", znear="0.005", zfar="5")
    asset = root.find("asset")
    for name, rgba in [("arm", "0.92 0.92 0.9 1"), ("peg", "0.85 0.45 0.15 1"),
                       ("base", "0.2 0.35 0.6 1"), ("table", "0.55 0.5 0.42 1"),
                       ("finger", "0.25 0.25 0.25 1")]:
        ET.SubElement(asset, "material", name=name, rgba=rgba, specular="0.2")
    # Arm geoms are drawn but collide with nothing: the task's contacts are the peg's.
    for g in root.iter("geom"):
        g.set("material", "arm")
        g.set("contype", "0")
        g.set("conaffinity", "0")
    world = root.find("worldbody")
    for b in root.iter("body"):
        for j in b.findall("joint"):
            if j.get("name", "").startswith("fr3_finger_joint"):
                # Fingers stand where they hold the peg: no joint, the body moved along the
                # finger axis instead.
                b.remove(j)
                q = [float(x) for x in b.get("quat").split()]
                pos = np.array([float(x) for x in b.get("pos").split()])
                b.set("pos", fmt(pos + quat_rotate(q, [0, PEG_HALF - SQUEEZE, 0])))
                for g in b.findall("geom"):
                    g.set("material", "finger")
        # The arm's joint friction is the arm's own controller's to compensate (as a Franka's
        # does): without that here, 0.2 Nm of dry friction per joint leaves the impedance
        # controller's tcp tilted by milliradians, which decides where a flat peg lands.
        for j in b.findall("joint"):
            if j.get("name", "").startswith("fr3_joint"):
                j.set("damping", "0.5")
                j.set("frictionloss", "0")
    link7 = next(b for b in root.iter("body") if b.get("name") == "fr3_link7")
    # The grasp frame: the hand's orientation, at the centre of the finger pads.
    grasp = ET.SubElement(link7, "body", name="grasp", pos="0 0 0.2107",
                          quat="0.92388 0 0 -0.382683")
    tip_z = PEG_TOP + PEG_LEN
    ET.SubElement(grasp, "site", name="tcp", pos=f"0 0 {tip_z}", size="0.003",
                  rgba="0 1 0 0")
    # The DIGIT on the +y finger, looking at the peg along -y; image up towards the hand.
    ET.SubElement(grasp, "camera", name="digit", pos=f"0 {PEG_HALF - SQUEEZE + DIGIT_DIST} 0",
                  xyaxes="1 0 0 0 0 -1",
                  fovy=f"{math.degrees(2 * math.atan(DIGIT_VIEW_H / 2 / DIGIT_DIST)):.4f}")
    # The wrist camera: on the hand, beside the fingers, looking past the peg tip.
    wpos = np.array([0.07, 0.0, -0.09])
    ET.SubElement(grasp, "camera", name="wrist", pos=fmt(wpos), fovy="70",
                  xyaxes=lookat_xyaxes(wpos, [0.0, 0.0, 0.10], np.array([0.0, 0.0, -1.0])))
    peg = ET.SubElement(grasp, "body", name="peg")
    ET.SubElement(peg, "inertial", pos=f"0 0 {PEG_TOP + PEG_LEN / 2}", mass="0.05",
                  diaginertia="2e-5 2e-5 3e-6")
    # The grasp's compliance: a gel grasp gives a little in every direction. Rotations from
    # the gel's shear (G ~ 50 kPa, 2.5 mm thick, two 15 mm pads 20 mm apart): about the pads'
    # normal (y) each pad twists in shear, G·J/h ~ 0.17 N·m/rad, so ~0.3 for the grasp; about
    # x the pads compress against each other, ~3 N·m/rad. A 3 N press 5 mm off the peg's axis
    # then turns it by a few degrees in the grasp, which the DIGIT sees as its imprint turning:
    # the side of the contact, what the expert's correction reads from the wrench.
    for axis, kind, stiff, damp in [("1 0 0", "slide", 4000, 8), ("0 1 0", "slide", 4000, 8),
                                    ("0 0 1", "slide", 4000, 8), ("1 0 0", "hinge", 3.0, 0.04),
                                    ("0 1 0", "hinge", 0.3, 0.01), ("0 0 1", "hinge", 20, 0.05)]:
        n = f"peg_{kind}_{axis.replace(' ', '')}"
        ET.SubElement(peg, "joint", name=n, type=kind, axis=axis, stiffness=str(stiff),
                      damping=str(damp), armature="2e-4" if kind == "hinge" else "0.02")
    peg_geom = dict(name="peg", material="peg", contype="2", conaffinity="2", group="2",
                    condim="3", friction="0.3 0.005 0.0001", solref="0.004 1",
                    solimp="0.95 0.99 0.0005", pos=f"0 0 {PEG_TOP + PEG_LEN / 2}")
    if shape == "round":
        # The cylinder's side meets the hole's walls; its flat end is carried by small spheres
        # on rings over the end face (a cylinder's face on a box gives the convex collider's
        # one deepest point, not the pressure over the face), 0.3 mm proud of the face.
        rs, proud = 0.0008, 0.0003
        body = dict(peg_geom)
        body["pos"] = f"0 0 {PEG_TOP + (PEG_LEN - proud) / 2}"
        ET.SubElement(peg, "geom", type="cylinder", size=f"{PEG_HALF} {(PEG_LEN - proud) / 2}",
                      **body)
        zc = PEG_TOP + PEG_LEN - rs
        pts = [(0.0, 0.0)]
        for ring_r, n in [(PEG_HALF - rs, 24), ((PEG_HALF - rs) * 0.55, 12)]:
            pts += [(ring_r * math.cos(2 * math.pi * k / n), ring_r * math.sin(2 * math.pi * k / n))
                    for k in range(n)]
        for k, (x, y) in enumerate(pts):
            g = dict(peg_geom)
            g["name"] = f"peg_end{k}"
            g["pos"] = fmt([x, y, zc])
            ET.SubElement(peg, "geom", type="sphere", size=str(rs), **g)
    else:
        ET.SubElement(peg, "geom", type="box", size=f"{PEG_HALF} {PEG_HALF} {PEG_LEN / 2}",
                      **peg_geom)

    # Table and lights.
    ET.SubElement(world, "light", pos="0.9 0.6 1.4", dir="-0.4 -0.4 -1", directional="true",
                  diffuse="0.5 0.5 0.5")
    ET.SubElement(world, "geom", name="table", type="box", material="table",
                  pos=f"0.5 0 {TABLE_Z - 0.02}", size="0.45 0.6 0.02", contype="2",
                  conaffinity="2", group="0")
    # The base: a mocap body (fixed in space, placed per episode) of boxes around the hole.
    base = ET.SubElement(world, "body", name="base", mocap="true",
                         pos=f"{BASE_XY[0]} {BASE_XY[1]} {TABLE_Z}")
    hole = PEG_HALF + clearance / 2
    box = dict(type="box", material="base", contype="2", conaffinity="2", group="1",
               condim="3", friction="0.3 0.005 0.0001", solref="0.004 1",
               solimp="0.95 0.99 0.0005")
    hz = BASE_H / 2
    if shape == "round":
        # A 32-gon of boxes, each inner face tangent to the hole's circle at radius `hole`;
        # each box is wide enough to meet its neighbours at the outer radius.
        n, t = 32, 0.012
        w = 2 * (hole + t) * math.tan(math.pi / n)
        for i in range(n):
            a = 2 * math.pi * i / n
            c = hole + t / 2
            ET.SubElement(base, "geom", name=f"ring{i}", pos=fmt([c * math.cos(a), c * math.sin(a), hz]),
                          euler=f"0 0 {a:.6f}", size=fmt([t / 2, w / 2, hz]), **box)
        inner = hole + t * 0.9
    else:
        inner = hole
    # Four slabs fill the block out to its square footprint around the inner part.
    o = BASE_HALF
    for i, (px, py, sx, sy) in enumerate([
        ((o + inner) / 2, 0, (o - inner) / 2, o),
        (-(o + inner) / 2, 0, (o - inner) / 2, o),
        (0, (o + inner) / 2, inner, (o - inner) / 2),
        (0, -(o + inner) / 2, inner, (o - inner) / 2),
    ]):
        ET.SubElement(base, "geom", name=f"slab{i}", pos=fmt([px, py, hz]),
                      size=fmt([sx, sy, hz]), **box)
    ET.SubElement(base, "site", name="hole_top", pos=f"0 0 {BASE_H}", size="0.002",
                  rgba="1 0 0 0")
    ET.SubElement(world, "camera", name="third_person", pos="1.05 0.42 0.42", fovy="30",
                  xyaxes=lookat_xyaxes([1.05, 0.42, 0.42], [0.5, 0.0, 0.11],
                                       np.array([0.0, 0.0, 1.0])))
    act = ET.SubElement(root, "actuator")
    for b in root.iter("body"):
        for j in b.findall("joint"):
            name = j.get("name", "")
            if name.startswith("fr3_joint"):
                lim = j.get("actuatorfrcrange").split()[1]
                ET.SubElement(act, "motor", name=f"act_{name}", joint=name,
                              ctrlrange=f"-{lim} {lim}")
    return ET.tostring(root, encoding="unicode")


# The simulated DIGIT's optics and gel, set so that its numbers stay on what has been measured
# on real DIGITs (Taxim, Si & Yuan 2022: the brightness change per surface slope; DIGIT's
# own sensor noise) and checked by `--check-digit` (the table in sim/mujoco/README.md).
DIGIT_SHADE_K = 84.0        # brightness per unit of shading (after the response below)
DIGIT_SHADE_GAMMA = 0.87    # the camera's compressive response to the LEDs' shading
DIGIT_SPREAD_MM = (0.3, 0.6, 1.2, 2.0)   # the gel's spread of a press: Gaussian σ (mm)
DIGIT_MEMBRANE = 150.0      # darkening per metre of press (the membrane thins over contact)
DIGIT_NOISE = 3.0           # per-pixel sensor noise, σ in 1/255
DIGIT_GAIN = 0.05           # ± per-episode gain (LEDs, exposure)
# Taxim's measured mean brightness change of a real DIGIT per surface slope (per channel).
TAXIM_SLOPE_TABLE = {2.0: (4.0, 4.0), 10.0: (15.0, 15.0), 20.0: (26.0, 29.0)}


class Digit:
    """A DIGIT from a depth render inside the finger pad: where the peg's surface is nearer
    than the undeformed gel it presses the gel in; the gel spreads the press around the
    contact (a sum of Gaussians, the contact itself kept sharp, as Taxim's deformation model
    does); the pressed gel's normals are shaded by three coloured lights (as the DIGIT's LEDs
    light the gel) over the no-contact background, with the sensor's gain and noise."""

    def __init__(self, model):
        # Depth and shading at half resolution, the image doubled at the end.
        self.rw, self.rh = DIGIT_W // 2, DIGIT_H // 2
        self.renderer = mujoco.Renderer(model, self.rh, self.rw)
        self.renderer.enable_depth_rendering()
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[:] = 0
        self.opt.geomgroup[2] = 1          # the peg only
        self.cam = model.camera("digit").id
        ys, xs = np.mgrid[0:self.rh, 0:self.rw].astype(np.float32)
        cx, cy = (xs - self.rw / 2) / self.rw, (ys - self.rh / 2) / self.rh
        vign = 1.0 - 0.6 * (cx ** 2 + cy ** 2)
        bg = np.stack([
            (120 + 40 * cx) * vign + 20,
            (135 - 30 * cy) * vign + 15,
            (150 + 25 * cy - 20 * cx) * vign + 10,
        ], axis=-1)
        self.bg_f = np.clip(bg, 0, 255).astype(np.uint8).astype(np.float32)
        # Light directions (gel plane x right, y down, z out of the gel) and colours.
        self.lights = [
            (np.array([0.0, -1.0, 0.6]), np.array([1.0, 0.2, 0.1])),
            (np.array([-0.87, 0.5, 0.6]), np.array([0.1, 1.0, 0.2])),
            (np.array([0.87, 0.5, 0.6]), np.array([0.15, 0.2, 1.0])),
        ]
        self.px_m = DIGIT_VIEW_H / self.rh           # metres per pixel of the half-size map
        self.spread = self.spread_kernel()
        self.start_episode(None)

    def start_episode(self, seed):
        """The episode's gain and noise stream (None: unit gain, no noise)."""
        if seed is None:
            self.gain, self.noise = 1.0, None
        else:
            rng = np.random.default_rng([seed, 0xD1617])
            self.gain = float(1.0 + rng.uniform(-DIGIT_GAIN, DIGIT_GAIN))
            self.noise = rng
        # The bare gel, as a background taken on purpose is: nothing touching it, averaged
        # over frames (so without the per-frame noise), at this sensor's gain.
        self.background = self.double(np.clip(self.bg_f * self.gain, 0, 255).astype(np.uint8))

    def spread_kernel(self):
        """The gel's spread of a press, in the frequency domain of the padded map: the mean of
        Gaussians of σ DIGIT_SPREAD_MM (one FFT convolution a frame, whatever the σ)."""
        self.pad = int(math.ceil(3 * max(DIGIT_SPREAD_MM) * 1e-3 / self.px_m))
        ph, pw = self.rh + 2 * self.pad, self.rw + 2 * self.pad
        fy = np.fft.fftfreq(ph)[:, None]
        fx = np.fft.rfftfreq(pw)[None, :]
        k = np.zeros((ph, pw // 2 + 1))
        for s_mm in DIGIT_SPREAD_MM:
            s = s_mm * 1e-3 / self.px_m
            k += np.exp(-2 * (math.pi * s) ** 2 * (fx ** 2 + fy ** 2))
        return k / len(DIGIT_SPREAD_MM)

    def spread_press(self, pen):
        p = np.pad(pen, self.pad, mode="edge")
        b = np.fft.irfft2(np.fft.rfft2(p) * self.spread, s=p.shape)
        b = b[self.pad:self.pad + self.rh, self.pad:self.pad + self.rw]
        # The contact region stays sharp: where the peg presses, the gel is where the peg is.
        return np.maximum(pen, b.astype(np.float32))

    @staticmethod
    def double(img):
        return np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)

    def depth_map(self, data):
        self.renderer.update_scene(data, camera=self.cam, scene_option=self.opt)
        return self.renderer.render()

    def shade(self, pen):
        """The gel's image (half size, float, before gain and noise) for a press map (m)."""
        h = pen / self.px_m                          # height in pixels
        gy, gx = np.gradient(h)
        n = np.stack([-gx, -gy, np.ones_like(h)], axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        out = self.bg_f.copy()
        for d, col in self.lights:
            d = d / np.linalg.norm(d)
            s = (n @ d) - d[2]                       # zero on the flat gel
            s = np.sign(s) * np.abs(s) ** DIGIT_SHADE_GAMMA
            out += DIGIT_SHADE_K * s[..., None] * col
        out *= (1.0 - DIGIT_MEMBRANE * pen)[..., None]
        return out

    def frame(self, data, noise=True):
        depth = self.depth_map(data)
        pen = np.clip(DIGIT_DIST - depth, 0.0, 0.003).astype(np.float32)   # metres into the gel
        out = self.shade(self.spread_press(pen)) * self.gain
        out = self.double(out)
        if noise and self.noise is not None:
            out = out + self.noise.normal(0.0, DIGIT_NOISE, out.shape)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    def slope_response(self, deg):
        """The largest per-channel brightness change a plane tilted by `deg` gives, over
        azimuths (no spread, gain 1, no noise): what Taxim's table measures."""
        best = 0.0
        for az in np.linspace(0, 2 * math.pi, 24, endpoint=False):
            ys, xs = np.mgrid[0:self.rh, 0:self.rw].astype(np.float32)
            t = math.tan(math.radians(deg)) * self.px_m
            pen = t * (math.cos(az) * (xs - self.rw / 2) + math.sin(az) * (ys - self.rh / 2))
            d = self.shade(pen.astype(np.float32)) - self.bg_f
            c = d[self.rh // 2 - 5:self.rh // 2 + 5, self.rw // 2 - 5:self.rw // 2 + 5]
            best = max(best, float(np.abs(c).mean(axis=(0, 1)).max()))
        return best


class Sim:
    def __init__(self, fr3, scene):
        self.shape, self.clearance = parse_scene(scene)
        self.scene = scene
        xml = build_xml(fr3, self.shape, self.clearance)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_j = [m.joint(f"fr3_joint{i}").id for i in range(1, 8)]
        self.arm_q = [m.jnt_qposadr[j] for j in self.arm_j]
        self.arm_v = [m.jnt_dofadr[j] for j in self.arm_j]
        self.tcp = m.site("tcp").id
        self.peg_geom = m.geom("peg").id
        self.peg_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("peg").id}
        self.peg_body = m.body("peg").id
        self.base_body = m.body("base").id
        self.base_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self.base_body}
        self.table_geom = m.geom("table").id
        self.ctrl_lim = m.actuator_ctrlrange[:, 1].copy()
        self.digit = Digit(m)
        self.cams = {}
        self.jacp = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))
        self.kp = np.array([1500.0, 1500.0, 1500.0, 150.0, 150.0, 150.0])
        self.kd = 2.0 * np.sqrt(self.kp * np.array([3.0, 3.0, 3.0, 0.05, 0.05, 0.05]))
        self.q_null = np.array(HOME_Q)
        self.target = None
        self.next_digit = 0.0
        self.digit_seq = 0
        self.touched_top = False
        self.max_force = 0.0

    # -- kinematics -------------------------------------------------------------------------
    def tcp_pose(self):
        d = self.data
        return d.site_xpos[self.tcp].copy(), d.site_xmat[self.tcp].reshape(3, 3).copy()

    def ik(self, pos, rot, iters=300):
        """Joint angles putting the tcp at (pos, rot), by damped least squares on the model's
        kinematics (used to place the arm at the start of an episode)."""
        m, d = self.model, self.data
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p, r = self.tcp_pose()
            e = np.concatenate([pos - p, rot_err(rot, r)])
            if np.linalg.norm(e) < 1e-9:
                break
            mujoco.mj_jacSite(m, d, self.jacp, self.jacr, self.tcp)
            jac = np.vstack([self.jacp, self.jacr])[:, self.arm_v]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), e)
            for i, a in enumerate(self.arm_q):
                d.qpos[a] += dq[i]

    # -- episodes ---------------------------------------------------------------------------
    def reset(self, seed, jitter_m=BASE_JITTER_M, inhand_m=0.0, inhand_rad=0.0):
        m, d = self.model, self.data
        rng = np.random.default_rng(seed)
        # The same draw at any jitter (uniform is linear in its bounds): a narrower jitter
        # moves each seed's base towards the nominal pose along the same direction.
        dx, dy = rng.uniform(-jitter_m, jitter_m, 2)
        yaw = rng.uniform(-BASE_JITTER_RAD, BASE_JITTER_RAD)
        # The peg's pose in the grasp, from its own stream of the seed (so the base's draw is
        # the same with or without it): offsets along the fingers' plane (grasp x) and the
        # approach axis (grasp z), a rotation about the pads' normal (grasp y). The joints'
        # springs hold the peg about this pose; the grasp then settles under gravity below.
        hand = np.random.default_rng([seed, 0x1A4D])
        ih_x, ih_z = hand.uniform(-1.0, 1.0, 2) * inhand_m
        ih_rot = hand.uniform(-1.0, 1.0) * inhand_rad
        m.body_pos[self.peg_body] = [ih_x, 0.0, ih_z]
        m.body_quat[self.peg_body] = [math.cos(ih_rot / 2), 0.0, math.sin(ih_rot / 2), 0.0]
        self.inhand = (float(ih_x), float(ih_z), float(ih_rot))
        # Per episode, the sensor's own gain (LED and camera exposure vary between sensors and
        # sessions) and its noise stream.
        self.digit.start_episode(seed)
        mujoco.mj_resetData(m, d)
        self.base_pos = np.array([BASE_XY[0] + dx, BASE_XY[1] + dy, TABLE_Z])
        self.base_yaw = yaw
        d.mocap_pos[0] = self.base_pos
        d.mocap_quat[0] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        for i, a in enumerate(self.arm_q):
            d.qpos[a] = HOME_Q[i]
        rot = np.diag([1.0, -1.0, -1.0])
        self.ik(np.array(START_TCP), rot)
        self.q_null = np.array([d.qpos[a] for a in self.arm_q])
        mujoco.mj_forward(m, d)
        p, r = self.tcp_pose()
        self.target = (p, r)
        self.next_digit = 0.0
        self.touched_top = False
        self.max_force = 0.0
        self.inserted_at = None
        # Let the grasp settle under gravity with the controller holding the arm.
        for _ in range(200):
            self.physics_step()
        d.time = 0.0
        # The settled grasp's frame: what a DIGIT's background is when it is taken at start
        # with the peg already in hand (the named ablation `--tactile mujoco:grasp`: the held
        # peg's imprint, which is where the peg sits in the hand, is subtracted away).
        self.grasp_background = self.digit.frame(d, noise=False)
        # Where the peg's tip ended up relative to the tcp after settling: the in-hand pose
        # error the policy must correct (tcp frame, and the base frame at the start pose).
        p, r = self.tcp_pose()
        tip_base = self.peg_tip() - p
        tip_tcp = r.T @ tip_base
        return {
            "hole": [*self.base_pos[:2].tolist(), TABLE_Z + BASE_H],
            "yaw": yaw,
            "shape": self.shape,
            "clearance": self.clearance,
            "peg_half": PEG_HALF,
            "goal_depth": GOAL_DEPTH,
            "start": list(START_TCP),
            "jitter_m": jitter_m,
            "inhand": {
                "x_mm": ih_x * 1e3,
                "z_mm": ih_z * 1e3,
                "rot_deg": math.degrees(ih_rot),
                "range_mm": inhand_m * 1e3,
                "range_deg": math.degrees(inhand_rad),
                "tip_tcp_mm": (tip_tcp * 1e3).tolist(),
                "tip_base_mm": (tip_base * 1e3).tolist(),
            },
            "digit_gain": self.digit.gain,
        }

    def physics_step(self):
        m, d = self.model, self.data
        p, r = self.tcp_pose()
        mujoco.mj_jacSite(m, d, self.jacp, self.jacr, self.tcp)
        jac = np.vstack([self.jacp, self.jacr])[:, self.arm_v]
        dq = d.qvel[self.arm_v]
        v = jac @ dq
        tp, tr = self.target
        e = np.concatenate([tp - p, rot_err(tr, r)])
        f = self.kp * e - self.kd * v
        tau = jac.T @ f
        # Null space: stay near the start posture, without disturbing the tcp.
        q = d.qpos[self.arm_q]
        tau_null = 5.0 * (self.q_null - q) - 1.0 * dq
        # (I - Jᵀ J⁺ᵀ) τ₀ with J⁺ = Jᵀ (J Jᵀ + λI)⁻¹: the posture torque less its tcp part.
        tau += tau_null - jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), jac @ tau_null)
        tau += d.qfrc_bias[self.arm_v]
        d.ctrl[:] = np.clip(tau, -self.ctrl_lim, self.ctrl_lim)
        mujoco.mj_step(m, d)
        self.track_contacts()

    def contact_wrench(self):
        """The task's contact forces on the peg (from the base and table) as a wrench about
        the tcp, in the base frame: what a Franka's O_F_ext_hat_K estimates."""
        m, d = self.model, self.data
        f6 = np.zeros(6)
        tcp = d.site_xpos[self.tcp]
        c6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 not in self.peg_geoms and c.geom2 not in self.peg_geoms:
                continue
            mujoco.mj_contactForce(m, d, i, c6)
            frame = c.frame.reshape(3, 3)
            fw = frame.T @ c6[:3]                 # force on geom2 from geom1, world frame
            if c.geom1 in self.peg_geoms:
                fw = -fw
            f6[:3] += fw
            f6[3:] += np.cross(c.pos - tcp, fw)
        return f6

    def track_contacts(self):
        d = self.data
        tip_z = self.peg_tip()[2]
        top = TABLE_Z + BASE_H
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 not in self.peg_geoms and c.geom2 not in self.peg_geoms:
                continue
            other = c.geom2 if c.geom1 in self.peg_geoms else c.geom1
            # A press on the base's top face (normal near vertical) before the tip is in.
            if other in self.base_geoms and abs(c.frame[2]) > 0.8 and tip_z > top - 0.002:
                self.touched_top = True

    def peg_tip(self):
        d = self.data
        rot = d.xmat[self.peg_body].reshape(3, 3)
        return d.xpos[self.peg_body] + rot @ np.array([0.0, 0.0, PEG_TOP + PEG_LEN])

    def inserted(self):
        tip = self.peg_tip()
        top = TABLE_Z + BASE_H
        lateral = np.linalg.norm(tip[:2] - self.base_pos[:2])
        return bool(tip[2] < top - GOAL_DEPTH and lateral < PEG_HALF + self.clearance + 0.002)

    def state(self):
        d = self.data
        p, r = self.tcp_pose()
        pose = np.eye(4)
        pose[:3, :3] = r
        pose[:3, 3] = p
        w = self.contact_wrench()
        self.max_force = max(self.max_force, float(np.linalg.norm(w[:3])))
        if self.inserted_at is None and self.inserted():
            self.inserted_at = float(d.time)
        return {
            "t": float(d.time),
            "q": d.qpos[self.arm_q].tolist(),
            "dq": d.qvel[self.arm_v].tolist(),
            "pose": pose.T.reshape(-1).tolist(),      # column-major, as libfranka's O_T_EE
            "wrench": w.tolist(),
            "gripper_width": 2 * (PEG_HALF - SQUEEZE),
            "tip": self.peg_tip().tolist(),
        }

    def step(self, target, dt):
        t = np.array(target, float).reshape(4, 4).T
        self.target = (t[:3, 3].copy(), t[:3, :3].copy())
        n = int(round(dt / TIMESTEP))
        frames = []
        render_ms = 0.0
        t0 = time.perf_counter()
        for _ in range(n):
            self.physics_step()
            if self.data.time + 1e-9 >= self.next_digit:
                r0 = time.perf_counter()
                frames.append((float(self.data.time), self.digit.frame(self.data)))
                render_ms += (time.perf_counter() - r0) * 1e3
                self.next_digit += 1.0 / DIGIT_FPS
        step_ms = (time.perf_counter() - t0) * 1e3 - render_ms
        return frames, step_ms, render_ms

    def render(self, cam, w, h):
        key = (w, h)
        if key not in self.cams:
            self.cams[key] = mujoco.Renderer(self.model, h, w)
        r = self.cams[key]
        r.update_scene(self.data, camera=cam)
        return r.render()

    def close(self):
        for r in self.cams.values():
            r.close()
        self.digit.renderer.close()


def rot_err(want, have):
    """Rotation vector (world frame) taking `have` to `want`."""
    r = want @ have.T
    ang = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if ang < 1e-9:
        return 0.5 * v
    return v * (ang / (2 * math.sin(ang)))


def check_digit(fr3, scene, seeds=8, inhand_mm=3.0, inhand_deg=5.0):
    """The simulated DIGIT against what is known of real ones: Taxim's brightness per slope,
    the grasp imprint's density against the bare gel, the noise, and how far the imprint
    moves with the peg's pose in the hand. Prints JSON."""
    sim = Sim(fr3, scene)
    dg = sim.digit
    slopes = {f"{deg:g}": {"sim": round(dg.slope_response(deg), 2), "taxim": TAXIM_SLOPE_TABLE[deg]}
              for deg in TAXIM_SLOPE_TABLE}
    dense, noise, moves = [], [], []
    for seed in range(seeds):
        sim.reset(seed, 0.0, inhand_mm * 1e-3, math.radians(inhand_deg))
        bg = dg.background.astype(np.float32)
        clean = sim.grasp_background.astype(np.float32)
        noisy = dg.frame(sim.data).astype(np.float32)
        noise.append(float((noisy - clean).std()))
        # The pad's strip: where the held peg presses the gel (from the depth map).
        depth = dg.depth_map(sim.data)
        strip = dg.double((DIGIT_DIST - depth) > 0)
        dev = np.abs(clean - bg).max(axis=-1)
        dense.append(float((dev[strip] > 10).mean()) if strip.any() else 0.0)
        moves.append(clean)
    # Mean absolute difference between two episodes' grasp frames (in-hand poses differ).
    pair = [float(np.abs(moves[i] - moves[i + 1]).mean()) for i in range(len(moves) - 1)]
    print(json.dumps({
        "scene": scene,
        "slope_response": slopes,
        "grasp_strip_dense_gt10": {"mean": float(np.mean(dense)), "min": float(np.min(dense))},
        "noise_std": float(np.mean(noise)),
        "gain_range": DIGIT_GAIN,
        "inhand_frame_diff_mean": float(np.mean(pair)),
        "inhand_mm": inhand_mm, "inhand_deg": inhand_deg,
    }, indent=1))
    sim.close()


def capture_range(fr3, scene, offsets_mm, directions=8, seed=0):
    """A straight descent from a fixed tip offset over the hole, no search: inserted or not.
    The task's capture range is the largest offset every direction still goes in from."""
    sim = Sim(fr3, scene)
    rows = []
    for off in offsets_mm:
        ok = 0
        for k in range(directions):
            a = 2 * math.pi * k / directions
            sim.reset(seed, 0.0)
            top = TABLE_Z + BASE_H
            yaw = sim.base_yaw
            rot = np.array([[math.cos(yaw), math.sin(yaw), 0], [math.sin(yaw), -math.cos(yaw), 0],
                            [0, 0, -1.0]])
            xy = sim.base_pos[:2] + off * 1e-3 * np.array([math.cos(a), math.sin(a)])
            tip0 = sim.peg_tip()
            p0, _ = sim.tcp_pose()
            sag = tip0 - p0                      # the settled tip relative to the tcp
            goal = np.array([xy[0] - sag[0], xy[1] - sag[1], top + 0.01])

            def run(target, seconds):
                t = np.eye(4)
                t[:3, :3] = rot
                t[:3, 3] = target
                sim.step(t.T.reshape(-1).tolist(), seconds)
            p, _ = sim.tcp_pose()
            for i in range(1, 21):
                run(p + (goal - p) * i / 20, 0.1)
            run(goal, 0.5)
            z = goal[2]
            while z > top - GOAL_DEPTH - 0.004:
                z -= 0.002
                run(np.array([goal[0], goal[1], z]), 0.1)
            run(np.array([goal[0], goal[1], z]), 1.0)
            ok += sim.inserted()
        rows.append({"offset_mm": off, "inserted": ok, "of": directions})
        print(json.dumps(rows[-1]), flush=True)
    sim.close()
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fr3", required=True)
    ap.add_argument("--dump-xml", help="write the scene's MJCF here and exit")
    ap.add_argument("--scene", default="round-1mm")
    ap.add_argument("--check-digit", action="store_true",
                    help="print the simulated DIGIT's numbers against real DIGITs' and exit")
    ap.add_argument("--capture-range", metavar="MM,MM,...",
                    help="straight descents from these tip offsets (mm); print the insertions")
    args = ap.parse_args()
    if args.check_digit:
        check_digit(args.fr3, args.scene)
        return
    if args.capture_range:
        capture_range(args.fr3, args.scene, [float(v) for v in args.capture_range.split(",")])
        return
    if args.dump_xml:
        shape, clr = parse_scene(args.scene)
        with open(args.dump_xml, "w") as f:
            f.write(build_xml(args.fr3, shape, clr))
        return
    out = sys.stdout.buffer
    sim = None

    def reply(obj, blobs=()):
        obj["blobs"] = [len(b) for b in blobs]
        out.write(json.dumps(obj).encode() + b"\n")
        for b in blobs:
            out.write(b)
        out.flush()

    for line in sys.stdin.buffer:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            cmd = req.get("cmd")
            if cmd == "quit":
                reply({"ok": True})
                break
            if cmd == "reset":
                scene = req.get("scene", "round-1mm")
                if sim is None or sim.scene != scene:
                    if sim is not None:
                        sim.close()
                    t0 = time.perf_counter()
                    sim = Sim(args.fr3, scene)
                    load_ms = (time.perf_counter() - t0) * 1e3
                else:
                    load_ms = 0.0
                jitter = req.get("jitter_mm")
                info = sim.reset(int(req.get("seed", 0)),
                                 BASE_JITTER_M if jitter is None else float(jitter) * 1e-3,
                                 float(req.get("inhand_mm", 0.0)) * 1e-3,
                                 math.radians(float(req.get("inhand_deg", 0.0))))
                bg, grasp = sim.digit.background, sim.grasp_background
                reply({"ok": True, "info": info, "state": sim.state(), "load_ms": load_ms,
                       "digit": [bg.shape[1], bg.shape[0]]}, [bg.tobytes(), grasp.tobytes()])
                continue
            if sim is None:
                raise ValueError(f"{cmd!r} before reset")
            if cmd == "step":
                frames, step_ms, render_ms = sim.step(req["target"], float(req["dt"]))
                reply({"ok": True, "state": sim.state(), "tactile_t": [t for t, _ in frames],
                       "step_ms": step_ms, "digit_ms": render_ms},
                      [f.tobytes() for _, f in frames])
            elif cmd == "render":
                t0 = time.perf_counter()
                img = sim.render(req["camera"], int(req["width"]), int(req["height"]))
                reply({"ok": True, "t": float(sim.data.time), "width": img.shape[1],
                       "height": img.shape[0], "ms": (time.perf_counter() - t0) * 1e3},
                      [img.tobytes()])
            elif cmd == "outcome":
                reply({"ok": True, "inserted": sim.inserted(), "touched_top": sim.touched_top,
                       "inserted_at": sim.inserted_at, "max_force": sim.max_force,
                       "tip": sim.peg_tip().tolist()})
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception as e:  # the reply says what failed; the server keeps serving
            reply({"ok": False, "error": f"{type(e).__name__}: {e}"})
    if sim is not None:
        sim.close()


if __name__ == "__main__":
    main()
