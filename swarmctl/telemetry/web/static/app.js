// swarmctl monitor --web: the map, the panels, and signed commands. No libraries, nothing fetched but this
// server's own /api/config and /api/events (docs/monitor.md).
'use strict';

const S = {
  config: null,
  snap: null,
  dirty: false,
  headings: {},          // drone id -> last heading (rad), kept while a drone hovers
  bounds: null,          // [xmin, ymin, xmax, ymax] of the map, metres; only ever grows
  lastPos: {},           // drone id -> "x,y" drawn last: counts position updates drawn
  draws: [],             // [performance.now(), ms to draw, drones, drone updates drawn]
  snapshots: [],         // performance.now() of every snapshot received
  key: null,             // the HMAC CryptoKey while unlocked (non-extractable); the secret itself is not kept
  operator: 'operator',
};

const $ = (id) => document.getElementById(id);
const num = (x, d) => (typeof x === 'number' && isFinite(x) ? x.toFixed(d) : '-');

// ------------------------------------------------------------------------------------------------ the feed
async function main() {
  S.config = await (await fetch('/api/config', { cache: 'no-store' })).json();
  const live = S.config.mode === 'live';
  $('mode').textContent = live ? 'LIVE' : 'REPLAY';
  $('mode').className = 'badge ' + (live ? 'live' : 'replay');
  $('title').textContent = 'swarmctl monitor' + (S.config.mission ? ': ' + S.config.mission : '');
  setupCommands();
  const es = new EventSource('/api/events');
  es.addEventListener('snapshot', (ev) => {
    S.snap = JSON.parse(ev.data);
    S.snapshots.push(performance.now());
    S.dirty = true;
    panels();
  });
  es.onerror = () => { $('connection').textContent = 'stream from the monitor lost; reconnecting'; };
  requestAnimationFrame(frame);
}

function frame() {
  if (S.dirty) {
    S.dirty = false;
    const t0 = performance.now();
    const updates = drawMap();
    drawChart($('err'), 1, null);
    drawChart($('sep'), 2, S.config.min_separation_m);
    const t1 = performance.now();
    S.draws.push([t1, t1 - t0, (S.snap.drones || []).length, updates]);
  }
  const cut = performance.now() - 10000;
  while (S.draws.length && S.draws[0][0] < cut) S.draws.shift();
  while (S.snapshots.length && S.snapshots[0] < cut) S.snapshots.shift();
  requestAnimationFrame(frame);
}

// ------------------------------------------------------------------------------------------------ the map
function growBounds(x, y) {
  if (typeof x !== 'number' || typeof y !== 'number' || !isFinite(x) || !isFinite(y)) return;
  const b = S.bounds;
  if (!b) { S.bounds = [x - 5, y - 5, x + 5, y + 5]; return; }
  b[0] = Math.min(b[0], x - 2); b[1] = Math.min(b[1], y - 2); b[2] = Math.max(b[2], x + 2); b[3] = Math.max(b[3], y + 2);
}

