// The forestseg point viewer: a small perspective point renderer on a 2D canvas with a per-pixel depth
// buffer in an ImageData, so it runs anywhere (headless, no GPU). Written for forestseg; loaded by
// forestseg.report.html and inlined into every page.
(function () {
  "use strict";
  var VIRIDIS = [[128, 128, 128], [128, 128, 128]];  // replaced by the page's ramp (forestseg.report.RAMP)
  function ramp(t) {
    if (!(t >= 0)) t = 0; if (t > 1) t = 1;
    var s = t * (VIRIDIS.length - 1), i = Math.min(Math.floor(s), VIRIDIS.length - 2), f = s - i;
    var a = VIRIDIS[i], b = VIRIDIS[i + 1];
    return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f];
  }
  function bytes(b64) {
    var bin = atob(b64), n = bin.length, u = new Uint8Array(n);
    for (var i = 0; i < n; i++) u[i] = bin.charCodeAt(i);
    return u;
  }
  function decode(b64) { return new Float32Array(bytes(b64).buffer); }
  // The colour of every category comes with the field, from Python's palette (forestseg.report).
  function palette(f) {
    if (!f.colors) {
      var vals = decode(f.palette), rgb = bytes(f.paletteRGB);
      f.colors = {};
      for (var j = 0; j < vals.length; j++) f.colors[vals[j]] = [rgb[3 * j], rgb[3 * j + 1], rgb[3 * j + 2]];
    }
    return f.colors;
  }
  function catColor(f, v) { return palette(f)[v] || [200, 200, 200]; }
  function fmt(v) {
    var a = Math.abs(v);
    return (a !== 0 && (a >= 1e5 || a < 1e-2)) ? v.toExponential(2) : (+v.toFixed(2)).toString();
  }
  function rgbCss(c) { return "rgb(" + Math.round(c[0]) + "," + Math.round(c[1]) + "," + Math.round(c[2]) + ")"; }

  function Viewer(root) {
    var data = JSON.parse(root.querySelector("script.fsv-data").textContent);
    var canvas = root.querySelector("canvas"), ctx = canvas.getContext("2d");
    var select = root.querySelector("select.fsv-field"), sizeSel = root.querySelector("select.fsv-size");
    var legend = root.querySelector(".fsv-legend"), info = root.querySelector(".fsv-info");
    var pos = decode(data.xyz), n = data.n, R = data.radius;
    if (data.ramp && data.ramp.length > 1) VIRIDIS = data.ramp;
    var fields = data.fields;
    var col = new Uint8Array(n * 3);
    var Z0 = 1.3, view = { yaw: -0.65, elev: 0.45, zoom: Z0, panX: 0, panY: 0 };
    var W = 0, H = 0, img = null, buf32 = null, depth = null, dirty = true, BG = [22, 27, 36];

    fields.forEach(function (f, k) {
      var o = document.createElement("option"); o.value = k; o.textContent = f.name; select.appendChild(o);
      if (f.name === data.colorBy) select.value = String(k);
    });
    info.textContent = n.toLocaleString("en") + (n < data.total ? " of " + data.total.toLocaleString("en") : "")
      + " points";

    function colorize() {
      var k = parseInt(select.value, 10), f = fields[k];
      legend.textContent = "";
      if (!f) { col.fill(200); return; }
      if (!f.values) f.values = decode(f.data);
      var v = f.values, i, c;
      if (f.kind === "category") {
        var cache = {};
        for (i = 0; i < n; i++) {
          c = cache[v[i]]; if (!c) c = cache[v[i]] = catColor(f, v[i]);
          col[3 * i] = c[0]; col[3 * i + 1] = c[1]; col[3 * i + 2] = c[2];
        }
        var title = document.createElement("div");
        title.textContent = f.name + " (" + f.nCategories + " values)"; legend.appendChild(title);
        var shown = f.categories.slice(0, 12).sort(function (a, b) { return a - b; });
        shown.forEach(function (val) {
          var s = document.createElement("span"), sw = document.createElement("i");
          s.className = "fsv-sw"; sw.style.background = rgbCss(catColor(f, Math.fround(val)));
          s.appendChild(sw); s.appendChild(document.createTextNode(fmt(val))); legend.appendChild(s);
        });
        if (f.nCategories > shown.length) legend.appendChild(document.createTextNode(" …"));
      } else {
        var lo = f.lo, span = (f.hi - f.lo) || 1;
        for (i = 0; i < n; i++) {
          c = ramp((v[i] - lo) / span);
          col[3 * i] = c[0]; col[3 * i + 1] = c[1]; col[3 * i + 2] = c[2];
        }
        var t = document.createElement("div"); t.textContent = f.name; legend.appendChild(t);
        var bar = document.createElement("div"); bar.className = "fsv-ramp";
        bar.style.background = "linear-gradient(to right," + VIRIDIS.map(rgbCss).join(",") + ")";
        legend.appendChild(bar);
        var labels = document.createElement("div"); labels.className = "fsv-ramp-labels";
        [f.lo, (f.lo + f.hi) / 2, f.hi].forEach(function (x) {
          var s = document.createElement("span"); s.textContent = fmt(x); labels.appendChild(s);
        });
        legend.appendChild(labels);
      }
      request();
    }

    function resize() {
      var dpr = Math.min(window.devicePixelRatio || 1, 2);
      var w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (w === W && h === H) return;
      W = canvas.width = w; H = canvas.height = h;
      img = ctx.createImageData(W, H); buf32 = new Uint32Array(img.data.buffer); depth = new Float32Array(W * H);
      request();
    }

    function draw() {
      dirty = false;
      if (!img) return;
      var bg = (255 << 24) | (BG[2] << 16) | (BG[1] << 8) | BG[0];
      buf32.fill(bg); depth.fill(Infinity);
      var cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), ce = Math.cos(view.elev), se = Math.sin(view.elev);
      var scale = view.zoom * 0.92 * Math.min(W, H) / (2 * R), dist = 3 * R;
      var ox = W / 2 + view.panX, oy = H / 2 + view.panY;
      var s = parseInt(sizeSel.value, 10) * (Math.min(window.devicePixelRatio || 1, 2) > 1.5 ? 2 : 1);
      var half = s >> 1, i, x, y, z, x1, y1, up, d, f, px, py, r, g, b, shade, packed, a, q, row, idx;
      for (i = 0; i < n; i++) {
        x = pos[3 * i]; y = pos[3 * i + 1]; z = pos[3 * i + 2];
        x1 = x * cy - y * sy; y1 = x * sy + y * cy;
        up = z * ce + y1 * se; d = y1 * ce - z * se;
        f = dist / (dist + d);
        if (f <= 0) continue;
        px = Math.round(ox + x1 * scale * f) - half; py = Math.round(oy - up * scale * f) - half;
        if (px < -s || py < -s || px >= W || py >= H) continue;
        shade = 1.08 - 0.38 * (d + R) / (2 * R);
        if (shade > 1) shade = 1; else if (shade < 0.55) shade = 0.55;
        r = col[3 * i] * shade; g = col[3 * i + 1] * shade; b = col[3 * i + 2] * shade;
        packed = (255 << 24) | ((b & 255) << 16) | ((g & 255) << 8) | (r & 255);
        for (q = 0; q < s; q++) {
          row = py + q; if (row < 0 || row >= H) continue;
          for (a = 0; a < s; a++) {
            var cx = px + a; if (cx < 0 || cx >= W) continue;
            idx = row * W + cx;
            if (d < depth[idx]) { depth[idx] = d; buf32[idx] = packed; }
          }
        }
      }
      ctx.putImageData(img, 0, 0);
    }
    function request() {
      if (dirty) return; dirty = true;
      if (window.requestAnimationFrame) window.requestAnimationFrame(draw); else setTimeout(draw, 16);
    }

    var drag = null;
    canvas.addEventListener("pointerdown", function (e) {
      drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 || e.button === 1 };
      try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic or finished pointer */ }
      e.preventDefault();
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      var dx = e.clientX - drag.x, dy = e.clientY - drag.y, dpr = W / Math.max(canvas.clientWidth, 1);
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) { view.panX += dx * dpr; view.panY += dy * dpr; }
      else {
        view.yaw += dx * 0.008;
        view.elev = Math.max(-Math.PI / 2, Math.min(Math.PI / 2, view.elev + dy * 0.008));
      }
      request();
    });
    function end() { drag = null; }
    canvas.addEventListener("pointerup", end); canvas.addEventListener("pointercancel", end);
    canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      view.zoom = Math.max(0.05, Math.min(200, view.zoom * Math.exp(-e.deltaY * 0.0015)));
      request();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () {
      view.yaw = -0.65; view.elev = 0.45; view.zoom = Z0; view.panX = 0; view.panY = 0; request();
    });
    root.querySelectorAll("button[data-view]").forEach(function (btn) {
      btn.addEventListener("click", function () {
        var v = btn.getAttribute("data-view");
        view.panX = 0; view.panY = 0; view.zoom = Z0;
        if (v === "top") { view.yaw = 0; view.elev = Math.PI / 2; }
        else if (v === "side") { view.yaw = 0; view.elev = 0; }
        else { view.yaw = -0.65; view.elev = 0.45; }
        request();
      });
    });
    select.addEventListener("change", colorize);
    sizeSel.addEventListener("change", request);
    window.addEventListener("resize", resize);
    resize(); colorize(); draw();
  }
  function start() {
    var roots = document.querySelectorAll(".fsv");
    for (var i = 0; i < roots.length; i++) {
      try { Viewer(roots[i]); }
      catch (err) { var p = roots[i].querySelector(".fsv-info"); if (p) p.textContent = "viewer error: " + err; }
    }
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start); else start();
})();
