"""The UR7e tabletop scene as MJCF, built from primitive geoms (no meshes, no downloads), and
the arm's kinematics (DH forward, and the damped-least-squares IK the sim steps with).
sim_ur7e.py compiles it into the world it simulates; this file knows nothing of episodes or
models.

The arm is the UR7e's exact kinematic chain (UR7e = UR5e kinematics with a 7.5 kg payload and
850 mm reach; DH parameters below). A two-finger parallel gripper sits on the tool flange with
the wrist camera; the front camera looks at the workspace; four 5 cm blocks, an open basket
and the layout perturbation's distractors wait parked out of view until a reset places them.

    python -m world.scene     # the model's size, and DH forward kinematics against MuJoCo's
"""
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: offscreen rendering on CPU (Mesa)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from world import perturbations as P  # noqa: E402  (the table textures and distractor shapes the perturbations need)

COLOURS = {"red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.15), "blue": (0.1, 0.25, 0.9), "yellow": (0.95, 0.85, 0.1)}
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
HALF = 0.025             # block half size (5 cm cubes: ~6 px in the 64 px front view)
BASKET_IN = 0.07         # basket inner half width
BASKET_WALL = 0.05       # basket wall height
TCP_OFFSET = 0.065       # flange -> TCP along the tool z axis (between the finger tips)
FINGER_OPEN = 0.04       # finger slide travel: half gap when open
ACTION_LOW = np.array([0.25, -0.35, 0.005, -math.pi / 2, 0.0])
ACTION_HIGH = np.array([0.75, 0.35, 0.45, math.pi / 2, 1.0])
HOME_TCP = np.array([0.45, 0.0, 0.25])
PARK = np.array([-2.0, 2.0, HALF])                   # unused blocks wait out of view
BLOCK_X, BLOCK_Y = (0.35, 0.58), (-0.2, 0.12)      # training range of block centres


def dh_forward(q):
    """UR DH forward kinematics: base -> tool flange as a 4x4 matrix (reference for tests)."""
    T = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, DH_A[i] * ct], [st, ct * ca, -ct * sa, DH_A[i] * st],
                          [0, sa, ca, DH_D[i]], [0, 0, 0, 1]])
    return T


def solve_ik(m, d, arm_q, arm_v, site, q, pos, yaw, iters=8):
    """Damped least squares on the 6-D pose error of `site` (position + tool-down orientation at
    `yaw`), from arm joints q (qpos indices arm_q, dof indices arm_v), on scratch data d."""
    c, s = math.cos(yaw), math.sin(yaw)
    R_des = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # columns: x=(c,s,0), y=(s,-c,0), z=down
    q = q.copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[arm_q] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[site].reshape(3, 3)
        err = np.concatenate([pos - d.site_xpos[site], 0.5 * np.cross(R, R_des, axisb=0, axisa=0).sum(0)])
        if np.abs(err).max() < 1e-5:
            break
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = np.vstack([jp, jr])[:, arm_v]                                        # (6, 6)
        q += J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
    return q


def flange_in_base(m, d, arm_q, q):
    """The model's forward kinematics: the tool flange pose (p (3,), R (3, 3)) in the `base` body's
    frame for arm joints q (qpos indices arm_q), on scratch data d (compare with dh_forward)."""
    d.qpos[arm_q] = q
    mujoco.mj_kinematics(m, d)
    b, f = m.body("base").id, m.site("flange").id
    Rb = d.xmat[b].reshape(3, 3)
    return Rb.T @ (d.site_xpos[f] - d.xpos[b]), Rb.T @ d.site_xmat[f].reshape(3, 3)


def _block_xml(name, rgb):
    return (f'<body name="{name}" pos="{PARK[0]} {PARK[1]} {HALF}"><freejoint/>'
            f'<geom type="box" size="{HALF} {HALF} {HALF}" mass="0.05" rgba="{rgb[0]} {rgb[1]} {rgb[2]} 1" '
            f'friction="1.2 0.01 0.001" condim="4"/></body>')


