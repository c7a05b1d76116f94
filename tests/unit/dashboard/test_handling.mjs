// The dashboard's pick-and-place view state (control_server/dashboard/web/handling.js), in node:
// which phase of the strip a..g is current, done, failed; the force trace and its limit line;
// a failure's phase from its reason. The page itself is driven in tests/browser.
//
// usage: node --test tests/unit/dashboard/test_handling.mjs
import assert from 'node:assert/strict';
import { createRequire } from 'node:module';
import { test } from 'node:test';

const require = createRequire(import.meta.url);
const H = require('../../../control_server/dashboard/web/handling.js');

const ev = (phase, message, metrics = {}) => ({ run_id: 'r1', task: 'pick-and-place', message,
  metrics: phase ? { phase, ...metrics } : metrics });
const states = (run) => run.phases().map((p) => p.state).join(' ');

test('the phase comes from the phase metric, else the message', () => {
  assert.equal(H.phaseIndex(ev(3, 'approach: dz 12 um')), 2);
  assert.equal(H.phaseIndex(ev(0, 'carry: part tracked')), 4);
  assert.equal(H.phaseIndex(ev(0, 'something else')), -1);
  assert.equal(H.phaseIndex(ev(9, 'grasp: x')), 3);  // a phase metric out of 1..7 is ignored
  assert.deepEqual(H.PHASES, ['locate', 'align', 'approach', 'grasp', 'carry', 'release', 'verify']);
});

test('the strip marks the phases before the current one done and the rest pending', () => {
  const run = new H.HandlingRun('r1', 8);
  assert.equal(states(run), 'pending pending pending pending pending pending pending');
  assert.equal(run.caption(), 'starting');
  assert.equal(run.progress(ev(1, 'locate: part found'), 0), true);
  assert.equal(states(run), 'current pending pending pending pending pending pending');
  assert.equal(run.progress(ev(1, 'locate: tips found'), 0.1), false);  // same phase: no redraw
  run.progress(ev(4, 'grasp: closing', { force_un: 1.2 }), 1);
  assert.equal(states(run), 'done done done current pending pending pending');
  assert.equal(run.caption(), 'd grasp');
  assert.equal(run.phases()[3].letter, 'd');
  assert.equal(run.progress({ ...ev(5, 'carry: x'), run_id: 'other' }, 2), false);  // another run
  assert.equal(run.current, 3);
});

test('the force trace keeps every reading against its limit line', () => {
  const run = new H.HandlingRun('r1', 8);
  run.progress(ev(2, 'align: x'), 10);  // no force_un: no point
  run.progress(ev(4, 'grasp: a', { force_un: 0.5 }), 11);
  run.progress(ev(4, 'grasp: b', { force_un: 4.1 }), 11.5);
  run.progress(ev(4, 'grasp: c', { force_un: 8.3 }), 12);
  const [t, f, limit] = H.forceSeries(run);
  assert.deepEqual(t, [0, 0.5, 1]);
  assert.deepEqual(f, [0.5, 4.1, 8.3]);
  assert.deepEqual(limit, [8, 8, 8]);
  assert.equal(run.overLimit, 1);
  assert.deepEqual(H.forceRange(run), [0, 8.3 * 1.15]);
  const unknown = new H.HandlingRun('r1', NaN);  // no limit known: no line, the axis from the readings
  unknown.progress(ev(4, 'grasp: a', { force_un: 2 }), 0);
  assert.deepEqual(H.forceSeries(unknown)[2], [null]);
  assert.deepEqual(H.forceRange(unknown), [0, 2 * 1.15]);
  assert.deepEqual(H.forceRange(new H.HandlingRun('r1', 8)), [0, 8 * 1.15]);
  assert.equal(H.timeLabel(run), 's since the first force reading');
});

