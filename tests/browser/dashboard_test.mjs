// End-to-end test of the web dashboard in headless Chromium (Debian's chromium, driven by
// playwright-core from the build tree's node_modules). Starts an image server on the simulated
// SEM (hosting the fake NV 40/3 and MM3A) and a control server with the dashboard, on ephemeral
// ports with generated keys; then, as a user would in the page: refuses an unauthenticated API
// call and a wrong key, logs in, sees the live image update, starts quality-monitor from the
// page and sees its progress and chart, cancels it, reads the run's record (/api/run); feeds the
// page pick-and-place progress and sees its phase strip and force trace; moves the stage from the manual controls
// and reads the gripper's force sensor; logs in as a viewer and is refused a task start.
//
// usage: node dashboard_test.mjs --image-server BIN --control-server BIN --node-modules DIR --out DIR
// Prints "N passed, N failed". A test that cannot run (no chromium, no playwright-core, a node
// the driver does not support) fails: a skipped browser test would let CI pass without it.
import { spawn } from 'node:child_process';
import crypto from 'node:crypto';
import fs from 'node:fs';
import { createRequire } from 'node:module';
import os from 'node:os';
import path from 'node:path';

const args = {};
for (let i = 2; i < process.argv.length; i += 2) args[process.argv[i].replace(/^--/, '')] = process.argv[i + 1];
for (const k of ['image-server', 'control-server', 'node-modules', 'out']) {
  if (!args[k]) { console.error(`dashboard_test: missing --${k}`); process.exit(2); }
}
function cannot_run(why) {
  console.log(`FAIL dashboard_test cannot run: ${why}`);
  console.log('0 passed, 1 failed');
  process.exit(1);
}
const CHROMIUM = process.env.SEMSERVO_CHROMIUM || '/usr/bin/chromium';
if (!fs.existsSync(CHROMIUM)) cannot_run(`${CHROMIUM} not found (scripts/install-deps installs chromium)`);
const require = createRequire(path.join(args['node-modules'], 'package.json'));
let chromium;
try {
  ({ chromium } = require('playwright-core'));
} catch (e) {
  cannot_run(`playwright-core not installed in ${args['node-modules']} (npm ci runs at build time): ${e.message}`);
}

const t0 = Date.now();
const results = [];
function check(name, ok, detail = '') {
  results.push({ name, ok });
  console.log(`${ok ? 'ok  ' : 'FAIL'} ${name}${detail ? ` — ${detail}` : ''}`);
  return ok;
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function waitFile(file, proc, what, timeoutMs = 15000) {
  const end = Date.now() + timeoutMs;
  while (Date.now() < end) {
    if (proc.exitCode !== null) throw new Error(`${what} exited with ${proc.exitCode}`);
    if (fs.existsSync(file) && fs.readFileSync(file, 'utf8').trim()) return fs.readFileSync(file, 'utf8').trim();
    await sleep(50);
  }
  throw new Error(`${what}: ${file} did not appear within ${timeoutMs} ms`);
}

const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'semservo-dash-'));
const out = args.out;
fs.mkdirSync(out, { recursive: true });
const keys = {};
let creds = '';
for (const [id, role] of [['ops', 'operator'], ['watcher', 'viewer'], ['link', 'operator']]) {
  const secret = crypto.randomBytes(32).toString('hex');
  const text = `[[key]]\nid = "${id}"\nrole = "${role}"\nsecret = "${secret}"\n`;
  fs.writeFileSync(path.join(tmp, `${id}.key`), text, { mode: 0o600 });
  keys[id] = secret;
  creds += `${text}\n`;
}
fs.writeFileSync(path.join(tmp, 'credentials.toml'), creds, { mode: 0o600 });
const auth = `[auth]\ncredentials = "credentials.toml"\nkey_file = "link.key"\n`;
fs.writeFileSync(path.join(tmp, 'image.toml'), auth);

const procs = [];
function start(bin, argv, logName) {
  const log = fs.openSync(path.join(out, logName), 'w');
  const p = spawn(bin, argv, { stdio: ['ignore', log, log] });
  procs.push(p);
  return p;
}