def build_xml(image_size=64):
    """The scene as MJCF. Arm chain: parent-frame offsets in MuJoCo Menagerie's convention,
    whose root is the DH base frame turned 180 deg about z (hence quat 0 0 0 1 under `base`).
    The `base` body itself is turned 180 deg in the world so the arm works towards +x."""
    arm = """
<body name="mroot" quat="0 0 0 1">
 <geom type="cylinder" size=".075 .045" pos="0 0 .045" class="vis"/>
 <body name="shoulder" pos="0 0 .1625"><inertial pos="0 0 0" mass="3.7" diaginertia=".0103 .0103 .0067"/>
  <joint name="shoulder_pan_joint" axis="0 0 1" class="big"/><geom type="cylinder" size=".06 .06" class="vis"/>
  <body name="upper_arm" pos="0 .138 0" quat="1 0 1 0"><inertial pos="0 0 .2125" mass="8.393" diaginertia=".134 .134 .0151"/>
   <joint name="shoulder_lift_joint" axis="0 1 0" class="big"/>
   <geom type="capsule" fromto="0 0 0 0 0 .425" size=".054" class="vis"/>
   <body name="forearm" pos="0 -.131 .425"><inertial pos="0 0 .196" mass="2.275" diaginertia=".0312 .0312 .004"/>
    <joint name="elbow_joint" axis="0 1 0" class="big" range="-3.1416 3.1416"/>
    <geom type="capsule" fromto="0 0 0 0 0 .3922" size=".04" class="vis"/>
    <body name="wrist1" pos="0 0 .3922" quat="1 0 1 0"><inertial pos="0 .127 0" mass="1.219" diaginertia=".0025 .0025 .0021"/>
     <joint name="wrist_1_joint" axis="0 1 0" class="small"/><geom type="cylinder" size=".04 .05" quat="1 1 0 0" pos="0 .07 0" class="vis"/>
     <body name="wrist2" pos="0 .1263 0"><inertial pos="0 0 .1" mass="1.219" diaginertia=".0025 .0025 .0021"/>
      <joint name="wrist_2_joint" axis="0 0 1" class="small"/><geom type="cylinder" size=".04 .05" pos="0 0 .05" class="vis"/>
      <body name="wrist3" pos="0 0 .0997"><inertial pos="0 .077 0" mass=".1889" diaginertia=".0001 .0001 .0001"/>
       <joint name="wrist_3_joint" axis="0 1 0" class="small"/><geom type="cylinder" size=".04 .04" quat="1 1 0 0" pos="0 .06 0" class="vis"/>
       <site name="flange" pos="0 .0996 0" quat="-1 1 0 0"/>
       <body name="gripper" pos="0 .0996 0" quat="-1 1 0 0"><inertial pos="0 0 .03" mass=".3" diaginertia=".0003 .0003 .0003"/>
        <geom type="box" size=".055 .02 .015" pos="0 0 .015" rgba=".2 .2 .2 1"/>
        <camera name="wrist" pos="0 -.06 .0" quat="0 1 0 0" fovy="80"/>
        <site name="tcp" pos="0 0 %(tcp)s" size=".005"/>
        <body name="finger_l"><joint name="finger_l" type="slide" axis="1 0 0" class="finger"/>
         <geom name="finger_l" type="box" size=".006 .012 .025" pos=".006 0 .055" class="pad"/></body>
        <body name="finger_r"><joint name="finger_r" type="slide" axis="-1 0 0" class="finger"/>
         <geom name="finger_r" type="box" size=".006 .012 .025" pos="-.006 0 .055" class="pad"/></body>
       </body></body></body></body></body></body></body></body>""" % {"tcp": TCP_OFFSET}
    arm = arm.replace("<body name=", '<body gravcomp="1" name=')  # servos track without gravity sag
    wall = [(f"{BASKET_IN + .005} 0 {BASKET_WALL / 2}", f".005 {BASKET_IN + .01} {BASKET_WALL / 2}"),
            (f"-{BASKET_IN + .005} 0 {BASKET_WALL / 2}", f".005 {BASKET_IN + .01} {BASKET_WALL / 2}"),
            (f"0 {BASKET_IN + .005} {BASKET_WALL / 2}", f"{BASKET_IN} .005 {BASKET_WALL / 2}"),
            (f"0 -{BASKET_IN + .005} {BASKET_WALL / 2}", f"{BASKET_IN} .005 {BASKET_WALL / 2}"),
            ("0 0 .0025", f"{BASKET_IN} {BASKET_IN} .0025")]
    basket = "".join(f'<geom type="box" pos="{p}" size="{s}" rgba=".55 .35 .2 1"/>' for p, s in wall)
    blocks = "".join(_block_xml(n, c) for n, c in COLOURS.items())
    # Distractors park inside the box the parked blocks and basket already span: a larger model
    # extent would move the cameras' clip planes and change every clean image.
    blocks += "".join(f'<body name="{n}" pos="{PARK[0] + 0.1 * i} {PARK[1] - 0.3} {HALF}"><freejoint/>{g}</body>'
                      for i, (n, (g, _)) in enumerate(P.DISTRACTORS.items()))
    return f"""<mujoco model="ur7e_tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual><global offwidth="{max(image_size, 256)}" offheight="{max(image_size, 256)}"/><quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/></visual>
<asset>{P.TABLE_TEXTURE_XML}</asset>
<default>
 <joint armature="0.1" damping="0" range="-6.2832 6.2832"/>
 <geom condim="4" friction="1.0 0.01 0.001"/>
 <default class="vis"><geom contype="0" conaffinity="0" rgba=".6 .65 .7 1"/></default>
 <default class="pad"><geom friction="1.5 0.02 0.002" rgba=".15 .15 .15 1" condim="4"/></default>
 <default class="big"><joint/></default><default class="small"><joint/></default>
 <default class="finger"><joint range="0 {FINGER_OPEN}" damping="4" armature="0.01"/></default>
</default>
<worldbody>
 <light name="sun" pos="0.5 0.5 1.5" dir="-0.2 -0.3 -1" directional="true" castshadow="false" diffuse=".6 .6 .6"/>
 <geom name="table" type="plane" size="1.5 1.5 .05" rgba=".55 .53 .5 1"/>
 <body name="look_at" pos="0.47 0.03 0"/>
 <camera name="front" pos="0.8 0.04 0.7" mode="targetbody" target="look_at" fovy="42"/>
 <body name="base" quat="0 0 0 1">{arm}</body>
 <body name="basket" pos="{PARK[0]} {-PARK[1]} 0">{basket}</body>
 {blocks}
</worldbody>
<actuator>
 {"".join(f'<position name="{j}" joint="{j}" kp="{kp}" kv="{kv}" forcerange="-{f} {f}" ctrlrange="-6.2832 6.2832"/>'
          for j, kp, kv, f in zip(ARM_JOINTS, [2000] * 3 + [500] * 3, [150] * 3 + [30] * 3, [150] * 3 + [28] * 3))}
 <position name="finger_l" joint="finger_l" kp="300" kv="10" forcerange="-15 15" ctrlrange="0 {FINGER_OPEN}"/>
 <position name="finger_r" joint="finger_r" kp="300" kv="10" forcerange="-15 15" ctrlrange="0 {FINGER_OPEN}"/>
</actuator>
</mujoco>"""

if __name__ == "__main__":
    m = mujoco.MjModel.from_xml_string(build_xml())
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    worst = 0.0
    arm_q = [m.joint(j).qposadr[0] for j in ARM_JOINTS]
    for _ in range(100):                     # random arm poses: DH flange position vs the model's
        q = rng.uniform(-math.pi, math.pi, 6)
        worst = max(worst, np.abs(flange_in_base(m, d, arm_q, q)[0] - dh_forward(q)[:3, 3]).max())
    print(f"scene: {m.nbody} bodies, {m.njnt} joints, {m.ngeom} geoms, {m.nu} actuators, cameras "
          f"{[m.camera(i).name for i in range(m.ncam)]}")
    print(f"DH forward kinematics against MuJoCo's over 100 random arm poses: worst flange error {worst:.1e} m")