function drawMap() {
  const cv = $('map');
  const dpr = window.devicePixelRatio || 1;
  const w = cv.clientWidth, h = cv.clientHeight;
  if (cv.width !== Math.round(w * dpr) || cv.height !== Math.round(h * dpr)) {
    cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr);
  }
  const g = cv.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = '#10141a'; g.fillRect(0, 0, w, h);
  const c = S.config, snap = S.snap, drones = snap.drones || [];
  if (c.geofence_m) { growBounds(c.geofence_m[0][0], c.geofence_m[0][1]); growBounds(c.geofence_m[1][0], c.geofence_m[1][1]); }
  for (const p of c.targets_m || []) growBounds(p[0], p[1]);
  for (const d of drones) if (d.pos_m) growBounds(d.pos_m[0], d.pos_m[1]);
  if (!S.bounds) return 0;
  const [x0, y0, x1, y1] = S.bounds;
  const scale = Math.min((w - 40) / (x1 - x0), (h - 40) / (y1 - y0));
  const ox = (w - scale * (x1 - x0)) / 2, oy = (h - scale * (y1 - y0)) / 2;
  const X = (x) => ox + (x - x0) * scale;
  const Y = (y) => h - oy - (y - y0) * scale;   // ENU: north up
  // grid, 10 m
  g.strokeStyle = '#1c232d'; g.lineWidth = 1; g.beginPath();
  for (let x = Math.ceil(x0 / 10) * 10; x <= x1; x += 10) { g.moveTo(X(x), Y(y0)); g.lineTo(X(x), Y(y1)); }
  for (let y = Math.ceil(y0 / 10) * 10; y <= y1; y += 10) { g.moveTo(X(x0), Y(y)); g.lineTo(X(x1), Y(y)); }
  g.stroke();
  if (c.geofence_m) {
    const [[fx0, fy0], [fx1, fy1]] = c.geofence_m;
    g.strokeStyle = '#c0504d'; g.setLineDash([6, 4]); g.lineWidth = 1.5;
    g.strokeRect(X(fx0), Y(fy1), (fx1 - fx0) * scale, (fy1 - fy0) * scale); g.setLineDash([]);
    g.fillStyle = '#c0504d'; g.font = '11px sans-serif'; g.fillText('geofence', X(fx0) + 4, Y(fy1) + 13);
  }
  g.strokeStyle = '#e0b64a'; g.lineWidth = 1.5;
  (c.targets_m || []).forEach((p, i) => {
    const x = X(p[0]), y = Y(p[1]);
    g.beginPath(); g.moveTo(x - 5, y - 5); g.lineTo(x + 5, y + 5); g.moveTo(x - 5, y + 5); g.lineTo(x + 5, y - 5); g.stroke();
    g.fillStyle = '#e0b64a'; g.font = '10px sans-serif'; g.fillText('T' + i, x + 6, y + 12);
  });
  let updates = 0;
  for (const d of drones) {
    if (!d.pos_m) continue;
    const key = d.pos_m[0] + ',' + d.pos_m[1];
    if (S.lastPos[d.id] !== key) { updates += 1; S.lastPos[d.id] = key; }
    const trail = d.trail || [];
    if (trail.length > 1) {
      g.strokeStyle = d.stale ? 'rgba(140,140,140,0.35)' : 'rgba(90,160,255,0.45)'; g.lineWidth = 1.5; g.beginPath();
      g.moveTo(X(trail[0][0]), Y(trail[0][1]));
      for (const p of trail) g.lineTo(X(p[0]), Y(p[1]));
      g.stroke();
    }
    const v = d.vel_m_s;
    if (v && Math.hypot(v[0], v[1]) > 0.1) S.headings[d.id] = Math.atan2(v[1], v[0]);
    const hd = S.headings[d.id];
    const x = X(d.pos_m[0]), y = Y(d.pos_m[1]);
    g.fillStyle = d.stale ? '#6b6b6b' : (d.armed === false ? '#4f8a5b' : '#4a90e2');
    g.beginPath();
    if (hd === undefined) { g.arc(x, y, 6, 0, 2 * Math.PI); } else {
      // a triangle pointing along the heading (screen y is flipped)
      const a = -hd;
      g.moveTo(x + 10 * Math.cos(a), y + 10 * Math.sin(a));
      g.lineTo(x + 6 * Math.cos(a + 2.5), y + 6 * Math.sin(a + 2.5));
      g.lineTo(x + 6 * Math.cos(a - 2.5), y + 6 * Math.sin(a - 2.5));
      g.closePath();
    }
    g.fill();
    if (d.stale) { g.strokeStyle = '#d27a7a'; g.setLineDash([3, 3]); g.beginPath(); g.arc(x, y, 11, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]); }
    g.fillStyle = d.stale ? '#d27a7a' : '#dde3ea'; g.font = '11px sans-serif';
    g.fillText('uav_' + d.id + (d.stale ? ' STALE ' + num(d.age_s, 1) + 's' : ''), x + 9, y - 8);
  }
  return updates;
}

