// vservo replay player: a canvas-2D renderer (painter's algorithm, flat shading), no library, no network.
(async function () {
  "use strict";
  const meta = JSON.parse(document.getElementById("replay-meta").textContent);
  const b64 = document.getElementById("replay-data").textContent.trim();
  const raw = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const stream = new Blob([raw]).stream().pipeThrough(new DecompressionStream("gzip"));
  const buf = await new Response(stream).arrayBuffer();
  const arr = (name) => {
    const L = meta.layout[name];
    if (!L) return null;
    if (L.type === "u16") return new Uint16Array(buf, L.offset, L.length);
    if (L.type === "f32") return new Float32Array(buf, L.offset, L.length);
    const q = new Int16Array(buf, L.offset, L.length), out = new Float32Array(L.length), n = L.scale.length;
    for (let i = 0; i < q.length; i++) out[i] = q[i] * L.scale[i % n];
    return out;
  };
  const links = meta.links.map((l, i) => {
    const qv = arr("v" + i), f = arr("f" + i), v = new Float32Array(qv.length);
    for (let k = 0; k < qv.length; k++) v[k] = l.min[k % 3] + qv[k] * l.scale[k % 3];
    return { name: l.name, color: l.color, v, f, w: new Float32Array(qv.length) };
  });
  const poses = arr("poses"), joints = arr("joints"), parents = arr("parents");
  const cams = arr("camera"), path = arr("path"), target = arr("target"), goal = arr("goal");
  const nl = links.length, nj = meta.skeleton.length, nf = meta.frames, T = meta.t;
  const K = meta.intrinsics;

  // --- maths ---
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };
  function rot(p, o, x, y, z) { // rotate (x, y, z) by the quaternion p[o+3..o+6] (x y z w), then translate
    const qx = p[o + 3], qy = p[o + 4], qz = p[o + 5], qw = p[o + 6];
    const tx = 2 * (qy * z - qz * y), ty = 2 * (qz * x - qx * z), tz = 2 * (qx * y - qy * x);
    return [x + qw * tx + (qy * tz - qz * ty) + p[o], y + qw * ty + (qz * tx - qx * tz) + p[o + 1],
            z + qw * tz + (qx * ty - qy * tx) + p[o + 2]];
  }

  // --- scene bounds and the orbit view ---
  const tpts = [];
  for (let i = 0; i < target.length; i += 3) tpts.push([target[i], target[i + 1], target[i + 2]]);
  const c0 = meta.centre, size = meta.size; // from the target, the goal, the arm and the nearby path
  const up = meta.up;
  const e1 = norm(Math.abs(up[0]) < 0.9 ? cross(up, [1, 0, 0]) : cross(up, [0, 1, 0])), e2 = cross(up, e1);
  // auto: the view frames the run (again on resize) until the user zooms or orbits
  const view = { az: meta.free ? 0.9 : -2.3, el: 0.45, dist: 3.4 * size, centre: c0, auto: true };
  const canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
  let W = 0, H = 0, F = 1, eye, R, U, Fw;
  function axes() { // view direction (centre -> eye), right and up of the screen
    const ce = Math.cos(view.el), se = Math.sin(view.el), ca = Math.cos(view.az), sa = Math.sin(view.az);
    const dir = [0, 1, 2].map((a) => ce * (ca * e1[a] + sa * e2[a]) + se * up[a]);
    const fw = [-dir[0], -dir[1], -dir[2]], r = norm(cross(fw, up));
    return [dir, r, cross(r, fw)];
  }
  // what the view must hold: the target, the camera's pyramid at every frame (the goal's too), the arm's
  // joints, the path (up to meta.frame_radius from the target: a diverging run is framed where it starts)
  const pyramid = (c, o) => { const d = meta.frustum_depth;
    return [[c[o], c[o + 1], c[o + 2]], ...[[0, 0], [K.w, 0], [K.w, K.h], [0, K.h]].map(([u, v]) =>
      rot(c, o, (u - K.cx) / K.fx * d, (v - K.cy) / K.fy * d, d))]; };
  const held = [...tpts, ...pyramid(goal, 0)];
  const near = (p) => p.every(Number.isFinite) && Math.hypot(...sub(p, c0)) <= meta.frame_radius;
  for (let k = 0; k < nf; k++) if (near([cams[7 * k], cams[7 * k + 1], cams[7 * k + 2]])) held.push(...pyramid(cams, 7 * k));
  if (meta.free && tpts.length) { // the world axes drawn at the target
    const o = [0, 1, 2].map((a) => tpts.reduce((m, p) => m + p[a] / tpts.length, 0));
    for (let a = 0; a < 3; a++) { const e = o.slice(); e[a] += 0.3 * size; held.push(e); }
  }
  for (let i = 0; i < path.length; i += 3) {
    const p = [path[i], path[i + 1], path[i + 2]];
    if (near(p)) held.push(p);
  }
  if (joints) for (let i = 0; i < joints.length; i += 3) held.push([joints[i], joints[i + 1], joints[i + 2]]);
  for (const k of new Set([0, nf >> 1, nf - 1])) { // the meshes at the start, middle and end (every 4th vertex)
    for (let l = 0; l < nl; l++) {
      const v = links[l].v, o = (k * nl + l) * 7;
      for (let i = 0; i < v.length; i += 12) held.push(rot(poses, o, v[i], v[i + 1], v[i + 2]));
    }
  }
  function fit() { // centre and distance that put every held point inside the canvas (8 % margin)
    const [dir, r, u] = axes();
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    const pr = held.map((p) => [dot(p, r), dot(p, u), dot(p, dir)]);
    for (const q of pr) for (let a = 0; a < 3; a++) { lo[a] = Math.min(lo[a], q[a]); hi[a] = Math.max(hi[a], q[a]); }
    const mid = [0, 1, 2].map((a) => (lo[a] + hi[a]) / 2);
    view.centre = [0, 1, 2].map((a) => mid[0] * r[a] + mid[1] * u[a] + mid[2] * dir[a]);
    const w = canvas.clientWidth || 1, h = canvas.clientHeight || 1, f = (h / 2) / Math.tan(0.35);
    let dist = 0.2 * size;
    for (const q of pr) {
      const depth = q[2] - mid[2]; // towards the eye
      dist = Math.max(dist, depth + f * Math.abs(q[0] - mid[0]) / (0.42 * w), depth + f * Math.abs(q[1] - mid[1]) / (0.42 * h),
                      depth + 0.05 * size);
    }
    view.dist = dist;
  }
  function setup() {
    const dpr = window.devicePixelRatio || 1;
    W = canvas.clientWidth; H = canvas.clientHeight;
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    F = (H / 2) / Math.tan(0.35);
    const [dir, r, u] = axes();
    eye = [0, 1, 2].map((a) => view.centre[a] + view.dist * dir[a]);
    Fw = [-dir[0], -dir[1], -dir[2]]; R = r; U = u;
  }
  if (meta.path_reach > meta.frame_radius) {
    document.getElementById("far").textContent = ` The camera's path leaves the view: it goes ${meta.path_reach.toPrecision(3)} m ` +
      `from the target (framed: up to ${meta.frame_radius.toPrecision(2)} m).`;
  }
  function proj(p) { // world -> [sx, sy, depth] (depth <= 0: behind the eye)
    const r = sub(p, eye), z = dot(r, Fw);
    return [W / 2 + F * dot(r, R) / z, H / 2 - F * dot(r, U) / z, z];
  }
  function line(a, b, color, width, dash) {
    const p = proj(a), q = proj(b);
    if (p[2] < 1e-3 || q[2] < 1e-3) return;
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
    ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
  }
  function frustum(c, o, color, width, dash) {
    const d = meta.frustum_depth, apex = [c[o], c[o + 1], c[o + 2]];
    const corners = [[0, 0], [K.w, 0], [K.w, K.h], [0, K.h]].map(([u, v]) =>
      rot(c, o, (u - K.cx) / K.fx * d, (v - K.cy) / K.fy * d, d));
    for (let i = 0; i < 4; i++) { line(apex, corners[i], color, width, dash); line(corners[i], corners[(i + 1) % 4], color, width, dash); }
    const top = rot(c, o, 0, (-0.15 * K.h - K.cy) / K.fy * d, d); // a tick above the image's top edge: image "up"
    line(corners[0], top, color, width, dash); line(top, corners[1], color, width, dash);
  }

  // --- drawing one frame ---
  const light = norm([0.35, 0.55, -1.0]);
  const state = { frame: 0, time: 0, playing: true, speed: 1, drawnTriangles: 0, dirty: true };
  function draw() {
    setup();
    ctx.clearRect(0, 0, W, H);
    const k = state.frame;
    if (!meta.free) { // floor grid at z = 0
      const step = Math.pow(10, Math.floor(Math.log10(size))) / 2, n = Math.ceil(1.5 * size / step);
      const gx = Math.round(c0[0] / step) * step, gy = Math.round(c0[1] / step) * step;
      for (let i = -n; i <= n; i++) {
        line([gx + i * step, gy - n * step, 0], [gx + i * step, gy + n * step, 0], "#e4e4e4", 1);
        line([gx - n * step, gy + i * step, 0], [gx + n * step, gy + i * step, 0], "#e4e4e4", 1);
      }
    }
    if (meta.free) { // world axes at the target: x red, y green, z blue
      const o = tpts.reduce((a, p) => [a[0] + p[0] / tpts.length, a[1] + p[1] / tpts.length, a[2] + p[2] / tpts.length], [0, 0, 0]);
      ["#d33", "#3a3", "#33d"].forEach((col, a) => { const e = o.slice(); e[a] += 0.3 * size; line(o, e, col, 1.5); });
    }
    const tris = [];
    for (let l = 0; l < nl; l++) {
      const L = links[l], o = (k * nl + l) * 7, v = L.v, w = L.w;
      for (let i = 0; i < v.length; i += 3) {
        const p = proj(rot(poses, o, v[i], v[i + 1], v[i + 2]));
        w[i] = p[0]; w[i + 1] = p[1]; w[i + 2] = p[2];
      }
      const f = L.f, col = L.color, tint = l % 2 ? 0.86 : 1.0;
      for (let i = 0; i < f.length; i += 3) {
        const a = 3 * f[i], b = 3 * f[i + 1], c = 3 * f[i + 2];
        if (w[a + 2] < 1e-3 || w[b + 2] < 1e-3 || w[c + 2] < 1e-3) continue;
        // normal in view space from the unprojected points (x*z/F, y*z/F, z)
        const A = [(w[a] - W / 2) * w[a + 2], -(w[a + 1] - H / 2) * w[a + 2], F * w[a + 2]];
        const B = [(w[b] - W / 2) * w[b + 2], -(w[b + 1] - H / 2) * w[b + 2], F * w[b + 2]];
        const C = [(w[c] - W / 2) * w[c + 2], -(w[c + 1] - H / 2) * w[c + 2], F * w[c + 2]];
        const nrm = norm(cross(sub(B, A), sub(C, A)));
        const s = (0.3 + 0.7 * Math.abs(dot(nrm, light))) * tint;
        tris.push([w[a + 2] + w[b + 2] + w[c + 2], w[a], w[a + 1], w[b], w[b + 1], w[c], w[c + 1],
                   `rgb(${Math.round(255 * col[0] * s)},${Math.round(255 * col[1] * s)},${Math.round(255 * col[2] * s)})`]);
      }
    }
    tris.sort((x, y) => y[0] - x[0]);
    ctx.setLineDash([]); ctx.lineWidth = 0.6; ctx.lineJoin = "round";
    for (const t of tris) {
      ctx.fillStyle = t[7]; ctx.strokeStyle = t[7];
      ctx.beginPath(); ctx.moveTo(t[1], t[2]); ctx.lineTo(t[3], t[4]); ctx.lineTo(t[5], t[6]); ctx.closePath();
      ctx.fill(); ctx.stroke();
    }
    state.drawnTriangles = tris.length;
    if (joints && nl === 0) { // no meshes: the kinematic skeleton
      for (let j = 1; j < nj; j++) {
        const o = (k * nj + j) * 3, po = (k * nj + parents[j]) * 3;
        line([joints[po], joints[po + 1], joints[po + 2]], [joints[o], joints[o + 1], joints[o + 2]], "#555", 4);
      }
      const o = (k * nj + meta.camera_joint) * 3; // the last link carries the camera
      line([joints[o], joints[o + 1], joints[o + 2]], [cams[7 * k], cams[7 * k + 1], cams[7 * k + 2]], "#555", 4);
    }
    // the camera's path: grey ahead, coloured behind; points far outside the scene are cut
    const now = meta.index[k], np = path.length / 3;
    for (let i = 1; i < np; i++) {
      const a = [path[3 * i - 3], path[3 * i - 2], path[3 * i - 1]], b = [path[3 * i], path[3 * i + 1], path[3 * i + 2]];
      if (Math.hypot(...sub(b, c0)) > meta.draw_radius || Math.hypot(...sub(a, c0)) > meta.draw_radius) continue;
      line(a, b, i <= now ? meta.color : "#bbbbbb", i <= now ? 2.5 : 1.5);
    }
    for (let i = 0; i < tpts.length; i++) line(tpts[i], tpts[(i + 1) % tpts.length], "#111", 1.5);
    for (const p of tpts) {
      const s = proj(p);
      if (s[2] > 0) { ctx.fillStyle = "#111"; ctx.beginPath(); ctx.arc(s[0], s[1], 4, 0, 2 * Math.PI); ctx.fill(); }
    }
    frustum(goal, 0, "#777", 1.2, [5, 4]);
    frustum(cams, k * 7, meta.color, 2.2);
    ctx.setLineDash([]);
    document.getElementById("time").textContent = `t = ${T[k].toFixed(2)} s / ${meta.t_end.toFixed(2)} s`;
    slider.value = String(k);
    state.dirty = false;
  }

  // --- controls and playback at the recorded rate ---
  const slider = document.getElementById("slider"), play = document.getElementById("play");
  slider.max = String(nf - 1);
  const frameAt = (t) => { let lo = 0, hi = nf - 1; while (lo < hi) { const m = (lo + hi + 1) >> 1; if (T[m] <= t) lo = m; else hi = m - 1; } return lo; };
  function setFrame(k) { state.frame = Math.max(0, Math.min(nf - 1, k)); state.time = T[state.frame]; state.dirty = true; }
  slider.addEventListener("input", () => { state.playing = false; play.textContent = "play"; setFrame(+slider.value); });
  const toggle = () => { state.playing = !state.playing; play.textContent = state.playing ? "pause" : "play";
    if (state.playing && state.frame >= nf - 1) setFrame(0); };
  play.addEventListener("click", toggle);
  document.addEventListener("keydown", (e) => { if (e.code === "Space") { e.preventDefault(); toggle(); } });
  document.getElementById("speed").addEventListener("change", (e) => { state.speed = +e.target.value; });
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    view.az -= (e.clientX - drag[0]) * 0.008; view.el = Math.max(-1.5, Math.min(1.5, view.el + (e.clientY - drag[1]) * 0.008));
    drag = [e.clientX, e.clientY]; view.auto = false; state.dirty = true;
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.dist *= Math.exp(e.deltaY * 0.001); view.auto = false;
    state.dirty = true; }, { passive: false });
  canvas.addEventListener("dblclick", () => { view.auto = true; fit(); state.dirty = true; });
  window.addEventListener("resize", () => { if (view.auto) fit(); state.dirty = true; });
  let last = null;
  function tick(now) {
    if (last !== null && state.playing) {
      state.time += (now - last) / 1000 * state.speed;
      if (state.time > meta.t_end + 1.0) state.time = 0; // hold the last frame a second, then loop
      const k = frameAt(state.time);
      if (k !== state.frame) { state.frame = k; state.dirty = true; }
    }
    last = now;
    if (state.dirty) draw();
    requestAnimationFrame(tick);
  }
  // framed(): the share of the held points that project inside the canvas (1 = the whole run is in view)
  const framed = () => { setup(); state.dirty = true; // setup() cleared the canvas: draw again
    return held.filter((p) => { const s = proj(p);
      return s[2] > 0 && s[0] >= 0 && s[0] <= W && s[1] >= 0 && s[1] <= H; }).length / held.length; };
  window.vservoReplay = { meta, links: links.map((l) => l.name), skeleton: meta.skeleton, frames: nf, state, setFrame,
    draw: () => { draw(); return state.drawnTriangles; }, framed, view, ready: true };
  fit();
  draw();
  requestAnimationFrame(tick);
})().catch((err) => { console.error("replay failed: " + err); document.body.insertAdjacentHTML("beforeend", `<p>replay failed: ${err}</p>`); });
