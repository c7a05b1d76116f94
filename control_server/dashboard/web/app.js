// semservo dashboard: login (HMAC-SHA256 challenge-response), live image over a WebSocket with
// SNR and drift overlays, task start/cancel with live charts (uPlot), manual device control;
// for pick-and-place the phase strip and force trace of handling.js.
'use strict';

const $ = (id) => document.getElementById(id);
const AXES = ['x', 'y', 'z'];
const MANIP_AXES = ['A', 'B', 'C'];

const state = {
  role: null,         // "viewer" | "operator" | "admin"
  ws: null,
  tasks: [],
  run: null,          // run id shown in the task panel
  chart: null,
  chartRun: null,
  chartKeys: [],
  chartData: null,
  chartDirty: false,
  pendingMeta: null,
  imageUrl: null,
  lastMeta: null,
  stats: { frames: 0, firstAt: 0, lastSeq: 0 },
  devices: {},
  reconnectTimer: null,
  handling: null,     // HandlingRun (handling.js) of a pick-and-place run shown, else null
  forceChart: null,
  forceDirty: false,
};
window.semservoDashboard = state;  // read by the browser test

// ---- helpers ---------------------------------------------------------------------------------
const hex = (bytes) => Array.from(bytes, (b) => b.toString(16).padStart(2, '0')).join('');
function unhex(text) {
  const t = text.trim();
  if (t.length % 2 || /[^0-9a-fA-F]/.test(t)) throw new Error('the secret must be hex digits');
  const out = new Uint8Array(t.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = parseInt(t.substr(i * 2, 2), 16);
  return out;
}
function fmt(v, digits = 2) {
  if (v === null || v === undefined || Number.isNaN(v)) return '–';
  return Number(v).toFixed(digits);
}

class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

async function api(method, path, body) {
  const init = { method, headers: {}, credentials: 'same-origin' };
  if (body !== undefined) {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const res = await fetch(path, init);
  let data = {};
  try { data = await res.json(); } catch (_) { /* empty body */ }
  if (!res.ok) {
    if (res.status === 401 && path !== '/api/login') showLogin();
    throw new ApiError(res.status, data.error || `${res.status} ${res.statusText}`);
  }
  return data;
}

function refusal(e) {
  if (e.status === 403) return `refused: ${e.message}`;
  return e.message;
}

// ---- login -----------------------------------------------------------------------------------
async function login(keyId, secretHex) {
  const ch = await api('POST', '/api/login/challenge', {});
  if (!ch.auth_required) return api('GET', '/api/session');
  if (!window.crypto || !crypto.subtle) {
    throw new Error('this browser offers no WebCrypto here (open the dashboard as http://127.0.0.1 or over https)');
  }
  const key = await crypto.subtle.importKey('raw', unhex(secretHex), { name: 'HMAC', hash: 'SHA-256' }, false, ['sign']);
  const clientNonce = crypto.getRandomValues(new Uint8Array(32));
  const serverNonce = unhex(ch.nonce);
  const id = new TextEncoder().encode(keyId);
  const msg = new Uint8Array(serverNonce.length + clientNonce.length + id.length);
  msg.set(serverNonce, 0);
  msg.set(clientNonce, serverNonce.length);
  msg.set(id, serverNonce.length + clientNonce.length);
  const proof = new Uint8Array(await crypto.subtle.sign('HMAC', key, msg));
  return api('POST', '/api/login', { key_id: keyId, nonce: ch.nonce, client_nonce: hex(clientNonce), proof: hex(proof) });
}

function showLogin(message) {
  $('login').hidden = false;
  $('app').hidden = true;
  $('logout-button').hidden = true;
  $('user-role').textContent = '';
  $('user-key').textContent = '';
  state.role = null;
  if (message) $('login-error').textContent = message;
  if (state.ws) { state.ws.onclose = null; state.ws.close(); state.ws = null; }
}

async function enter(session) {
  state.role = session.role;
  $('login').hidden = true;
  $('app').hidden = false;
  $('logout-button').hidden = !session.auth_required;
  $('user-key').textContent = session.key_id || '';
  $('user-role').textContent = session.role;
  document.body.dataset.role = session.role;
  const operator = session.role === 'operator' || session.role === 'admin';
  for (const b of document.querySelectorAll('.operator')) {
    b.disabled = !operator;
    b.title = operator ? '' : 'needs the operator role';
  }
  try {
    state.tasks = await api('GET', '/api/tasks');
  } catch (e) {
    state.tasks = [];
    $('task-error').textContent = e.message;
  }
  fillTaskSelect();
  connect();
}

$('login-file').addEventListener('change', async (ev) => {
  const f = ev.target.files[0];
  if (!f) return;
  const text = await f.text();
  const id = /\bid\s*=\s*"([^"]+)"/.exec(text);
  const secret = /\bsecret\s*=\s*"([0-9a-fA-F]+)"/.exec(text);
  if (!id || !secret) { $('login-error').textContent = 'no [[key]] with id and secret in that file'; return; }
  $('login-key-id').value = id[1];
  $('login-secret').value = secret[1];
});

