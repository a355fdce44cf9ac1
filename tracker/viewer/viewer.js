// The `fapclone view` page: the source video (with its sound), the clone playing the track (the glb
// drawn by three.js through camera 0), the fitted mesh over the video (a toggle), the 6 P curves, the
// status and residual timeline, scrubbing and frame stepping. Frame n is shown at video time
// (n + 0.5) / fps when stepping (the middle of its display interval) and the clone at n / fps.
// window.fapcloneViewer: {seek(n) → Promise, play(), pause(), frame(), data, clone, overlay, video}
// (the tests use it).
import { CloneView, base64ToBytes } from 'fapclone/clone_view.js';

const SVG = 'http://www.w3.org/2000/svg';
const COLOURS = ['#e6194b', '#3cb44b', '#4363d8', '#f58231', '#911eb4', '#42d4f4'];
const STATUS_COLOURS = { ok: '#3cb44b', init: '#4363d8', lost: '#e6194b', flagged: '#f58231' };

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

export async function startViewer() {
  const data = JSON.parse(document.getElementById('data').textContent);
  const F = data.P.length, fps = data.fps, [W, H] = data.size;
  const glb = base64ToBytes(document.getElementById('glb').textContent);
  const clone = new CloneView(document.getElementById('clone'), glb, { K: data.K, size: data.size });
  const overlay = new CloneView(document.getElementById('overlay'), glb, { K: data.K, size: data.size });
  await Promise.all([clone.ready, overlay.ready]);
  overlay.setWireframe(true);
  const video = document.getElementById('video');
  const hasVideo = data.video !== null;
  if (hasVideo) {
    const bytes = base64ToBytes(document.getElementById('webm').textContent);
    video.src = URL.createObjectURL(new Blob([bytes], { type: 'video/webm' }));
    await new Promise((ok, bad) => { video.onloadeddata = ok; video.onerror = () => bad(new Error('the video does not play')); });
  } else {
    video.style.display = 'none';
  }

  // ---- curves: x(n) = x0 + n·dx, y(v) = y0 − v·dy (the same mapping for the six curves)
  const curves = document.getElementById('curves');
  const cw = 1200, ch = 240, m = 40;
  let lo = Math.min(...data.P.flat()), hi = Math.max(...data.P.flat());
  if (hi - lo < 1e-9) { lo -= 1; hi += 1; }
  const map = { x0: m, dx: (cw - 2 * m) / Math.max(F - 1, 1), y0: m / 2 + (ch - m) * hi / (hi - lo), dy: (ch - m) / (hi - lo) };
  curves.setAttribute('viewBox', `0 0 ${cw} ${ch}`);
  Object.entries(map).forEach(([k, v]) => curves.dataset[k] = v);
  el('line', { x1: m, x2: cw - m, y1: map.y0, y2: map.y0, stroke: '#666', 'stroke-dasharray': '4 4' }, curves);
  for (const v of [lo, hi]) el('text', { x: 2, y: map.y0 - v * map.dy + 4, fill: '#aaa', 'font-size': 11 }, curves).textContent = v.toFixed(1);
  data.param_names.forEach((name, k) => {
    const pts = data.P.map((p, n) => `${(map.x0 + n * map.dx).toFixed(3)},${(map.y0 - p[k] * map.dy).toFixed(3)}`).join(' ');
    el('polyline', { id: `curve-${k}`, points: pts, fill: 'none', stroke: COLOURS[k % 6], 'stroke-width': 1.6, 'data-param': name }, curves);
  });
  const cursor = el('line', { id: 'cursor', y1: 0, y2: ch, stroke: '#fff', 'stroke-width': 1 }, curves);

  // ---- status and residual timeline
  const tl = document.getElementById('timeline');
  const th = 70;
  tl.setAttribute('viewBox', `0 0 ${cw} ${th}`);
  const bw = map.dx || (cw - 2 * m);
  data.status.forEach((s, n) => el('rect', { x: map.x0 + n * map.dx - bw / 2, y: 4, width: bw + 0.5, height: 14,
    fill: STATUS_COLOURS[data.status_names[s]] || '#888', 'data-status': data.status_names[s] }, tl));
  const rmax = Math.max(...data.residual.filter(Number.isFinite), 1e-9);
  el('polyline', { id: 'residual', fill: 'none', stroke: '#ddd', 'stroke-width': 1.2, points: data.residual.map((r, n) =>
    `${(map.x0 + n * map.dx).toFixed(3)},${(th - 4 - (Number.isFinite(r) ? r : 0) / rmax * (th - 28)).toFixed(3)}`).join(' ') }, tl);
  el('text', { x: 2, y: 16, fill: '#aaa', 'font-size': 11 }, tl).textContent = 'status';
  el('text', { x: 2, y: th - 6, fill: '#aaa', 'font-size': 11 }, tl).textContent = `resid ≤ ${rmax.toPrecision(3)}`;
  const tcursor = el('line', { y1: 0, y2: th, stroke: '#fff', 'stroke-width': 1 }, tl);

  // ---- readout
  const values = document.getElementById('values');
  const cells = data.param_names.map((name, k) => {
    const tr = document.createElement('tr');
    tr.innerHTML = `<td style="color:${COLOURS[k % 6]}">■ ${name}</td><td class="v" id="value-${k}"></td>`;
    values.appendChild(tr);
    return tr.querySelector('.v');
  });
  const scrub = document.getElementById('scrub');
  scrub.max = F - 1;
  const label = document.getElementById('frame');
  let frame = 0, playing = false;

  function show(n, t) {
    frame = n;
    for (const v of [clone, overlay]) { v.setTime(t); v.render(); }
    const x = map.x0 + n * map.dx;
    for (const c of [cursor, tcursor]) { c.setAttribute('x1', x); c.setAttribute('x2', x); }
    cells.forEach((c, k) => c.textContent = data.P[n][k].toFixed(3));
    scrub.value = n;
    label.textContent = `frame ${n} / ${F - 1}   t = ${(n / fps).toFixed(2)} s   status ${data.status_names[data.status[n]]}   residual ${Number.isFinite(data.residual[n]) ? data.residual[n].toPrecision(3) : '–'}`;
  }

  async function seek(n) {
    n = Math.max(0, Math.min(F - 1, Math.round(n)));
    pause();
    if (hasVideo) {
      const target = (n + 0.5) / fps;
      if (Math.abs(video.currentTime - target) > 1e-4) {
        await new Promise((ok) => { video.addEventListener('seeked', ok, { once: true }); video.currentTime = target; });
      }
    }
    show(n, n / fps);
    return n;
  }

  function tick() {
    if (!playing) return;
    const t = hasVideo ? video.currentTime : (performance.now() - tick.start) / 1000;
    const n = Math.min(F - 1, Math.floor(t * fps));
    show(n, Math.min(t, (F - 1) / fps));
    if (t >= F / fps || (hasVideo && video.ended)) { pause(); return; }
    requestAnimationFrame(tick);
  }
  function play() {
    if (playing) return;
    playing = true;
    document.getElementById('play').textContent = '❚❚ pause';
    if (hasVideo) { if (frame >= F - 1) video.currentTime = 0; video.play(); } else tick.start = performance.now() - frame / fps * 1000;
    requestAnimationFrame(tick);
  }
  function pause() {
    playing = false;
    document.getElementById('play').textContent = '▶ play';
    if (hasVideo) video.pause();
  }

  // the video's own play and pause (media keys, picture-in-picture) drive the page too
  video.addEventListener('play', () => {
    if (playing) return;
    playing = true;
    document.getElementById('play').textContent = '❚❚ pause';
    requestAnimationFrame(tick);
  });
  video.addEventListener('pause', () => { if (playing) pause(); });
  document.getElementById('play').onclick = () => (playing ? pause() : play());
  document.getElementById('prev').onclick = () => seek(frame - 1);
  document.getElementById('next').onclick = () => seek(frame + 1);
  scrub.oninput = () => seek(Number(scrub.value));
  const pick = (e, svg) => { const r = svg.getBoundingClientRect(); seek(((e.clientX - r.left) / r.width * cw - map.x0) / map.dx); };
  curves.onclick = (e) => pick(e, curves);
  tl.onclick = (e) => pick(e, tl);
  const mesh = document.getElementById('mesh');
  mesh.onchange = () => { document.getElementById('overlay').style.visibility = mesh.checked ? 'visible' : 'hidden'; };
  mesh.onchange();
  document.addEventListener('keydown', (e) => {
    if (e.key === 'ArrowLeft') seek(frame - 1);
    else if (e.key === 'ArrowRight') seek(frame + 1);
    else if (e.key === ' ') { e.preventDefault(); playing ? pause() : play(); }
  });
  await seek(0);
  return { seek, play, pause, frame: () => frame, playing: () => playing, data, clone, overlay, video };
}

window.fapcloneReady = startViewer().then((v) => { window.fapcloneViewer = v; return true; });
