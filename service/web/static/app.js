// scanfuse live page: the fused cloud coloured by confidence, the low-confidence regions and their next views,
// a movable map slice, and live counters, fed by the session's WebSocket (service/live/) and the REST API.
//
// Staying responsive at 30 updates/s: socket messages only update a plain state object; the DOM is written once
// per animation frame at most; the socket runs with ?ack=1 and is acknowledged from the animation frame, so the
// server merges whatever happened meanwhile into its next message; the cloud is re-fetched as a decimated
// binary array (GET /cloud?format=bin) at most once per CLOUD_MIN_INTERVAL_MS (longer when fetches are slow),
// only after new frames; the WebGL scene is redrawn only when something changed.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';

const CLOUD_MIN_INTERVAL_MS = 700;
const SLICE_MIN_INTERVAL_MS = 2000;
const SLICE_RESOLUTION = 128;
const REGIONS_SHOWN = 50;
const FPS_WINDOW_MS = 3000;
const COUNTERS_INTERVAL_MS = 250; // people read counters a few times a second; each write repaints

const $ = (id) => document.getElementById(id);

// ---------- colours: matplotlib's jet, as in the paper's figures (blue low, red high)
function jet(x) {
  const t = Math.min(1, Math.max(0, x));
  const channel = (c) => Math.min(1, Math.max(0, 1.5 - Math.abs(4 * t - c)));
  return [channel(3), channel(2), channel(1)];
}

function drawLegend(canvas, reversed) {
  const context = canvas.getContext('2d');
  for (let i = 0; i < canvas.width; i++) {
    const x = i / (canvas.width - 1);
    const [r, g, b] = jet(reversed ? 1 - x : x);
    context.fillStyle = `rgb(${r * 255},${g * 255},${b * 255})`;
    context.fillRect(i, 0, 1, canvas.height);
  }
}

// ---------- state shared by the socket, the fetches and the drawing
const debug = {
  messages: 0, frameMessages: 0, domUpdates: 0, renders: 0, acks: 0,
  cloudFetches: 0, cloudPointsDrawn: 0, sliceRenders: 0, lastSliceMax: null, frustaDrawn: 0,
};
// The station token lives in sessionStorage, never in an address: a `?token=` the page was opened with is moved
// there and stripped from the address bar (browser history, proxy logs); the WebSocket gets it in a subprotocol.
function takeToken() {
  const params = new URLSearchParams(location.search);
  const given = params.get('token');
  localStorage.removeItem('scanfuse-token'); // where older pages kept it, for good
  if (given) {
    sessionStorage.setItem('scanfuse-token', given);
    params.delete('token');
    const rest = params.toString();
    history.replaceState(null, '', `${location.pathname}${rest ? `?${rest}` : ''}${location.hash}`);
  }
  return sessionStorage.getItem('scanfuse-token') || '';
}

