// Small SVG charts for the dashboard: histograms and line/scatter plots, no libraries (the
// service must work on machines with no network, so nothing is fetched from a CDN).
"use strict";

const Charts = (() => {
  const NS = "http://www.w3.org/2000/svg";
  const W = 360, H = 180, PAD = { l: 48, r: 10, t: 8, b: 28 };

  function el(tag, attrs, text) {
    const e = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function fmt(v) {
    if (v === 0) return "0";
    const a = Math.abs(v);
    if (a >= 1e4 || a < 1e-2) return v.toExponential(1);
    return (+v.toPrecision(3)).toString();
  }

  function frame(title, xlab) {
    const box = document.createElement("div");
    box.className = "chart";
    const t = document.createElement("div");
    t.className = "title";
    t.textContent = title;
    box.appendChild(t);
    const svg = el("svg", { width: W, height: H, viewBox: `0 0 ${W} ${H}` });
    if (xlab) svg.appendChild(el("text", { x: (PAD.l + W - PAD.r) / 2, y: H - 2, "text-anchor": "middle", "font-size": 10, fill: "#68717c" }, xlab));
    box.appendChild(svg);
    return { box, svg };
  }

  function axes(svg, x0, x1, y0, y1, yLog) {
    const sx = (x) => PAD.l + ((x - x0) / (x1 - x0 || 1)) * (W - PAD.l - PAD.r);
    const ty = (y) => (yLog ? Math.log10(y) : y);
    const ly0 = ty(y0), ly1 = ty(y1);
    const sy = (y) => H - PAD.b - ((ty(y) - ly0) / (ly1 - ly0 || 1)) * (H - PAD.t - PAD.b);
    svg.appendChild(el("line", { x1: PAD.l, y1: H - PAD.b, x2: W - PAD.r, y2: H - PAD.b, stroke: "#9ca3af" }));
    svg.appendChild(el("line", { x1: PAD.l, y1: PAD.t, x2: PAD.l, y2: H - PAD.b, stroke: "#9ca3af" }));
    for (const [v, y] of [[y0, H - PAD.b], [y1, PAD.t + 8]]) svg.appendChild(el("text", { x: PAD.l - 4, y, "text-anchor": "end", "font-size": 10, fill: "#68717c" }, fmt(v)));
    for (const [v, anchor] of [[x0, "start"], [x1, "end"]]) svg.appendChild(el("text", { x: sx(v), y: H - PAD.b + 12, "text-anchor": anchor, "font-size": 10, fill: "#68717c" }, fmt(v)));
    return { sx, sy };
  }

  /** Histogram {name, unit, edges (bins+1), counts (bins)} as bars. */
  function histogram(h) {
    const { box, svg } = frame(`${h.name} [${h.unit}]`, "");
    if (!h.counts.length) { svg.appendChild(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", fill: "#68717c" }, "no data")); return box; }
    const e = h.edges, top = Math.max(...h.counts);
    const { sx, sy } = axes(svg, e[0], e[e.length - 1], 0, top, false);
    h.counts.forEach((c, i) => {
      const x = sx(e[i]), w = Math.max(1, sx(e[i + 1] ?? e[i]) - x - 1);
      svg.appendChild(el("rect", { x, y: sy(c), width: e.length > 2 ? w : 8, height: H - PAD.b - sy(c), fill: "#60a5fa" }));
    });
    return box;
  }

  /** Lines [{label, color, points: [[x, y]], dots?, step?}] with a legend; yLog for losses. */
  function lines(title, xlab, series, opts = {}) {
    const { box, svg } = frame(title, xlab);
    const pts = series.flatMap((s) => s.points).filter(([, y]) => Number.isFinite(y) && (!opts.yLog || y > 0));
    if (!pts.length) { svg.appendChild(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", fill: "#68717c" }, "no data yet")); return box; }
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    let y0 = Math.min(...ys), y1 = Math.max(...ys);
    if (y0 === y1) { y0 = opts.yLog ? y0 / 2 : y0 - 1; y1 = opts.yLog ? y1 * 2 : y1 + 1; }
    const { sx, sy } = axes(svg, Math.min(...xs), Math.max(...xs), y0, y1, opts.yLog);
    series.forEach((s, k) => {
      const p = s.points.filter(([, y]) => Number.isFinite(y) && (!opts.yLog || y > 0));
      if (s.dots) {
        for (const [x, y] of p) svg.appendChild(el("circle", { cx: sx(x), cy: sy(y), r: 2.5, fill: s.color }));
      } else if (p.length) {
        let d = `M${sx(p[0][0])},${sy(p[0][1])}`;
        for (let i = 1; i < p.length; i++) d += s.step ? `H${sx(p[i][0])}V${sy(p[i][1])}` : `L${sx(p[i][0])},${sy(p[i][1])}`;
        svg.appendChild(el("path", { d, fill: "none", stroke: s.color, "stroke-width": 1.6 }));
      }
      svg.appendChild(el("rect", { x: PAD.l + 8, y: PAD.t + 4 + 12 * k, width: 8, height: 8, fill: s.color }));
      svg.appendChild(el("text", { x: PAD.l + 20, y: PAD.t + 12 + 12 * k, "font-size": 10, fill: "#374151" }, s.label));
    });
    return box;
  }

  return { histogram, lines, fmt };
})();