$('login-form').addEventListener('submit', async (ev) => {
  ev.preventDefault();
  $('login-error').textContent = '';
  try {
    await login($('login-key-id').value.trim(), $('login-secret').value);
    $('login-secret').value = '';
    await enter(await api('GET', '/api/session'));
  } catch (e) {
    $('login-error').textContent = e.status === 429 ? `locked out: ${e.message}` : `login failed: ${e.message}`;
  }
});

$('logout-button').addEventListener('click', async () => {
  try { await api('POST', '/api/logout', {}); } catch (_) { /* gone anyway */ }
  showLogin('logged out');
});

// ---- live feed -------------------------------------------------------------------------------
function connect() {
  if (state.ws) return;
  const ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`);
  ws.binaryType = 'blob';
  state.ws = ws;
  ws.onopen = () => { $('link-state').textContent = 'dashboard connected'; };
  ws.onmessage = (ev) => {
    if (typeof ev.data === 'string') onText(JSON.parse(ev.data));
    else onImage(ev.data);
  };
  ws.onclose = async () => {
    state.ws = null;
    $('link-state').textContent = 'dashboard disconnected';
    $('link-state').className = 'pill bad';
    try {
      await api('GET', '/api/session');  // 401 shows the login form
      clearTimeout(state.reconnectTimer);
      state.reconnectTimer = setTimeout(connect, 1000);
    } catch (_) { /* logged out */ }
  };
}

function onText(m) {
  switch (m.type) {
    case 'frame': state.pendingMeta = m; break;
    case 'status': onStatus(m.data); break;
    case 'progress': onProgress(m.data); break;
    case 'result': onResult(m.data); break;
    default: break;
  }
}

function showImage(blob, m) {
  const url = URL.createObjectURL(blob);
  const img = $('live-image');
  img.onload = () => {
    if (state.imageUrl) URL.revokeObjectURL(state.imageUrl);
    state.imageUrl = url;
    if (m) drawOverlay(m);
  };
  img.src = url;
}

// The corrected view (line offset/gain correction, vision::destripe) is the picture only: the
// SNR, shift and drift shown beside it, and every task, use the raw frame. One request at a
// time; frames that arrive meanwhile are not redrawn.
async function correctedImage() {
  if (state.destripeBusy) return null;
  state.destripeBusy = true;
  try {
    const r = await fetch('/api/frame.jpg?destripe=1', { credentials: 'same-origin' });
    if (!r.ok) return null;
    $('destripe-info').textContent =
      `stripe std ${r.headers.get('X-Stripe-Std')} removed, ${r.headers.get('X-Rows-Corrected')} rows`;
    return await r.blob();
  } catch (_) {
    return null;
  } finally {
    state.destripeBusy = false;
  }
}

function onImage(blob) {
  const m = state.pendingMeta;
  state.pendingMeta = null;
  const img = $('live-image');
  if ($('destripe-view').checked) {
    correctedImage().then((b) => { if (b) showImage(b, m); });
  } else {
    $('destripe-info').textContent = '';
    showImage(blob, m);
  }
  if (!m) return;
  state.lastMeta = m;
  const s = state.stats;
  if (!s.frames) s.firstAt = performance.now();
  s.frames += 1;
  s.lastSeq = m.seq;
  img.dataset.seq = String(m.seq);
  $('frame-seq').textContent = `#${m.seq} (${m.src_width}×${m.src_height}, ${m.bit_depth}-bit, ${fmt(m.pixel_size_nm)} nm/px)`;
  $('snr').textContent = `${fmt(m.snr_db, 1)} dB (${m.snr_method})`;
  const n = m.noise;
  $('noise').textContent = n && n.white_noise_std > 0
    ? `white ${fmt(n.white_noise_std)}, line ${fmt(100 * n.line_noise_fraction, 0)} %, ` +
      `r1 ${fmt(n.scan_correlation)}, jitter ${fmt(n.jitter_px)} px`
    : '–';
  $('shift').textContent = m.shift.ok
    ? `${fmt(m.shift.dx_px)} px, ${fmt(m.shift.dy_px)} px (${fmt(m.shift.dx_nm, 1)}, ${fmt(m.shift.dy_nm, 1)} nm)`
    : (m.shift.reason || '–');
  $('drift').textContent = `${fmt(m.drift_total_nm[0], 1)} nm, ${fmt(m.drift_total_nm[1], 1)} nm`;
  $('update-rate').textContent = `${fmt(m.update_hz, 1)} /s (${fmt(m.process_ms, 1)} ms to prepare)`;
  $('link-rate').textContent = `${fmt(m.link_hz, 1)} frames/s`;
}