// the WebSocket subprotocols carrying a token (service.api.deps: "scanfuse", then the token in base64url)
function tokenProtocols(token) {
  if (!token) return [];
  const bytes = new TextEncoder().encode(token);
  const base64 = btoa(String.fromCharCode(...bytes)).replace(/\+/g, '-').replace(/\//g, '_').replace(/=+$/, '');
  return ['scanfuse', `scanfuse.token.${base64}`];
}

const state = {
  token: takeToken(),
  sessionId: null,
  sessionState: null,
  tracking: null, // frames without poses: 'tracking', 'lost' or 'relocalizing'; null otherwise
  counters: { frames: 0, rejected: 0, points: 0, cells: 0, meanConfidence: null, confidenceSe: null },
  fpsSamples: [],
  regions: new Map(),
  nextViews: [], // the best next views, best first (GET /sessions/{id}/next_views), drawn as camera frusta
  lastViewSelection: null,
  selectedRegion: null,
  lastSelection: null,
  domDirty: true,
  regionsDirty: true,
  cloudDirty: true,
  cloudInFlight: false,
  lastCloudFetch: -Infinity,
  cloudInterval: CLOUD_MIN_INTERVAL_MS,
  bounds: null,
  voxel: 0.01,
  sliceDirty: true,
  sliceInFlight: false,
  lastSlice: -Infinity,
  sliceParamsChanged: true,
  socket: null,
  ackDue: false,
  needsRender: true,
  fitPending: true,
};

// ---------- REST
class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${detail}`);
    this.status = status;
  }
}

async function api(path, options = {}) {
  const headers = { ...(options.headers || {}) };
  if (state.token) headers.Authorization = `Bearer ${state.token}`;
  const response = await fetch(path, { ...options, headers });
  if (response.status === 401) {
    showTokenBox('This server needs a station token.');
    throw new ApiError(401, 'missing or unknown token');
  }
  if (!response.ok) {
    let detail = response.statusText;
    try {
      const body = await response.json();
      detail = typeof body.detail === 'string' ? body.detail : JSON.stringify(body.detail);
    } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, detail);
  }
  return response;
}

function showBanner(text) {
  const banner = $('banner');
  banner.textContent = text;
  banner.hidden = !text;
}

function showTokenBox(message) {
  $('token-box').hidden = false;
  $('token-error').textContent = message;
}

// ---------- the 3D view
const container = $('view');
THREE.ColorManagement.enabled = false; // colours are drawn as given (the legend's), not converted
const renderer = makeRenderer();
container.appendChild(renderer.domElement);

// Without WebGL (blocked, no driver) the scene is kept but not drawn: counters, regions and the slice image
// still update, and the view says why it is empty.
function makeRenderer() {
  try {
    const made = new THREE.WebGLRenderer({ antialias: false });
    made.outputColorSpace = THREE.LinearSRGBColorSpace;
    made.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    return made;
  } catch (error) {
    const notice = document.createElement('div');
    notice.id = 'no-webgl';
    notice.textContent = 'The 3D view needs WebGL, which this browser does not offer '
      + `(${error.message}). Counters, regions and the map slice still update.`;
    return { domElement: notice, webgl: false, render() {}, setSize() {} };
  }
}
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x15171c);
const camera = new THREE.PerspectiveCamera(55, 1, 0.01, 100);
camera.up.set(0, -1, 0);
camera.position.set(0, 0, -2);
let controls = makeControls();

function makeControls() {
  const made = new OrbitControls(camera, renderer.domElement);
  made.enableDamping = true;
  made.addEventListener('change', () => { state.needsRender = true; });
  return made;
}

const cloudGeometry = new THREE.BufferGeometry();
const cloudMaterial = new THREE.PointsMaterial({ size: 0.015, vertexColors: true, sizeAttenuation: true });
const cloudPoints = new THREE.Points(cloudGeometry, cloudMaterial);
cloudPoints.frustumCulled = false;
scene.add(cloudPoints);

const markerGroup = new THREE.Group();
scene.add(markerGroup);
const markers = new Map(); // region id -> {box: its bounding box, ball: a clickable marker at its centroid}
const KIND_COLOURS = { uncertain: 0xff8c1a, sparse: 0xd23cff };
const SELECTED_COLOUR = 0xffff00;

const viewGroup = new THREE.Group();
scene.add(viewGroup);
const viewBalls = []; // one clickable ball at each next view's camera centre
const VIEW_COLOURS = [0x3ddc84, 0x2fa866, 0x1f7548]; // best first
const NEXT_VIEWS_SHOWN = 3;

let slicePlane = null;
let camAnimation = null;

function resize() {
  const { clientWidth: width, clientHeight: height } = container;
  renderer.setSize(width, height, false);
  camera.aspect = width / Math.max(1, height);
  camera.updateProjectionMatrix();
  state.needsRender = true;
}
new ResizeObserver(resize).observe(container);

function setUp(axis) {
  const up = { '-y': [0, -1, 0], '+y': [0, 1, 0], '+z': [0, 0, 1] }[axis];
  camera.up.set(...up);
  const target = controls.target.clone();
  controls.dispose(); // OrbitControls takes the up axis when made
  controls = makeControls();
  controls.target.copy(target);
  fitView();
}

function fitView() {
  if (!state.bounds) return;
  const { centre, radius } = state.bounds;
  const direction = new THREE.Vector3(0.3, -0.5, -1).normalize();
  if (camera.up.z === 1) direction.set(0.6, -1, 0.5).normalize();
  if (camera.up.y === 1) direction.set(0.3, 0.5, 1).normalize();
  const position = new THREE.Vector3(...centre).addScaledVector(direction, radius * 1.9);
  moveCamera(position, new THREE.Vector3(...centre), 0);
  camera.near = Math.max(0.001, radius / 200);
  camera.far = radius * 50;
  camera.updateProjectionMatrix();
}

function moveCamera(position, target, durationMs) {
  if (durationMs <= 0) {
    camera.position.copy(position);
    controls.target.copy(target);
    controls.update();
    camAnimation = null;
    state.needsRender = true;
    return;
  }
  camAnimation = {
    start: performance.now(), durationMs,
    fromPosition: camera.position.clone(), fromTarget: controls.target.clone(),
    toPosition: position, toTarget: target,
  };
}

function stepCameraAnimation(now) {
  if (!camAnimation) return;
  const a = camAnimation;
  const t = Math.min(1, (now - a.start) / a.durationMs);
  const eased = t * t * (3 - 2 * t);
  camera.position.lerpVectors(a.fromPosition, a.toPosition, eased);
  controls.target.lerpVectors(a.fromTarget, a.toTarget, eased);
  state.needsRender = true;
  if (t >= 1) camAnimation = null;
}

// ---------- the cloud: decimated float32 rows x, y, z, confidence
async function fetchCloud() {
  if (!state.sessionId) return;
  const session = state.sessionId;
  state.cloudInFlight = true;
  state.cloudDirty = false;
  const started = performance.now();
  state.lastCloudFetch = started;
  try {
    const budget = $('point-budget').value;
    const response = await api(`/sessions/${session}/cloud?format=bin&max_points=${budget}`);
    const rows = new Float32Array(await response.arrayBuffer());
    if (session !== state.sessionId) return;
    state.voxel = parseFloat(response.headers.get('X-Voxel-Size')) || state.voxel;
    drawCloud(rows, parseInt(response.headers.get('X-Cells'), 10) || 0);
    debug.cloudFetches += 1;
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not fetch the cloud: ${error.message}`);
  } finally {
    state.cloudInFlight = false;
    // slow fetches (a big cloud, a busy server) space the next ones out: at most ~1/4 of the time fetching
    state.cloudInterval = Math.max(CLOUD_MIN_INTERVAL_MS, 4 * (performance.now() - started));
  }
}

