"""Monte-Carlo problems: seeded random start poses around a goal, on the free camera, panda and ur5.

Every problem has a 640x480 camera (f = 800 px), a 10 px image margin and a retreat bound. A start is
drawn again until it is a sound benchmark start (targets in front of the camera, every feature at
least the margin inside the image and 30 px away from its goal, arm joints inside their limits less
the margin), so the files only depend on the seed.

- Free camera: goal 1 m in front of a 0.2 m square; start = goal moved by up to 0.15 m sideways,
  0.3 m along the axis, tilted by up to 15 deg and turned by up to 90 deg about the optical axis.
- Arms: a RealSense D435 on a wrist bracket (``_common.MOUNTS``); the goal is a nominal configuration
  looking down; the 0.1 m square target lies 0.45 m in front of the camera there; the start perturbs
  every joint by up to 0.3 rad.

Run ``python problems/generate/montecarlo.py`` to rewrite ``problems/montecarlo/``.
"""

from __future__ import annotations

import numpy as np
from _common import MOUNTS, check_valid, d435_camera, free_camera, generator_main, mount_se3, num, pose, square

SEED = 20240611
N_FREE = 8
N_ARM = 5
ARMS = {
    # name: (camera frame, locked joints, nominal q looking down at the table)
    "panda": ("panda_hand", ["panda_finger_joint1", "panda_finger_joint2"],
              [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]),
    "ur5": ("tool0", [], [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]),
}
LIMITS = {"image_margin_px": 10.0, "retreat_max_m": 0.15}
MIN_START_ERROR_PX = 30.0


def _free(rng: np.random.Generator, i: int) -> dict:
    from vservo.problem import problem_from_dict

    while True:
        xyz = [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), -1.0 + rng.uniform(-0.3, 0.3)]
        rpy = [rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-90, 90)]
        prob = {
            "description": f"Monte-Carlo start {i} around a goal 1 m in front of a 0.2 m square (free camera)",
            "tags": ["montecarlo", "free"],
            "camera": free_camera(),
            "robot": {"type": "free"},
            "target": {"points": square(0.1)},
            "start": {"camera": pose(xyz, rpy)},
            "goal": {"camera": pose([0.0, 0.0, -1.0], [0.0, 0.0, 0.0])},
            "limits": dict(LIMITS),
            "sim": {"dt": 0.01, "t_max": 8.0, "tol_px": 0.5},
        }
        if _acceptable(problem_from_dict(prob)):
            return prob


def _acceptable(problem) -> bool:
    try:
        check_valid(problem)
    except AssertionError:
        return False
    cam = problem.camera
    uv = cam.to_pixels(cam.project(problem.start_pose, problem.target_points).xy)
    return float(np.max(np.linalg.norm(uv - problem.goal_pixels, axis=1))) >= MIN_START_ERROR_PX


def _arm(name: str, rng: np.random.Generator, i: int) -> dict:
    from vservo.problem import problem_from_dict
    from vservo.robots import ArmCamera

    frame, locked, q_goal = ARMS[name]
    arm = ArmCamera.from_example_robot_data(name, frame, mount_se3(name), locked)
    oMc = arm.camera_pose(np.array(q_goal))
    points_c = np.array([[x, y, 0.45] for x, y in ((-0.05, -0.05), (0.05, -0.05), (0.05, 0.05), (-0.05, 0.05))])
    points = [[num(v) for v in oMc.act(p)] for p in points_c]
    robot = {"type": "example-robot-data", "name": name, "camera_frame": frame, "camera_mount": MOUNTS[name]}
    if locked:
        robot["locked_joints"] = locked
    while True:
        q0 = [num(v) for v in np.asarray(q_goal) + rng.uniform(-0.3, 0.3, len(q_goal))]
        prob = {
            "description": f"Monte-Carlo start {i} around a nominal {name} pose looking down at a 0.1 m square",
            "tags": ["montecarlo", "arm", name],
            "camera": d435_camera(),
            "robot": {**robot, "q0": q0},
            "target": {"points": points},
            "goal": {"q": list(q_goal)},
            "limits": {**LIMITS, "joint_margin_rad": 0.05},
            "sim": {"dt": 0.01, "t_max": 8.0, "tol_px": 0.5},
        }
        try:
            candidate = problem_from_dict(prob)
        except Exception:  # noqa: BLE001 (a start outside the limits or behind the camera: draw again)
            continue
        if _acceptable(candidate):
            return prob


def problems() -> dict[str, dict]:
    """All Monte-Carlo problems, by file stem; each family has its own seeded stream."""
    out = {}
    rng = np.random.default_rng([SEED, 0])
    for i in range(N_FREE):
        out[f"free-mc-{i:02d}"] = _free(rng, i)
    for k, name in enumerate(ARMS, start=1):
        rng = np.random.default_rng([SEED, k])
        for i in range(N_ARM):
            out[f"{name}-mc-{i:02d}"] = _arm(name, rng, i)
    return out


def main(argv: list[str] | None = None) -> None:
    generator_main(__doc__.splitlines()[0], problems, "montecarlo", "montecarlo.py", argv)


if __name__ == "__main__":
    main()
