// semservo dashboard: the pick-and-place view (docs/tasks-handling.md). The phase strip a..g with
// the current phase highlighted, and the live force trace with the run's max_force_un limit.
// The run's state is kept by HandlingRun, which knows nothing of the page (node tests it:
// tests/unit/dashboard/test_handling.mjs); renderStrip and forceSeries draw it.
'use strict';

(function (root) {
  const PHASES = ['locate', 'align', 'approach', 'grasp', 'carry', 'release', 'verify'];
  const LETTERS = 'abcdefg';
  const TASK = 'pick-and-place';

  // 0..6 for a progress event: its `phase` metric (1..7), else its message's leading phase name.
  function phaseIndex(p) {
    const m = (p && p.metrics) || {};
    const n = Number(m.phase);
    if (Number.isFinite(n) && Math.round(n) >= 1 && Math.round(n) <= PHASES.length) return Math.round(n) - 1;
    const head = String((p && p.message) || '').split(':')[0].trim();
    return PHASES.indexOf(head);
  }

  // The phase a failure reason "<phase>: <reason>" names, as [index, reason]; null for none.
  function failedPhase(reason) {
    const text = String(reason || '');
    const colon = text.indexOf(': ');
    if (colon < 0) return null;
    const i = PHASES.indexOf(text.slice(0, colon));
    return i < 0 ? null : [i, text.slice(colon + 2)];
  }

  class HandlingRun {
    constructor(runId, maxForce) {
      this.runId = runId;
      this.maxForce = maxForce;  // uN, the run's max_force_un
      this.current = -1;         // phase of the latest event
      this.ended = null;         // 'succeeded' | 'failed' | 'cancelled' once the result came
      this.failedAt = -1;
      this.reason = '';
      this.t0 = null;
      // The trace's clock: 'task' when the events carry sim_s (the task's seconds since its
      // start, the clock of force.csv: a page that connects late replays the run's history
      // with its times), else 'page' (seconds since the first reading, as the events arrive).
      this.clock = null;
      this.t = [];
      this.force = [];           // uN
      this.overLimit = 0;        // samples above maxForce (the task must never let one through)
      this.placement = null;
    }

    // One progress event at page time nowS; returns true when the strip changed.
    progress(p, nowS) {
      if (p.run_id !== this.runId) return false;
      const before = this.current;
      const i = phaseIndex(p);
      if (i >= 0) this.current = i;
      const f = p.metrics ? Number(p.metrics.force_un) : NaN;
      if (p.metrics && 'force_un' in p.metrics && Number.isFinite(f)) {
        const sim = Number(p.metrics.sim_s);
        if (this.clock === null) this.clock = 'sim_s' in p.metrics && Number.isFinite(sim) ? 'task' : 'page';
        if (this.t0 === null) this.t0 = nowS;
        const last = this.t.length ? this.t[this.t.length - 1] : 0;
        const t = this.clock === 'task' ? (Number.isFinite(sim) ? sim : last) : nowS - this.t0;
        this.t.push(Math.max(t, last));  // uPlot wants x in order
        this.force.push(f);
        if (Number.isFinite(this.maxForce) && f > this.maxForce) this.overLimit += 1;
      }
      return this.current !== before;
    }

    result(r) {
      if (r.run_id !== this.runId) return;
      const s = String(r.state || '').replace('TASK_STATE_', '').toLowerCase();
      this.ended = s;
      this.reason = (r.status && r.status.reason) || '';
      const fp = failedPhase(this.reason);
      this.failedAt = s === 'succeeded' ? -1 : (fp ? fp[0] : this.current);
    }

    // One entry per phase: letter, name and state: 'done' before the current phase, 'current',
    // 'pending' after it; once the run ended, every phase 'done' on success, else the phase it
    // ended in 'failed' (a cancel too: that is where it stopped).
    phases() {
      return PHASES.map((name, i) => {
        let st = 'pending';
        if (this.ended === 'succeeded') st = 'done';
        else if (i === this.failedAt) st = 'failed';
        else if (i < this.current) st = 'done';
        else if (i === this.current && !this.ended) st = 'current';
        return { letter: LETTERS[i], name, state: st };
      });
    }

    // The strip's caption: where the run is, or how it ended.
    caption() {
      if (this.ended === 'succeeded') return 'placed';
      if (this.ended) {
        const fp = failedPhase(this.reason);
        const where = this.failedAt >= 0 ? `${LETTERS[this.failedAt]} ${PHASES[this.failedAt]}` : '';
        return `${this.ended}${where ? ' in ' + where : ''}: ${fp ? fp[1] : this.reason}`;
      }
      return this.current >= 0 ? `${LETTERS[this.current]} ${PHASES[this.current]}` : 'starting';
    }
  }

  // uPlot data for the force chart: time, force, and the limit as a flat line (null, no line,
  // while the limit is not known).
  function forceSeries(run) {
    const limit = Number.isFinite(run.maxForce) ? run.maxForce : null;
    return [run.t.slice(), run.force.slice(), run.t.map(() => limit)];
  }

  function timeLabel(run) {
    return run.clock === 'task' ? 's since the run started (task clock, as force.csv)' : 's since the first force reading';
  }

  // The force axis: from 0 to a little above the larger of the readings and the limit.
  function forceRange(run) {
    const top = Math.max(1, ...run.force.filter(Number.isFinite), Number.isFinite(run.maxForce) ? run.maxForce : 0);
    return [0, top * 1.15];
  }

  // Draws the strip into a <ol>: one <li> per phase with data-state, the current one marked
  // aria-current="step".
  function renderStrip(ol, run) {
    const phases = run.phases();
    if (ol.children.length !== phases.length) {
      ol.innerHTML = '';
      for (const ph of phases) {
        const li = ol.ownerDocument.createElement('li');
        li.innerHTML = `<b></b> <span></span>`;
        ol.appendChild(li);
      }
    }
    phases.forEach((ph, i) => {
      const li = ol.children[i];
      li.children[0].textContent = ph.letter;
      li.children[1].textContent = ph.name;
      li.dataset.phase = ph.name;
      li.dataset.state = ph.state;
      li.className = `phase ${ph.state}`;
      if (ph.state === 'current') li.setAttribute('aria-current', 'step');
      else li.removeAttribute('aria-current');
    });
  }

  function placementText(p) {
    if (!p) return '';
    const f = (v, d = 2) => Number(v).toFixed(d);
    return `part moved (${f(p.dx_um)}, ${f(p.dy_um)}) µm, at ${f(p.angle_deg)}°; ` +
      `target (${p.target_dx_um}, ${p.target_dy_um}) µm: off by ${f(p.error_um)} µm, ${f(p.angle_error_deg)}°`;
  }

  const api = { TASK, PHASES, LETTERS, phaseIndex, failedPhase, HandlingRun, forceSeries, forceRange, timeLabel, renderStrip, placementText };
  if (typeof module !== 'undefined' && module.exports) module.exports = api;
  else root.semservoHandling = api;
})(typeof window !== 'undefined' ? window : globalThis);