function drawCloud(rows, cells) {
  const count = rows.length / 4;
  const positions = new Float32Array(count * 3);
  const colours = new Float32Array(count * 3);
  const lower = [Infinity, Infinity, Infinity];
  const upper = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < count; i++) {
    for (let k = 0; k < 3; k++) {
      const value = rows[4 * i + k];
      positions[3 * i + k] = value;
      if (value < lower[k]) lower[k] = value;
      if (value > upper[k]) upper[k] = value;
    }
    const [r, g, b] = jet(1 - rows[4 * i + 3]); // red: low confidence, as in the paper's Fig. 4
    colours[3 * i] = r; colours[3 * i + 1] = g; colours[3 * i + 2] = b;
  }
  cloudGeometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
  cloudGeometry.setAttribute('color', new THREE.BufferAttribute(colours, 3));
  cloudGeometry.computeBoundingSphere();
  // every step-th cell is drawn: on a surface the drawn points are sqrt(step) cells apart
  cloudMaterial.size = state.voxel * 1.3 * Math.sqrt(Math.max(1, cells / Math.max(1, count)));
  debug.cloudPointsDrawn = count;
  $('drawn-points').textContent = count ? `${count.toLocaleString()} of ${cells.toLocaleString()} cells drawn` : '';
  if (count) {
    const centre = lower.map((v, k) => (v + upper[k]) / 2);
    const radius = Math.max(0.05, Math.hypot(...upper.map((v, k) => v - lower[k])) / 2);
    state.bounds = { lower, upper, centre, radius };
    if (state.fitPending) {
      state.fitPending = false;
      fitView();
      state.sliceParamsChanged = true;
    }
  }
  state.needsRender = true;
}

// ---------- regions: markers and the ranked list
function regionList() {
  return [...state.regions.values()].sort((a, b) => b.gain - a.gain).slice(0, REGIONS_SHOWN);
}

function updateMarkers() {
  for (const [id, marker] of markers) {
    if (!state.regions.has(id)) {
      markerGroup.remove(marker.box, marker.ball);
      marker.box.geometry.dispose();
      markers.delete(id);
    }
  }
  for (const region of state.regions.values()) {
    const size = region.bbox_max.map((v, k) => Math.max(v - region.bbox_min[k], state.voxel));
    const centre = region.bbox_min.map((v, k) => (v + region.bbox_max[k]) / 2);
    let marker = markers.get(region.id);
    if (!marker) {
      const box = new THREE.LineSegments(
        new THREE.EdgesGeometry(new THREE.BoxGeometry(1, 1, 1)),
        new THREE.LineBasicMaterial({ color: KIND_COLOURS[region.kind] || 0xffffff }),
      );
      const ball = new THREE.Mesh(
        new THREE.SphereGeometry(1, 12, 8),
        new THREE.MeshBasicMaterial({ color: KIND_COLOURS[region.kind] || 0xffffff }),
      );
      ball.userData.regionId = region.id;
      markerGroup.add(box, ball);
      marker = { box, ball };
      markers.set(region.id, marker);
    }
    marker.box.position.set(...centre);
    marker.box.scale.set(...size);
    marker.ball.position.set(...region.centroid);
    marker.ball.scale.setScalar(state.voxel * (region.id === state.selectedRegion ? 3 : 1.5));
    const colour = region.id === state.selectedRegion ? SELECTED_COLOUR : (KIND_COLOURS[region.kind] || 0xffffff);
    marker.box.material.color.setHex(colour);
    marker.ball.material.color.setHex(colour);
  }
  state.needsRender = true;
}

