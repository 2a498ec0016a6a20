"""Arm problems near the joint limits and near the image border, on panda, ur5 and xarm7.

- ``<arm>-joint-limit``: the goal configuration has one joint 0.08 rad inside its limit less the
  margin (0.05 rad) and the start turns that joint 1.3 rad away (plus a small offset of the others), so the
  camera must turn about its optical axis towards the limit: a controller that overshoots, or whose
  camera retreat drags the arm around, passes the bound.
- ``<arm>-image-border``: the start puts a feature 12..25 px from the image border (the margin is
  10 px) with the goal centred: a controller whose feature paths bulge outwards leaves the image.

The camera is a RealSense D435 on a wrist bracket (``_common.MOUNTS``); the target (a 0.1 m square)
lies 0.45 m in front of it at the goal. Image-border starts are
drawn from a seeded stream until they fit, so the files only depend on the seed.

Run ``python problems/generate/arms_extra.py`` to rewrite ``problems/arms-extra/``.
"""

from __future__ import annotations

import numpy as np
from _common import MOUNTS, check_valid, d435_camera, generator_main, mount_se3, num

SEED = 7
ARMS = {
    # name: camera frame, locked joints, nominal q looking down, joint index for the limit test
    "panda": ("panda_hand", ["panda_finger_joint1", "panda_finger_joint2"],
              [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], 6),
    "ur5": ("tool0", [], [0.0, -1.9, 1.9, -1.571, -1.571, 0.0], 5),
    "xarm7": ("link_eef", [], [0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0], 6),
}
MARGIN_PX = 10.0
JOINT_MARGIN = 0.05
GOAL_INSIDE = 0.08  # rad inside the bound (limit - margin) at the goal
TURN = 1.3  # rad the start is turned away from the limit
BORDER_BAND_PX = (12.0, 25.0)


def _arm(name: str):
    from vservo.robots import ArmCamera

    frame, locked, _, _ = ARMS[name]
    return ArmCamera.from_example_robot_data(name, frame, mount_se3(name), locked)


def _target(arm, q_goal: np.ndarray) -> list[list[float]]:
    oMc = arm.camera_pose(q_goal)
    pc = [[x, y, 0.45] for x, y in ((-0.05, -0.05), (0.05, -0.05), (0.05, 0.05), (-0.05, 0.05))]
    return [[num(v) for v in oMc.act(np.array(p))] for p in pc]


def _problem(name: str, description: str, tags: list[str], q0, q_goal, points) -> dict:
    frame, locked, _, _ = ARMS[name]
    robot = {"type": "example-robot-data", "name": name, "camera_frame": frame, "camera_mount": MOUNTS[name]}
    if locked:
        robot["locked_joints"] = locked
    robot["q0"] = [num(v) for v in q0]
    return {
        "description": description,
        "tags": ["arm", name, *tags],
        "camera": d435_camera(),
        "robot": robot,
        "target": {"points": points},
        "goal": {"q": [num(v) for v in q_goal]},
        "limits": {"image_margin_px": MARGIN_PX, "retreat_max_m": 0.1, "joint_margin_rad": JOINT_MARGIN},
        "sim": {"dt": 0.01, "t_max": 8.0, "tol_px": 0.5},
    }


def joint_limit(name: str) -> dict:
    """The goal has joint j near its upper limit; the start is turned TURN rad away from it."""
    _, _, q_nom, j = ARMS[name]
    arm = _arm(name)
    q_goal = np.array(q_nom, dtype=float)
    q_goal[j] = arm.position_upper[j] - JOINT_MARGIN - GOAL_INSIDE
    q0 = q_goal.copy()
    q0[j] -= TURN
    # A small offset of the other joints so the motion is not a pure turn of one joint.
    q0[:j] += 0.05 * np.cos(np.arange(j))
    jname = arm.joint_names()[j]
    return _problem(name, f"{name}: {jname} must come within {GOAL_INSIDE} rad of its limit less the "
                          f"{JOINT_MARGIN} rad margin (a {np.degrees(TURN):.0f} deg turn about the optical axis)",
                    ["joint-limit"], q0, q_goal, _target(arm, q_goal))


def image_border(name: str, rng: np.random.Generator) -> dict:
    """A start with a feature 12..25 px from the border (found by seeded sampling), goal centred."""
    from vservo.problem import problem_from_dict

    _, _, q_nom, _ = ARMS[name]
    arm = _arm(name)
    q_goal = np.array(q_nom, dtype=float)
    points = _target(arm, q_goal)
    while True:
        q0 = q_goal + rng.uniform(-0.35, 0.35, len(q_goal))
        prob = _problem(name, f"{name}: the start has a feature {BORDER_BAND_PX[0]:.0f}-{BORDER_BAND_PX[1]:.0f} px "
                              f"from the image border (margin {MARGIN_PX:.0f} px), the goal is centred",
                        ["image-border"], q0, q_goal, points)
        try:
            p = problem_from_dict(prob)
            check_valid(p)
        except Exception:  # noqa: BLE001 (outside the limits, behind the camera or the image: draw again)
            continue
        cam = p.camera
        uv = cam.to_pixels(cam.project(p.start_pose, p.target_points).xy)
        if BORDER_BAND_PX[0] <= float(np.min(cam.margins_px(uv))) <= BORDER_BAND_PX[1]:
            return prob


def problems() -> dict[str, dict]:
    """All problems, by file stem."""
    out = {}
    for k, name in enumerate(ARMS):
        out[f"{name}-joint-limit"] = joint_limit(name)
        out[f"{name}-image-border"] = image_border(name, np.random.default_rng([SEED, k]))
    return out


def main(argv: list[str] | None = None) -> None:
    generator_main(__doc__.splitlines()[0], problems, "arms-extra", "arms_extra.py", argv)


if __name__ == "__main__":
    main()
