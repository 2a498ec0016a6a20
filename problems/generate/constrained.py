"""Problems where one bound decides the outcome: the ``constrained`` suite (issue 24).

Each case is built from the geometry of the bound it tests, never from a controller's runs:

- ``free-border-turn-<deg>``: a 0.44 m square 1 m away (corners 249 px from the image centre) turned
  about the optical axis by <deg>. A pure turn sweeps the corners over a circle that leaves the 480 px
  high image (visibility: pbvs and the partitioned law turn in place); the classic IBVS law moves the
  points on chords and retreats by 1/cos(deg/2) - 1 of the depth, beyond the retreat bound. Backing off
  by 249/230 - 1 = 0.083 m is enough to stay inside, well under the 0.15 m bound.
- ``free-view-turn-<deg>``: the same square turned by 170 and 175 deg under a view-angle bound of 85 deg
  (``limits.view_angle_max_deg``): the in-place turn leaves the image, the classic IBVS law retreats
  10 m and more, and a path that backs off by swinging the camera round the target must keep the line of
  sight within 85 deg of the target's normal (at 90 deg the planar target is edge-on and lost).
- ``free-retreat-turn-<deg>``: a small square turned by 120-150 deg under a 5 cm retreat bound: the
  classic law's retreat is 1 m and more; pbvs and the partitioned law turn without retreating.
- ``free-border-tilt-<k>``: seeded starts tilted and turned by 60-120 deg about the optical axis with a
  feature 12-30 px from the border: the straight camera path (pbvs) swings features out, the classic
  IBVS law retreats past 0.1 m.
- ``free-velocity-<k>``: a combined move under binding twist limits (0.1 m/s, 0.4 rad/s) with t_max
  three times the fastest motion those limits allow plus 5 s of exponential tail (lambda = 1/s from the
  start error to 0.5 px): a law that scales its whole twist to the most limited component moves every
  component at the slowest pace; visibility margins are 15-40 px at the start.
- ``<arm>-border-turn``: on the arm, the goal view turned by 100 deg about the optical axis (solved by
  inverse kinematics), corners 262 px from the centre: the same visibility/retreat pair as on the free
  camera.
- ``<arm>-joint-near-limit``: the start has one joint 0.02-0.06 rad inside its limit less the margin, the
  goal 0.02-0.15 rad, the other joints up to 0.8 rad apart, and the straight Cartesian path to the goal
  (the resolved-rate motion q' = J+ log(oMc^-1 oMc*), which a classic law follows to first order) drives
  it past that limit.
- ``<arm>-joint-conflict``: the same with the joint 0.08-0.15 rad inside: the straight path passes the
  limit by at least 0.02 rad, the goal (0.02-0.15 rad inside, as for near-limit) is inside it; the 7-DOF
  panda can reach the goal by its redundancy, the ur5 only by a curved camera path (panda and ur5 only:
  on the xarm7 no such start kept the target in view).

Arms carry a RealSense D435 on a wrist bracket (``_common.MOUNTS``); a sampled arm start is kept only if
the MuJoCo twin's rendered camera finds every feature (the arm's links can hide the target), so this
script needs the twin extra. Seeded sampling: the files only
depend on SEED. Run ``python problems/generate/constrained.py`` to rewrite ``problems/constrained/``.
"""

from __future__ import annotations

import math

import numpy as np
from _common import (
    MOUNTS,
    check_valid,
    d435_camera,
    free_camera,
    generator_main,
    mount_se3,
    num,
    pose,
    square,
)

SEED = 24
MARGIN_PX = 10.0
JOINT_MARGIN = 0.05
ARMS = {
    # name: camera frame, locked joints, nominal q looking down, (joint index, limit side) of the limit cases
    "panda": ("panda_hand", ["panda_finger_joint1", "panda_finger_joint2"],
              [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], (3, "upper")),
    "ur5": ("tool0", [], [0.0, -1.9, 1.9, -1.571, -1.571, 0.0], (3, "upper")),
    "xarm7": ("link_eef", [], [0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0], (1, "upper")),
}
ARM_DEPTH_M = 0.45
# xarm7: no start 0.08-0.15 rad inside a limit was found whose straight path passes it with the target in view
CONFLICT_ARMS = ("panda", "ur5")
MAX_DRAWS = 600
TWIN_DETECTION_TOL_PX = 1.0  # a corner the twin's camera finds counts as seen within this of its true projection