function renderRegionList() {
  const list = $('region-list');
  const regions = regionList();
  list.replaceChildren(...regions.map((region, rank) => {
    const item = document.createElement('li');
    item.dataset.regionId = String(region.id);
    item.className = `region ${region.kind}${region.id === state.selectedRegion ? ' selected' : ''}`;
    const extent = region.bbox_max.map((v, k) => v - region.bbox_min[k]);
    item.innerHTML = `<span class="rank">${rank + 1}</span><span class="kind">${region.kind}</span>`
      + `<span class="size">${(region.area_m2 * 1e4).toFixed(0)} cm² · ${region.point_count} cells</span>`
      + `<span class="extent">${extent.map((e) => (e * 100).toFixed(0)).join('×')} cm</span>`
      + `<span class="conf">conf ${region.mean_confidence.toFixed(2)}</span>`;
    item.title = `region ${region.id}: look from the suggested next view`;
    item.addEventListener('click', () => selectRegion(region.id));
    return item;
  }));
  $('no-regions').hidden = regions.length > 0;
}

function selectRegion(id) {
  const region = state.regions.get(id);
  if (!region) return false;
  state.selectedRegion = id;
  state.lastSelection = { id, position: [...region.next_view.position], target: [...region.next_view.target] };
  moveCamera(new THREE.Vector3(...region.next_view.position), new THREE.Vector3(...region.next_view.target), 600);
  updateMarkers();
  state.regionsDirty = true;
  return true;
}

// ---------- next views: camera frusta; a click on one flies there
async function fetchNextViews() {
  const session = state.sessionId;
  if (!session) return;
  try {
    const answer = await (await api(`/sessions/${session}/next_views?k=${NEXT_VIEWS_SHOWN}`)).json();
    if (session !== state.sessionId) return;
    state.nextViews = answer.views;
  } catch (error) {
    if (error.status === 409) state.nextViews = []; // no depth frame yet
    else if (error.status !== 401) showBanner(`Could not plan the next views: ${error.message}`);
  }
  drawNextViews();
}

function drawNextViews() {
  viewGroup.clear();
  viewBalls.length = 0;
  state.nextViews.forEach((view, rank) => {
    const p = view.pose; // row-major camera-to-world, OpenCV axes (z forward, y down)
    const apex = new THREE.Vector3(p[3], p[7], p[11]);
    const depth = Math.max(state.voxel * 10, 0.25 * apex.distanceTo(new THREE.Vector3(...view.target)));
    const corner = (x, y) => new THREE.Vector3(
      p[0] * x + p[1] * y + p[2] * depth + p[3],
      p[4] * x + p[5] * y + p[6] * depth + p[7],
      p[8] * x + p[9] * y + p[10] * depth + p[11],
    );
    const w = depth * 0.5, h = depth * 0.375; // a nominal 4:3 field of view
    const c = [corner(-w, -h), corner(w, -h), corner(w, h), corner(-w, h)];
    const lines = [apex, c[0], apex, c[1], apex, c[2], apex, c[3], c[0], c[1], c[1], c[2], c[2], c[3], c[3], c[0]];
    const colour = VIEW_COLOURS[Math.min(rank, VIEW_COLOURS.length - 1)];
    viewGroup.add(new THREE.LineSegments(
      new THREE.BufferGeometry().setFromPoints(lines), new THREE.LineBasicMaterial({ color: colour }),
    ));
    const ball = new THREE.Mesh(new THREE.SphereGeometry(depth * 0.12, 12, 8), new THREE.MeshBasicMaterial({ color: colour }));
    ball.position.copy(apex);
    ball.userData.viewIndex = rank;
    viewGroup.add(ball);
    viewBalls.push(ball);
  });
  debug.frustaDrawn = state.nextViews.length;
  state.needsRender = true;
}

function selectView(index) {
  const view = state.nextViews[index];
  if (!view) return false;
  state.lastViewSelection = { index, position: [...view.position], target: [...view.target] };
  moveCamera(new THREE.Vector3(...view.position), new THREE.Vector3(...view.target), 600);
  return true;
}

