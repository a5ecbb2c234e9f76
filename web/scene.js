// Four-rooms scene renderer: walls (capsules), goal star, agent and its trail, from the
// server's scene dict (interface/domains/navigation.py render_state) and state messages.
"use strict";

class SceneView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.scene = null;
    this.trail = [];
    this.flash = null; // "ok" | "bad" after an episode
  }

  setScene(scene) {
    this.scene = scene;
    this.trail = [scene.agent.slice()];
    this.flash = null;
    this.draw();
  }

  moveAgent(xy) {
    if (!this.scene) return;
    this.scene.agent = xy;
    this.trail.push(xy.slice());
    if (this.trail.length > 400) this.trail.shift();
    this.draw();
  }

  // world [-h, h]^2 (y up) -> canvas pixels (y down)
  px(x, y) {
    const [lo, hi] = this.scene.arena;
    const w = this.canvas.width, m = 18, s = (w - 2 * m) / (hi - lo);
    return [m + (x - lo) * s, m + (hi - y) * s, s];
  }

  star(cx, cy, r, color) {
    const c = this.ctx;
    c.beginPath();
    for (let i = 0; i < 10; i++) {
      const a = -Math.PI / 2 + (i * Math.PI) / 5, rr = i % 2 ? r * 0.45 : r;
      c.lineTo(cx + rr * Math.cos(a), cy + rr * Math.sin(a));
    }
    c.closePath();
    c.fillStyle = color;
    c.fill();
    c.lineWidth = 2;
    c.strokeStyle = "#8a6d00";
    c.stroke();
  }

  draw() {
    const c = this.ctx, W = this.canvas.width;
    c.clearRect(0, 0, W, W);
    if (!this.scene) {
      c.fillStyle = "#8892a4";
      c.font = "18px system-ui";
      c.textAlign = "center";
      c.fillText("The task appears here when an episode starts.", W / 2, W / 2);
      return;
    }
    const sc = this.scene;
    const [lo, hi] = sc.arena;
    const [x0, y0, s] = this.px(lo, hi);
    const [x1, y1] = this.px(hi, lo);
    c.fillStyle = this.flash === "ok" ? "#effaf3" : this.flash === "bad" ? "#fdf1f1" : "#fbfcfe";
    c.fillRect(x0, y0, x1 - x0, y1 - y0);
    c.strokeStyle = "#2b3140";
    c.lineWidth = 4;
    c.strokeRect(x0, y0, x1 - x0, y1 - y0);
    // goal region and other goals (faint)
    for (const g of sc.goals || []) {
      const [gx, gy] = this.px(g[0], g[1]);
      c.beginPath();
      c.arc(gx, gy, sc.success_radius * s, 0, 2 * Math.PI);
      c.fillStyle = "rgba(120,130,150,.07)";
      c.fill();
    }
    const [gx, gy] = this.px(sc.goal[0], sc.goal[1]);
    c.beginPath();
    c.arc(gx, gy, sc.success_radius * s, 0, 2 * Math.PI);
    c.fillStyle = "rgba(255,212,59,.22)";
    c.fill();
    this.star(gx, gy, 0.06 * s, "#ffd43b");
    // walls: capsules (segments with round caps)
    c.strokeStyle = "#2b3140";
    c.lineCap = "round";
    c.lineWidth = 2 * sc.wall_radius * s;
    for (const seg of sc.walls) { // [x1, y1, x2, y2]
      const [ax, ay] = this.px(seg[0], seg[1]);
      const [bx, by] = this.px(seg[2], seg[3]);
      c.beginPath();
      c.moveTo(ax, ay);
      c.lineTo(bx, by);
      c.stroke();
    }
    // trail and agent
    c.lineWidth = 2;
    c.strokeStyle = "rgba(47,111,222,.45)";
    c.beginPath();
    this.trail.forEach((p, i) => {
      const [tx, ty] = this.px(p[0], p[1]);
      if (i === 0) c.moveTo(tx, ty); else c.lineTo(tx, ty);
    });
    c.stroke();
    const [ax, ay] = this.px(sc.agent[0], sc.agent[1]);
    c.beginPath();
    c.arc(ax, ay, 0.03 * s, 0, 2 * Math.PI);
    c.fillStyle = "#2f6fde";
    c.fill();
    c.lineWidth = 2;
    c.strokeStyle = "#fff";
    c.stroke();
  }
}
window.SceneView = SceneView;