def _free(description: str, tags: list[str], half: float, start, goal, limits: dict, t_max: float = 10.0,
          robot: dict | None = None) -> dict:
    return {
        "description": description,
        "tags": ["constrained", "free", *tags],
        "camera": free_camera(),
        "robot": {"type": "free", **(robot or {})},
        "target": {"points": square(half)},
        "start": {"camera": start},
        "goal": {"camera": goal},
        "limits": {"image_margin_px": MARGIN_PX, **limits},
        "sim": {"dt": 0.01, "t_max": t_max, "tol_px": 0.5},
    }


def border_turn(deg: float) -> dict:
    """The 0.44 m square turned by ``deg`` about the optical axis, 1 m away."""
    ibvs_retreat = 1.0 / math.cos(math.radians(deg) / 2) - 1.0
    return _free(f"Visibility under rotation: corners 249 px from the centre turned {deg:.0f} deg about the optical "
                 f"axis; a turn in place (pbvs, partitioned) sweeps them out of the 480 px high image, the classic "
                 f"IBVS law retreats {ibvs_retreat:.2f} m (bound 0.15 m); backing off 0.083 m is enough",
                 ["visibility", "rotation"], 0.22, pose([0, 0, -1.0], [0, 0, deg]), pose([0, 0, -1.0], [0, 0, 0]),
                 {"retreat_max_m": 0.15})


def view_turn(deg: float) -> dict:
    """The border turn's square turned by ``deg`` with the view angle bounded at 85 deg."""
    ibvs_retreat = 1.0 / math.cos(math.radians(deg) / 2) - 1.0
    return _free(f"View angle and visibility: corners 249 px from the centre turned {deg:.0f} deg about the optical "
                 f"axis, view_angle_max_deg = 85; a turn in place (pbvs, partitioned) sweeps them out of the 480 px "
                 f"high image, the classic IBVS law retreats {ibvs_retreat:.1f} m (bound 0.15 m); a path that backs "
                 f"off by swinging the camera round the target must stay within 85 deg of its normal (at 90 deg "
                 f"the planar target is edge-on and lost)",
                 ["visibility", "view-angle", "rotation"], 0.22, pose([0, 0, -1.0], [0, 0, deg]),
                 pose([0, 0, -1.0], [0, 0, 0]), {"retreat_max_m": 0.15, "view_angle_max_deg": 85.0})


def retreat_turn(deg: float) -> dict:
    """A small square turned by ``deg`` under a 5 cm retreat bound."""
    ibvs_retreat = 1.0 / math.cos(math.radians(deg) / 2) - 1.0
    return _free(f"Retreat bound: a {deg:.0f} deg turn about the optical axis with retreat_max_m = 0.05; the classic "
                 f"IBVS law moves the points on chords through the centre and retreats {ibvs_retreat:.1f} m",
                 ["retreat", "rotation"], 0.1, pose([0, 0, -1.0], [0, 0, deg]), pose([0, 0, -1.0], [0, 0, 0]),
                 {"retreat_max_m": 0.05})


def _start_margin(prob: dict) -> float | None:
    from vservo.problem import problem_from_dict

    try:
        p = problem_from_dict(prob)
        check_valid(p)
    except Exception:  # noqa: BLE001 (behind the camera, outside the image or the limits: draw again)
        return None
    cam = p.camera
    return float(np.min(cam.margins_px(cam.to_pixels(cam.project(p.start_pose, p.target_points).xy))))