// clicking a next view's camera flies there; clicking a marker selects its region (a drag is an orbit, not a click)
let pointerDown = null;
renderer.domElement.addEventListener('pointerdown', (event) => { pointerDown = [event.clientX, event.clientY]; });
renderer.domElement.addEventListener('pointerup', (event) => {
  if (!pointerDown || Math.hypot(event.clientX - pointerDown[0], event.clientY - pointerDown[1]) > 4) return;
  const rect = renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(
    ((event.clientX - rect.left) / rect.width) * 2 - 1,
    -((event.clientY - rect.top) / rect.height) * 2 + 1,
  );
  const raycaster = new THREE.Raycaster();
  raycaster.setFromCamera(ndc, camera);
  // views may share a camera position (aimed differently): of the balls under the cursor, the best view
  const views = raycaster.intersectObjects(viewBalls, false).map((h) => h.object.userData.viewIndex);
  if (views.length) { selectView(Math.min(...views)); return; }
  const balls = [...markers.values()].map((m) => m.ball);
  const hit = raycaster.intersectObjects(balls, false)[0];
  if (hit) selectRegion(hit.object.userData.regionId);
});

// ---------- the map slice (an image beside the view, and a textured plane in it)
function sliceNormal() {
  const azimuth = THREE.MathUtils.degToRad(parseFloat($('slice-azimuth').value));
  const elevation = THREE.MathUtils.degToRad(parseFloat($('slice-elevation').value));
  return [Math.cos(elevation) * Math.cos(azimuth), Math.cos(elevation) * Math.sin(azimuth), Math.sin(elevation)];
}

function sliceParams() {
  if (!state.bounds) return null;
  const normal = sliceNormal();
  const { centre, radius } = state.bounds;
  const offset = parseFloat($('slice-offset').value) * radius;
  const origin = centre.map((c, k) => c + offset * normal[k]);
  const extent = Math.max(0.05, 2 * radius * parseFloat($('slice-extent').value)); // a share of the cloud's size
  return { kind: $('slice-kind').value, origin, normal, extent };
}

