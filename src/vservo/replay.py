"""``vservo replay RUN.npz``: a self-contained HTML page that plays a run in 3D.

The page shows the arm's links (meshes from example-robot-data, decimated; a free camera has none),
the camera's viewing pyramid, the target points and the camera's path, at the recorded rate with a
time slider. Everything is inline: a small canvas player (no three.js, no WebGL, no network), the
meshes and poses as one gzip-compressed, base64-encoded buffer the browser inflates with its own
DecompressionStream.

Python use::

    write_replay(traj, "replay.html")        # a Trajectory
    write_replay("run.npz", "replay.html")   # an .npz written by Trajectory.save
"""

from __future__ import annotations

import argparse
import base64
import gzip
import json
from dataclasses import dataclass
from functools import lru_cache
from html import escape
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .safety import atomic_write_text

if TYPE_CHECKING:
    from .problem import Problem
    from .trajectory import Trajectory

FPS = 30  # frames stored per second of recorded time (the player interpolates nothing: it picks frames)
MAX_TRIANGLES = 700  # per link after decimation
# The view frames the camera's whole path unless it runs off (a diverging law): then the part within
# FRAME_REACH x the start/goal distance to the target; beyond DRAW_REACH x that distance it is not drawn.
FRAME_REACH = 6.0
DRAW_REACH = 60.0
PLAYER = Path(__file__).with_name("replay_player.js")
# Arrays stored as int16: the factor per component of the last axis (repeated to its length).
QUANTISED = {"poses": (2000.0, 2000.0, 2000.0, 32767.0, 32767.0, 32767.0, 32767.0),
             "camera": (2000.0, 2000.0, 2000.0, 32767.0, 32767.0, 32767.0, 32767.0), "joints": (2000.0,)}


@dataclass
class ReplayRun:
    """What a replay needs from a run."""

    problem: Problem
    controller: str
    status: str
    t: np.ndarray  # (N+1,)
    q: np.ndarray  # (N+1, nq)
    oMc: np.ndarray  # (N+1, 4, 4)


def load_run(source: Trajectory | str | Path) -> ReplayRun:
    """A Trajectory, or an .npz written by ``Trajectory.save`` (it holds the problem's data and path)."""
    from .trajectory import Trajectory

    if isinstance(source, Trajectory):
        return ReplayRun(source.problem, source.controller, source.status, source.t, source.q, source.oMc)
    from .problem import problem_from_dict
    from .trajectory import TrajectoryFileError, read_npz

    path = Path(source)
    data = read_npz(path, ("t", "q", "oMc", "problem_data"), what="an .npz written by `vservo run --save` "
                                                                 "(Trajectory.save), which stores the problem")
    try:
        pdata = json.loads(str(data["problem_data"]))
    except ValueError:
        raise TrajectoryFileError(str(path), "problem_data", "expected the problem's table as JSON") from None
    if not isinstance(pdata, dict):
        raise TrajectoryFileError(str(path), "problem_data", "expected the problem's table as JSON")
    ppath = str(data["problem_path"]) if "problem_path" in data else ""
    problem = problem_from_dict(pdata, Path(ppath) if ppath else None,
                                name=str(data["problem_name"]) if "problem_name" in data else None)
    t, q, oMc = (np.asarray(data[k]) for k in ("t", "q", "oMc"))
    if t.ndim != 1 or q.ndim != 2 or oMc.shape[1:] != (4, 4) or not len(t) == len(q) == len(oMc) or \
            not all(np.issubdtype(a.dtype, np.number) for a in (t, q, oMc)):
        raise TrajectoryFileError(str(path), "oMc", f"expected numeric t (N,), q (N, nq), oMc (N, 4, 4); got "
                                                    f"{t.shape}, {q.shape}, {oMc.shape}")
    return ReplayRun(problem, str(data["controller"]) if "controller" in data else "?",
                     str(data["status"]) if "status" in data else "?", t, q, oMc)


# --- meshes --------------------------------------------------------------------------------------
def decimate(vertices: np.ndarray, triangles: np.ndarray, max_triangles: int = MAX_TRIANGLES
             ) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: merge vertices on a grid, coarser until at most ``max_triangles`` remain."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(triangles, dtype=np.int64)
    if len(f) <= max_triangles:
        return v, f
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float((hi - lo).max()) or 1.0
    cells = 64
    while True:
        key = np.floor((v - lo) / (size / cells)).astype(np.int64)
        _, cluster, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.reshape(-1)
        g = cluster[f]
        ok = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
        g = g[ok]
        _, first = np.unique(np.sort(g, axis=1), axis=0, return_index=True)
        g = g[np.sort(first)]
        if len(g) <= max_triangles or cells <= 4:
            break
        cells = int(cells * 0.8)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, v)
    centres /= counts[:, None]
    used, g = np.unique(g, return_inverse=True)
    return centres[used], g.reshape(-1, 3)