function drawChart(cv, col, line) {
  const dpr = window.devicePixelRatio || 1;
  const w = cv.clientWidth, h = cv.clientHeight;
  if (cv.width !== Math.round(w * dpr)) { cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr); }
  const g = cv.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = '#151b23'; g.fillRect(0, 0, w, h);
  const hist = (S.snap.history || []).filter((r) => typeof r[col] === 'number');
  if (!hist.length) { g.fillStyle = '#8a96a5'; g.font = '11px sans-serif'; g.fillText('no data this flight', 6, 14); return; }
  const t0 = Math.min(hist[0][0], -10), vmax = Math.max(...hist.map((r) => r[col]), line || 0) * 1.1 || 1;
  const X = (t) => w * (t - t0) / (0 - t0), Y = (v) => h - 4 - (h - 8) * v / vmax;
  if (line) { g.strokeStyle = '#c0504d'; g.setLineDash([4, 3]); g.beginPath(); g.moveTo(0, Y(line)); g.lineTo(w, Y(line)); g.stroke(); g.setLineDash([]); }
  g.strokeStyle = '#4a90e2'; g.lineWidth = 1.5; g.beginPath();
  hist.forEach((r, i) => (i ? g.lineTo(X(r[0]), Y(r[col])) : g.moveTo(X(r[0]), Y(r[col]))));
  g.stroke();
  g.fillStyle = '#dde3ea'; g.font = '11px sans-serif';
  g.fillText(num(hist[hist.length - 1][col], 2) + ' m', w - 52, 12);
}

// ------------------------------------------------------------------------------------------------ panels
function panels() {
  const s = S.snap, sw = s.swarm;
  $('connection').textContent = s.link_error ? 'broker lost (' + s.link_error + '); reconnecting' : (s.connection || '');
  $('phase').textContent = 'phase ' + (sw && sw.phase ? sw.phase : '-');
  $('step').textContent = 'step ' + (sw && sw.step !== null && sw.step !== undefined ? sw.step : '-');
  $('phase').className = 'badge' + (sw && sw.stale ? ' stale' : '');
  $('flight').textContent = sw && sw.flight_id ? 'flight ' + sw.flight_id : '';
  if (sw) {
    const v = sw.verdict, action = v && typeof v === 'object' ? v.action : (v || '-');
    $('swarm').textContent = 'formation error ' + num(sw.formation_error_m, 2) + ' m, min separation ' +
      num(sw.min_separation_m, 2) + ' m, verdict ' + action + (sw.stale ? ' (STALE, ' + num(sw.age_s, 1) + ' s old)' : '');
    $('swarm').className = 'panel' + (sw.stale ? ' dim' : '');
  } else {
    $('swarm').textContent = (s.drones || []).length ? 'swarm: no status yet for this flight' : 'swarm: waiting for messages …';
  }
  const body = $('drones').tBodies[0];
  const rows = (s.drones || []).map((d) => '<tr data-drone="' + d.id + '" class="' + (d.stale ? 'stale' : 'fresh') + '"><td>uav_' +
    d.id + '</td><td>' + esc(d.mode || '-') + '</td><td>' + armedText(d) +
    '</td><td>' + num(d.age_s, 1) + '</td><td>' + (d.stale ? 'STALE' : 'ok') + '</td></tr>');
  body.innerHTML = rows.join('');
  const trips = s.trips || [];
  $('trips').innerHTML = trips.length ? trips.slice().reverse().map((t) => '<li>step ' + esc(String(t.step ?? '-')) + ': ' +
    esc(String(t.monitor)) + ': ' + esc(String(t.reason)) + '</li>').join('') : '<li class="dim">none</li>';
  if (s.last_ack) {
    $('last-ack').textContent = 'last acknowledgement on the broker: ' + s.last_ack.kind + ' ' + (s.last_ack.accepted ? 'accepted' : 'REJECTED (' + s.last_ack.reason + ')');
  }
}

// A fresh armed state as it is; a stale one as the last value heard, marked: the vehicle may have changed since.
function armedText(d) {
  const yn = (v) => (v === true ? 'yes' : v === false ? 'no' : '-');
  return d.stale ? (d.armed_last === null || d.armed_last === undefined ? '-' : yn(d.armed_last) + ' (stale)') : yn(d.armed);
}

