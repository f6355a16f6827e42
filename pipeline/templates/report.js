// The interaction of report.html (pipeline/html.py): plain JavaScript, no library, no network.
// Poses are [x, y, θ] (world, radians); points are [x, y]. The script computes in world coordinates
// and draws in the page frame (view.frame: a point p at (p − center) · scale, inside the SVG group that
// flips y), where the numbers stay near 1000 whatever the linkage's size and place: browsers draw SVG
// in single precision.
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("fourbar-data").textContent);
  var view = data.view;
  var fb = view.fourbar;
  var DEG = 180 / Math.PI;

  function $(id) { return document.getElementById(id); }
  function apply(pose, m) {
    var c = Math.cos(pose[2]), s = Math.sin(pose[2]);
    return [c * m[0] - s * m[1] + pose[0], s * m[0] + c * m[1] + pose[1]];
  }
  var frame = view.frame || { center: [0, 0], scale: 1 };
  function page(p) { return [(p[0] - frame.center[0]) * frame.scale, (p[1] - frame.center[1]) * frame.scale]; }
  function pts(list) { return list.map(function (w) { var p = page(w); return p[0] + "," + p[1]; }).join(" "); }
  function fmt(v, d) { return (Math.round(v * Math.pow(10, d)) / Math.pow(10, d)).toFixed(d); }
  // a coordinate: decimals for about 5 significant digits of the linkage's size (it may be 1e-5 long,
  // or 25 long and 1e7 from the origin), the task's unit once after the pair
  var unit = view.units ? " " + view.units : "";
  var decimals = Math.max(0, Math.min(12, 4 - Math.floor(Math.log10(view.size > 0 ? view.size : 1))));
  function len(v) { return v.toFixed(decimals); }
  // an angle in degrees within (−180°, 180°], as the table gives it
  function wrapDeg(a) { var w = ((a + 180) % 360 + 360) % 360 - 180; return w === -180 ? 180 : w; }

  // The driven dyad (pipeline.fourbar.dyad_solve): pivot P0 carries the crank (radius r, coupler pin
  // p); the other pin q is at distance h from the crank pin and rho from the other pivot Q0, on the
  // side `sign` of the line from the crank pin to Q0.
  function dyad(linkage, pivot) {
    var k = pivot === "B0" ? 1 : 0;
    var p = linkage.coupler[k], q = linkage.coupler[1 - k];
    return { P0: linkage.ground[k], Q0: linkage.ground[1 - k], p: p, q: q,
             r: k ? linkage.follower : linkage.crank, rho: k ? linkage.crank : linkage.follower,
             h: Math.hypot(q[0] - p[0], q[1] - p[1]) };
  }
  // The coupler pose at crank angle phi (radians) and assembly sign (±1); null if it does not assemble.
  function poseAt(d, phi, sign) {
    var Ax = d.P0[0] + d.r * Math.cos(phi), Ay = d.P0[1] + d.r * Math.sin(phi);
    var vx = d.Q0[0] - Ax, vy = d.Q0[1] - Ay, e = Math.hypot(vx, vy);
    var ux = vx / e, uy = vy / e;
    var x = (d.h * d.h - d.rho * d.rho + e * e) / (2 * e), h2 = d.h * d.h - x * x;
    if (!(h2 >= -view.dead_point_tol * d.h * d.h)) { return null; }
    var height = sign * Math.sqrt(Math.max(h2, 0));
    var Bx = Ax + ux * x - uy * height, By = Ay + uy * x + ux * height;
    // rotation e^{iθ} = (B − A) conj(q − p) / h², translation t = A − rot p
    var dx = d.q[0] - d.p[0], dy = d.q[1] - d.p[1], wx = Bx - Ax, wy = By - Ay, hh = d.h * d.h;
    var rc = (wx * dx + wy * dy) / hh, rs = (wy * dx - wx * dy) / hh;
    return [Ax - (rc * d.p[0] - rs * d.p[1]), Ay - (rs * d.p[0] + rc * d.p[1]), Math.atan2(rs, rc)];
  }

  // Draw a linkage (ids with `prefix`) with its coupler at `pose`.
  function drawLinkage(prefix, linkage, pose) {
    var scene = $(prefix + "scene");
    if (!scene || !linkage) { return; }
    var group = scene.querySelector(".linkage");
    if (!pose) { group.classList.add("broken"); return; }
    group.classList.remove("broken");
    group.setAttribute("visibility", "visible");
    var a = apply(pose, linkage.coupler[0]), b = apply(pose, linkage.coupler[1]);
    var A0 = linkage.ground[0], B0 = linkage.ground[1];
    setLine($(prefix + "link-a"), A0, a);
    setLine($(prefix + "link-b"), B0, b);
    $(prefix + "coupler").setAttribute("points", pts([a, b, [pose[0], pose[1]]]));
    $(prefix + "body").setAttribute("points", pts(view.outline.map(function (m) { return apply(pose, m); })));
    setCircle($(prefix + "pin-a"), a);
    setCircle($(prefix + "pin-b"), b);
  }
  function setLine(el, w, v) {
    var p = page(w), q = page(v);
    el.setAttribute("x1", p[0]); el.setAttribute("y1", p[1]); el.setAttribute("x2", q[0]); el.setAttribute("y2", q[1]);
  }
  function setCircle(el, w) { var p = page(w); el.setAttribute("cx", p[0]); el.setAttribute("cy", p[1]); }

  var scene = $("scene"), slider = $("crank"), playButton = $("play");
  var state = { angle: 0, sign: 1, frame: -1, target: -1, playing: false };
  var frames = view.frames;
  var d = fb ? dyad(fb, view.pivot) : null;

  // The crank torque at the crank's angle (view.dynamics: the sweep's samples, unwrapped angles):
  // the nearest sample on the sweep's assembly sign, the cursor on the chart and the readout; hidden
  // where the crank is off the driven range (or the linkage does not assemble there).
  var dyn = view.dynamics;
  function wrapRad(a) { return a - 2 * Math.PI * Math.round(a / (2 * Math.PI)); }
  function showTorque(angle, sign, assembled) {
    var marker = $("torque-marker"), readout = $("torque-readout");
    if (!dyn || !marker || !readout) { return; }
    var best = -1, gap = Infinity;
    if (assembled && sign * dyn.sigma > 0) {
      for (var k = 0; k < dyn.angle.length; k++) {
        var g = Math.abs(wrapRad(angle - dyn.angle[k]));
        if (g < gap) { gap = g; best = k; }
      }
    }
    if (best < 0 || gap > dyn.tolerance) {
      marker.setAttribute("visibility", "hidden");
      marker.removeAttribute("data-sample");
      var swept = dyn.sigma < 0 ? "−1" : "+1";
      readout.textContent = !assembled ? "torque: the linkage does not assemble here" :
        sign * dyn.sigma > 0 ? "torque: the crank is off the driven range here (swept at " + dyn.rpm + " rpm)" :
        "torque: the other assembly sign (the sweep drove σ = " + swept + ")";
      return;
    }
    $("torque-cursor").setAttribute("x1", dyn.x[best]);
    $("torque-cursor").setAttribute("x2", dyn.x[best]);
    $("torque-dot").setAttribute("cx", dyn.x[best]);
    $("torque-dot").setAttribute("cy", dyn.y[best]);
    marker.setAttribute("visibility", "visible");
    marker.setAttribute("data-sample", String(best));
    readout.textContent = "at φ = " + fmt(wrapDeg(dyn.angle[best] * DEG), 1) + "°: torque " +
      dyn.torque[best].toPrecision(4) + " N·m, power " + dyn.power[best].toPrecision(4) + " W (" +
      dyn.rpm + " rpm)";
  }

  function showPose(pose, angle, sign) {
    drawLinkage("", fb, pose);
    showTorque(angle, sign, !!pose);
    state.angle = angle;
    state.sign = sign;
    slider.value = String(angle * DEG);
    $(sign < 0 ? "sign-minus" : "sign-plus").checked = true;
    $("crank-readout").textContent = "φ = " + fmt(wrapDeg(angle * DEG), 2) + "° at " + view.pivot + ", σ = " +
      (sign < 0 ? "−1" : "+1") + (pose ? "" : ": does not assemble here");
    $("pose-readout").textContent = pose ? "· coupler at x = " + len(pose[0]) + ", y = " + len(pose[1]) +
      unit + ", θ = " + fmt(wrapDeg(pose[2] * DEG), 2) + "°" : "";
  }
  function setCrank(angle, sign) {
    select(-1);
    showPose(poseAt(d, angle, sign), angle, sign);
    $("frame-readout").textContent = "crank set by hand (analytic pose)";
  }
  function showFrame(k) {
    state.frame = k;
    scene.setAttribute("data-frame", String(k));
    showPose(frames.pose[k], frames.angle[k], frames.sign[k]);
    $("frame-readout").textContent = frames.source + " frame " + (k + 1) + "/" + frames.pose.length +
      (frames.time.length ? " (step " + frames.step[k] + ", t = " + fmt(frames.time[k], 3) + " s)" : "");
  }

  // Targets: hover highlights the row and the outlines; a click on a row or a target selects it.
  var rows = Array.prototype.slice.call(document.querySelectorAll("#targets tbody tr"));
  function marks(j) { return document.querySelectorAll('[data-target="' + j + '"]'); }
  function hover(j, on) {
    Array.prototype.forEach.call(marks(j), function (el) {
      el.classList.toggle(el.tagName === "TR" ? "hover" : "hl", on);
    });
  }
  function select(j) {
    rows.forEach(function (r, i) { r.classList.toggle("selected", i === j); });
    Array.prototype.forEach.call(document.querySelectorAll(".sel"), function (el) { el.classList.remove("sel"); });
    Array.prototype.forEach.call(marks(j), function (el) { if (el.tagName !== "TR") { el.classList.add("sel"); } });
    state.target = j;
    scene.setAttribute("data-selected", String(j));
  }
  function goToTarget(j) {
    var c = view.closest[j];
    if (!c) { return; }
    pause();
    select(j);
    showPose(c.pose, c.angle, c.sign);
    $("frame-readout").textContent = "closest pose of target " + j;
    if (view.published && view.published.closest) {
      drawLinkage("pub-", view.published.fourbar, view.published.closest[j]);
    }
  }
  Array.prototype.forEach.call(document.querySelectorAll("[data-target]"), function (el) {
    var j = Number(el.getAttribute("data-target"));
    el.addEventListener("mouseenter", function () { hover(j, true); });
    el.addEventListener("mouseleave", function () { hover(j, false); });
    el.addEventListener("click", function () {
      goToTarget(j);
      if (el.tagName !== "TR" && rows[j]) { rows[j].scrollIntoView({ block: "nearest" }); }
    });
    if (el.tagName === "TR") {
      el.addEventListener("keydown", function (ev) {
        if (ev.key === "Enter" || ev.key === " ") { ev.preventDefault(); goToTarget(j); }  // (Space: no page scroll)
      });
    }
  });

  // Play / pause along the embedded (simulated) motion.
  var last = null;
  function tick(now) {
    if (!state.playing) { return; }
    if (last === null) { last = now; }
    var n = frames.pose.length, perFrame = 1000 * view.play_seconds / n;
    var step = Math.floor((now - last) / perFrame);
    if (step >= 1) {
      last += step * perFrame;  // (the rest of a frame carries over: the pace is the display's own)
      showFrame((state.frame + step) % n);
    }
    requestAnimationFrame(tick);
  }
  function play() {
    if (!frames) { return; }
    select(-1);
    state.playing = true;
    last = null;
    playButton.textContent = "❚❚ pause";
    if (state.frame < 0) { showFrame(0); }
    requestAnimationFrame(tick);
  }
  function pause() {
    state.playing = false;
    playButton.textContent = "▶ play";
  }

  if (!fb || !view.slider) { return; }
  playButton.addEventListener("click", function () { if (state.playing) { pause(); } else { play(); } });
  if (!frames) { playButton.disabled = true; }
  slider.addEventListener("input", function () { pause(); setCrank(Number(slider.value) / DEG, state.sign); });
  Array.prototype.forEach.call(document.querySelectorAll('input[name="sign"]'), function (el) {
    el.addEventListener("change", function () { pause(); setCrank(state.angle, Number(el.value)); });
  });
  if (view.published && view.published.closest) {
    drawLinkage("pub-", view.published.fourbar, view.published.closest[0]);
  }
  if (frames) { showFrame(0); } else if (view.closest.length) { goToTarget(0); }
})();
