/* ModNN dashboard: a small single-page app over the service's JSON API.
 *
 * Routes (in the URL fragment, never a token):
 *   #/                               buildings overview
 *   #/buildings/<id>?start=&end=     one building: control settings, readings/decisions charts, models, audit log
 *   #/buildings/<id>/models/<v>?window=   one model version: predictions, Jacobian, MMD, training curves
 *
 * The admin token is typed into the sign-in form, kept in sessionStorage (this tab only) and
 * sent as an Authorization header. Every text that comes from the API is inserted with
 * textContent, never parsed as HTML. Charts are plotly.js, served by the service itself.
 */
'use strict';

(() => {
  const TOKEN_KEY = 'modnn.adminToken';
  const COLORS = {
    measured: '#1d2330', predicted: '#1f6feb', maxCooling: '#0a9396', noCooling: '#d62828',
    band: 'rgba(26,127,55,0.13)', bandLine: 'rgba(26,127,55,0.55)', decision: '#e76f51',
    outdoor: '#bc6c25', solar: '#e9c46a', train: '#1f6feb', val: '#e76f51',
    modelPairs: 'rgba(31,111,235,0.55)', dataPairs: 'rgba(29,35,48,0.45)',
  };
  const PLOT_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ['select2d', 'lasso2d'] };

  const main = document.getElementById('main');
  const crumbs = document.getElementById('crumbs');
  const loginBox = document.getElementById('login');
  const logoutBtn = document.getElementById('logout');
  let renderSeq = 0; // a newer navigation makes older renders drop their results

  // --- small DOM helpers ---------------------------------------------------------------------

  /** Create an element; attrs may hold class, text, on<event> handlers and plain attributes. */
  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === undefined || v === null || v === false) continue;
      if (k === 'class') node.className = v;
      else if (k === 'text') node.textContent = v;
      else if (k.startsWith('on')) node.addEventListener(k.slice(2), v);
      else node.setAttribute(k, v === true ? '' : String(v));
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined || c === false) continue;
      node.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return node;
  }
  const card = (...children) => el('section', { class: 'card' }, ...children);
  const tableWrap = (table) => el('div', { class: 'table-wrap' }, table);

  function fmt(x, digits = 2) {
    if (x === null || x === undefined || Number.isNaN(x)) return '–';
    if (typeof x !== 'number') return String(x);
    const a = Math.abs(x);
    if (a !== 0 && (a < 10 ** -digits || a >= 1e6)) return x.toExponential(2);
    return x.toFixed(digits);
  }
  function fmtAge(seconds) {
    if (seconds === null || seconds === undefined) return 'never';
    const s = Math.max(0, seconds);
    if (s < 90) return `${Math.round(s)} s`;
    if (s < 5400) return `${Math.round(s / 60)} min`;
    if (s < 172800) return `${(s / 3600).toFixed(1)} h`;
    return `${Math.round(s / 86400).toLocaleString('en')} d`;
  }
  const badge = (status) => el('span', { class: `badge ${status}`, text: String(status).replace('_', ' ') });
  // A version whose weights and control law retention emptied (MODNN_MODEL_KEEP_ARTIFACTS): its row stays.
  const prunedBadge = (m) => el('span', { class: 'badge pruned', text: 'pruned', title: `artifacts emptied by retention at ${m.artifacts_pruned_at}` });

  /** Format ISO instants as wall-clock text in a building's zone (what plotly's date axis shows). */
  function localizer(tz) {
    let f;
    try {
      f = new Intl.DateTimeFormat('en-CA', {
        timeZone: tz, year: 'numeric', month: '2-digit', day: '2-digit',
        hour: '2-digit', minute: '2-digit', second: '2-digit', hourCycle: 'h23',
      });
    } catch (e) {
      f = new Intl.DateTimeFormat('en-CA', { timeZone: 'UTC', year: 'numeric', month: '2-digit', day: '2-digit',
        hour: '2-digit', minute: '2-digit', second: '2-digit', hourCycle: 'h23' });
    }
    return (iso) => {
      const p = {};
      for (const part of f.formatToParts(new Date(iso))) p[part.type] = part.value;
      return `${p.year}-${p.month}-${p.day} ${p.hour}:${p.minute}:${p.second}`;
    };
  }
  /** The UTC instant of local midnight starting `day` (YYYY-MM-DD) in zone `tz`. */
  function zonedMidnight(day, tz) {
    const [y, m, d] = day.split('-').map(Number);
    const wall = localizer(tz);
    let t = Date.UTC(y, m - 1, d);
    for (let i = 0; i < 2; i += 1) { // twice: the offset may differ across a DST change
      const shown = Date.parse(wall(new Date(t).toISOString()).replace(' ', 'T') + 'Z');
      t -= shown - Date.UTC(y, m - 1, d);
    }
    return new Date(t);
  }
  const localDay = (iso, tz) => localizer(tz)(iso).slice(0, 10);
  const addDays = (day, n) => new Date(Date.parse(day + 'T00:00:00Z') + n * 86400000).toISOString().slice(0, 10);

  // --- API -----------------------------------------------------------------------------------

  class ApiError extends Error {
    constructor(status, code, message, details = []) {
      super(message); this.status = status; this.code = code; this.details = details;
    }
  }

  async function api(path, { method = 'GET', body } = {}) {
    const token = sessionStorage.getItem(TOKEN_KEY);
    if (!token) throw new ApiError(401, 'unauthorized', 'not signed in');
    const headers = { Authorization: `Bearer ${token}`, Accept: 'application/json' };
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    const res = await fetch(path, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body),
      cache: 'no-store', credentials: 'omit', referrerPolicy: 'no-referrer',
    });
    let data = null;
    try { data = await res.json(); } catch (e) { data = null; }
    if (!res.ok) {
      const err = (data && data.error) || {};
      throw new ApiError(res.status, err.code || 'http_error', err.message || `HTTP ${res.status}`,
        Array.isArray(err.details) ? err.details : []);
    }
    return data;
  }
  /** Like api(), but answer null for 404 (an optional resource). */
  async function apiOptional(path) {
    try { return await api(path); } catch (e) { if (e.status === 404) return null; throw e; }
  }

  // --- sign-in -------------------------------------------------------------------------------

  function showLogin(message = '') {
    main.replaceChildren();
    crumbs.replaceChildren();
    loginBox.hidden = false;
    logoutBtn.hidden = true;
    document.getElementById('login-error').textContent = message;
    document.getElementById('token').focus();
  }

  document.getElementById('login-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const input = document.getElementById('token');
    const token = input.value.trim();
    if (!token) return;
    sessionStorage.setItem(TOKEN_KEY, token);
    input.value = '';
    try {
      await api('/v1/dashboard/buildings?limit=1');
    } catch (e) {
      sessionStorage.removeItem(TOKEN_KEY);
      showLogin(e.status === 401 || e.status === 403 ? 'That token was refused.' : `Sign-in failed: ${e.message}`);
      return;
    }
    loginBox.hidden = true;
    route();
  });
  /**
   * A token the service no longer takes (401: unknown, or rotated away; 403 with `all`: not the admin's):
   * forget it, close any dialog and ask for the token again. Answer whether it did.
   */
  function signInAgainIf(e, { all = false } = {}) {
    if (!(e && (e.status === 401 || (all && e.status === 403)))) return false;
    sessionStorage.removeItem(TOKEN_KEY);
    for (const d of document.querySelectorAll('dialog[open]')) d.close();
    showLogin('The token was refused; please sign in again.');
    return true;
  }
  logoutBtn.addEventListener('click', () => {
    sessionStorage.removeItem(TOKEN_KEY);
    showLogin('Signed out.');
  });

  // --- reason dialog (promote / rollback) --------------------------------------------------------

  /** Ask for a reason (and optionally `force`), then run `action({reason, force})`; resolve true if done. */
  function askReason({ title, text, withForce = false, forceChecked = false, confirm = 'Confirm', action }) {
    const dialog = document.getElementById('reason-dialog');
    const form = document.getElementById('reason-form');
    const input = document.getElementById('reason-input');
    const force = document.getElementById('force-input');
    const error = document.getElementById('reason-error');
    const ok = document.getElementById('reason-ok');
    document.getElementById('reason-title').textContent = title;
    document.getElementById('reason-text').textContent = text;
    document.getElementById('force-row').hidden = !withForce;
    force.checked = forceChecked;
    input.value = '';
    error.textContent = '';
    ok.textContent = confirm;
    ok.disabled = false;
    return new Promise((resolve) => {
      const cleanup = (result) => {
        form.removeEventListener('submit', onSubmit);
        cancel.removeEventListener('click', onCancel);
        dialog.removeEventListener('cancel', onCancel);
        if (dialog.open) dialog.close();
        resolve(result);
      };
      const cancel = document.getElementById('reason-cancel');
      const onCancel = (ev) => { ev.preventDefault(); cleanup(false); };
      const onSubmit = async (ev) => {
        ev.preventDefault();
        const reason = input.value.trim();
        if (reason.length < 3) { error.textContent = 'Please give a reason (at least 3 characters).'; return; }
        ok.disabled = true;
        error.textContent = '';
        try {
          await action({ reason, force: withForce && force.checked });
          cleanup(true);
        } catch (e) {
          ok.disabled = false;
          if (signInAgainIf(e)) { cleanup(false); return; }
          error.textContent = e.message;
        }
      };
      form.addEventListener('submit', onSubmit);
      cancel.addEventListener('click', onCancel);
      dialog.addEventListener('cancel', onCancel);
      dialog.showModal();
      input.focus();
    });
  }

  // --- charts ----------------------------------------------------------------------------------

  function baseLayout(ytitle, extra = {}) {
    const narrow = window.innerWidth < 760;
    return {
      margin: { l: 52, r: extra.yaxis2 ? 52 : 12, t: 10, b: narrow ? 30 : 36 },
      height: narrow ? 260 : 300,
      xaxis: { type: 'date', automargin: true },
      yaxis: { title: { text: ytitle, font: { size: 12 } }, automargin: true, zeroline: false },
      legend: { orientation: 'h', y: -0.18, font: { size: 11 } },
      hovermode: 'x unified',
      paper_bgcolor: 'rgba(0,0,0,0)',
      plot_bgcolor: '#fff',
      ...extra,
    };
  }

  /** Draw traces into a chart div (or an "empty" note when no trace has a point). */
  function plot(div, traces, layout) {
    const points = traces.reduce((n, t) => n + ((t.x || t.z || []).length), 0);
    div.dataset.points = String(points);
    if (points === 0) {
      div.replaceChildren(el('p', { class: 'empty', text: 'No data for this period.' }));
      return;
    }
    window.Plotly.newPlot(div, traces, layout, PLOT_CONFIG);
  }

  /** Keep the x ranges of these time charts together (zoom one, all follow). */
  function linkZoom(divs) {
    let syncing = false;
    for (const div of divs) {
      if (!div.on) continue;
      div.on('plotly_relayout', (ev) => {
        if (syncing) return;
        const update = {};
        if (ev['xaxis.autorange']) update['xaxis.autorange'] = true;
        else if (ev['xaxis.range[0]'] !== undefined) update['xaxis.range'] = [ev['xaxis.range[0]'], ev['xaxis.range[1]']];
        else return;
        syncing = true;
        Promise.all(divs.filter((d) => d !== div && d.on).map((d) => window.Plotly.relayout(d, update)))
          .finally(() => { syncing = false; });
      });
    }
  }

  /** A card with an HTML title (wraps on a phone, unlike a plotly title), a caption and the chart div. */
  function chartCard(id, title, { wide = false, tall = false } = {}) {
    const div = el('div', { id, class: `chart${tall ? ' tall' : ''}` });
    const section = el('section', { class: `card chart-card${wide ? ' wide' : ''}` },
      el('h3', { class: 'chart-title', text: title }), el('p', { class: 'caption muted', id: `${id}-caption` }), div);
    return [section, div];
  }
  const caption = (div, text) => { document.getElementById(`${div.id}-caption`).textContent = text; };

  // --- page: buildings -------------------------------------------------------------------------

  async function renderBuildings(seq) {
    setCrumbs([['Buildings', null]]);
    const data = await api('/v1/dashboard/buildings?limit=1000');
    if (seq !== renderSeq) return;
    const rows = data.buildings.map((b) => el('tr', { 'data-building': b.id },
      el('td', {}, el('a', { href: `#/buildings/${encodeURIComponent(b.id)}`, text: b.name })),
      el('td', { title: b.status_reason }, badge(b.status), b.training ? [' ', badge(b.training)] : null),
      el('td', { class: 'num', text: b.champion_version === null ? '–' : `v${b.champion_version}` }),
      el('td', { class: 'num', title: b.last_reading_at || '', text: fmtAge(b.last_reading_age_s) }),
      el('td', { class: 'num source-policy', text: b.decisions_last_day.policy.toLocaleString('en') }),
      el('td', { class: 'num source-fallback', text: b.decisions_last_day.fallback.toLocaleString('en') }),
      el('td', { class: 'hide-narrow muted', text: b.timezone }),
    ));
    main.replaceChildren(card(
      el('div', { class: 'head' }, el('h1', { text: 'Buildings' }), el('span', { class: 'spacer' }),
        el('span', { class: 'muted', text: `as of ${new Date(data.generated_at).toLocaleString()}` })),
      rows.length === 0 ? el('p', { class: 'muted', text: 'No buildings yet.' }) : tableWrap(el('table', { id: 'buildings' },
        el('thead', {}, el('tr', {},
          el('th', { text: 'Building' }), el('th', { text: 'Status' }), el('th', { class: 'num', text: 'Champion' }),
          el('th', { class: 'num', text: 'Last reading' }),
          el('th', { class: 'num', title: 'decisions served by the champion\'s control law in the last 24 h', text: 'Policy 24 h' }),
          el('th', { class: 'num', title: 'decisions served by the on-off fallback in the last 24 h', text: 'Fallback 24 h' }),
          el('th', { class: 'hide-narrow', text: 'Time zone' }))),
        el('tbody', {}, rows))),
    ));
  }

  // --- page: one building ----------------------------------------------------------------------

  async function renderBuilding(seq, buildingId, params) {
    const enc = encodeURIComponent(buildingId);
    const building = await api(`/v1/buildings/${enc}`);
    if (seq !== renderSeq) return;
    const tz = building.timezone;
    setCrumbs([['Buildings', '#/'], [building.name, null]]);

    const q = new URLSearchParams({ max_points: params.get('max_points') || '600' });
    if (params.get('start')) q.set('start', zonedMidnight(params.get('start'), tz).toISOString());
    if (params.get('end')) q.set('end', zonedMidnight(addDays(params.get('end'), 1), tz).toISOString());
    const [series, models, audit] = await Promise.all([
      api(`/v1/dashboard/buildings/${enc}/series?${q}`),
      apiOptional(`/v1/buildings/${enc}/models`),
      apiOptional(`/v1/buildings/${enc}/audit`),
    ]);
    if (seq !== renderSeq) return;

    const c = building.comfort;
    const header = card(
      el('div', { class: 'head' }, el('h1', { text: building.name }), el('span', { class: 'spacer' }),
        el('button', { type: 'button', class: 'danger', id: 'rollback', onclick: () => doRollback(building) }, 'Roll back champion')),
      el('ul', { class: 'facts' },
        el('li', {}, 'Time zone ', el('b', { text: tz })),
        el('li', {}, 'Comfort occupied ', el('b', { text: `${c.occupied_lower_c}–${c.occupied_upper_c} °C` })),
        el('li', {}, 'unoccupied ', el('b', { text: `${c.unoccupied_lower_c}–${c.unoccupied_upper_c} °C` })),
        el('li', {}, 'Peak ', el('b', { text: `${building.peak.start}–${building.peak.end}` })),
        el('li', {}, 'Airflow ', el('b', { text: `${building.hvac.airflow_min_m3s}–${building.hvac.airflow_max_m3s} m³/s` }))),
    );
    const periodCard = periodControls(building, series, params);
    const [tempCard, tempDiv] = chartCard('chart-temp', 'Zone temperature and comfort band', { wide: true });
    const [airCard, airDiv] = chartCard('chart-airflow', 'Supply airflow');
    const [powerCard, powerDiv] = chartCard('chart-power', 'HVAC power (− = cooling)');
    const [outCard, outDiv] = chartCard('chart-outdoor', 'Outdoor temperature and solar', { wide: true });
    const charts = el('div', { class: 'charts' }, tempCard, airCard, powerCard, outCard);
    main.replaceChildren(header, controlCard(building), periodCard, charts,
      modelsCard(building, models), auditCard(building, audit));
    drawBuildingCharts(series, tz, { tempDiv, airDiv, powerDiv, outDiv });
  }

  function periodControls(building, series, params) {
    const tz = building.timezone;
    const startDay = localDay(series.start, tz);
    const endDay = localDay(new Date(Date.parse(series.end) - 1).toISOString(), tz);
    const startIn = el('input', { type: 'date', id: 'period-start', value: startDay });
    const endIn = el('input', { type: 'date', id: 'period-end', value: endDay });
    const maxIn = el('select', { id: 'period-points' },
      ['150', '300', '600', '1200', '2400'].map((v) => el('option', { value: v, selected: v === (params.get('max_points') || '600'), text: v })));
    const go = (start, end) => {
      const p = new URLSearchParams({ start, end, max_points: maxIn.value });
      location.hash = `#/buildings/${encodeURIComponent(building.id)}?${p}`;
    };
    const preset = (label, days) => el('button', { type: 'button', class: 'ghost small', onclick: () => go(addDays(endDay, 1 - days), endDay) }, label);
    const bucket = series.bucket_s >= 3600 ? `${fmt(series.bucket_s / 3600, 1)} h` : `${series.bucket_s / 60} min`;
    return card(el('div', { class: 'controls' },
      el('label', {}, 'From', startIn), el('label', {}, 'To (incl.)', endIn), el('label', {}, 'Max points', maxIn),
      el('button', { type: 'button', id: 'period-apply', onclick: () => go(startIn.value, endIn.value) }, 'Show'),
      el('span', { class: 'presets' }, preset('1 d', 1), preset('7 d', 7), preset('30 d', 30), preset('92 d', 92)),
      el('span', { class: 'muted', id: 'period-info',
        text: `${series.raw_readings.toLocaleString('en')} readings, ${series.raw_decisions.toLocaleString('en')} decisions; bucket ${bucket}` })));
  }

  function drawBuildingCharts(s, tz, { tempDiv, airDiv, powerDiv, outDiv }) {
    const wall = localizer(tz);
    const r = s.readings;
    const d = s.decisions;
    const rt = r.t.map(wall);
    const dt = d.t.map(wall);
    const bucketed = s.bucket_s > 900;
    plot(tempDiv, [
      { x: rt, y: r.comfort_lower_c, name: 'comfort band', mode: 'lines', line: { color: COLORS.bandLine, width: 1, shape: 'hv' }, legendgroup: 'band', hoverinfo: 'skip' },
      { x: rt, y: r.comfort_upper_c, name: 'comfort band', mode: 'lines', fill: 'tonexty', fillcolor: COLORS.band, line: { color: COLORS.bandLine, width: 1, shape: 'hv' }, legendgroup: 'band', showlegend: false },
      ...(bucketed ? [
        { x: rt, y: r.zone_temp_c_min, name: 'min', mode: 'lines', line: { width: 0 }, showlegend: false, hoverinfo: 'skip' },
        { x: rt, y: r.zone_temp_c_max, name: 'bucket min–max', mode: 'lines', fill: 'tonexty', fillcolor: 'rgba(29,35,48,0.12)', line: { width: 0 }, hoverinfo: 'skip' },
      ] : []),
      { x: rt, y: r.zone_temp_c, name: 'zone temperature', mode: 'lines', line: { color: COLORS.measured, width: 1.6 } },
      { x: dt, y: d.setpoint_c, name: 'decided setpoint', mode: 'lines', line: { color: COLORS.decision, width: 1, dash: 'dot' } },
    ], baseLayout('°C'));
    caption(tempDiv, bucketed
      ? 'Bucket means, with the min–max of each bucket; the band is the occupied one if any interval in the bucket was occupied.'
      : 'Zone air temperature at each reading; the band follows occupancy.');
    plot(airDiv, [
      { x: rt, y: r.supply_airflow_m3s, name: 'measured', mode: 'lines', line: { color: COLORS.measured, width: 1.4 } },
      { x: dt, y: d.supply_airflow_m3s, name: 'decided', mode: 'lines', line: { color: COLORS.decision, width: 1.2, dash: 'dot' } },
    ], baseLayout('m³/s'));
    caption(airDiv, 'Measured (readings) and decided (stored decisions, policy or fallback).');
    plot(powerDiv, [
      { x: rt, y: r.hvac_power_w.map((w) => w / 1000), name: 'measured', mode: 'lines', line: { color: COLORS.predicted, width: 1.4 } },
      { x: dt, y: d.hvac_power_w.map((w) => w / 1000), name: 'decided', mode: 'lines', line: { color: COLORS.decision, width: 1.2, dash: 'dot' } },
    ], baseLayout('kW'));
    caption(powerDiv, 'Thermal power delivered to the zone air.');
    plot(outDiv, [
      { x: rt, y: r.outdoor_temp_c, name: 'outdoor temperature', mode: 'lines', line: { color: COLORS.outdoor, width: 1.4 } },
      { x: rt, y: r.solar_w_m2, name: 'solar', mode: 'lines', yaxis: 'y2', line: { color: COLORS.solar, width: 1 } },
    ], baseLayout('°C', {
      yaxis2: { title: { text: 'W/m²', font: { size: 12 } }, overlaying: 'y', side: 'right', showgrid: false, rangemode: 'tozero' },
    }));
    caption(outDiv, 'Outdoor dry bulb (left axis) and global horizontal solar (right axis). Zoom one chart and the others follow.');
    linkZoom([tempDiv, airDiv, powerDiv, outDiv]);
  }

  // [key, label, digits, shown on a phone too]
  const METRICS = [
    ['mae_c', 'MAE °C', 3, true], ['mape_pct', 'MAPE %', 2, false], ['trv_plus_ch', 'TRV+ °C·h', 3, false],
    ['trv_minus_ch', 'TRV− °C·h', 3, false], ['mmd', 'MMD', 3, true],
  ];

  function gateChips(gate) {
    if (!gate || !Array.isArray(gate.checks)) return el('span', { class: 'muted', text: '–' });
    return el('span', {}, gate.checks.map((ch) => el('span', {
      class: `chip ${ch.passed ? 'pass' : 'fail'}`,
      'data-check': ch.name,
      title: `${ch.name}: ${fmt(ch.value, 4)} vs ${fmt(ch.threshold, 4)} — ${ch.reason || ''}`,
      text: `${ch.passed ? '✓' : '✗'} ${ch.name}`,
    })));
  }

  function modelsCard(building, models) {
    const list = models && (models.models || models.versions || (Array.isArray(models) ? models : null));
    if (!list) return card(el('h2', { text: 'Model versions' }), el('p', { class: 'notice', text: 'The model registry is not available on this service.' }));
    const enc = encodeURIComponent(building.id);
    const rows = list.map((m) => el('tr', { class: m.status === 'champion' ? 'current' : null, 'data-version': m.version },
      el('td', {}, el('a', { href: `#/buildings/${enc}/models/${m.version}`, text: `v${m.version}` })),
      el('td', { text: m.kind }),
      el('td', { title: m.status_reason || '' }, badge(m.status), m.artifacts_pruned_at ? [' ', prunedBadge(m)] : null),
      el('td', { class: 'hide-narrow', text: m.created_at ? localizer(building.timezone)(m.created_at).slice(0, 16) : '–' }),
      METRICS.map(([k, , digits, narrow]) => el('td', { class: `num${narrow ? '' : ' hide-narrow'}`, text: fmt((m.metrics || {})[k], digits) })),
      el('td', { class: 'gate-cell' }, gateChips(m.gate)),
      el('td', {}, m.status === 'champion' || m.artifacts_pruned_at ? null : el('button', {
        type: 'button', class: 'small promote', 'data-version': m.version,
        onclick: () => doPromote(building, m),
      }, 'Promote')),
    ));
    return card(
      el('h2', { text: 'Model versions' }),
      list.length === 0 ? el('p', { class: 'muted', text: 'No model versions yet.' }) : tableWrap(el('table', { id: 'models' },
        el('thead', {}, el('tr', {}, el('th', { text: 'Version' }), el('th', { text: 'Kind' }), el('th', { text: 'Status' }),
          el('th', { class: 'hide-narrow', text: 'Created' }), METRICS.map(([, label, , narrow]) => el('th', { class: `num${narrow ? '' : ' hide-narrow'}`, text: label })),
          el('th', { text: 'Gate' }), el('th', { text: '' }))),
        el('tbody', {}, rows))));
  }

  // --- control settings -------------------------------------------------------------------------

  // [field, label, meaning] of the numeric settings (ranges: the service's, shown in the dialog)
  const CONTROL_FIELDS = [
    ['comfort_weight', 'Comfort weight', 'cost per °C·h of planned comfort violation above the band'],
    ['peak_price', 'Peak price', 'relative energy price inside the peak window (1 outside)'],
    ['demand_weight', 'Demand weight', 'cost per kW of the highest planned cooling inside the peak window'],
    ['comfort_margin_c', 'Comfort margin °C', 'degrees below the band\'s upper bound the plan aims for'],
  ];
  const fmtSetting = (x) => (typeof x === 'number' ? String(Number(x.toPrecision(6))) : String(x));

  function controlCard(building) {
    const c = building.control;
    if (!c) return card(el('h2', { text: 'Control settings' }), el('p', { class: 'notice', text: 'Control settings are not available on this service.' }));
    return card(
      el('div', { class: 'head' }, el('h2', { text: 'Control settings' }), el('span', { class: 'spacer' }),
        el('button', { type: 'button', id: 'control-edit', onclick: () => doEditControl(building) }, 'Change')),
      el('ul', { class: 'facts', id: 'control' },
        el('li', { 'data-field': 'mode', title: 'policy: the control-law network; mpc: exact MPC on the champion model' },
          'Mode ', el('b', { text: c.mode })),
        CONTROL_FIELDS.map(([k, label, meaning]) => el('li', { 'data-field': k, title: meaning }, `${label} `, el('b', { text: fmtSetting(c[k]) })))),
      el('p', { class: 'caption muted', text: 'Costs in energy-cost units (relative price × kWh electric). Every change is audited.' }));
  }

  /** The control settings dialog: send the fields that changed and a reason; show the service's 422. */
  function doEditControl(building) {
    const c = building.control;
    const dialog = document.getElementById('control-dialog');
    const form = document.getElementById('control-form');
    const cancel = document.getElementById('control-cancel');
    const ok = document.getElementById('control-ok');
    const error = document.getElementById('control-error');
    const reason = document.getElementById('control-reason');
    const inputs = { mode: document.getElementById('control-mode') };
    for (const [k] of CONTROL_FIELDS) inputs[k] = document.getElementById(`control-${k}`);
    for (const [k, input] of Object.entries(inputs)) { input.value = String(c[k]); input.removeAttribute('aria-invalid'); }
    reason.value = '';
    reason.removeAttribute('aria-invalid');
    error.textContent = '';
    ok.disabled = false;
    const cleanup = () => {
      form.removeEventListener('submit', onSubmit);
      cancel.removeEventListener('click', onCancel);
      dialog.removeEventListener('cancel', onCancel);
      if (dialog.open) dialog.close();
    };
    const onCancel = (ev) => { ev.preventDefault(); cleanup(); };
    const onSubmit = async (ev) => {
      ev.preventDefault();
      const changes = {};
      if (inputs.mode.value !== c.mode) changes.mode = inputs.mode.value;
      for (const [k] of CONTROL_FIELDS) {
        const raw = inputs[k].value.trim();
        const value = raw === '' ? null : Number(raw); // an emptied (or unreadable) number: the service says why
        if (value !== c[k]) changes[k] = value;
      }
      if (Object.keys(changes).length === 0) { error.textContent = 'Nothing changed.'; return; }
      ok.disabled = true;
      error.textContent = '';
      for (const input of [...Object.values(inputs), reason]) input.removeAttribute('aria-invalid');
      try {
        await api(`/v1/buildings/${encodeURIComponent(building.id)}/control`,
          { method: 'PUT', body: { ...changes, reason: reason.value.trim() } });
      } catch (e) {
        ok.disabled = false;
        if (signInAgainIf(e)) { cleanup(); return; }
        const bad = (e.details || []).filter((d) => d.field);
        error.textContent = bad.length ? bad.map((d) => `${d.field}: ${d.reason}`).join('; ') : e.message;
        for (const d of bad) {
          const input = d.field === 'reason' ? reason : inputs[d.field];
          if (input) input.setAttribute('aria-invalid', 'true');
        }
        return;
      }
      cleanup();
      route();
    };
    form.addEventListener('submit', onSubmit);
    cancel.addEventListener('click', onCancel);
    dialog.addEventListener('cancel', onCancel);
    dialog.showModal();
    inputs.mode.focus();
  }

  /** The From / To cells of an audit entry: versions, or the changed control settings. */
  function auditChange(a, side) {
    if (a.details && a.action === 'control_settings') {
      return Object.entries(a.details).map(([k, v]) => `${k} ${fmtSetting(v[side])}`).join(', ');
    }
    const v = side === 'from' ? a.from_version : a.to_version;
    return v === null || v === undefined ? '–' : `v${v}`;
  }

  function auditCard(building, audit) {
    const wall = localizer(building.timezone);
    const list = audit && (audit.entries || audit.audit || (Array.isArray(audit) ? audit : null));
    if (!list) return card(el('h2', { text: 'Audit log' }), el('p', { class: 'notice', text: 'The audit log is not available on this service.' }));
    const rows = list.map((a) => el('tr', {},
      el('td', { class: 'nowrap', text: a.at ? wall(a.at).slice(0, 16) : '–' }),
      el('td', { text: a.action }), el('td', { text: a.actor }),
      el('td', { class: 'num', text: auditChange(a, 'from') }),
      el('td', { class: 'num', text: auditChange(a, 'to') }),
      el('td', { class: 'reason', text: a.reason || '' })));
    return card(el('h2', { text: 'Audit log' }),
      list.length === 0 ? el('p', { class: 'muted', text: 'No entries yet.' }) : tableWrap(el('table', { id: 'audit' },
        el('thead', {}, el('tr', {}, el('th', { text: `When (${building.timezone})` }), el('th', { text: 'Action' }), el('th', { text: 'Who' }),
          el('th', { class: 'num', text: 'From' }), el('th', { class: 'num', text: 'To' }), el('th', { text: 'Reason' }))),
        el('tbody', {}, rows))));
  }

  async function doPromote(building, m) {
    const failed = m.gate && m.gate.passed === false;
    const noPolicy = m.has_policy === false;
    const why = [
      failed ? 'it did not pass the gate' : null,
      noPolicy ? 'it has no control law (decisions would come from the on-off fallback)' : null,
    ].filter(Boolean);
    const done = await askReason({
      title: `Promote v${m.version} (${m.kind})`,
      text: why.length
        ? `This version needs "force": ${why.join(', and ')}. A forced promotion is recorded as such.`
        : 'The current champion is retired and this version serves decisions from now on.',
      withForce: why.length > 0,
      confirm: 'Promote',
      action: ({ reason, force }) => api(`/v1/buildings/${encodeURIComponent(building.id)}/models/${m.version}/promote`,
        { method: 'POST', body: { reason, force } }),
    });
    if (done) route();
  }

  async function doRollback(building) {
    const done = await askReason({
      title: 'Roll back the champion',
      text: 'The previous champion serves again; the current one is retired.',
      confirm: 'Roll back',
      action: ({ reason }) => api(`/v1/buildings/${encodeURIComponent(building.id)}/rollback`, { method: 'POST', body: { reason } }),
    });
    if (done) route();
  }

  // --- page: one model version -----------------------------------------------------------------

  async function renderModel(seq, buildingId, version, params) {
    const enc = encodeURIComponent(buildingId);
    const base = `/v1/buildings/${enc}/models/${encodeURIComponent(version)}`;
    const win = params.get('window');
    const wq = win === null || win === '' ? '' : `window=${encodeURIComponent(win)}`;
    const [building, model] = await Promise.all([api(`/v1/buildings/${enc}`), api(base)]);
    if (seq !== renderSeq) return;
    setCrumbs([['Buildings', '#/'], [building.name, `#/buildings/${enc}`], [`v${model.version}`, null]]);
    const wall = localizer(building.timezone);
    const loading = el('p', { class: 'loading', text: 'Evaluating the model on its test windows…' });
    const [trajCard, trajDiv] = chartCard('chart-trajectories', 'Predictions vs measured, with maximum cooling and no cooling', { wide: true, tall: true });
    const [predCard, predDiv] = chartCard('chart-predictions', 'Predictions vs measured across the test days', { wide: true });
    const [jacCard, jacDiv] = chartCard('chart-jacobian', 'Jacobian dT/du over the horizon', { tall: true });
    const [mmdCard, mmdDiv] = chartCard('chart-mmd', 'MMD: model pairs vs data pairs', { tall: true });
    const [curveCard, curveDiv] = chartCard('chart-training', 'Training curves', { wide: true });
    if (model.artifacts_pruned_at) { // no model to evaluate: the stored curves only
      main.replaceChildren(modelSummary(building, model), el('div', { class: 'charts' }, curveCard));
      drawTrainingCurves(curveDiv, model.history || []);
      return;
    }
    main.replaceChildren(modelSummary(building, model), loading,
      el('div', { class: 'charts' }, trajCard, jacCard, mmdCard, predCard, curveCard));
    drawTrainingCurves(curveDiv, model.history || []);

    // The first view rebuilds the model on the server (then cached): ask for it alone, then the rest.
    const cons = await api(`${base}/consistency${wq ? `?${wq}` : ''}`);
    if (seq !== renderSeq) return;
    loading.replaceWith(windowControls(building, model, cons));
    drawTrajectories(trajDiv, cons.trajectories, wall);
    drawMmd(mmdDiv, cons.mmd);
    const [jac, pred] = await Promise.all([
      api(`${base}/jacobian${wq ? `?${wq}` : ''}`),
      // About one window per test day, so the 24-h predictions tile the test period.
      api(`${base}/predictions?samples=${Math.min(48, Math.max(1, Math.ceil(cons.n_windows / 96)))}`),
    ]);
    if (seq !== renderSeq) return;
    drawJacobian(jacDiv, jac, wall);
    drawSamplePredictions(predDiv, pred, wall);
  }

  // The control law's plans against the exact MPC on this frozen model (policy_metrics.optimality_gap).
  function optimalityGap(m) {
    const g = (m.policy_metrics || {}).optimality_gap;
    if (!g || !g.windows) return null;
    return el('li', { id: 'optimality-gap', title: 'objective of the control law\'s plan / the exact MPC optimum, on the test windows (1 = optimal)' },
      'Control law vs exact MPC ', el('b', { text: `×${fmt(g.ratio_median, 2)} median, ×${fmt(g.ratio_p90, 2)} p90` }),
      ` (${g.windows} windows; LP ${fmt(g.solve_ms_median, 1)} ms median)`);
  }

  function modelSummary(building, m) {
    const checks = (m.gate && m.gate.checks) || [];
    const wall = localizer(building.timezone);
    return card(
      el('div', { class: 'head' },
        el('h1', { text: `v${m.version} · ${m.kind}` }), badge(m.status),
        m.gate ? el('span', { class: `badge ${m.gate.passed ? 'ok' : 'rejected'}`, text: m.gate.passed ? 'gate passed' : 'gate failed' }) : null,
        el('span', { class: 'spacer' }),
        m.artifacts_pruned_at ? prunedBadge(m) : null,
        m.status === 'champion' || m.artifacts_pruned_at ? null : el('button', { type: 'button', class: 'promote', onclick: () => doPromote(building, m) }, 'Promote')),
      m.status_reason ? el('p', { class: 'muted', text: m.status_reason }) : null,
      m.artifacts_pruned_at ? el('p', { class: 'notice', id: 'pruned', text: `Retention emptied this version's weights and control law at ${wall(m.artifacts_pruned_at).slice(0, 16)}: it cannot be promoted, rolled back to or evaluated again. Its metrics, gate report and training curves remain.` }) : null,
      el('ul', { class: 'facts' },
        el('li', {}, 'Created ', el('b', { text: m.created_at ? wall(m.created_at).slice(0, 16) : '–' })),
        el('li', {}, 'Data ', el('b', { text: m.data_start ? `${wall(m.data_start).slice(0, 10)} → ${wall(m.data_end).slice(0, 10)}` : '–' })),
        METRICS.map(([k, label, digits]) => el('li', {}, `${label} `, el('b', { text: fmt((m.metrics || {})[k], digits) }))),
        optimalityGap(m)),
      checks.length ? tableWrap(el('table', { id: 'gate' },
        el('thead', {}, el('tr', {}, el('th', { text: 'Check' }), el('th', { class: 'num', text: 'Value' }),
          el('th', { class: 'num', text: 'Threshold' }), el('th', { text: 'Verdict' }), el('th', { text: 'Reason' }))),
        el('tbody', {}, checks.map((ch) => el('tr', { class: ch.passed ? 'check-pass' : 'check-fail', 'data-check': ch.name },
          el('td', { text: ch.name }), el('td', { class: 'num', text: fmt(ch.value, 4) }),
          el('td', { class: 'num', text: fmt(ch.threshold, 4) }),
          el('td', { class: 'verdict', text: ch.passed ? 'pass' : 'fail' }), el('td', { class: 'reason', text: ch.reason || '' })))))) : null,
    );
  }

  function windowControls(building, model, view) {
    const n = view.n_windows;
    const input = el('input', { id: 'window-input', type: 'number', min: 0, max: Math.max(0, n - 1), step: 1, value: view.window });
    const go = (w) => {
      const clamped = Math.min(Math.max(0, w), n - 1);
      location.hash = `#/buildings/${encodeURIComponent(building.id)}/models/${model.version}?window=${clamped}`;
    };
    const day = 96; // test windows are one per 15-minute step
    return card(el('div', { class: 'controls' },
      el('label', {}, `Test window (0–${n - 1})`, input),
      el('button', { type: 'button', id: 'window-show', onclick: () => go(Number(input.value)) }, 'Show'),
      el('span', { class: 'presets' },
        el('button', { type: 'button', class: 'ghost small', onclick: () => go(view.window - day) }, '− 1 day'),
        el('button', { type: 'button', class: 'ghost small', onclick: () => go(view.window + day) }, '+ 1 day')),
      el('span', { class: 'muted', id: 'window-info',
        text: `decision point ${localizer(building.timezone)(view.decision_timestamp).slice(0, 16)} (${building.timezone})`
          + (view.data_digest_matches ? '' : ' · the stored readings changed since training') })));
  }

  function drawTrajectories(div, p, wall) {
    const t = p.timestamps.map(wall);
    const ht = (p.history_timestamps || []).map(wall);
    const kw = (a) => (a || []).map((w) => (w === null ? null : w / 1000));
    const traces = [
      { x: ht, y: p.history_measured_c || [], name: 'history (measured)', mode: 'lines', line: { color: '#8b96a8', width: 1.2 } },
      { x: t, y: p.measured_c, name: 'measured', mode: 'lines', line: { color: COLORS.measured, width: 2 } },
      { x: t, y: p.predicted_c, name: 'predicted (recorded u)', mode: 'lines', line: { color: COLORS.predicted, width: 2 } },
      { x: t, y: p.max_cooling_c, name: 'max cooling', mode: 'lines', line: { color: COLORS.maxCooling, width: 1.5, dash: 'dash' } },
      { x: t, y: p.no_cooling_c, name: 'no cooling', mode: 'lines', line: { color: COLORS.noCooling, width: 1.5, dash: 'dash' } },
      { x: t, y: kw(p.hvac_power_w), name: 'u recorded', mode: 'lines', xaxis: 'x', yaxis: 'y2', line: { color: COLORS.predicted, width: 1, shape: 'hv' }, showlegend: false },
      { x: t, y: kw(p.max_cooling_power_w), name: 'u max cooling', mode: 'lines', yaxis: 'y2', line: { color: COLORS.maxCooling, width: 1, dash: 'dash', shape: 'hv' }, showlegend: false },
      { x: t, y: kw(p.no_cooling_power_w), name: 'u off', mode: 'lines', yaxis: 'y2', line: { color: COLORS.noCooling, width: 1, dash: 'dash', shape: 'hv' }, showlegend: false },
    ];
    caption(div, 'One test window: 12 h of measured history, then the 24-h prediction with the recorded HVAC power, '
      + 'with maximum cooling and with the HVAC off from the decision point on (lower panel: the power sequences). '
      + 'A physically consistent model keeps max cooling below and no cooling above the prediction (TRV = 0).');
    const layout = baseLayout('°C', {
      height: window.innerWidth < 760 ? 380 : 440,
      xaxis: { type: 'date', anchor: 'y2', automargin: true },
      yaxis: { title: { text: 'zone °C', font: { size: 12 } }, domain: [0.34, 1], zeroline: false },
      yaxis2: { title: { text: 'u kW', font: { size: 12 } }, domain: [0, 0.26], zeroline: true },
      shapes: [{ type: 'line', xref: 'x', yref: 'paper', x0: wall(p.decision_timestamp), x1: wall(p.decision_timestamp), y0: 0, y1: 1, line: { color: '#8b96a8', width: 1, dash: 'dot' } }],
    });
    plot(div, traces, layout);
  }

  /** Predictions vs measured over evenly spaced test windows (the paper's Fig. 4/5 over the test period). */
  function drawSamplePredictions(div, pred, wall) {
    const traces = [];
    pred.windows.forEach((w, i) => {
      const t = w.timestamps.map(wall);
      traces.push({ x: t, y: w.measured_c, name: 'measured', legendgroup: 'm', showlegend: i === 0, mode: 'lines', line: { color: COLORS.measured, width: 1.6 } });
      traces.push({ x: t, y: w.predicted_c, name: 'predicted (24 h ahead)', legendgroup: 'p', showlegend: i === 0, mode: 'lines', line: { color: COLORS.predicted, width: 1.6 } });
    });
    caption(div, `${pred.windows.length} of the ${pred.n_windows} test windows, each predicted 24 h ahead from its decision point.`);
    plot(div, traces, baseLayout('°C'));
  }

  function drawJacobian(div, j, wall) {
    caption(div, `Window ${j.window} (${wall(j.decision_timestamp).slice(0, 16)}), ${j.units}: `
      + `smallest causal entry ${fmt(j.min_causal, 4)} (must be ≥ 0), largest |non-causal| ${fmt(j.max_abs_noncausal, 4)} (must be 0).`);
    const n = j.matrix.length;
    const steps = Array.from({ length: n }, (_, i) => i + 1);
    plot(div, [{
      type: 'heatmap', z: j.matrix, x: steps, y: steps, colorscale: 'Viridis',
      colorbar: { title: { text: j.units || '', side: 'right' }, thickness: 12 },
      hovertemplate: 'output k=%{y}<br>input j=%{x}<br>dT/du=%{z:.4f}<extra></extra>',
    }], {
      ...baseLayout(''),
      height: window.innerWidth < 760 ? 360 : 420,
      xaxis: { title: { text: 'input step j', font: { size: 12 } }, constrain: 'domain' },
      yaxis: { title: { text: 'output step k', font: { size: 12 } }, autorange: 'reversed', scaleanchor: 'x', constrain: 'domain' },
      hovermode: 'closest',
    });
  }

  function drawMmd(div, m) {
    caption(div, `(Δu, ΔT) one-step pairs: the model under a random HVAC sequence (P) and the measured data (Q) of the test split; MMD ${fmt(m.mmd, 3)}.`);
    const mp = m.model_pairs || [];
    const dp = m.data_pairs || [];
    const units = m.units || { delta_u: 'W', delta_t: 'degC' };
    plot(div, [
      { x: dp.map((p) => p[0] / 1000), y: dp.map((p) => p[1]), name: 'data pairs (Q)', mode: 'markers', type: 'scatter', marker: { color: COLORS.dataPairs, size: 5 } },
      { x: mp.map((p) => p[0] / 1000), y: mp.map((p) => p[1]), name: 'model pairs (P)', mode: 'markers', type: 'scatter', marker: { color: COLORS.modelPairs, size: 5, symbol: 'x' } },
    ], {
      ...baseLayout(`one-step ΔT (${units.delta_t === 'degC' ? '°C' : units.delta_t})`),
      height: window.innerWidth < 760 ? 360 : 420,
      xaxis: { title: { text: `one-step Δu (k${units.delta_u})`, font: { size: 12 } }, zeroline: true },
      hovermode: 'closest',
    });
  }

  function drawTrainingCurves(div, history) {
    caption(div, `Mean squared error per epoch on the training and validation windows (${history.length} epochs).`);
    const ep = history.map((h) => h.epoch);
    plot(div, [
      { x: ep, y: history.map((h) => h.train_loss), name: 'train loss', mode: 'lines+markers', line: { color: COLORS.train } },
      { x: ep, y: history.map((h) => h.val_loss), name: 'validation loss', mode: 'lines+markers', line: { color: COLORS.val } },
    ], {
      ...baseLayout('loss', { hovermode: 'x unified' }),
      xaxis: { title: { text: 'epoch', font: { size: 12 } } },
      yaxis: { title: { text: 'loss (°C²)', font: { size: 12 } }, rangemode: 'tozero' },
      legend: { x: 1, xanchor: 'right', y: 1, bgcolor: 'rgba(255,255,255,0.75)', font: { size: 11 } },
    });
  }

  // --- router ----------------------------------------------------------------------------------

  function setCrumbs(items) {
    crumbs.replaceChildren(...items.flatMap(([label, href], i) => [
      ...(i ? [el('span', { class: 'sep', text: '›' })] : []),
      href ? el('a', { href, text: label }) : el('span', { text: label }),
    ]));
  }

  async function route() {
    const seq = ++renderSeq;
    if (!sessionStorage.getItem(TOKEN_KEY)) { showLogin(); return; }
    loginBox.hidden = true;
    logoutBtn.hidden = false;
    const [path, query] = (location.hash.replace(/^#/, '') || '/').split('?');
    const params = new URLSearchParams(query || '');
    const parts = path.split('/').filter(Boolean).map(decodeURIComponent);
    document.body.dataset.page = 'loading';
    main.replaceChildren(el('p', { class: 'loading', text: 'Loading…' }));
    try {
      let page;
      if (parts.length === 0) { page = 'buildings'; await renderBuildings(seq); }
      else if (parts[0] === 'buildings' && parts.length === 2) { page = 'building'; await renderBuilding(seq, parts[1], params); }
      else if (parts[0] === 'buildings' && parts[2] === 'models' && parts.length === 4) {
        page = 'model'; await renderModel(seq, parts[1], parts[3], params);
      } else { page = 'not-found'; main.replaceChildren(card(el('p', { text: 'No such page.' }), el('a', { href: '#/', text: 'Buildings' }))); }
      if (seq === renderSeq) document.body.dataset.page = page; // tests wait for this
    } catch (e) {
      if (seq !== renderSeq) return;
      if (signInAgainIf(e, { all: true })) return;
      document.body.dataset.page = 'error';
      main.replaceChildren(card(el('h2', { text: 'Something went wrong' }),
        el('p', { class: 'error', id: 'page-error', text: `${e.message}${e.code ? ` (${e.code})` : ''}` }),
        el('a', { href: '#/', text: 'Back to the buildings' })));
    }
  }

  window.addEventListener('hashchange', route);
  route();
})();