function drawOverlay(m) {
  const img = $('live-image');
  const c = $('overlay');
  c.width = img.clientWidth;
  c.height = img.clientHeight;
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  g.font = '13px system-ui, sans-serif';
  const corrected = $('destripe-view').checked ? '  corrected view' : '';
  const label = `#${m.seq}  SNR ${fmt(m.snr_db, 1)} dB${corrected}`;
  g.fillStyle = 'rgba(0,0,0,0.55)';
  g.fillRect(6, 6, g.measureText(label).width + 12, 22);
  g.fillStyle = m.snr_db >= 6 ? '#9f9' : '#f99';
  g.fillText(label, 12, 22);
  if (!m.shift.ok) return;
  // Frame-to-frame shift, drawn 20x from the image centre (display pixels).
  const k = (c.width / m.src_width) * 20;
  const cx = c.width / 2;
  const cy = c.height / 2;
  const ex = cx + m.shift.dx_px * k;
  const ey = cy + m.shift.dy_px * k;
  g.strokeStyle = '#ffd24a';
  g.lineWidth = 2;
  g.beginPath();
  g.moveTo(cx, cy);
  g.lineTo(ex, ey);
  g.stroke();
  g.beginPath();
  g.arc(cx, cy, 3, 0, 2 * Math.PI);
  g.stroke();
  g.fillStyle = '#ffd24a';
  g.fillText(`shift ×20: ${fmt(m.shift.dx_px)}, ${fmt(m.shift.dy_px)} px`, 12, c.height - 12);
}

// ---- tasks -----------------------------------------------------------------------------------
function fillTaskSelect() {
  const sel = $('task-select');
  sel.innerHTML = '';
  for (const t of state.tasks) {
    const o = document.createElement('option');
    o.value = t.name;
    o.textContent = t.moves_hardware ? `${t.name} (moves hardware)` : t.name;
    sel.appendChild(o);
  }
  if (state.tasks.some((t) => t.name === 'quality-monitor')) sel.value = 'quality-monitor';
  fillParams();
}