def border_tilt(k: int, rng: np.random.Generator) -> dict:
    """A tilted, turned start with a feature 12-30 px from the border; goal frontal and centred."""
    for _ in range(MAX_DRAWS):
        yaw = rng.uniform(60, 120) * rng.choice([-1.0, 1.0])
        start = pose([rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), -1.0 + rng.uniform(-0.15, 0.15)],
                     [rng.uniform(-20, 20), rng.uniform(-20, 20), yaw])
        prob = _free(f"Visibility and retreat: the start is tilted and turned {abs(yaw):.0f} deg about the optical "
                     f"axis with a feature near the border; the straight camera path (pbvs) swings features out of "
                     f"the image, the classic IBVS law retreats beyond the 0.1 m bound",
                     ["visibility", "retreat", "tilt"], 0.15, start, pose([0, 0, -1.0], [0, 0, 0]),
                     {"retreat_max_m": 0.1})
        m = _start_margin(prob)
        if m is not None and 12.0 <= m <= 30.0:
            return prob
    raise RuntimeError(f"free-border-tilt-{k}: no start found in {MAX_DRAWS} draws")


V_MAX, W_MAX = 0.1, 0.4
A_MAX, ALPHA_MAX = 0.5, 1.5


def velocity(k: int, rng: np.random.Generator) -> dict:
    """A combined move under binding twist limits; t_max from the fastest motion the limits allow."""
    import pinocchio as pin

    from vservo.problem import problem_from_dict

    for _ in range(MAX_DRAWS):
        start = pose([rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25), -1.0 + rng.uniform(-0.3, 0.3)],
                     [rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(30, 70) * rng.choice([-1.0, 1.0])])
        goal = pose([0, 0, -1.0], [0, 0, 0])
        robot = {"velocity_max": [V_MAX] * 3 + [W_MAX] * 3, "acceleration_max": [A_MAX] * 3 + [ALPHA_MAX] * 3}
        prob = _free("", ["velocity"], 0.12, start, goal, {"retreat_max_m": 0.15}, robot=robot)
        m = _start_margin(prob)
        if m is None or not 15.0 <= m <= 40.0:
            continue
        p = problem_from_dict(prob)
        twist = pin.log6(p.start_pose.inverse() * p.goal_pose).vector
        t_fast = max(float(np.max(np.abs(twist[:3]))) / V_MAX, float(np.max(np.abs(twist[3:]))) / W_MAX)
        cam = p.camera
        uv0 = cam.to_pixels(cam.project(p.start_pose, p.target_points).xy)
        e0 = float(np.max(np.linalg.norm(uv0 - p.goal_pixels, axis=1)))
        tail = math.log(e0 / 0.5)  # lambda = 1/s
        t_max = round(3.0 * t_fast + tail + 5.0, 1)
        prob["sim"]["t_max"] = t_max
        prob["description"] = (f"Binding velocity limits ({V_MAX} m/s, {W_MAX} rad/s per component): the limits allow "
                               f"the move in {t_fast:.1f} s, t_max = {t_max} s is three times that plus the "
                               f"exponential tail; a classic law scales its whole twist to the most limited "
                               f"component and moves every component at the slowest pace")
        return prob
    raise RuntimeError(f"free-velocity-{k}: no start found in {MAX_DRAWS} draws")


def _arm(name: str):
    from vservo.robots import ArmCamera

    frame, locked, _, _ = ARMS[name]
    return ArmCamera.from_example_robot_data(name, frame, mount_se3(name), locked)


def _target(arm, q_goal: np.ndarray, half: float) -> list[list[float]]:
    oMc = arm.camera_pose(q_goal)
    pc = [[x, y, ARM_DEPTH_M] for x, y in ((-half, -half), (half, -half), (half, half), (-half, half))]
    return [[num(v) for v in oMc.act(np.array(p))] for p in pc]