def _primitive(geom: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a box, cylinder or sphere (coal shapes), or None."""
    name = type(geom).__name__
    if name == "Box":
        hx, hy, hz = np.asarray(geom.halfSide, dtype=float)
        v = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
        f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return v, f
    if name in ("Cylinder", "Capsule", "Sphere"):
        r = float(geom.radius)
        h = float(getattr(geom, "halfLength", 0.0))
        n = 16
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        zs = [-h, h] if name != "Sphere" else list(r * np.cos(np.linspace(0.2, np.pi - 0.2, 6)))
        rs = [r, r] if name != "Sphere" else list(r * np.sin(np.linspace(0.2, np.pi - 0.2, 6)))
        v = np.array([[rr * np.cos(t), rr * np.sin(t), z] for z, rr in zip(zs, rs, strict=True) for t in a])
        tris: list[list[int]] = []
        for ring in range(len(zs) - 1):
            for i in range(n):
                a0, a1 = ring * n + i, ring * n + (i + 1) % n
                tris += [[a0, a1, a1 + n], [a0, a1 + n, a0 + n]]
        return v, np.array(tris)
    return None


def _visual_model(problem: Problem) -> tuple[Any, Any, list[dict[str, Any]]] | None:
    """(model, visual GeometryModel, decimated meshes) matching ``problem.robot.model``, or None."""
    source = getattr(problem.robot, "source", "")
    locked = tuple(problem.data.get("robot", {}).get("locked_joints", []))
    found = _load_visual(source, locked)
    model = getattr(problem.robot, "model", None)
    return found if found is not None and model is not None and found[0].nq == model.nq else None


@lru_cache(maxsize=8)
def _load_visual(source: str, locked: tuple[str, ...]) -> tuple[Any, Any, list[dict[str, Any]]] | None:
    import pinocchio as pin

    try:
        if source.startswith("example-robot-data:"):
            import example_robot_data as erd

            r = erd.load(source.split(":", 1)[1])
            model, visual, q_ref = r.model, r.visual_model, r.q0
        elif source.startswith("urdf:"):
            urdf = source.split(":", 1)[1]
            model = pin.buildModelFromUrdf(urdf)
            visual = pin.buildGeomFromUrdf(model, urdf, pin.GeometryType.VISUAL, package_dirs=[str(Path(urdf).parent)])
            q_ref = pin.neutral(model)
        else:
            return None
    except Exception:  # noqa: BLE001 (no meshes: the page still shows the skeleton)
        return None
    if locked:
        ids = [model.getJointId(n) for n in locked]
        model, visual = pin.buildReducedModel(model, visual, ids, q_ref)
    return model, visual, _link_meshes(visual)


def _link_meshes(visual: Any) -> list[dict[str, Any]]:
    links: list[dict[str, Any]] = []
    for go in visual.geometryObjects:
        geom = go.geometry
        if hasattr(geom, "vertices") and int(getattr(geom, "num_tris", 0)) > 0:
            v = np.asarray(geom.vertices(), dtype=float)
            f = np.array([[geom.tri_indices(i)[k] for k in range(3)] for i in range(geom.num_tris)])
        else:
            prim = _primitive(geom)
            if prim is None:
                continue
            v, f = prim
        v = v * np.asarray(go.meshScale, dtype=float) if hasattr(go, "meshScale") else v
        v, f = decimate(v, f)
        links.append({"name": go.name, "color": [float(c) for c in np.asarray(go.meshColor)[:3]], "v": v, "f": f,
                      "index": len(links), "geom_id": visual.getGeometryId(go.name)})
    return links


# --- the scene -----------------------------------------------------------------------------------
def _frames(t: np.ndarray, fps: int) -> np.ndarray:
    """Indices of the recorded states shown: one per 1/fps of recorded time (every state if slower)."""
    if len(t) < 2:
        return np.arange(len(t))
    want = np.arange(float(t[0]), float(t[-1]) + 1e-9, 1.0 / fps)
    idx = np.unique(np.clip(np.searchsorted(t, want, side="left"), 0, len(t) - 1))
    return np.unique(np.append(idx, len(t) - 1))


def _pose7(m: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    return np.concatenate([m[:3, 3], pin.Quaternion(m[:3, :3]).coeffs()])  # x y z qx qy qz qw


def scene(run: ReplayRun, fps: int = FPS) -> tuple[dict[str, Any], bytes]:
    """(header, binary buffer) of the page: meshes, per-frame poses, camera, target, path."""
    import pinocchio as pin

    from .plots import style

    problem = run.problem
    idx = _frames(run.t, fps)
    arrays: list[tuple[str, np.ndarray]] = []
    links: list[dict[str, Any]] = []
    skeleton_names: list[str] = []
    camera_joint = 0
    is_free = bool(getattr(problem.robot, "is_free", False))
    if not is_free:
        model: Any = getattr(problem.robot, "model")  # noqa: B009 (an ArmCamera: Robot does not declare it)
        data = model.createData()
        vm = _visual_model(problem)
        meshes = vm[2] if vm is not None else []
        gdata = vm[1].createData() if vm is not None else None
        vdata = vm[0].createData() if vm is not None else None
        poses = np.zeros((len(idx), len(meshes), 7), dtype=np.float32)
        joints = np.zeros((len(idx), model.njoints, 3), dtype=np.float32)
        for k, i in enumerate(idx):
            q = np.asarray(run.q[i], dtype=float)
            pin.forwardKinematics(model, data, q)
            joints[k] = np.array([data.oMi[j].translation for j in range(model.njoints)])
            if vm is not None and gdata is not None:
                pin.forwardKinematics(vm[0], vdata, q)
                pin.updateGeometryPlacements(vm[0], vdata, vm[1], gdata)
                for n, link in enumerate(meshes):
                    poses[k, n] = _pose7(gdata.oMg[link["geom_id"]].homogeneous)
        for link in meshes:
            v, f = link["v"], link["f"]
            lo, hi = v.min(axis=0), v.max(axis=0)
            scale = np.where(hi > lo, (hi - lo) / 65535.0, 1.0)
            qv = np.round((v - lo) / scale).astype(np.uint16)
            arrays += [(f"v{link['index']}", qv), (f"f{link['index']}", f.astype(np.uint16))]
            links.append({"name": link["name"], "color": link["color"], "min": lo.tolist(), "scale": scale.tolist()})
        arrays.append(("poses", poses))
        arrays.append(("joints", joints))
        arrays.append(("parents", np.array(model.parents, dtype=np.uint16)))
        skeleton_names = [str(model.names[j]) for j in range(model.njoints)]
        camera_joint = int(model.frames[problem.robot.frame_id].parentJoint)  # type: ignore[attr-defined]
    cams = np.array([_pose7(run.oMc[i]) for i in idx], dtype=np.float32)
    arrays += [("camera", cams), ("path", np.asarray(run.oMc[:, :3, 3], dtype=np.float32)),
               ("target", np.asarray(problem.target_points, dtype=np.float32)),
               ("goal", _pose7(problem.goal_pose.homogeneous).astype(np.float32))]
    buf, layout = bytearray(), {}
    for name, a in arrays:
        while len(buf) % 4:
            buf.append(0)
        a = np.ascontiguousarray(a)
        entry: dict[str, Any] = {"offset": len(buf), "length": int(a.size), "shape": list(a.shape)}
        if a.dtype == np.uint16:
            entry["type"], data = "u16", a.astype("<u2")
        elif name in QUANTISED:  # poses per frame: positions to 0.5 mm, quaternions to 3e-5
            scale = np.array(QUANTISED[name] * (a.shape[-1] // len(QUANTISED[name])), dtype=float)
            entry["type"], entry["scale"] = "i16", [float(1.0 / x) for x in scale[: a.shape[-1]]]
            data = np.clip(np.round(a * scale[: a.shape[-1]]), -32767, 32767).astype("<i2")
        else:
            entry["type"], data = "f32", a.astype("<f4")
        layout[name] = entry
        buf += data.tobytes()
    cam = problem.camera
    centre = problem.target_points.mean(axis=0)
    reach = max(float(np.linalg.norm(problem.start_pose.translation - centre)),
                float(np.linalg.norm(problem.goal_pose.translation - centre)), 0.05)
    path = np.asarray(run.oMc[:, :3, 3], dtype=float)
    path = path[np.isfinite(path).all(axis=1)]
    away = np.linalg.norm(path - centre, axis=1) if len(path) else np.zeros(0)
    framed = path[away <= FRAME_REACH * reach]
    shown = [problem.target_points, problem.goal_pose.translation[None], problem.start_pose.translation[None], framed]
    if not is_free:
        shown.append(joints[0].astype(float))
    allp = np.vstack(shown)
    header = {
        "centre": ((allp.max(axis=0) + allp.min(axis=0)) / 2).tolist(),
        "size": max(float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0))) / 2, 0.1),
        "problem": problem.name, "controller": run.controller, "status": run.status,
        "color": style(run.controller).color, "t": [round(float(run.t[i]), 6) for i in idx],
        "index": [int(i) for i in idx], "t_end": float(run.t[-1]),
        "frames": int(len(idx)), "recorded_steps": int(len(run.t)), "links": links, "skeleton": skeleton_names,
        "camera_joint": camera_joint,
        "free": is_free, "up": [0, -1, 0] if is_free else [0, 0, 1], "layout": layout,
        "intrinsics": {"w": cam.width, "h": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
        "frustum_depth": 0.3 * reach if not is_free else 0.25 * reach,
        "frame_radius": FRAME_REACH * reach, "draw_radius": DRAW_REACH * reach,
        "path_reach": float(away.max()) if len(away) else 0.0,
    }
    return header, bytes(buf)


def render_page(header: dict[str, Any], buffer: bytes) -> str:
    """The HTML page: header as JSON, the buffer gzip + base64, the player inline."""
    blob = base64.b64encode(gzip.compress(buffer, compresslevel=9, mtime=0)).decode()
    title = f"vservo replay: {header['problem']} / {header['controller']} ({header['status']})"
    meta = json.dumps(header, separators=(",", ":")).replace("</", "<\\/")
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{escape(title)}</title>\n'
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n<style>'
            "body{margin:0;font-family:system-ui,sans-serif;background:#fafafa;color:#222}"
            "#bar{display:flex;gap:.8em;align-items:center;padding:.4em .8em;font-size:14px}"
            "#bar b{overflow:hidden;text-overflow:ellipsis;white-space:nowrap;min-width:0}"
            "#slider{flex:1;min-width:6em}"
            "canvas{display:block;width:100%;height:calc(100vh - 5.2em);background:#fff}"
            "#help{font-size:12px;color:#666;padding:0 .8em}</style>\n</head>\n<body>\n"
            f'<div id="bar"><b>{escape(title)}</b><button id="play">pause</button>'
            '<select id="speed"><option value="0.25">0.25x</option><option value="0.5">0.5x</option>'
            '<option value="1" selected>1x</option><option value="2">2x</option></select>'
            '<input id="slider" type="range" min="0" value="0"><span id="time"></span></div>\n'
            '<canvas id="view"></canvas>\n<div id="help">drag: orbit, wheel: zoom, double-click: frame the whole '
            "run, space: play/pause. Camera: its viewing pyramid (goal: dashed); path: grey ahead, coloured behind; "
            'target: black.<span id="far"></span></div>\n'
            f'<script id="replay-meta" type="application/json">{meta}</script>\n'
            f'<script id="replay-data" type="application/octet-stream">{blob}</script>\n'
            f"<script>\n{PLAYER.read_text()}\n</script>\n</body>\n</html>\n")


def write_replay(traj_or_npz: Trajectory | str | Path, out_path: str | Path, fps: int = FPS) -> Path:
    """Write the replay page of a run (a Trajectory or an .npz written by ``Trajectory.save``)."""
    run = load_run(traj_or_npz)
    header, buf = scene(run, fps)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, render_page(header, buf))
    return out


# --- command line --------------------------------------------------------------------------------
def _cmd_replay(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.run).with_suffix(".html")
    from .outputs import output_file

    output_file(out, "--out", create_parents=True)  # writable, before the run file is read and the scene built
    path = write_replay(args.run, out, fps=args.fps)
    print(f"replay written to {path} ({path.stat().st_size / 1024:.0f} kB)")
    return 0


def add_parser(sub: Any) -> None:
    """``vservo replay RUN.npz [--out replay.html]``."""
    p = sub.add_parser("replay", help="a self-contained HTML page that plays a saved run in 3D")
    p.add_argument("run", help="an .npz written by `vservo run --save` (Trajectory.save)")
    p.add_argument("--out", "-o", help="the HTML page (default: RUN.html)")
    p.add_argument("--fps", type=int, default=FPS, help="frames per second of recorded time")
    p.set_defaults(func=_cmd_replay)
