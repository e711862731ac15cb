// dad-hil live view: the run's stream (/events, Server-Sent Events) drawn with uPlot.
// Keeps the last WINDOW_S seconds of each series; redraws at most REDRAW_MS apart.
// window.dadHilLive tells a test what was drawn (points, messages, the last message's type).
"use strict";
const WINDOW_S = 10;
const REDRAW_MS = 200;
const live = { points: 0, messages: 0, last: null, stopped: false };
window.dadHilLive = live;

// x and the columns of each plot, in the order of its series.
const plots = [
  { id: "plot-angle", title: "angle θ and reference r (load encoder)", unit: "rad",
    series: [["theta", "θ [rad]", "#1f77b4", 1], ["r", "r [rad]", "#7f7f7f", 1]] },
  { id: "plot-error", title: "tracking error e = r − θ", unit: "mrad",
    series: [["error", "e [mrad]", "#d62728", 1e3]] },
  { id: "plot-current", title: "motor currents: setpoints and measured", unit: "A",
    series: [["i1_cmd", "i1 setpoint [A]", "#1f77b4", 1], ["i2_cmd", "i2 setpoint [A]", "#ff7f0e", 1],
             ["i1_meas", "i1 measured [A]", "#aec7e8", 1], ["i2_meas", "i2 measured [A]", "#ffbb78", 1]] },
  { id: "plot-lateness", title: "loop lateness (max per plotted point)", unit: "ms",
    series: [["lateness_s", "lateness [ms]", "#2ca02c", 1e3]] },
  { id: "plot-skipped", title: "skipped slots and overruns (since the start)", unit: "count",
    counters: true, series: [["skipped", "skipped slots", "#9467bd", 1], ["overruns", "overruns", "#8c564b", 1]] },
];

function makePlot(p) {
  const width = Math.max(600, window.innerWidth - 40);
  const opts = {
    title: p.title, width: width, height: 200,
    scales: { x: { time: false } },
    axes: [{ label: "t [s]" }, { label: p.unit }],
    series: [{ label: "t [s]" }].concat(p.series.map(s => ({ label: s[1], stroke: s[2], width: 1 }))),
  };
  p.data = [[]].concat(p.series.map(() => []));
  p.chart = new uPlot(opts, p.data, document.getElementById(p.id));
}
plots.forEach(makePlot);

function addData(msg) {
  const t = msg.series.t;
  if (!t.length) return;
  for (const p of plots) {
    if (p.counters) {  // one point per message: the loop's counters then
      p.data[0].push(t[t.length - 1]);
      p.series.forEach((s, i) => p.data[i + 1].push(msg[s[0]]));
    } else {
      p.data[0].push(...t);
      p.series.forEach((s, i) => {
        const scale = s[3];
        p.data[i + 1].push(...msg.series[s[0]].map(v => v * scale));
      });
    }
    // Keep the last WINDOW_S seconds.
    const tEnd = p.data[0].length ? p.data[0][p.data[0].length - 1] : 0;
    let cut = 0;
    while (cut < p.data[0].length && p.data[0][cut] < tEnd - WINDOW_S) cut++;
    if (cut) p.data = p.data.map(col => col.slice(cut));
  }
  live.points += t.length;
}

function showStates(states) {
  const body = document.querySelector("#drives tbody");
  body.innerHTML = "";
  for (const [name, state] of Object.entries(states)) {
    const row = body.insertRow();
    row.insertCell().textContent = name;
    row.insertCell().textContent = state;
  }
}

function showStatus(msg) {
  const el = document.getElementById("status");
  if (msg.type === "data") {
    const missed = Object.entries(msg.missed).map(([d, n]) => d + " " + n).join(", ");
    el.textContent = "running: slot " + msg.cycle + ", skipped slots " + msg.skipped +
      ", overruns " + msg.overruns + ", missed feedback " + missed +
      ", updates dropped " + msg.dropped + " (the loop never waits for this page)";
  } else if (msg.type === "end") {
    el.textContent = "cycles over at slot " + msg.cycle + ": zeroing and disabling the drives…";
  } else if (msg.type === "stop") {
    el.textContent = "run over (" + msg.stop_reason + "): " + msg.line;
  }
}

let dirty = false;
const source = new EventSource("events");
source.onmessage = (ev) => {
  const msg = JSON.parse(ev.data);
  live.messages += 1;
  live.last = msg.type;
  if (msg.type === "data") { addData(msg); dirty = true; }
  if (msg.type === "stop") { live.stopped = true; source.close(); dirty = true; }
  showStatus(msg);
  if (msg.states) showStates(msg.states);
};
source.onerror = () => { if (live.stopped) source.close(); };
setInterval(() => {
  if (!dirty) return;
  dirty = false;
  for (const p of plots) p.chart.setData(p.data);
}, REDRAW_MS);