async function fetchSlice() {
  const params = sliceParams();
  if (!state.sessionId || !params) return;
  const session = state.sessionId;
  state.sliceInFlight = true;
  state.sliceDirty = false;
  state.sliceParamsChanged = false;
  state.lastSlice = performance.now();
  const fmt = (v) => v.map((x) => x.toFixed(5)).join(',');
  const query = `origin=${fmt(params.origin)}&normal=${fmt(params.normal)}&extent=${params.extent.toFixed(4)}`
    + `&resolution=${SLICE_RESOLUTION}&format=npy`;
  try {
    const response = await api(`/sessions/${session}/maps/${params.kind}?${query}`);
    const values = parseNpy(await response.arrayBuffer());
    if (session !== state.sessionId) return;
    const u = response.headers.get('X-Slice-U').split(',').map(Number);
    const v = response.headers.get('X-Slice-V').split(',').map(Number);
    const top = values.data.reduce((m, x) => (x > m ? x : m), 0);
    drawSlice(values, top, params, u, v);
    debug.sliceRenders += 1;
    debug.lastSliceMax = top;
    $('slice-max').textContent = top.toPrecision(3);
    const polarity = params.kind === 'likelihood' ? 'red: a surface likely' : 'red: least sure';
    $('slice-info').textContent = `${params.kind} on a ${(params.extent * 100).toFixed(0)} cm plane through `
      + `(${params.origin.map((x) => x.toFixed(2)).join(', ')}); red = ${top.toPrecision(3)} (${polarity})`;
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not compute the slice: ${error.message}`);
  } finally {
    state.sliceInFlight = false;
  }
}

// a C-ordered little-endian float array in NumPy's .npy format (what ?format=npy returns)
function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const offset = major === 1 ? 10 + headerLength : 12 + headerLength;
  const header = new TextDecoder().decode(bytes.subarray(offset - headerLength, offset));
  const descr = header.match(/'descr':\s*'([^']+)'/)[1];
  const shape = header.match(/'shape':\s*\(([^)]*)\)/)[1].split(',').filter((x) => x.trim()).map(Number);
  if (/True/.test(header.match(/'fortran_order':\s*(\w+)/)[1])) throw new Error('Fortran-ordered .npy');
  const ArrayType = { '<f8': Float64Array, '<f4': Float32Array }[descr];
  if (!ArrayType) throw new Error(`unsupported .npy dtype ${descr}`);
  return { shape, data: new ArrayType(buffer.slice(offset)) };
}

function drawSlice(values, top, params, u, v) {
  const [height, width] = values.shape;
  const canvas = $('slice-image');
  canvas.width = width;
  canvas.height = height;
  const context = canvas.getContext('2d');
  const image = context.createImageData(width, height);
  const texel = new Uint8Array(width * height * 4); // rows bottom-up, as WebGL textures are
  for (let row = 0; row < height; row++) {
    for (let col = 0; col < width; col++) {
      const scaled = top > 0 ? values.data[row * width + col] / top : 0;
      const [r, g, b] = jet(scaled);
      const i = 4 * (row * width + col);
      image.data[i] = r * 255; image.data[i + 1] = g * 255; image.data[i + 2] = b * 255; image.data[i + 3] = 255;
      const j = 4 * ((height - 1 - row) * width + col);
      texel[j] = r * 255; texel[j + 1] = g * 255; texel[j + 2] = b * 255;
      texel[j + 3] = 230 * Math.min(1, 2.5 * scaled); // low values fade out: the cloud stays visible through them
    }
  }
  context.putImageData(image, 0, 0);
  if (slicePlane) {
    scene.remove(slicePlane);
    slicePlane.geometry.dispose();
    slicePlane.material.map.dispose();
    slicePlane.material.dispose();
    slicePlane = null;
  }
  if ($('slice-in-view').checked) {
    const texture = new THREE.DataTexture(texel, width, height, THREE.RGBAFormat);
    texture.magFilter = THREE.LinearFilter;
    texture.needsUpdate = true;
    const material = new THREE.MeshBasicMaterial({
      map: texture, transparent: true, side: THREE.DoubleSide, depthWrite: false,
    });
    slicePlane = new THREE.Mesh(new THREE.PlaneGeometry(params.extent, params.extent), material);
    // the plane's local x, y are the image's columns (u) and rows (v, top row +v), its z the normal
    const n = new THREE.Vector3(...u).cross(new THREE.Vector3(...v));
    slicePlane.matrixAutoUpdate = false;
    slicePlane.matrix.makeBasis(new THREE.Vector3(...u), new THREE.Vector3(...v), n).setPosition(...params.origin);
    scene.add(slicePlane);
  }
  state.needsRender = true;
}

for (const id of ['slice-kind', 'slice-azimuth', 'slice-elevation', 'slice-offset', 'slice-extent', 'slice-in-view']) {
  $(id).addEventListener('input', () => { state.sliceParamsChanged = true; });
}

// ---------- live counters
function framesPerSecond(now) {
  const samples = state.fpsSamples.filter(([t]) => now - t <= FPS_WINDOW_MS);
  state.fpsSamples = samples;
  if (samples.length < 2) return 0;
  const [t0, f0] = samples[0];
  const [, f1] = samples[samples.length - 1];
  return ((f1 - f0) * 1000) / Math.max(now - t0, 1);
}

function writeCounters(now) {
  const c = state.counters;
  $('count-frames').textContent = c.frames.toLocaleString();
  $('count-fps').textContent = framesPerSecond(now).toFixed(1);
  $('count-points').textContent = c.points.toLocaleString();
  $('count-cells').textContent = c.cells.toLocaleString();
  // while the cells' statistics lag, the live figure is an estimate: shown with its standard error
  const se = c.confidenceSe == null ? '' : ` ± ${c.confidenceSe.toFixed(3)}`;
  $('count-confidence').textContent = c.meanConfidence == null ? '–' : c.meanConfidence.toFixed(3) + se;
  $('count-regions').textContent = String(state.regions.size);
  $('count-rejected').textContent = c.rejected.toLocaleString();
  const tracking = $('count-tracking');
  tracking.textContent = state.tracking || '–';
  tracking.className = state.tracking ? `tracking ${state.tracking}` : '';
  const label = $('session-state');
  label.textContent = state.sessionState || 'no session';
  label.className = `state ${state.sessionState || ''}`;
  $('stop-capture').disabled = !(state.sessionState === 'running');
  debug.domUpdates += 1;
  lastCounterWrite = now;
}

// ---------- the session's WebSocket
function connect(sessionId) {
  if (state.socket) {
    state.socket.onclose = null;
    state.socket.close();
  }
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const url = `${scheme}://${location.host}/sessions/${sessionId}/live?ack=1&regions=${REGIONS_SHOWN}`;
  const socket = new WebSocket(url, tokenProtocols(state.token));
  state.socket = socket;
  socket.onmessage = (event) => onMessage(JSON.parse(event.data));
  socket.onclose = (event) => {
    if (state.socket !== socket) return;
    state.socket = null;
    if (event.code === 1000) return; // the session ended and everything was told
    if (event.code === 1008) { showTokenBox('The live view needs a station token.'); return; }
    if (event.code === 4404) { showBanner(`No session ${sessionId}.`); return; }
    setTimeout(() => { if (state.sessionId === sessionId && !state.socket) connect(sessionId); }, 1000);
  };
}

function onMessage(message) {
  debug.messages += 1;
  const c = state.counters;
  const now = performance.now();
  switch (message.type) {
    case 'hello':
      state.sessionState = message.state;
      state.tracking = message.tracking ?? null;
      c.frames = message.frames_integrated;
      c.rejected = message.frames_rejected;
      c.points = message.points;
      state.fpsSamples = [[now, c.frames]];
      break;
    case 'frame':
      debug.frameMessages += 1;
      state.tracking = message.tracking ?? null;
      c.frames = message.frames_integrated;
      c.rejected = message.frames_rejected;
      c.points = message.points;
      if (message.cells != null) {
        c.cells = message.cells;
        c.meanConfidence = message.mean_confidence;
        c.confidenceSe = message.mean_confidence_se ?? null;
      }
      state.fpsSamples.push([now, c.frames]);
      if (message.accepted) { state.cloudDirty = true; state.sliceDirty = true; }
      break;
    case 'stats':
      c.cells = message.cells;
      c.meanConfidence = message.mean_confidence;
      c.confidenceSe = message.estimate ? message.estimate.mean_confidence_se : null;
      break;
    case 'regions':
      for (const region of [...message.new, ...message.changed]) state.regions.set(region.id, region);
      for (const id of message.resolved) state.regions.delete(id);
      if (state.selectedRegion != null && !state.regions.has(state.selectedRegion)) state.selectedRegion = null;
      state.regionsDirty = true;
      break;
    case 'next_view':
      fetchNextViews(); // the best view changed: the top views with it
      break;
    case 'end':
      state.sessionState = message.state;
      state.cloudDirty = true;
      if (message.error) showBanner(`Session ${message.state}: ${message.error}`);
      refreshSessions();
      break;
    default:
      break;
  }
  state.domDirty = true;
  state.ackDue = true;
}

// ---------- sessions: picker, start, stop
let sessionsTicket = 0;

async function refreshSessions() {
  const ticket = ++sessionsTicket;
  let sessions;
  try {
    sessions = await (await api('/sessions')).json();
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not list the sessions: ${error.message}`);
    return;
  }
  if (ticket !== sessionsTicket) return; // a later listing is on its way: this one may predate a new session
  const picker = $('session-picker');
  picker.replaceChildren(...sessions.map((s) => {
    const option = document.createElement('option');
    option.value = s.id;
    option.textContent = `${s.id} · ${s.source.kind} · ${s.state}`;
    return option;
  }));
  if (!sessions.length) {
    const option = document.createElement('option');
    option.textContent = 'no sessions: start one';
    option.value = '';
    picker.append(option);
  }
  if (!state.sessionId || !sessions.some((s) => s.id === state.sessionId)) {
    const wanted = initialSessionId();
    const chosen = sessions.find((s) => s.id === wanted)
      || sessions.find((s) => s.state === 'running') || sessions[0];
    if (chosen) selectSession(chosen.id, chosen);
    if (wanted && !sessions.some((s) => s.id === wanted)) showBanner(`No session ${wanted}: showing ${chosen ? chosen.id : 'none'}.`);
  }
  picker.value = state.sessionId || '';
}

function initialSessionId() {
  const match = location.pathname.match(/^\/view\/([^/]+)/);
  return match ? decodeURIComponent(match[1]) : new URLSearchParams(location.search).get('session');
}

function selectSession(id, status) {
  if (state.sessionId === id) return;
  state.sessionId = id;
  state.sessionState = status ? status.state : null;
  state.tracking = status ? status.tracking ?? null : null;
  state.counters = {
    frames: status ? status.frames_integrated : 0,
    rejected: status ? status.frames_rejected : 0,
    points: status ? status.points : 0,
    cells: status ? status.cells : 0,
    meanConfidence: status ? status.mean_confidence : null,
    confidenceSe: null,
  };
  if (status && status.voxel_size_m) state.voxel = status.voxel_size_m;
  state.regions.clear();
  state.selectedRegion = null;
  state.nextViews = [];
  drawNextViews();
  state.fpsSamples = [];
  state.bounds = null;
  state.fitPending = true;
  state.cloudDirty = state.sliceDirty = state.regionsDirty = state.domDirty = true;
  cloudGeometry.deleteAttribute('position');
  cloudGeometry.deleteAttribute('color');
  debug.cloudPointsDrawn = 0;
  updateMarkers();
  history.replaceState(null, '', `/view/${encodeURIComponent(id)}`);
  showBanner('');
  connect(id);
}

async function loadSources() {
  try {
    const sources = await (await api('/sources')).json();
    $('source-picker').replaceChildren(...sources.map((s, i) => {
      const option = document.createElement('option');
      option.value = String(i);
      option.textContent = s.label;
      option.dataset.source = JSON.stringify(s.source);
      return option;
    }));
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not list the sources: ${error.message}`);
  }
}