function fillParams() {
  const t = state.tasks.find((x) => x.name === $('task-select').value);
  const form = $('task-params');
  form.innerHTML = '';
  $('task-description').textContent = t ? t.description : '';
  if (!t) return;
  for (const p of t.params) {
    const label = document.createElement('label');
    label.title = p.description;
    const name = document.createElement('span');
    name.textContent = p.name + (p.unit ? ` (${p.unit})` : '');
    let input;
    if (p.choices && p.choices.length) {
      input = document.createElement('select');
      for (const c of p.choices) {
        const o = document.createElement('option');
        o.textContent = c;
        input.appendChild(o);
      }
      input.value = p.default;
    } else if (p.type === 'flag') {
      input = document.createElement('input');
      input.type = 'checkbox';
      input.checked = !!p.default;
    } else {
      input = document.createElement('input');
      input.placeholder = p.default === null ? '' : String(p.default);
      if (p.min !== undefined || p.max !== undefined) input.title = `${p.min ?? '−∞'} … ${p.max ?? '∞'}`;
    }
    input.name = p.name;
    input.dataset.type = p.type;
    label.append(name, input);
    form.appendChild(label);
  }
}
$('task-select').addEventListener('change', fillParams);

function formParams() {
  const params = {};
  for (const el of $('task-params').elements) {
    if (!el.name) continue;
    if (el.type === 'checkbox') params[el.name] = el.checked;
    else if (el.value.trim() !== '') params[el.name] = el.value.trim();
  }
  return params;
}

async function startTask(task, params, errorEl = $('task-error')) {
  errorEl.textContent = '';
  try {
    const r = await api('POST', '/api/tasks/start', { task, params });
    showRun(r.run_id, r.task);
    return r;
  } catch (e) {
    errorEl.textContent = `${task}: ${refusal(e)}`;
    return null;
  }
}

$('task-start').addEventListener('click', () => startTask($('task-select').value, formParams()));
$('task-cancel').addEventListener('click', async () => {
  $('task-error').textContent = '';
  try {
    await api('POST', '/api/tasks/cancel', { run_id: state.run || '' });
  } catch (e) {
    $('task-error').textContent = `cancel: ${refusal(e)}`;
  }
});

function showRun(runId, task) {
  if (state.run === runId) return;
  state.run = runId;
  $('run-id').textContent = runId;
  $('run-task').textContent = task;
  $('run-state').textContent = 'starting';
  $('run-iteration').textContent = '0';
  $('run-result').textContent = '';
  $('run-message').textContent = '';
  resetChart(runId);
  resetHandling(runId, task);
}

const stateName = (s) => String(s).replace('TASK_STATE_', '').toLowerCase();

function onProgress(p) {
  if (state.run !== p.run_id) {
    // Follow a run started elsewhere (CLI, another page) when none of ours is running.
    const cur = $('run-state').textContent;
    if (state.run && (cur === 'running' || cur === 'starting' || cur === 'queued')) return;
    showRun(p.run_id, p.task);
  }
  $('run-state').textContent = stateName(p.state);
  $('run-iteration').textContent = String(p.iteration);
  $('run-frame').textContent = p.frame_sequence ? `#${p.frame_sequence}` : '–';
  if (p.message) $('run-message').textContent = p.message;
  $('run-progress').value = p.fraction >= 0 ? p.fraction : 0;
  addPoint(p);
  if (state.handling && state.handling.runId === p.run_id) {
    const n = state.handling.force.length;
    if (state.handling.progress(p, performance.now() / 1000)) drawHandling();
    if (state.handling.force.length !== n) {
      if (!state.forceChart) buildForceChart();
      state.forceDirty = true;
    }
  }
}

function onResult(r) {
  if (state.run !== r.run_id) return;
  $('run-state').textContent = stateName(r.state);
  $('run-progress').value = r.state === 'TASK_STATE_SUCCEEDED' ? 1 : $('run-progress').value;
  const metrics = Object.entries(r.metrics || {}).map(([k, v]) => `${k}=${fmt(v, 3)}`).join(', ');
  const reason = r.status && r.status.reason ? ` — ${r.status.reason}` : '';
  $('run-result').textContent = `${r.frames_used} frames, ${fmt(r.wall_s, 1)} s${reason}${metrics ? '; ' + metrics : ''}`;
  if (state.handling && state.handling.runId === r.run_id) {
    state.handling.result(r);
    drawHandling();
    loadHandlingRun(r.run_id);
  }
}