def _arm_problem(name: str, description: str, tags: list[str], q0, q_goal, points, retreat: float = 0.12) -> dict:
    frame, locked, _, _ = ARMS[name]
    robot = {"type": "example-robot-data", "name": name, "camera_frame": frame, "camera_mount": MOUNTS[name]}
    if locked:
        robot["locked_joints"] = locked
    robot["q0"] = [num(v) for v in q0]
    return {
        "description": description,
        "tags": ["constrained", "arm", name, *tags],
        "camera": d435_camera(),
        "robot": robot,
        "target": {"points": points},
        "goal": {"q": [num(v) for v in q_goal]},
        "limits": {"image_margin_px": MARGIN_PX, "retreat_max_m": retreat, "joint_margin_rad": JOINT_MARGIN},
        "sim": {"dt": 0.01, "t_max": 10.0, "tol_px": 0.5},
    }


def _ik(arm, q: np.ndarray, oMc_wanted, iters: int = 300) -> np.ndarray | None:
    """Damped resolved-rate inverse kinematics of the camera pose from q (None when it does not converge)."""
    import pinocchio as pin

    q = q.copy()
    for _ in range(iters):
        err = pin.log6(arm.camera_pose(q).inverse() * oMc_wanted).vector
        if np.linalg.norm(err) < 1e-9:
            return q
        q = q + arm.twist_to_velocity(q, err, damping=1e-6)
    return None


def _straight_path_extremes(arm, q0: np.ndarray, oMc_goal, steps: int = 100, dt: float = 0.07):
    """Joint extremes along the resolved-rate motion q' = J+ log(oMc^-1 oMc*) from q0 (the straight Cartesian path)."""
    import pinocchio as pin

    q = q0.copy()
    lo, hi = q.copy(), q.copy()
    for _ in range(steps):
        twist = pin.log6(arm.camera_pose(q).inverse() * oMc_goal).vector
        q = q + dt * arm.twist_to_velocity(q, twist)
        lo, hi = np.minimum(lo, q), np.maximum(hi, q)
    return lo, hi


def border_turn_arm(name: str) -> dict:
    """The goal view turned 100 deg about the optical axis, corners 262 px from the image centre."""
    import pinocchio as pin

    _, _, q_nom, _ = ARMS[name]
    arm = _arm(name)
    q_goal = np.array(q_nom, dtype=float)
    half = 185.0 * ARM_DEPTH_M / d435_camera()["fx"]  # corners 185 px off each axis, 262 px from the centre
    turned = arm.camera_pose(q_goal) * pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, math.radians(100.0)), np.zeros(3))
    q0 = _ik(arm, q_goal, turned)
    if q0 is None:
        raise RuntimeError(f"{name}-border-turn: no inverse kinematics solution")
    ibvs_retreat = (1.0 / math.cos(math.radians(50.0)) - 1.0) * ARM_DEPTH_M
    return _arm_problem(name, f"{name}: visibility under rotation: the view turned 100 deg about the optical axis, "
                              f"corners 262 px from the centre; a turn in place leaves the 480 px high image, the "
                              f"classic IBVS law retreats {ibvs_retreat:.2f} m (bound 0.12 m); backing off 0.063 m "
                              f"is enough", ["visibility", "rotation"], q0, q_goal, _target(arm, q_goal, half))


