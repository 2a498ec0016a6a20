// vservo report: the image plane, animated (one clock for every controller's panel).
(function () {
  "use strict";
  document.querySelectorAll(".anim").forEach(function (box) {
    var A = JSON.parse(box.querySelector(".anim-data").textContent);
    var nf = A.t.length, k = nf - 1, playing = false, last = null, time = A.t[nf - 1];
    var slider = box.querySelector("input"), btn = box.querySelector("button"), lab = box.querySelector(".anim-t");
    slider.max = String(nf - 1);
    var sc = 260 / (1.1 * A.w), cw = 260, ch = Math.round(1.1 * A.h * sc), dpr = window.devicePixelRatio || 1;
    var panels = A.runs.map(function (r) {
      var fig = document.createElement("figure"), c = document.createElement("canvas"), cap = document.createElement("figcaption");
      c.width = cw * dpr; c.height = ch * dpr; c.style.height = ch + "px";
      cap.textContent = r.controller + " (" + r.status + ")"; cap.style.color = r.color;
      fig.appendChild(c); fig.appendChild(cap); box.querySelector(".anim-panels").appendChild(fig);
      return { r: r, ctx: c.getContext("2d") };
    });
    var X = function (u) { return (u + 0.05 * A.w) * sc; }, Y = function (v) { return (v + 0.05 * A.h) * sc; };
    function draw() {
      panels.forEach(function (P) {
        var g = P.ctx, r = P.r, n = r.px[0].length / 2;
        g.setTransform(dpr, 0, 0, dpr, 0, 0); g.clearRect(0, 0, cw, ch);
        g.fillStyle = "#e6e6e6"; g.fillRect(X(0), Y(0), A.w * sc, A.h * sc);
        g.fillStyle = "#fff"; g.fillRect(X(A.margin), Y(A.margin), (A.w - 2 * A.margin) * sc, (A.h - 2 * A.margin) * sc);
        g.strokeStyle = "#000"; g.lineWidth = 1; g.setLineDash([]); g.strokeRect(X(0), Y(0), A.w * sc, A.h * sc);
        g.strokeStyle = "#000"; g.lineWidth = 1.5;
        A.goal.forEach(function (p) { var x = X(p[0]), y = Y(p[1]); g.beginPath(); g.moveTo(x - 4, y - 4); g.lineTo(x + 4, y + 4);
          g.moveTo(x + 4, y - 4); g.lineTo(x - 4, y + 4); g.stroke(); });
        g.lineWidth = 1;
        A.start.forEach(function (p) { g.beginPath(); g.arc(X(p[0]), Y(p[1]), 3.5, 0, 2 * Math.PI); g.stroke(); });
        g.strokeStyle = r.color; g.lineWidth = 1.4; g.setLineDash(r.dash);
        for (var j = 0; j < n; j++) {
          g.beginPath();
          var pen = false; // a feature behind the camera (stored far off the image) breaks its path
          for (var f = 0; f <= k; f++) { var u = r.px[f][2 * j], v = r.px[f][2 * j + 1];
            if (u <= -9999 || v <= -9999) { pen = false; continue; }
            if (!pen) g.moveTo(X(u), Y(v)); else g.lineTo(X(u), Y(v)); pen = true; }
          g.stroke();
        }
        g.setLineDash([]); g.fillStyle = r.color;
        for (j = 0; j < n; j++) { g.beginPath(); g.arc(X(r.px[k][2 * j]), Y(r.px[k][2 * j + 1]), 3.5, 0, 2 * Math.PI); g.fill(); }
      });
      slider.value = String(k); lab.textContent = "t = " + A.t[k].toFixed(2) + " s";
    }
    function tick(now) {
      if (!playing) { last = null; return; }
      if (last !== null) { time += (now - last) / 1000; if (time > A.t[nf - 1] + 1) time = 0; }
      last = now;
      var j = 0; while (j < nf - 1 && A.t[j + 1] <= time) j++;
      if (j !== k) { k = j; draw(); }
      requestAnimationFrame(tick);
    }
    btn.addEventListener("click", function () { playing = !playing; btn.textContent = playing ? "pause" : "play";
      if (playing) { if (k >= nf - 1) { k = 0; time = 0; } else time = A.t[k]; requestAnimationFrame(tick); } });
    slider.addEventListener("input", function () { playing = false; btn.textContent = "play"; k = +slider.value; time = A.t[k]; draw(); });
    box.vservoAnim = { frames: nf, panels: panels.length, setFrame: function (i) { k = i; draw(); } };
    draw();
  });
})();
