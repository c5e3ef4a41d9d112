// mapfuse viewer: streams a Potree 2.0 octree (metadata.json, hierarchy.bin, octree.bin), picks nodes by
// screen-space error under a point budget, draws them with three.js, and fills gaps between the points of
// frontier nodes with mapfuse's coarse gap-fill cells (gapfill.bin, described in mapfuse-lod.json).
// mapfuse's inner nodes hold voxel averages of everything below them (replacement, not Potree's additive
// subsets), so a node draws only the octants whose child is not drawn: the points on screen never exceed the
// map's own.
import * as THREE from './three.module.min.js';

const $ = (id) => document.getElementById(id);
const stats = { nodes: 0, points: 0, gapNodes: 0, totalNodes: 0, loadedNodes: 0, pending: 0,
                traversalMs: 0, renderMs: 0, frameMs: 0, frames: 0, budget: 0, wanted: 0, error: null };
const api = { stats, ready: null };
window.mapfuse = api;

async function getJSON(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

// byte ranges of a file: HTTP range requests, or the whole file once when the server ignores ranges
class ByteSource {
  constructor(url) { this.url = url; this.whole = null; }
  async read(offset, size) {
    if (size === 0) return new ArrayBuffer(0);
    if (!this.whole) {
      const r = await fetch(this.url, { headers: { Range: `bytes=${offset}-${offset + size - 1}` } });
      if (!r.ok) throw new Error(`${this.url}: HTTP ${r.status}`);
      if (r.status === 206) return r.arrayBuffer();
      this.whole = r.arrayBuffer();
    }
    return (await this.whole).slice(offset, offset + size);
  }
}

// hierarchy.bin as Potree's loader reads it: 22-byte records, breadth first, children in index order
function parseHierarchy(buffer, meta, cubeSize) {
  const view = new DataView(buffer);
  const count = buffer.byteLength / 22;
  const root = { name: 'r', level: 0, min: new THREE.Vector3(0, 0, 0), size: cubeSize };
  const nodes = [root];
  for (let i = 0; i < count; i++) {
    const node = nodes[i];
    const o = i * 22;
    node.leaf = view.getUint8(o) === 1;
    const mask = view.getUint8(o + 1);
    node.numPoints = view.getUint32(o + 2, true);
    node.byteOffset = Number(view.getBigUint64(o + 6, true));
    node.byteSize = Number(view.getBigUint64(o + 14, true));
    node.spacing = meta.spacing / 2 ** node.level;
    node.box = new THREE.Box3(node.min.clone(), node.min.clone().addScalar(node.size));
    node.center = node.box.getCenter(new THREE.Vector3());
    node.radius = node.size * Math.sqrt(3) / 2;
    node.children = [];
    for (let c = 0; c < 8; c++) {
      if (!((mask >> c) & 1)) continue;
      const half = node.size / 2;
      const min = node.min.clone().add(new THREE.Vector3((c >> 2) & 1, (c >> 1) & 1, c & 1).multiplyScalar(half));
      const child = { name: node.name + c, level: node.level + 1, min, size: half, parent: node };
      node.children.push(child);
      nodes.push(child);
    }
  }
  return nodes;
}

function attributeLayout(meta) {
  const layout = {};
  let offset = 0;
  for (const a of meta.attributes) {
    layout[a.name] = { offset, type: a.type, max: a.max };
    offset += a.size;
  }
  layout.bytesPerPoint = offset;
  return layout;
}

// octant of a position about a node's centre, numbered as the hierarchy numbers children (x: 4, y: 2, z: 1)
const octant = (x, y, z, c) => (x >= c.x ? 4 : 0) + (y >= c.y ? 2 : 0) + (z >= c.z ? 1 : 0);

function decode(buffer, count, layout, meta, cubeMin, center) {
  const view = new DataView(buffer);
  const bpp = layout.bytesPerPoint;
  const pos = new Float32Array(3 * count);
  const rgb = new Uint8Array(3 * count);
  const label = new Float32Array(count);
  const cls = new Float32Array(count);
  const [sx, sy, sz] = meta.scale;
  const ox = meta.offset[0] - cubeMin[0], oy = meta.offset[1] - cubeMin[1], oz = meta.offset[2] - cubeMin[2];
  const P = layout.position.offset;
  const C = layout.rgb ? layout.rgb.offset : -1;
  const L = layout['point source id'] ? layout['point source id'].offset : -1;
  const K = layout.classification ? layout.classification.offset : -1;
  const perOctant = new Array(8).fill(0);
  for (let i = 0; i < count; i++) {
    const b = i * bpp;
    pos[3 * i] = view.getInt32(b + P, true) * sx + ox;
    pos[3 * i + 1] = view.getInt32(b + P + 4, true) * sy + oy;
    pos[3 * i + 2] = view.getInt32(b + P + 8, true) * sz + oz;
    if (C >= 0) {
      rgb[3 * i] = view.getUint16(b + C, true) >> 8;
      rgb[3 * i + 1] = view.getUint16(b + C + 2, true) >> 8;
      rgb[3 * i + 2] = view.getUint16(b + C + 4, true) >> 8;
    }
    if (L >= 0) label[i] = view.getUint16(b + L, true);
    if (K >= 0) cls[i] = view.getUint8(b + K);
    perOctant[octant(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2], center)]++;
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.BufferAttribute(pos, 3));
  g.setAttribute('rgb', new THREE.BufferAttribute(rgb, 3, true));
  g.setAttribute('label', new THREE.BufferAttribute(label, 1));
  g.setAttribute('cls', new THREE.BufferAttribute(cls, 1));
  g.userData.perOctant = perOctant;
  return g;
}

