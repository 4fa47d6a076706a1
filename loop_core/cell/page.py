"""The live page of ``loop serve`` (``GET /``): plain HTML and JavaScript, no build step. It opens
``/stream`` (the page's own ``?token=`` passed on), draws each frame with every part's box,
heading arrow, name, score and table pose, lists the parts in a table and shows the latency.
The box corners follow LOOP's convention (loop_core.geometry): ``p_i = c + R(theta) d_i``, ``d = (-w/2,-h/2), (w/2,-h/2),
(w/2,h/2), (-w/2,h/2)``, the heading along ``p0 -> p1``."""

PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>LOOP live poses</title>
<style>
  body { font-family: sans-serif; margin: 1em; background: #f4f4f4; }
  #view { background: #222; max-width: 100%; }
  table { border-collapse: collapse; margin-top: 0.5em; }
  td, th { border: 1px solid #aaa; padding: 2px 8px; text-align: right; }
  th { background: #ddd; }
  #status { margin: 0.3em 0; }
</style>
</head>
<body>
<h1>LOOP live poses</h1>
<div id="status">connecting...</div>
<canvas id="view" width="640" height="480"></canvas>
<div>frame <span id="frame">-</span>, model <span id="latency">-</span> ms, dropped
<span id="dropped">0</span></div>
<table id="parts"><thead><tr><th>part</th><th>score</th><th>x px</th><th>y px</th>
<th>heading deg</th><th>x mm</th><th>y mm</th><th>heading mm-frame deg</th></tr></thead>
<tbody></tbody></table>
<script>
const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const token = new URLSearchParams(location.search).get("token");
const scheme = location.protocol === "https:" ? "wss" : "ws";
const url = `${scheme}://${location.host}/stream` + (token ? `?token=${encodeURIComponent(token)}` : "");
const socket = new WebSocket(url);
const colours = ["#e6194b", "#3cb44b", "#ffe119", "#4363d8", "#f58231", "#911eb4", "#46f0f0",
                 "#f032e6", "#bcf60c", "#fabebe"];
function colour(name) {
  let h = 0;
  for (const c of name) h = (h * 31 + c.charCodeAt(0)) >>> 0;
  return colours[h % colours.length];
}
function corners(obb) {
  const [cx, cy, w, h, t] = obb, c = Math.cos(t), s = Math.sin(t);
  return [[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]].map(
    ([dx, dy]) => [cx + c * dx - s * dy, cy + s * dx + c * dy]);
}
function draw(message) {
  for (const part of message.instances) {
    const p = corners(part.obb), col = colour(part.class);
    ctx.strokeStyle = col; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(p[0][0], p[0][1]);
    for (const q of p.slice(1)) ctx.lineTo(q[0], q[1]);
    ctx.closePath(); ctx.stroke();
    const [cx, cy, w, , t] = part.obb;
    ctx.beginPath(); ctx.moveTo(cx, cy);
    ctx.lineTo(cx + Math.cos(t) * w / 2, cy + Math.sin(t) * w / 2); ctx.stroke();
    let label = `${part.class} ${part.score.toFixed(2)}`;
    if (part.table) label += ` (${part.table.x_mm.toFixed(1)}, ${part.table.y_mm.toFixed(1)}) mm`;
    ctx.fillStyle = col; ctx.font = "13px sans-serif";
    ctx.fillText(label, p[0][0], p[0][1] - 4);
  }
}
function table(message) {
  const body = document.querySelector("#parts tbody");
  body.innerHTML = "";
  for (const part of message.instances) {
    const row = document.createElement("tr");
    row.className = "part";
    const t = part.table || {};
    const cells = [part.class, part.score.toFixed(3), part.obb[0].toFixed(1), part.obb[1].toFixed(1),
                   (part.obb[4] * 180 / Math.PI).toFixed(1),
                   t.x_mm !== undefined ? t.x_mm.toFixed(1) : "-",
                   t.y_mm !== undefined ? t.y_mm.toFixed(1) : "-",
                   t.heading_deg !== undefined ? t.heading_deg.toFixed(1) : "-"];
    for (const value of cells) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.appendChild(cell);
    }
    body.appendChild(row);
  }
}
socket.onopen = () => { document.getElementById("status").textContent = "live"; };
socket.onclose = () => { document.getElementById("status").textContent = "closed"; };
socket.onmessage = (event) => {
  const message = JSON.parse(event.data);
  if (message.end) {
    document.getElementById("status").textContent = message.error ? message.error : "the source ended";
    return;
  }
  document.getElementById("frame").textContent = message.frame;
  document.getElementById("latency").textContent = message.ms !== undefined ? message.ms.toFixed(1) : "-";
  document.getElementById("dropped").textContent = message.dropped;
  table(message);
  if (!message.jpeg) { draw(message); return; }
  const image = new Image();
  image.onload = () => {
    if (canvas.width !== image.width) { canvas.width = image.width; canvas.height = image.height; }
    ctx.drawImage(image, 0, 0);
    draw(message);
  };
  image.src = "data:image/jpeg;base64," + message.jpeg;
};
</script>
</body>
</html>
"""