// ---- pick-and-place: phase strip, force trace with its limit, placement ----------------------
const HANDLING = window.semservoHandling;

function defaultMaxForce() {
  const t = state.tasks.find((x) => x.name === HANDLING.TASK);
  const p = t && t.params.find((q) => q.name === 'max_force_un');
  return p && Number.isFinite(Number(p.default)) ? Number(p.default) : NaN;
}

function resetHandling(runId, task) {
  if (state.forceChart) { state.forceChart.destroy(); state.forceChart = null; }
  $('force-chart').textContent = '';
  $('placement').textContent = '';
  if (task !== HANDLING.TASK) {
    state.handling = null;
    $('handling').hidden = true;
    return;
  }
  state.handling = new HANDLING.HandlingRun(runId, defaultMaxForce());
  $('handling').hidden = false;
  drawHandling();
  loadHandlingRun(runId);
}

function drawHandling() {
  const h = state.handling;
  if (!h) return;
  HANDLING.renderStrip($('phase-strip'), h);
  $('phase-caption').textContent = h.caption();
  $('phase-caption').className = h.ended && h.ended !== 'succeeded' ? 'error' : 'hint';
  $('force-limit').textContent = Number.isFinite(h.maxForce) ? `${fmt(h.maxForce, 1)} µN` : '–';
  $('placement').textContent = HANDLING.placementText(h.placement);
}

// The run's own max_force_un (params.json) and, once measured, its placement (placement.json).
async function loadHandlingRun(runId) {
  try {
    const r = await api('GET', `/api/run?id=${encodeURIComponent(runId)}`);
    const h = state.handling;
    if (!h || h.runId !== runId) return;
    const limit = r.params ? Number(r.params.max_force_un) : NaN;
    if (Number.isFinite(limit) && limit !== h.maxForce) {
      h.maxForce = limit;
      h.overLimit = h.force.filter((f) => f > limit).length;
      if (state.forceChart) buildForceChart();
    }
    if (r.placement) h.placement = r.placement;
    drawHandling();
  } catch (_) { /* the strip and trace do without: the default limit stays */ }
}

function buildForceChart() {
  if (state.forceChart) state.forceChart.destroy();
  state.forceChart = null;
  if (typeof uPlot === 'undefined') { $('force-chart').textContent = 'chart library not bundled'; return; }
  const width = Math.max(320, $('force-chart').clientWidth || 480);
  state.forceChart = new uPlot({
    width,
    height: 200,
    scales: { x: { time: false }, y: { range: () => HANDLING.forceRange(state.handling) } },
    axes: [{ label: HANDLING.timeLabel(state.handling) }, { label: 'µN' }],
    series: [{ label: 's' },
      { label: 'force_un', stroke: '#1f77b4', width: 1.5 },
      { label: 'max_force_un', stroke: '#b42318', width: 1.5, dash: [6, 4] }],
  }, HANDLING.forceSeries(state.handling), $('force-chart'));
}

// ---- charts ----------------------------------------------------------------------------------
const COLORS = ['#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b', '#e377c2', '#17becf'];

function resetChart(runId) {
  if (state.chart) { state.chart.destroy(); state.chart = null; }
  state.chartRun = runId;
  state.chartKeys = [];
  state.chartData = [[]];
  $('chart').textContent = '';
}

function buildChart() {
  if (state.chart) state.chart.destroy();
  if (typeof uPlot === 'undefined') { $('chart').textContent = 'chart library not bundled'; return; }
  const width = Math.max(320, $('chart').clientWidth || 480);
  state.chart = new uPlot({
    width,
    height: 240,
    scales: { x: { time: false } },
    axes: [{ label: 'iteration' }, {}],
    series: [{ label: 'iteration' }, ...state.chartKeys.map((k, i) => ({ label: k, stroke: COLORS[i % COLORS.length], width: 1.5 }))],
  }, state.chartData, $('chart'));
}