$('session-picker').addEventListener('change', (event) => {
  if (event.target.value) selectSession(event.target.value, null);
  refreshSessions();
});

$('start-capture').addEventListener('click', async () => {
  const option = $('source-picker').selectedOptions[0];
  if (!option) return;
  try {
    const response = await api('/sessions', {
      method: 'POST', headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify({ source: JSON.parse(option.dataset.source) }),
    });
    const { id } = await response.json();
    selectSession(id, null);
    await refreshSessions();
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not start a session: ${error.message}`);
  }
});

$('stop-capture').addEventListener('click', async () => {
  if (!state.sessionId) return;
  try {
    const status = await (await api(`/sessions/${state.sessionId}/stop`, { method: 'POST' })).json();
    state.sessionState = status.state;
    state.domDirty = true;
  } catch (error) {
    if (error.status !== 401) showBanner(`Could not stop the session: ${error.message}`);
  }
});

$('token-form').addEventListener('submit', (event) => {
  event.preventDefault();
  state.token = $('token-input').value.trim();
  sessionStorage.setItem('scanfuse-token', state.token);
  $('token-box').hidden = true;
  state.sessionId = null;
  loadSources();
  refreshSessions();
});

$('point-budget').addEventListener('change', () => { state.cloudDirty = true; state.lastCloudFetch = -Infinity; });
$('up-axis').addEventListener('change', (event) => setUp(event.target.value));
$('fit-view').addEventListener('click', () => fitView());

// ---------- one loop: DOM, fetches, drawing, acknowledgements
function tick(now) {
  requestAnimationFrame(tick);
  if (state.domDirty && now - lastCounterWrite >= COUNTERS_INTERVAL_MS) { state.domDirty = false; writeCounters(now); }
  if (state.regionsDirty) { state.regionsDirty = false; renderRegionList(); updateMarkers(); }
  if (state.cloudDirty && !state.cloudInFlight && now - state.lastCloudFetch >= state.cloudInterval) fetchCloud();
  const sliceDue = state.sliceParamsChanged || (state.sliceDirty && now - state.lastSlice >= SLICE_MIN_INTERVAL_MS);
  if (sliceDue && !state.sliceInFlight && now - state.lastSlice >= 150) fetchSlice();
  stepCameraAnimation(now);
  if (controls.update() || state.needsRender) {
    state.needsRender = false;
    renderer.render(scene, camera);
    debug.renders += 1;
  }
  if (state.ackDue && state.socket && state.socket.readyState === WebSocket.OPEN) {
    state.ackDue = false;
    state.socket.send('ack');
    debug.acks += 1;
  }
  if (now - lastCounterWrite >= 500) writeCounters(now); // frames/s decays when frames stop
}
let lastCounterWrite = -Infinity;

// for the operator's console and the browser tests
window.scanfuse = {
  debug,
  state,
  camera: () => ({ position: camera.position.toArray(), target: controls.target.toArray(), moving: !!camAnimation }),
  selectRegion,
  selectView,
  lookFrom: (position, target) => moveCamera(new THREE.Vector3(...position), new THREE.Vector3(...target), 0),
  regionIds: () => regionList().map((r) => r.id),
  // where a next view's camera ball is on the page (CSS pixels), for a click
  viewOnScreen: (index) => {
    const ball = viewBalls[index];
    if (!ball) return null;
    camera.updateMatrixWorld();
    const ndc = ball.position.clone().project(camera);
    const rect = renderer.domElement.getBoundingClientRect();
    return { x: rect.left + (ndc.x + 1) / 2 * rect.width, y: rect.top + (1 - ndc.y) / 2 * rect.height, z: ndc.z };
  },
  webgl: renderer.webgl !== false,
  // the share of the view's pixels that are not background (rendered and read in one task: the drawing
  // buffer is not preserved, for speed); 0 without WebGL
  litFraction: () => {
    if (renderer.webgl === false) return 0;
    renderer.render(scene, camera);
    const probe = document.createElement('canvas');
    probe.width = 200; probe.height = 120;
    const context = probe.getContext('2d');
    context.drawImage(renderer.domElement, 0, 0, probe.width, probe.height);
    const pixels = context.getImageData(0, 0, probe.width, probe.height).data;
    let lit = 0;
    for (let i = 0; i < pixels.length; i += 4) {
      if (Math.abs(pixels[i] - 0x15) + Math.abs(pixels[i + 1] - 0x17) + Math.abs(pixels[i + 2] - 0x1c) > 30) lit++;
    }
    return lit / (probe.width * probe.height);
  },
};

drawLegend($('cloud-legend-bar'), true);
drawLegend($('slice-legend-bar'), false);
resize();
loadSources();
refreshSessions();
setInterval(refreshSessions, 10000);
requestAnimationFrame(tick);