const VERTEX = `
attribute vec3 rgb; attribute float label; attribute float cls;
uniform int uMode; uniform float uZMin, uZMax, uSpacing, uProj, uDepthBias, uMaxPx, uHide;
uniform vec3 uCenter;
varying vec3 vColor;
vec3 ramp(float t) {  // blue - cyan - green - yellow - red
  return clamp(vec3(1.5 - abs(4.0 * t - 3.0), 1.5 - abs(4.0 * t - 2.0), 1.5 - abs(4.0 * t - 1.0)), 0.0, 1.0);
}
vec3 category(float k) { return 0.3 + 0.7 * fract(sin(vec3(k * 12.9898, k * 78.233, k * 37.719)) * 43758.5453); }
void main() {
  // an octant whose child is drawn (bit set in uHide) is left to the child: moved outside the clip volume
  float oct = (position.x >= uCenter.x ? 4.0 : 0.0) + (position.y >= uCenter.y ? 2.0 : 0.0)
            + (position.z >= uCenter.z ? 1.0 : 0.0);
  if (mod(floor(uHide / exp2(oct)), 2.0) >= 1.0) { gl_Position = vec4(2.0, 2.0, 2.0, 1.0); gl_PointSize = 0.0; vColor = vec3(0.0); return; }
  vec4 mv = modelViewMatrix * vec4(position, 1.0);
  gl_Position = projectionMatrix * mv;
  gl_Position.z += uDepthBias * gl_Position.w;
  gl_PointSize = clamp(uSpacing * uProj / max(-mv.z, 1e-6), 1.0, uMaxPx);
  if (uMode == 0) vColor = rgb;
  else if (uMode == 1) vColor = ramp(clamp((position.z - uZMin) / max(uZMax - uZMin, 1e-9), 0.0, 1.0));
  else if (uMode == 2) vColor = category(label + 1.0);
  else vColor = category(cls + 101.0);
}`;
const FRAGMENT_ROUND = `
varying vec3 vColor;
void main() { if (length(gl_PointCoord - 0.5) > 0.5) discard; gl_FragColor = vec4(vColor, 1.0); }`;
const FRAGMENT_SQUARE = `
varying vec3 vColor;
void main() { gl_FragColor = vec4(vColor, 1.0); }`;