function addPoint(p) {
  if (state.chartRun !== p.run_id) resetChart(p.run_id);
  const metrics = p.metrics || {};
  const keys = Object.keys(metrics).filter((k) => Number.isFinite(metrics[k]));
  if (!keys.length) return;
  let rebuild = false;
  for (const k of keys) {
    if (!state.chartKeys.includes(k) && state.chartKeys.length < COLORS.length) {
      state.chartKeys.push(k);
      state.chartData.push(state.chartData[0].map(() => null));
      rebuild = true;
    }
  }
  state.chartData[0].push(p.iteration);
  state.chartKeys.forEach((k, i) => state.chartData[i + 1].push(k in metrics ? metrics[k] : null));
  if (rebuild || !state.chart) buildChart();
  state.chartDirty = true;
}

function chartLoop() {
  if (state.chartDirty && state.chart) {
    state.chart.setData(state.chartData);
    state.chartDirty = false;
  }
  if (state.forceDirty && state.forceChart && state.handling) {
    state.forceChart.setData(HANDLING.forceSeries(state.handling));
    state.forceDirty = false;
  }
  requestAnimationFrame(chartLoop);
}
requestAnimationFrame(chartLoop);

// ---- status, runs and manual control ---------------------------------------------------------
function onStatus(s) {
  const l = s.link;
  $('link-state').textContent = l.connected ? `image server ${l.image_server}` : `image server down: ${l.last_error}`;
  $('link-state').className = l.connected ? 'pill ok' : 'pill bad';
  $('lease-state').textContent = s.lease ? `hardware lease: ${s.lease}` : 'hardware free';
  const body = $('runs-body');
  body.innerHTML = '';
  for (const r of s.runs.slice(0, 12)) {
    const tr = document.createElement('tr');
    for (const v of [r.run_id, r.task, stateName(r.state), r.iteration, r.message]) {
      const td = document.createElement('td');
      td.textContent = String(v);
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  const running = s.runs.find((r) => r.state === 'TASK_STATE_RUNNING');
  if (running && !state.run) showRun(running.run_id, running.task);
  for (const d of s.devices) updateDevice(d);
}

function updateDevice(d) {
  state.devices[d.device] = d;
  const driver = $(`${d.device}-driver`);
  if (driver) driver.textContent = `${d.driver} — ${d.enabled ? 'enabled' : d.connected ? 'connected, disabled' : 'disconnected'}`;
  if (d.device === 'stage') {
    const tbody = $('stage-axes');
    if (tbody.rows.length !== d.position.length) {
      tbody.innerHTML = '';
      d.position.forEach((_, i) => {
        const tr = document.createElement('tr');
        tr.innerHTML = `<td>${AXES[i]}</td><td class="num" id="stage-v-${i}"></td><td class="num" id="stage-lim-${i}"></td>` +
          `<td><input type="number" step="0.1" size="7" id="stage-target-${i}"></td>` +
          `<td><button type="button" class="operator" id="stage-move-${i}">Move</button></td>`;
        tbody.appendChild(tr);
        $(`stage-move-${i}`).addEventListener('click', () => moveStageAxis(i));
      });
      enter_roles();
    }
    d.position.forEach((v, i) => {
      $(`stage-v-${i}`).textContent = `${fmt(v, 3)} ${d.unit}`;
      const lim = $(`stage-lim-${i}`);
      lim.textContent = `${fmt(d.limits_min[i], 1)} … ${fmt(d.limits_max[i], 1)} ${d.unit}`;
      if (d.hardware_min && d.hardware_min.length > i && d.hardware_max && d.hardware_max.length > i) {
        const narrowed = d.limits_min[i] > d.hardware_min[i] || d.limits_max[i] < d.hardware_max[i];
        if (narrowed) lim.textContent += ` (amplifier ${fmt(d.hardware_min[i], 0)} … ${fmt(d.hardware_max[i], 0)})`;
        lim.title = `installation limits ([devices] stage_min_v / stage_max_v); amplifier range ` +
          `${fmt(d.hardware_min[i], 0)} … ${fmt(d.hardware_max[i], 0)} ${d.unit}`;
      }
      const target = $(`stage-target-${i}`);
      target.min = d.limits_min[i];
      target.max = d.limits_max[i];
    });
  } else if (d.device === 'manipulator') {
    const tbody = $('manipulator-axes');
    if (tbody.rows.length !== 3) {
      tbody.innerHTML = '';
      MANIP_AXES.forEach((name, i) => {
        const tr = document.createElement('tr');
        tr.innerHTML = `<td>${name}</td><td class="num" id="manip-count-${i}"></td>` +
          `<td><input type="number" step="1" size="7" id="manip-steps-${i}" value="0"></td>` +
          `<td><button type="button" class="operator" id="manip-move-${i}">Step</button></td>` +
          `<td><input type="number" min="1" max="80" step="1" size="4" id="manip-speed-${i}" value="40"></td>` +
          `<td><button type="button" class="operator" id="manip-speed-set-${i}">Set</button></td>`;
        tbody.appendChild(tr);
        $(`manip-move-${i}`).addEventListener('click', () => moveManipAxis(i));
        $(`manip-speed-set-${i}`).addEventListener('click', setManipSpeed);
      });
      enter_roles();
    }
    MANIP_AXES.forEach((_, i) => { $(`manip-count-${i}`).textContent = d.position[i] === undefined ? '–' : String(d.position[i]); });
  } else if (d.device === 'gripper') {
    $('gripper-position').textContent = fmt(d.position[0], 1);
    if ($('gripper-opening').value === '') $('gripper-opening').max = d.limits_max[0];
  }
}

function enter_roles() {
  const operator = state.role === 'operator' || state.role === 'admin';
  for (const b of document.querySelectorAll('.operator')) {
    b.disabled = !operator;
    b.title = operator ? '' : 'needs the operator role';
  }
}

function moveStageAxis(i) {
  const v = parseFloat($(`stage-target-${i}`).value);
  if (!Number.isFinite(v)) { $('manual-error').textContent = `stage ${AXES[i]}: enter a target`; return; }
  const params = { unit: $('stage-unit').value, relative: $('stage-relative').checked };
  params[AXES[i]] = v;
  startTask('stage-move', params, $('manual-error'));
}

function moveManipAxis(i) {
  const n = parseInt($(`manip-steps-${i}`).value, 10);
  if (!Number.isFinite(n) || n === 0) { $('manual-error').textContent = `manipulator ${MANIP_AXES[i]}: enter a step count`; return; }
  const params = {};
  params[AXES[i]] = n;
  startTask('manipulator-move', params, $('manual-error'));
}

function setManipSpeed() {
  const params = {};
  AXES.forEach((a, i) => { params[a] = parseInt($(`manip-speed-${i}`).value, 10) || 40; });
  startTask('manipulator-speed', params, $('manual-error'));
}

async function device(dev, action, values) {
  $('manual-error').textContent = '';
  try {
    const r = await api('POST', '/api/device', { device: dev, action, values: values || [] });
    if (r.device) updateDevice(r.device);
    return r;
  } catch (e) {
    $('manual-error').textContent = `${dev} ${action}: ${refusal(e)}`;
    return null;
  }
}

for (const b of document.querySelectorAll('button[data-device]')) {
  b.addEventListener('click', () => device(b.dataset.device, b.dataset.action));
}
$('gripper-open').addEventListener('click', () => {
  const v = parseFloat($('gripper-opening').value);
  startTask('gripper-open', Number.isFinite(v) ? { opening_um: v } : {}, $('manual-error'));
});
$('gripper-close').addEventListener('click', () => startTask('gripper-close', {}, $('manual-error')));
async function readForce() {
  const r = await device('gripper', 'force');
  if (r) $('gripper-force').textContent = `${fmt(r.reading, 3)} µN`;
}
$('gripper-read-force').addEventListener('click', readForce);
setInterval(() => { if ($('gripper-force-live').checked && state.role) readForce(); }, 500);

// ---- start -----------------------------------------------------------------------------------
(async () => {
  try {
    await enter(await api('GET', '/api/session'));
  } catch (_) {
    showLogin();
  }
})();