test('with sim_s in the events the trace runs on the task clock (a replayed history keeps its times)', () => {
  const run = new H.HandlingRun('r1', 8);
  for (const [sim, f] of [[12.5, 0], [30.25, 1.5], [31.0, 4.0]]) run.progress(ev(4, 'grasp: x', { force_un: f, sim_s: sim }), 500);
  run.progress(ev(4, 'grasp: y', { force_un: 4.1 }), 501);  // no sim_s: the last time, never back
  assert.deepEqual(H.forceSeries(run)[0], [12.5, 30.25, 31.0, 31.0]);
  assert.equal(run.clock, 'task');
  assert.match(H.timeLabel(run), /task clock/);
});

test('a failure marks the phase its reason names, a success every phase done', () => {
  const failed = new H.HandlingRun('r1', 8);
  failed.progress(ev(5, 'carry: tracking'), 0);
  failed.result({ run_id: 'r1', state: 'TASK_STATE_FAILED', status: { reason: 'carry: part lost 8.1 um from the target' } });
  assert.equal(states(failed), 'done done done done failed pending pending');
  assert.equal(failed.caption(), 'failed in e carry: part lost 8.1 um from the target');
  assert.deepEqual(H.failedPhase('grasp: force over 8 uN'), [3, 'force over 8 uN']);
  assert.equal(H.failedPhase('image server: gone'), null);

  const cancelled = new H.HandlingRun('r1', 8);
  cancelled.progress(ev(3, 'approach: z'), 0);
  cancelled.result({ run_id: 'r1', state: 'TASK_STATE_CANCELLED', status: { reason: 'cancelled by ops' } });
  assert.equal(states(cancelled), 'done done failed pending pending pending pending');
  assert.equal(cancelled.caption(), 'cancelled in c approach: cancelled by ops');

  const ok = new H.HandlingRun('r1', 8);
  ok.progress(ev(7, 'verify: placed'), 0);
  ok.result({ run_id: 'r1', state: 'TASK_STATE_SUCCEEDED', status: {} });
  assert.equal(states(ok), 'done done done done done done done');
  assert.equal(ok.caption(), 'placed');
});

test('renderStrip draws one item per phase and marks the current one', () => {
  class El {
    constructor(doc, tag) { this.ownerDocument = doc; this.tag = tag; this.children = []; this.dataset = {}; this.attrs = {}; this.textContent = ''; this.className = ''; }
    set innerHTML(v) { this.children = v === '' ? [] : [new El(this.ownerDocument, 'b'), new El(this.ownerDocument, 'span')]; }
    appendChild(c) { this.children.push(c); }
    setAttribute(k, v) { this.attrs[k] = v; }
    removeAttribute(k) { delete this.attrs[k]; }
  }
  const doc = { createElement: (tag) => new El(doc, tag) };
  const ol = new El(doc, 'ol');
  const run = new H.HandlingRun('r1', 8);
  run.progress(ev(6, 'release: touch-off'), 0);
  H.renderStrip(ol, run);
  assert.equal(ol.children.length, 7);
  assert.equal(ol.children[5].dataset.state, 'current');
  assert.equal(ol.children[5].attrs['aria-current'], 'step');
  assert.equal(ol.children[5].children[0].textContent, 'f');
  assert.equal(ol.children[5].children[1].textContent, 'release');
  assert.equal(ol.children[0].className, 'phase done');
  run.progress(ev(7, 'verify: image'), 1);
  H.renderStrip(ol, run);
  assert.equal(ol.children[5].attrs['aria-current'], undefined);
  assert.equal(ol.children[6].dataset.state, 'current');
});

test('the placement reads as a sentence', () => {
  assert.equal(H.placementText(null), '');
  assert.equal(H.placementText({ dx_um: 19.93, dy_um: 0.12, angle_deg: 0.3, error_um: 0.14, angle_error_deg: 0.3,
    target_dx_um: 20, target_dy_um: 0 }),
  'part moved (19.93, 0.12) µm, at 0.30°; target (20, 0) µm: off by 0.14 µm, 0.30°');
});