let browser;
let exitCode = 0;
try {
  const fakeDir = path.join(tmp, 'fake-devices');
  const img = start(args['image-server'], ['--config', path.join(tmp, 'image.toml'), '--backend', 'sim', '--listen', '127.0.0.1:0',
    '--port-file', path.join(tmp, 'image.port'), '--fake-devices', fakeDir], 'image-server.log');
  const imagePort = await waitFile(path.join(tmp, 'image.port'), img, 'image server');
  const devices = JSON.parse(await waitFile(path.join(fakeDir, 'devices.json'), img, 'fake devices'));
  const pathOf = (d) => (d && typeof d === 'object' ? d.path : d);
  const nv40 = pathOf(devices.nv40 || devices.stage);
  const mm3a = pathOf(devices.mm3a);
  // z narrowed by this installation: the stage table shows it beside the amplifier's range.
  let devToml = `[devices]\nstage = "nv40"\nstage_port = "${nv40}"\nstage_max_v = [130, 130, 120]\ngripper = "fake"\n`;
  if (mm3a) devToml += `manipulator = "mm3a"\nmanipulator_port = "${mm3a}"\n`;
  fs.writeFileSync(path.join(tmp, 'control.toml'), `${auth}[runs]\ndir = "runs"\n${devToml}`);
  const ctl = start(args['control-server'], ['--config', path.join(tmp, 'control.toml'), '--listen', '127.0.0.1:0',
    '--image-server', `127.0.0.1:${imagePort}`, '--port-file', path.join(tmp, 'control.port'),
    '--dashboard', '127.0.0.1:0', '--dashboard-port-file', path.join(tmp, 'dashboard.port')], 'control-server.log');
  await waitFile(path.join(tmp, 'control.port'), ctl, 'control server');
  const dashPort = await waitFile(path.join(tmp, 'dashboard.port'), ctl, 'dashboard');
  const url = `http://127.0.0.1:${dashPort}/`;
  console.log(`dashboard at ${url} (daemon logs in ${out})`);

  browser = await chromium.launchPersistentContext(path.join(tmp, 'chromium-profile'), {
    executablePath: CHROMIUM,
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    viewport: { width: 1400, height: 1000 },
  });
  const page = browser.pages()[0] || await browser.newPage();
  const consoleErrors = [];
  page.on('pageerror', (e) => consoleErrors.push(String(e)));
  await page.goto(url);

  // Not logged in: the login form, and the API refuses.
  await page.waitForSelector('#login:not([hidden])', { timeout: 10000 });
  check('login form shown before login', await page.isVisible('#login-form'));
  const unauth = await page.evaluate(async () => (await fetch('/api/status')).status);
  check('unauthenticated API request gets 401', unauth === 401, `status ${unauth}`);
  const wsRefused = await page.evaluate(() => new Promise((resolve) => {
    const ws = new WebSocket(`ws://${location.host}/ws`);
    ws.onopen = () => resolve(false);
    ws.onerror = () => resolve(true);
  }));
  check('unauthenticated WebSocket refused', wsRefused);

  // A wrong secret for a real key id is refused.
  await page.fill('#login-key-id', 'ops');
  await page.fill('#login-secret', crypto.randomBytes(32).toString('hex'));
  await page.click('#login-button');
  await page.waitForFunction(() => document.getElementById('login-error').textContent.length > 0, null, { timeout: 10000 });
  const wrong = await page.textContent('#login-error');
  check('wrong key refused', /login failed/.test(wrong) && await page.isHidden('#app'), wrong);

  // Operator login: HMAC in the page, then the session cookie (HttpOnly: not visible to scripts).
  await page.fill('#login-key-id', 'ops');
  await page.fill('#login-secret', keys.ops);
  await page.click('#login-button');
  await page.waitForSelector('#app:not([hidden])', { timeout: 10000 });
  const role = (await page.textContent('#user-role')).trim();
  const cookies = await browser.cookies(url);
  const c = cookies.find((k) => k.name === 'semservo_session');
  check('operator logged in', role === 'operator', `role ${role}`);
  check('session cookie is HttpOnly and SameSite=Strict', !!c && c.httpOnly && c.sameSite === 'Strict' &&
    c.value.length >= 64 && !(await page.evaluate(() => document.cookie.includes('semservo_session'))));

  // Live image: the frame id changes; measure the update rate in the page.
  await page.waitForFunction(() => window.semservoDashboard.stats.frames > 0, null, { timeout: 15000 });
  const seq1 = await page.evaluate(() => window.semservoDashboard.stats.lastSeq);
  await page.waitForFunction((s) => window.semservoDashboard.stats.lastSeq > s, seq1, { timeout: 10000 });
  const f0 = await page.evaluate(() => ({ n: window.semservoDashboard.stats.frames, seq: window.semservoDashboard.stats.lastSeq, t: performance.now() }));
  await sleep(4000);
  const f1 = await page.evaluate(() => ({ n: window.semservoDashboard.stats.frames, seq: window.semservoDashboard.stats.lastSeq,
    t: performance.now(), meta: window.semservoDashboard.lastMeta }));
  const rate = (f1.n - f0.n) / ((f1.t - f0.t) / 1000);
  check('live image updates (frame id changes)', f1.seq > f0.seq && f1.n > f0.n,
    `#${seq1} -> #${f1.seq}; ${rate.toFixed(1)} images/s in the page over 4 s, image server ${f1.meta.link_hz.toFixed(1)} frames/s, ` +
    `${f1.meta.process_ms.toFixed(1)} ms to prepare a ${f1.meta.src_width}x${f1.meta.src_height} frame`);
  const imgSeq = await page.getAttribute('#live-image', 'data-seq');
  const natural = await page.evaluate(() => document.getElementById('live-image').naturalWidth);
  check('image element shows a decoded frame', Number(imgSeq) > 0 && natural > 0, `naturalWidth ${natural}`);
  const snr = await page.textContent('#snr');
  check('SNR overlay shows a value in dB', /^-?\d+(\.\d)? dB/.test(snr.trim()), snr);
  // The text and the metadata it was drawn from, read together (a new frame may arrive between).
  const { noise, nm } = await page.evaluate(() => ({
    noise: document.getElementById('noise').textContent.trim(),
    nm: window.semservoDashboard.lastMeta.noise || {} }));
  const fields = ['white_noise_std', 'line_noise_fraction', 'scan_correlation', 'jitter_px'];
  check('frames carry the noise structure', fields.every((k) => typeof nm[k] === 'number'), JSON.stringify(nm));
  check('noise structure shown when measured',
    nm.white_noise_std > 0 ? /^white \d+\.\d+, line \d+ %, r1 -?\d+\.\d+, jitter \d+\.\d+ px$/.test(noise) : noise === '–',
    noise);
  const drift = await page.textContent('#shift');
  check('drift (frame-to-frame shift) shown', /px/.test(drift), drift);

  // The corrected (destriped) view is a separate picture: the plain route stays raw.
  const views = await page.evaluate(async () => {
    const raw = await fetch('/api/frame.jpg');
    const cor = await fetch('/api/frame.jpg?destripe=1');
    const bad = await fetch('/api/frame.jpg?destripe=yes');
    return { raw: raw.status, rawFlag: raw.headers.get('X-Destriped'), cor: cor.status,
      corFlag: cor.headers.get('X-Destriped'), rows: cor.headers.get('X-Rows-Corrected'), bad: bad.status };
  });
  check('frame.jpg is raw, ?destripe=1 the corrected view, a bad value 400',
    views.raw === 200 && views.rawFlag === '0' && views.cor === 200 && views.corFlag === '1' &&
    Number(views.rows) >= 0 && views.bad === 400, JSON.stringify(views));
  await page.check('#destripe-view');
  await page.waitForFunction(() => /stripe std/.test(document.getElementById('destripe-info').textContent),
    null, { timeout: 10000 });
  check('corrected view toggled on the page, SNR still from the raw frame',
    /^-?\d+(\.\d)? dB/.test((await page.textContent('#snr')).trim()), await page.textContent('#destripe-info'));
  await page.uncheck('#destripe-view');

  // Start quality-monitor from the page (frames=0: until cancelled), see progress, cancel.
  await page.selectOption('#task-select', 'quality-monitor');
  await page.fill('#task-params input[name="frames"]', '0');
  await page.click('#task-start');
  await page.waitForFunction(() => Number(document.getElementById('run-iteration').textContent) >= 3 &&
    document.getElementById('run-state').textContent === 'running', null, { timeout: 30000 });
  const it = await page.textContent('#run-iteration');
  const runId = await page.textContent('#run-id');
  check('task started from the page shows progress', Number(it) >= 3, `${runId}: iteration ${it}`);
  await page.waitForSelector('#chart .uplot canvas', { timeout: 10000 });
  const series = await page.evaluate(() => window.semservoDashboard.chartKeys.length);
  const points = await page.evaluate(() => window.semservoDashboard.chartData[0].length);
  check('live chart (uPlot) draws the progress metrics', series > 0 && points >= 3, `${series} series, ${points} points`);
  await page.screenshot({ path: path.join(out, 'dashboard-running.png'), fullPage: true });
  await page.click('#task-cancel');
  await page.waitForFunction(() => document.getElementById('run-state').textContent === 'cancelled', null, { timeout: 15000 });
  check('cancel from the page ends the run as cancelled', true, await page.textContent('#run-result'));

  // A run's record: parameters as resolved, summary once ended; an unknown or missing id refused.
  const rec = await page.evaluate(async (id) => {
    const r = await fetch(`/api/run?id=${encodeURIComponent(id)}`);
    const part = await fetch(`/api/run?id=${encodeURIComponent(id.slice(0, 12))}`);
    const none = await fetch('/api/run');
    return { status: r.status, body: await r.json(), part: part.status, none: none.status };
  }, runId.trim());
  check('/api/run answers a run\'s params and summary; a partial id 404, no id 400',
    rec.status === 200 && rec.body.params.frames === 0 && /cancelled$/i.test(rec.body.summary.state) &&
    rec.body.placement === null && rec.part === 404 && rec.none === 400,
    `${rec.status} ${JSON.stringify(rec.body).slice(0, 160)}; partial ${rec.part}, none ${rec.none}`);

  // The pick-and-place view, fed the task's progress and result messages as the WebSocket
  // delivers them (the page's own onText): the strip follows the phase, the force trace grows
  // against the limit line, a failure marks its phase.
  const ppTask = await page.evaluate(() => window.semservoDashboard.tasks.find((t) => t.name === 'pick-and-place') || null);
  const ppLimit = ppTask ? Number(ppTask.params.find((q) => q.name === 'max_force_un').default) : NaN;
  check('pick-and-place: hidden for other tasks', await page.isHidden('#handling'));
  const feed = async (events) => {
    for (const e of events) { await page.evaluate((m) => onText(m), e); await sleep(60); }
  };
  const ppEv = (phase, message, metrics) => ({ type: 'progress', data: { run_id: 'pp-view-test', task: 'pick-and-place',
    state: 'TASK_STATE_RUNNING', iteration: phase, message, fraction: phase / 7, metrics: { phase, ...metrics } } });
  await feed([ppEv(1, 'locate: part found', { part_x_px: 120, part_y_px: 90 }), ppEv(2, 'align: servoing', { rel_x_um: 3.1 }),
    ppEv(4, 'grasp: closing', { force_un: 0.8, sim_s: 41.5 }), ppEv(4, 'grasp: closing', { force_un: 2.6, sim_s: 42.25 }),
    ppEv(4, 'grasp: holding', { force_un: 4.02, sim_s: 43 })]);
  await page.waitForSelector('#force-chart .uplot canvas', { timeout: 10000 });
  const strip = await page.evaluate(() => Array.from(document.querySelectorAll('#phase-strip li'),
    (li) => `${li.textContent.trim()}=${li.dataset.state}`));
  const current = await page.getAttribute('#phase-strip li[aria-current="step"]', 'data-phase');
  check('pick-and-place: the phase strip a..g highlights the current phase',
    strip.length === 7 && strip[0] === 'a locate=done' && strip[3] === 'd grasp=current' && strip[6] === 'g verify=pending' &&
    current === 'grasp' && (await page.textContent('#phase-caption')) === 'd grasp', strip.join(', '));
  const trace = await page.evaluate(() => {
    const c = window.semservoDashboard.forceChart;
    return { t: c.data[0], force: c.data[1], limit: c.data[2], series: c.series.map((x) => x.label), yMax: c.scales.y.max,
      shown: document.getElementById('force-limit').textContent };
  });
  check('pick-and-place: the force trace is charted with the max_force_un limit line',
    trace.t.join(',') === '41.5,42.25,43' && trace.force.join(',') === '0.8,2.6,4.02' && trace.series.join(',') === 's,force_un,max_force_un' &&
    (ppTask ? trace.limit.every((v) => v === ppLimit) && trace.shown === `${ppLimit.toFixed(1)} µN` && trace.yMax > ppLimit
      : trace.limit.every((v) => v === null) && trace.shown === '–' && trace.yMax > 4.02),
    `${JSON.stringify(trace)}; task ${ppTask ? 'registered, default limit ' + ppLimit : 'not registered here: no limit known'}`);
  await page.screenshot({ path: path.join(out, 'dashboard-pick-and-place.png'), fullPage: true });
  await feed([ppEv(5, 'carry: tracking', { force_un: 4.0, error_um: 9.5 }),
    { type: 'result', data: { run_id: 'pp-view-test', task: 'pick-and-place', state: 'TASK_STATE_FAILED',
      status: { reason: 'carry: part lost from the gripper 8.1 um from the target' }, metrics: {}, frames_used: 40, wall_s: 3 } }]);
  const failedStrip = await page.evaluate(() => Array.from(document.querySelectorAll('#phase-strip li'), (li) => li.dataset.state));
  check('pick-and-place: a failure marks its phase and says why',
    failedStrip.join(',') === 'done,done,done,done,failed,pending,pending' &&
    /failed in e carry: part lost/.test(await page.textContent('#phase-caption')), await page.textContent('#phase-caption'));

  // Manual control through the same tasks the CLI uses: stage x to 5 V on the fake NV 40/3.
  await page.waitForSelector('#stage-target-0', { timeout: 10000 });
  await page.fill('#stage-target-0', '5');
  await page.click('#stage-move-0');
  let stageOk = false;
  try {
    await page.waitForFunction(() => /^5\.000 V/.test(document.getElementById('stage-v-0').textContent), null, { timeout: 20000 });
    stageOk = true;
  } catch (_) { /* reported below */ }
  check('stage axis moved from the manual controls', stageOk,
    `x reads ${await page.textContent('#stage-v-0')}; ${await page.textContent('#manual-error')}`);
  const zLimits = await page.textContent('#stage-lim-2');
  check('the stage table shows the installation limits beside the amplifier range',
    /-20\.0 … 120\.0 V \(amplifier -20 … 130\)/.test(zLimits), `z limits read '${zLimits}'`);
  await page.click('#gripper-read-force');
  await page.waitForFunction(() => /µN/.test(document.getElementById('gripper-force').textContent), null, { timeout: 10000 });
  check('gripper force sensor read', true, await page.textContent('#gripper-force'));

  // Viewer: may watch, may not start tasks or move hardware (403, and the buttons are disabled).
  await page.click('#logout-button');
  await page.waitForSelector('#login:not([hidden])', { timeout: 10000 });
  await page.fill('#login-key-id', 'watcher');
  await page.fill('#login-secret', keys.watcher);
  await page.click('#login-button');
  await page.waitForSelector('#app:not([hidden])', { timeout: 10000 });
  check('viewer logged in', (await page.textContent('#user-role')).trim() === 'viewer');
  check('viewer sees Start disabled', await page.isDisabled('#task-start'));
  const refused = await page.evaluate(async () => {
    const post = (p, b) => fetch(p, { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(b) });
    const a = await post('/api/tasks/start', { task: 'quality-monitor', params: { frames: 1 } });
    const m = await post('/api/device', { device: 'gripper', action: 'open', values: [10] });
    const s = await fetch('/api/status');
    return { start: a.status, startBody: await a.json(), device: m.status, status: s.status };
  });
  check('viewer refused a task start (403)', refused.start === 403, JSON.stringify(refused.startBody));
  check('viewer refused motion (403), may read status (200)', refused.device === 403 && refused.status === 200,
    `device ${refused.device}, status ${refused.status}`);
  await page.waitForFunction((s) => window.semservoDashboard.stats.lastSeq > s, f1.seq, { timeout: 10000 });
  check('viewer sees the live image', true);
  await page.screenshot({ path: path.join(out, 'dashboard-viewer.png'), fullPage: true });
  // Requests a cross-site page could send: a form-encodable body, a foreign Origin.
  const plain = await fetch(`${url}api/tasks/start`, { method: 'POST', headers: { 'Content-Type': 'text/plain' }, body: '{}' });
  const foreign = await fetch(`${url}api/tasks/start`, { method: 'POST',
    headers: { 'Content-Type': 'application/json', Origin: 'http://evil.example' }, body: '{}' });
  check('non-JSON and cross-origin requests refused', plain.status === 415 && foreign.status === 403,
    `text/plain ${plain.status}, foreign Origin ${foreign.status}`);
  // Repeated failed logins: the daemons' lockout answers 429 once 5 failures follow the last
  // successful login from this address (max_failures = 5).
  const lock = await page.evaluate(async () => {
    const post = (p, b) => fetch(p, { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(b) });
    const statuses = [];
    for (let i = 0; i < 8; i++) {
      const ch = await (await post('/api/login/challenge', {})).json();
      const r = await post('/api/login', { key_id: 'ops', nonce: ch.nonce, client_nonce: '00'.repeat(32), proof: '11'.repeat(32) });
      statuses.push(r.status);
      if (r.status === 429) break;
    }
    return statuses;
  });
  check('repeated failed logins locked out (429) after 5 failures', lock.join(',') === '401,401,401,401,401,429', lock.join(','));
  check('no script errors in the page', consoleErrors.length === 0, consoleErrors.join('; '));
  const log = fs.readFileSync(path.join(out, 'control-server.log'), 'utf8');
  check('refusals are logged', /dashboard: refused task_request quality-monitor for key 'watcher'/.test(log) &&
    /dashboard: refused login for key id 'ops'/.test(log));
} catch (e) {
  check(`unexpected: ${e.message}`, false);
} finally {
  // The daemons stop while the page is still connected (and reconnecting): a clean exit then
  // is part of the test.
  for (const p of procs.reverse()) {
    if (p.exitCode === null) p.kill('SIGTERM');
    const code = await new Promise((resolve) => {
      if (p.exitCode !== null) return resolve(p.exitCode);
      const t = setTimeout(() => { p.kill('SIGKILL'); resolve('killed'); }, 10000);
      p.on('exit', (c) => { clearTimeout(t); resolve(c); });
    });
    if (code !== 0) check(`daemon ${path.basename(p.spawnargs[0])} exits cleanly`, false, `exit ${code}`);
  }
  if (browser) await browser.close().catch(() => {});
  fs.rmSync(tmp, { recursive: true, force: true });
}
const failed = results.filter((r) => !r.ok).length;
console.log(`dashboard_test: ${((Date.now() - t0) / 1000).toFixed(1)} s`);
console.log(`${results.length - failed} passed, ${failed} failed`);
exitCode = failed ? 1 : 0;
process.exit(exitCode);
