// Two small plots on 2D canvases: s0 of the chosen point over time (with the line s0 = 1 the
// a-priori σ predicts), and its trajectory seen from above.

function setup(canvas) {
  const dpr = window.devicePixelRatio || 1, w = canvas.clientWidth, h = canvas.clientHeight;
  canvas.width = Math.max(1, w * dpr); canvas.height = Math.max(1, h * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px system-ui, sans-serif";
  return { ctx, w, h };
}

function frame(ctx, w, h, m) {
  ctx.strokeStyle = "#2a3340"; ctx.strokeRect(m, 4, w - m - 4, h - m - 4);
}

// series: [[t_s, s0, verdict], ...]; now: seconds
export function plotS0(canvas, series, now, span = 60) {
  const { ctx, w, h } = setup(canvas), m = 30;
  frame(ctx, w, h, m);
  const pts = series.filter((p) => p[1] !== null && now - p[0] <= span);
  const ymax = Math.max(2, ...pts.map((p) => p[1])) * 1.1;
  const X = (t) => m + ((t - (now - span)) / span) * (w - m - 4), Y = (v) => 4 + (1 - v / ymax) * (h - m - 4);
  ctx.fillStyle = "#8593a3";
  ctx.fillText(ymax.toFixed(1), 2, 14); ctx.fillText("0", 2, h - m); ctx.fillText(`-${span} s`, m, h - 12); ctx.fillText("now", w - 28, h - 12);
  ctx.strokeStyle = "#5aa9ff"; ctx.setLineDash([4, 4]); ctx.beginPath(); ctx.moveTo(m, Y(1)); ctx.lineTo(w - 4, Y(1)); ctx.stroke();
  ctx.setLineDash([]); ctx.fillText("1", m + 3, Y(1) - 3);
  for (const p of pts) {
    ctx.fillStyle = p[2] === "accepted" ? "#3ecf6e" : p[2] === "rejected" ? "#ef4e4e" : "#f0b429";
    ctx.fillRect(X(p[0]) - 1.5, Y(p[1]) - 1.5, 3, 3);
  }
  if (!pts.length) { ctx.fillStyle = "#8593a3"; ctx.fillText("no point with s0 yet", m + 10, h / 2); }
}

// trail: [[x, y, z, t_ns], ...] in m; drawn in mm with equal scales
export function plotTrajectory(canvas, trail) {
  const { ctx, w, h } = setup(canvas), m = 30;
  frame(ctx, w, h, m);
  if (!trail || trail.length < 2) { ctx.fillStyle = "#8593a3"; ctx.fillText("no trajectory yet", m + 10, h / 2); return; }
  const xs = trail.map((p) => p[0] * 1000), ys = trail.map((p) => p[1] * 1000);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const span = Math.max(x1 - x0, y1 - y0, 1) * 1.1, cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const s = Math.min(w - m - 4, h - m - 4) / span;
  const X = (x) => m + (w - m - 4) / 2 + (x - cx) * s, Y = (y) => 4 + (h - m - 4) / 2 - (y - cy) * s;
  ctx.strokeStyle = "#5aa9ff"; ctx.beginPath();
  xs.forEach((x, i) => (i ? ctx.lineTo(X(x), Y(ys[i])) : ctx.moveTo(X(x), Y(ys[i]))));
  ctx.stroke();
  ctx.fillStyle = "#ffffff"; ctx.fillRect(X(xs[xs.length - 1]) - 3, Y(ys[ys.length - 1]) - 3, 6, 6);
  ctx.fillStyle = "#8593a3";
  ctx.fillText(`x ${cx.toFixed(0)} ± ${(span / 2).toFixed(0)}`, m, h - 12);
  ctx.fillText(`y ${cy.toFixed(0)}`, 2, 14);
}