// a binary max-heap of [priority, node]
class Heap {
  constructor() { this.a = []; }
  get size() { return this.a.length; }
  push(p, v) {
    const a = this.a; a.push([p, v]);
    let i = a.length - 1;
    while (i > 0) { const j = (i - 1) >> 1; if (a[j][0] >= a[i][0]) break; [a[i], a[j]] = [a[j], a[i]]; i = j; }
  }
  pop() {
    const a = this.a; const top = a[0]; const last = a.pop();
    if (a.length) {
      a[0] = last; let i = 0;
      for (;;) {
        const l = 2 * i + 1, r = l + 1; let m = i;
        if (l < a.length && a[l][0] > a[m][0]) m = l;
        if (r < a.length && a[r][0] > a[m][0]) m = r;
        if (m === i) break; [a[i], a[m]] = [a[m], a[i]]; i = m;
      }
    }
    return top;
  }
}

async function main() {
  const config = await getJSON('config.json');
  const base = config.pointcloud.replace(/[^/]*$/, '');
  const meta = await getJSON(config.pointcloud);
  let gapIndex = {};
  try { gapIndex = (await getJSON(base + 'mapfuse-lod.json')).gapfill.index; } catch (e) { gapIndex = {}; }
  const hier = await (await fetch(base + 'hierarchy.bin')).arrayBuffer();
  const cubeMin = meta.boundingBox.min;
  const cubeSize = meta.boundingBox.max[0] - cubeMin[0];
  const nodes = parseHierarchy(hier, meta, cubeSize);
  const root = nodes[0];
  const layout = attributeLayout(meta);
  const octree = new ByteSource(base + 'octree.bin');
  const gapfile = new ByteSource(base + 'gapfill.bin');
  stats.totalNodes = nodes.length;
  document.title = $('title').textContent = config.title || 'mapfuse';

  const canvas = $('canvas');
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x111111);
  const camera = new THREE.PerspectiveCamera(60, 1, cubeSize * 1e-4, cubeSize * 20);
  camera.up.set(0, 0, 1);
  const pos = meta.attributes.find((a) => a.name === 'position');
  const lo = new THREE.Vector3(...pos.min.map((v, i) => v - cubeMin[i]));
  const hi = new THREE.Vector3(...pos.max.map((v, i) => v - cubeMin[i]));
  const target = lo.clone().add(hi).multiplyScalar(0.5);
  const extent = hi.clone().sub(lo).length();
  const orbit = { theta: -Math.PI * 0.75, phi: Math.PI * 0.3, distance: extent * 1.1 };

  const rgbMax = layout.rgb ? Math.max(...layout.rgb.max) : 0;
  $('mode').value = rgbMax > 0 ? '0' : '1';
  const shared = {
    uMode: { value: Number($('mode').value) }, uZMin: { value: lo.z }, uZMax: { value: hi.z },
    uProj: { value: 1 }, uMaxPx: { value: 6 },
  };
  $('budget').value = config.pointBudget || 2000000;
  const material = (spacing, square, center) => new THREE.ShaderMaterial({
    uniforms: { ...shared, uSpacing: { value: spacing }, uDepthBias: { value: square ? 0.002 : 0.0 },
                uHide: { value: 0 }, uCenter: { value: center } },
    vertexShader: VERTEX, fragmentShader: square ? FRAGMENT_SQUARE : FRAGMENT_ROUND,
  });

  // trajectories of every robot, one colour each
  const trajGroup = new THREE.Group();
  scene.add(trajGroup);
  (config.trajectories || []).forEach((t, i) => {
    const flat = new Float32Array(t.positions.length * 3);
    t.positions.forEach((p, k) => { for (let a = 0; a < 3; a++) flat[3 * k + a] = p[a] - cubeMin[a]; });
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(flat, 3));
    const colour = new THREE.Color().setHSL((i * 0.37 + 0.05) % 1, 0.9, 0.55);
    trajGroup.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: colour })));
    const item = document.createElement('div');
    item.textContent = '\u2014 ' + t.name;
    item.style.color = '#' + colour.getHexString();
    $('panel').insertBefore(item, $('stats'));
  });
  $('traj').onchange = () => { trajGroup.visible = $('traj').checked; };
  $('mode').onchange = () => { shared.uMode.value = Number($('mode').value); };

  // loading: a few nodes at a time, most wanted first
  const pointGroup = new THREE.Group();
  scene.add(pointGroup);
  let loading = 0;
  let loadedPoints = 0;
  const MAX_LOADS = 4;
  function load(node) {
    node.loading = true; loading++;
    const jobs = [octree.read(node.byteOffset, node.byteSize)];
    const gap = gapIndex[node.name];
    if (gap) jobs.push(gapfile.read(gap[0], gap[1] * layout.bytesPerPoint));
    Promise.all(jobs).then(([buf, gbuf]) => {
      node.points = new THREE.Points(decode(buf, node.numPoints, layout, meta, cubeMin, node.center),
                                     material(node.spacing, false, node.center));
      node.points.frustumCulled = false;
      node.points.visible = false;
      pointGroup.add(node.points);
      if (gbuf) {
        node.gap = new THREE.Points(decode(gbuf, gap[1], layout, meta, cubeMin, node.center),
                                    material(gap[2], true, node.center));
        node.gap.frustumCulled = false;
        node.gap.visible = false;
        pointGroup.add(node.gap);
      }
      loadedPoints += node.numPoints;
      stats.loadedNodes++;
    }).catch((e) => { stats.error = String(e); $('error').textContent = String(e); })
      .finally(() => { node.loading = false; loading--; });
  }
  function unload(node) {
    for (const key of ['points', 'gap']) {
      if (!node[key]) continue;
      pointGroup.remove(node[key]); node[key].geometry.dispose(); node[key].material.dispose(); node[key] = null;
    }
    loadedPoints -= node.numPoints;
    stats.loadedNodes--;
  }

  const frustum = new THREE.Frustum();
  const projScreen = new THREE.Matrix4();
  let frame = 0;
  // nodes by screen-space error (their point spacing in pixels) until the point budget is spent
  function traverse(budget, maxError) {
    projScreen.multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse);
    frustum.setFromProjectionMatrix(projScreen);
    const proj = shared.uProj.value;
    const heap = new Heap();
    const chosen = [];
    let points = 0;
    heap.push(Infinity, root);
    while (heap.size) {
      const [, node] = heap.pop();
      if (!frustum.intersectsBox(node.box)) continue;
      if (points + node.numPoints > budget) break;
      chosen.push(node);
      points += node.numPoints;
      node.chosenFrame = frame;
      for (const child of node.children) {
        const d = Math.max(child.box.distanceToPoint(camera.position), child.spacing);
        const error = child.parent.spacing * proj / d;  // the gaps left if the child is not drawn
        if (error > maxError) heap.push(error, child);
      }
    }
    return { chosen, points };
  }

  function resize() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    shared.uProj.value = h / (2 * Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2));
  }

  function placeCamera() {
    const s = Math.sin(orbit.phi);
    camera.position.set(target.x + orbit.distance * s * Math.cos(orbit.theta),
                        target.y + orbit.distance * s * Math.sin(orbit.theta),
                        target.z + orbit.distance * Math.cos(orbit.phi));
    camera.lookAt(target);
    camera.updateMatrixWorld();
  }

  const times = { traversal: [], render: [], frame: [] };
  const mean = (a) => a.reduce((x, y) => x + y, 0) / Math.max(a.length, 1);
  let last = performance.now();
  let idleFrames = 0;
  function tick() {
    const now = performance.now();
    resize();
    placeCamera();
    frame++;
    const budget = Math.max(1, Number($('budget').value) || 1);
    const maxError = Math.max(0.01, Number($('sse').value) || 1.5);
    const t0 = performance.now();
    const { chosen, points } = traverse(budget, maxError);
    const t1 = performance.now();
    const wanted = chosen.filter((n) => !n.points && !n.loading);
    for (const n of wanted.slice(0, Math.max(0, MAX_LOADS - loading))) load(n);
    let drawnNodes = 0, drawnPoints = 0, gapNodes = 0;
    const gapOn = $('gapfill').checked;
    for (const n of nodes) {
      const chosenNow = n.chosenFrame === frame;
      if (n.points) n.points.visible = chosenNow;
      if (n.gap) n.gap.visible = false;
      if (chosenNow && n.points) {
        n.lastSeen = frame;
        let hide = 0;  // octants whose child is drawn this frame
        for (const c of n.children) if (c.chosenFrame === frame && c.points) hide |= 1 << Number(c.name.slice(-1));
        n.points.material.uniforms.uHide.value = hide;
        if (n.gap) n.gap.material.uniforms.uHide.value = hide;
        const own = n.points.geometry.userData.perOctant.reduce((sum, k, o) => sum + ((hide >> o) & 1 ? 0 : k), 0);
        n.points.visible = own > 0;
        if (own > 0) { drawnNodes++; drawnPoints += own; }
        // frontier node: a child in view was left out, fill the gaps with the coarse cells
        const open = n.children.some((c) => c.chosenFrame !== frame && frustum.intersectsBox(c.box));
        if (gapOn && n.gap && open) { n.gap.visible = true; gapNodes++; }
      }
    }
    if (loadedPoints > 3 * budget) {  // forget the longest unseen nodes
      const old = nodes.filter((n) => n.points && n.chosenFrame !== frame).sort((a, b) => a.lastSeen - b.lastSeen);
      for (const n of old) { if (loadedPoints <= 2 * budget) break; unload(n); }
    }
    const t2 = performance.now();
    renderer.render(scene, camera);
    const t3 = performance.now();
    for (const [k, v] of [['traversal', t1 - t0], ['render', t3 - t2], ['frame', now - last]]) {
      times[k].push(v); if (times[k].length > 30) times[k].shift();
    }
    last = now;
    Object.assign(stats, { nodes: drawnNodes, points: drawnPoints, gapNodes, pending: wanted.length + loading,
                           budget, wanted: chosen.length, chosenPoints: points, traversalMs: mean(times.traversal),
                           renderMs: mean(times.render), frameMs: mean(times.frame), frames: frame });
    idleFrames = stats.pending === 0 ? idleFrames + 1 : 0;
    $('stats').textContent =
      `frame ${stats.frameMs.toFixed(1)} ms  traversal ${stats.traversalMs.toFixed(2)} ms\n` +
      `nodes ${drawnNodes} / ${nodes.length}  gap-fill ${gapNodes}\n` +
      `points ${drawnPoints.toLocaleString()} / budget ${budget.toLocaleString()}` +
      (stats.pending ? `\nloading ${stats.pending}` : '');
    requestAnimationFrame(tick);
  }

  // mouse: drag orbits, right-drag / shift-drag pans, wheel zooms
  let drag = null;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('pointerdown', (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey }; });
  window.addEventListener('pointerup', () => { drag = null; });
  window.addEventListener('pointermove', (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const k = orbit.distance / shared.uProj.value;
      const right = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 0);
      const up = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 1);
      target.addScaledVector(right, -dx * k).addScaledVector(up, dy * k);
    } else {
      orbit.theta -= dx * 0.005;
      orbit.phi = Math.min(Math.PI - 0.01, Math.max(0.01, orbit.phi - dy * 0.005));
    }
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    orbit.distance = Math.min(extent * 10, Math.max(extent * 1e-4, orbit.distance * Math.pow(1.1, e.deltaY / 100)));
  }, { passive: false });

  // for scripts and tests: camera distance in units of the map's diagonal, and a wait for loads to settle
  api.setDistance = (f) => { orbit.distance = f * extent; };
  api.setTarget = (fx, fy, fz) => { target.set(lo.x + fx * (hi.x - lo.x), lo.y + fy * (hi.y - lo.y), lo.z + fz * (hi.z - lo.z)); };
  api.orbit = orbit;
  api.idle = (frames = 5) => new Promise((resolve) => {
    const check = () => (idleFrames >= frames ? resolve({ ...stats }) : requestAnimationFrame(check));
    check();
  });
  api.traversalBench = (repeats = 50, budget = null, maxError = null) => {  // mean traversal time, this camera
    resize(); placeCamera();
    budget = budget ?? Math.max(1, Number($('budget').value) || 1);
    maxError = maxError ?? Math.max(0.01, Number($('sse').value) || 1.5);
    const t0 = performance.now();
    let r = null;
    for (let i = 0; i < repeats; i++) { frame++; r = traverse(budget, maxError); }
    return { ms: (performance.now() - t0) / repeats, nodes: r.chosen.length, points: r.points };
  };
  requestAnimationFrame(tick);
}

api.ready = main().catch((e) => { stats.error = String(e); $('error').textContent = String(e); throw e; });