def joint_limit_case(name: str, rng: np.random.Generator, inside: tuple[float, float], past: float,
                     kind: str) -> dict:
    """Start joint j ``inside`` rad from its bound; the straight Cartesian path passes the bound by ``past``."""
    from vservo.problem import problem_from_dict

    _, _, q_nom, (j, side) = ARMS[name]
    arm = _arm(name)
    sign = 1.0 if side == "upper" else -1.0
    bound = (arm.position_upper[j] - JOINT_MARGIN) if side == "upper" else (arm.position_lower[j] + JOINT_MARGIN)
    jname = arm.joint_names()[j]
    for _ in range(MAX_DRAWS):
        q_goal = np.array(q_nom, dtype=float) + rng.uniform(-0.3, 0.3, len(q_nom))
        q_goal[j] = bound - sign * rng.uniform(0.02, 0.15)
        q0 = q_goal + rng.uniform(-0.8, 0.8, len(q_nom))
        d0 = rng.uniform(*inside)
        q0[j] = bound - sign * d0
        lo, hi = _straight_path_extremes(arm, q0, arm.camera_pose(q_goal))
        excess = (hi[j] - bound) if side == "upper" else (bound - lo[j])
        if excess < past:
            continue
        redundancy = ("the 7-DOF arm reaches it through its redundancy" if len(q_nom) == 7
                      else "the 6-DOF arm only along a curved camera path")
        if kind == "near-limit":
            text = (f"{name}: joint position limit: {jname} starts {d0:.3f} rad inside its {side} limit less the "
                    f"margin and the straight Cartesian path to the goal (what a classic law follows) drives it "
                    f"{excess:.2f} rad past; {redundancy}")
        else:
            text = (f"{name}: joint-limit/task conflict: the straight Cartesian path to the goal drives {jname} "
                    f"{excess:.2f} rad past its {side} limit less the margin (start {d0:.2f} rad inside, goal "
                    f"inside), as a classic law follows it; {redundancy}")
        prob = _arm_problem(name, text, ["joint-limit", kind], q0, q_goal, _target(arm, q_goal, 0.05))
        try:
            check_valid(problem_from_dict(prob))
        except Exception:  # noqa: BLE001 (outside the limits, behind the camera or the image: draw again)
            continue
        if _twin_sees(prob):
            return prob
    raise RuntimeError(f"{name}-joint-{kind}: no start found in {MAX_DRAWS} draws")


def _twin_sees(prob: dict) -> bool:
    """Whether the MuJoCo twin's rendered camera finds every feature at q0, each within
    TWIN_DETECTION_TOL_PX of its true projection (the arm's own links can hide the target, or part of it,
    where the kinematic model sees it)."""
    from vservo.problem import problem_from_dict
    from vservo.twin.gl import choose_backend

    choose_backend()
    from vservo.twin import MujocoBody

    problem = problem_from_dict(prob).with_overrides({"plant.model": "mujoco", "perception.mode": "rendered"})
    body = MujocoBody(problem)
    sensor = body.sensor()
    body.reset(problem.q0)
    sensor.reset()
    m = sensor.measure(problem.robot.camera_pose(problem.q0), np.zeros(problem.robot.nv))
    if not np.all(np.isfinite(m.pixels)):
        return False
    # a corner the arm hides in part is still "found", off its true place: that is not seeing it
    return bool(np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < TWIN_DETECTION_TOL_PX)


def problems() -> dict[str, dict]:
    """All problems, by file stem; each seeded family has its own stream."""
    out: dict[str, dict] = {}
    for deg in (80, 100, 160):
        out[f"free-border-turn-{deg:03d}"] = border_turn(deg)
    for deg in (170, 175):
        out[f"free-view-turn-{deg:03d}"] = view_turn(deg)
    for deg in (120, 150):
        out[f"free-retreat-turn-{deg:03d}"] = retreat_turn(deg)
    rng = np.random.default_rng([SEED, 0])
    for k in range(2):
        out[f"free-border-tilt-{k}"] = border_tilt(k, rng)
    rng = np.random.default_rng([SEED, 1])
    for k in range(2):
        out[f"free-velocity-{k}"] = velocity(k, rng)
    for i, name in enumerate(ARMS, start=2):
        out[f"{name}-border-turn"] = border_turn_arm(name)
        rng = np.random.default_rng([SEED, i])
        out[f"{name}-joint-near-limit"] = joint_limit_case(name, rng, (0.02, 0.06), 0.02, "near-limit")
        if name in CONFLICT_ARMS:
            out[f"{name}-joint-conflict"] = joint_limit_case(name, rng, (0.08, 0.15), 0.02, "conflict")
    return out


def main(argv: list[str] | None = None) -> None:
    generator_main(__doc__.splitlines()[0], problems, "constrained", "constrained.py", argv)


if __name__ == "__main__":
    main()