function esc(t) { return t.replace(/[&<>"']/g, (ch) => '&#' + ch.charCodeAt(0) + ';'); }

// ------------------------------------------------------------------------------------------------ commands
// The secret is typed here, turned into a non-extractable WebCrypto key, and the input cleared: it is never in
// a URL, never stored, never sent. The server only forwards what the page signed (docs/monitor.md).
function setupCommands() {
  const c = S.config;
  if (!c.commands) { $('cmd-why').textContent = c.mode === 'live' ? 'View only: start the monitor with --mission to send commands.' : 'View only (replay).'; return; }
  if (!(window.crypto && window.crypto.subtle)) {
    $('cmd-why').textContent = 'View only: signing needs a secure context: open the page on 127.0.0.1 (from elsewhere through ssh -L).';
    return;
  }
  $('cmd-why').textContent = 'View only until unlocked with the command secret.';
  $('unlock').hidden = false;
  $('unlock').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const secret = $('secret').value;
    $('secret').value = '';
    if (secret.length < 16) { $('cmd-result').textContent = 'the secret has at least 16 characters'; return; }
    S.key = await crypto.subtle.importKey('raw', new TextEncoder().encode(secret), { name: 'HMAC', hash: 'SHA-256' }, false, ['sign']);
    S.operator = $('operator').value || 'operator';
    $('cmd-locked').hidden = true; $('cmd-unlocked').hidden = false;
    $('cmd-result').textContent = 'unlocked: commands are signed as ' + S.operator;
  });
  for (const kind of c.command_kinds) {
    const b = document.createElement('button');
    b.type = 'button'; b.textContent = kind; b.id = 'cmd-' + kind;
    if (kind === 'abort' || kind === 'land') b.className = 'danger';
    b.addEventListener('click', () => send(kind));
    $('cmd-buttons').appendChild(b);
  }
  $('lock').addEventListener('click', () => { S.key = null; $('cmd-locked').hidden = false; $('cmd-unlocked').hidden = true; $('cmd-result').textContent = 'locked'; });
}

// The canonical JSON of swarmctl.telemetry.commands.canonical_bytes: keys sorted, no blanks, ASCII only.
function canonical(obj) {
  const ascii = (s) => JSON.stringify(s).replace(/[\u007f-\uffff]/g, (ch) => '\\u' + ch.charCodeAt(0).toString(16).padStart(4, '0'));
  return '{' + Object.keys(obj).sort().map((k) => ascii(k) + ':' + (typeof obj[k] === 'string' ? ascii(obj[k]) : JSON.stringify(obj[k]))).join(',') + '}';
}

const hex = (buf) => Array.from(new Uint8Array(buf), (b) => b.toString(16).padStart(2, '0')).join('');

async function signCommand(kind) {
  const nonce = hex(crypto.getRandomValues(new Uint8Array(16)).buffer);
  const fields = { v: S.config.schema_version, kind, mission: S.config.mission, operator: S.operator, issued_ms: Date.now(), nonce };
  const mac = await crypto.subtle.sign('HMAC', S.key, new TextEncoder().encode(canonical(fields)));
  return { ...fields, hmac: hex(mac) };
}

async function send(kind) {
  if (!S.key) return;
  $('cmd-result').textContent = 'sending ' + kind + ' …';
  try {
    const cmd = await signCommand(kind);
    const r = await fetch('/api/command', { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(cmd) });
    const ans = await r.json();
    $('cmd-result').textContent = r.ok ? kind + ': ' + (ans.ack.accepted ? 'accepted' : 'REJECTED (' + ans.ack.reason + ')') : kind + ': ' + ans.error;
  } catch (err) {
    $('cmd-result').textContent = kind + ': ' + err;
  }
}

// ------------------------------------------------------------------------------------------------ for tests
window.swarmctl = {
  ready: () => S.snap !== null,
  drones: () => (S.snap ? S.snap.drones.map((d) => ({ id: d.id, pos_m: d.pos_m, stale: d.stale, age_s: d.age_s, armed: d.armed, armed_last: d.armed_last })) : []),
  phase: () => (S.snap && S.snap.swarm ? S.snap.swarm.phase : null),
  snapshot: () => S.snap,
  stats: () => {
    const now = performance.now(), span = 5000;
    const d = S.draws.filter((r) => r[0] > now - span), n = S.snapshots.filter((t) => t > now - span).length;
    const ms = d.map((r) => r[1]).sort((a, b) => a - b);
    const drones = d.length ? d[d.length - 1][2] : 0;
    return {
      window_s: span / 1000, drones, snapshots_per_s: n / (span / 1000), draws_per_s: d.length / (span / 1000),
      draw_ms_mean: ms.length ? ms.reduce((a, b) => a + b, 0) / ms.length : null,
      draw_ms_p95: ms.length ? ms[Math.min(ms.length - 1, Math.floor(0.95 * ms.length))] : null,
      updates_per_drone_per_s: drones ? d.reduce((a, r) => a + r[3], 0) / drones / (span / 1000) : 0,
    };
  },
};

main();
