// relight serve's live page: ./live/status every second, written into the page as text (worker
// names come from the workers: never parsed as HTML).

const POLL_MS = 1000;
const $ = (id) => document.getElementById(id);
const probe = window.relightLive = { polls: 0, last: null };

const seconds = (s) => {
  if (s === null || s === undefined || !Number.isFinite(s)) return '–';
  if (s < 90) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(1)} min`;
  return `${(s / 3600).toFixed(1)} h`;
};
const count = (n) => Number(n).toLocaleString('en-US');

function counts(s) {
  const b = s.batches;
  return [
    ['batches done', `${count(b.done)} / ${count(b.total)}`],
    ['leased', count(b.leased)],
    ['pending', count(b.pending)],
    ['leases expired', count(b.expired_leases)],
    ['results refused', count(s.results_refused)],
    ['paths done', `${count(s.paths_done)} / ${count(s.paths_total)}`],
    ['paths/s', count(Math.round(s.paths_per_second))],
    ['ETA', s.done ? 'done' : seconds(s.eta_seconds)],
    ['elapsed', seconds(s.elapsed_seconds)],
    ['workers alive', count(s.workers_alive)],
  ];
}

function fill(s) {
  const list = $('counts');
  list.replaceChildren(...counts(s).map(([name, value]) => {
    const item = document.createElement('div');
    const dt = document.createElement('dt');
    const dd = document.createElement('dd');
    dt.textContent = name;
    dd.textContent = value;
    item.append(dt, dd);
    return item;
  }));
  $('progress').style.width = `${(100 * s.paths_done / Math.max(1, s.paths_total)).toFixed(2)}%`;
  $('state').textContent = s.failure ? `failed: ${s.failure}` : s.done ? 'done' : 'running';
  const rows = s.workers.map((w) => {
    const row = document.createElement('tr');
    if (w.blocklisted) row.className = 'blocklisted';
    const cells = [w.id, w.name, w.address || '–', w.threads, count(Math.round(w.paths_per_second)),
      `${seconds(w.last_heartbeat_seconds)} ago`, w.batches_held, w.batches_merged, w.blocklisted ? 'yes' : 'no'];
    row.append(...cells.map((text) => {
      const cell = document.createElement('td');
      cell.textContent = String(text);
      return cell;
    }));
    return row;
  });
  $('workers').tBodies[0].replaceChildren(...rows);
  const f = s.frames;
  const frames = $('frames');
  if (f.final > 0) {
    const link = document.createElement('a');
    link.href = `./view/?frame=${f.final}`;
    link.textContent = `open frame ${f.final} in the viewer`;
    frames.replaceChildren(`${count(f.final)} of ${count(f.total)} frames final · `, link);
  } else {
    frames.textContent = `0 of ${count(f.total)} frames final (radiosity.npy is written as frames become final)`;
  }
}

async function poll() {
  try {
    const response = await fetch('./live/status');
    if (!response.ok) throw new Error(`${response.status} ${(await response.text()).trim()}`);
    const status = await response.json();
    probe.last = status;
    probe.polls++;
    fill(status);
    $('error').textContent = '';
  } catch (e) {
    $('error').textContent = `cannot read the coordinator's status: ${e.message || e}`;
  }
  setTimeout(poll, POLL_MS);
}

poll();
