// The dashboard in a real browser (issue 16, item 3): starts pilcod on a
// loopback port with a fresh database, drives headless Chromium over the
// DevTools protocol (Node's own WebSocket; no npm packages), and checks
// that
//   - the job page's progress changes while a small experiment runs, with
//     no reload (the page's EventSource updates the bar),
//   - the experiment's learning curve appears on its page while it runs,
//   - each page (jobs, job, dataset, model, policy, experiment, study)
//     renders its plot (an inline SVG chart with drawn paths, or a study
//     figure image that loaded).
// Usage: node --experimental-websocket tests/browser/dashboard.mjs PILCOD_BINARY [SCREENSHOT_DIR]
// (tests/browser/run.sh installs Chromium if missing and runs this).
import { spawn } from "node:child_process";
import { mkdtempSync, readFileSync, existsSync, writeFileSync, mkdirSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { createServer } from "node:net";

const [binary, shots] = process.argv.slice(2);
if (!binary) { console.error("usage: dashboard.mjs PILCOD_BINARY [SCREENSHOT_DIR]"); process.exit(2); }
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const deadline = Date.now() + 10 * 60 * 1000; // the whole test
const children = [];
const dirs = [];
let passed = 0, failed = 0;

function check(name, ok, detail) {
  if (ok) { passed++; console.log(`ok   ${name}`); }
  else { failed++; console.log(`FAIL ${name}${detail ? ": " + detail : ""}`); }
}

function cleanup() {
  for (const c of children) { try { c.kill("SIGTERM"); } catch {} }
  for (const d of dirs) { try { rmSync(d, { recursive: true, force: true }); } catch {} }
}
process.on("exit", cleanup);
for (const sig of ["SIGINT", "SIGTERM"]) process.on(sig, () => { cleanup(); process.exit(1); });

async function freePort() {
  return new Promise((resolve, reject) => {
    const s = createServer();
    s.listen(0, "127.0.0.1", () => { const p = s.address().port; s.close(() => resolve(p)); });
    s.on("error", reject);
  });
}

async function until(what, f, ms = 60000, every = 100) {
  const end = Math.min(Date.now() + ms, deadline);
  for (;;) {
    const v = await f();
    if (v) return v;
    if (Date.now() > end) throw new Error(`timed out waiting for ${what}`);
    await sleep(every);
  }
}

// --- pilcod ---------------------------------------------------------------
const dbDir = mkdtempSync(join(tmpdir(), "pilcod-browser-db-")); dirs.push(dbDir);
const port = await freePort();
const API = `http://127.0.0.1:${port}`;
const server = spawn(binary, ["serve", "--bind", `127.0.0.1:${port}`,
  "--database-url", `sqlite://${join(dbDir, "pilcod.db")}`, "--workers", "2", "--threads", "1",
  "--progress-interval-ms", "100"], { stdio: ["ignore", "ignore", "inherit"], env: { ...process.env, RUST_LOG: "warn" } });
children.push(server);
server.on("exit", (code) => { if (code !== null && code !== 0) console.error(`pilcod exited with ${code}`); });
await until("pilcod to answer /readyz", async () => {
  try { return (await fetch(`${API}/readyz`)).ok; } catch { return false; }
}, 60000, 200);

async function api(method, path, body) {
  const r = await fetch(API + path, { method, headers: body ? { "content-type": "application/json" } : {}, body: body ? JSON.stringify(body) : undefined });
  const text = await r.text();
  if (!r.ok) throw new Error(`${method} ${path}: ${r.status} ${text}`);
  return text ? JSON.parse(text) : null;
}

// --- Chromium over CDP ----------------------------------------------------
const profile = mkdtempSync(join(tmpdir(), "pilcod-browser-profile-")); dirs.push(profile);
const chrome = spawn(CHROMIUM, ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
  `--user-data-dir=${profile}`, "--remote-debugging-port=0", "--window-size=1280,900", "about:blank"],
  { stdio: ["ignore", "ignore", "pipe"] });
children.push(chrome);
let chromeLog = "";
chrome.stderr.on("data", (d) => { chromeLog += d; if (chromeLog.length > 20000) chromeLog = chromeLog.slice(-20000); });
const activePort = join(profile, "DevToolsActivePort");
await until("Chromium's DevTools port", () => existsSync(activePort) && readFileSync(activePort, "utf8").includes("\n"), 60000, 200)
  .catch((e) => { console.error(chromeLog); throw e; });
const [devPort, wsPath] = readFileSync(activePort, "utf8").trim().split("\n");
const ws = new WebSocket(`ws://127.0.0.1:${devPort}${wsPath}`);
await new Promise((resolve, reject) => { ws.onopen = resolve; ws.onerror = () => reject(new Error("CDP connect failed")); });
let nextId = 1;
const pending = new Map();
const listeners = [];
ws.onmessage = (m) => {
  const msg = JSON.parse(m.data);
  if (msg.id && pending.has(msg.id)) {
    const { resolve, reject } = pending.get(msg.id); pending.delete(msg.id);
    msg.error ? reject(new Error(JSON.stringify(msg.error))) : resolve(msg.result);
  } else if (msg.method) for (const l of listeners) l(msg);
};
function send(method, params = {}, sessionId) {
  const id = nextId++;
  ws.send(JSON.stringify({ id, method, params, sessionId }));
  return new Promise((resolve, reject) => {
    pending.set(id, { resolve, reject });
    setTimeout(() => { if (pending.has(id)) { pending.delete(id); reject(new Error(`CDP ${method} timed out`)); } }, 60000);
  });
}
const { targetId } = await send("Target.createTarget", { url: "about:blank" });
const { sessionId } = await send("Target.attachToTarget", { targetId, flatten: true });
const page = (method, params) => send(method, params, sessionId);
await page("Page.enable");
await page("Runtime.enable");
await page("Emulation.setDeviceMetricsOverride", { width: 1280, height: 900, deviceScaleFactor: 1, mobile: false });
const consoleErrors = [];
listeners.push((m) => {
  if (m.sessionId === sessionId && m.method === "Runtime.exceptionThrown") consoleErrors.push(JSON.stringify(m.params.exceptionDetails.exception?.description || m.params.exceptionDetails.text));
});

async function evaluate(expr) {
  const r = await page("Runtime.evaluate", { expression: expr, returnByValue: true, awaitPromise: true });
  if (r.exceptionDetails) throw new Error(`evaluate ${expr}: ${JSON.stringify(r.exceptionDetails)}`);
  return r.result.value;
}
async function open(path) {
  await page("Page.navigate", { url: API + path });
  await until(`${path} to load`, async () => (await evaluate("document.readyState")) === "complete" && (await evaluate("location.pathname + location.search")) === path, 30000);
}
async function screenshot(name) {
  if (!shots) return;
  mkdirSync(shots, { recursive: true });
  const h = await evaluate("Math.min(4000, document.documentElement.scrollHeight)");
  await page("Emulation.setDeviceMetricsOverride", { width: 1280, height: h, deviceScaleFactor: 1, mobile: false });
  const { data } = await page("Page.captureScreenshot", { format: "png" });
  await page("Emulation.setDeviceMetricsOverride", { width: 1280, height: 900, deviceScaleFactor: 1, mobile: false });
  writeFileSync(join(shots, `${name}.png`), Buffer.from(data, "base64"));
}
// Charts that drew something: an inline SVG with a series path of points.
const CHARTS = "Array.from(document.querySelectorAll('svg.chart')).filter(s => Array.from(s.querySelectorAll('path.series')).some(p => (p.getAttribute('d') || '').includes('L'))).length";

// --- the run ----------------------------------------------------------------
try {
  // A study (tiny) and an experiment that runs long enough to watch.
  const study = await api("POST", "/v1/studies", { system: "pendulum", methods: ["standard"], seeds: 1, iterations: 1, horizon: 12,
    sigma_kappa: [{ factor: 10 }], fresh_starts: 0, policy_budget: { line_searches: 2, evaluations: 4 },
    train_budget: { line_searches: 8, evaluations: 16 } });
  const acc = await api("POST", "/v1/experiments", { system: "pendulum", method: "integral", iterations: 5, seed: 1,
    horizon: 40, centres: 20, policy_budget: { line_searches: 40, evaluations: 120 }, train_budget: { line_searches: 80 } });
  const job = acc.job.id, exp = acc.experiment.id;

  // The job page: the progress moves while the job runs, without a reload.
  await open(`/ui/jobs/${job}`);
  await evaluate("window.__loaded = performance.timeOrigin, 1");
  const seen = new Set();
  let reloaded = false;
  await until("the job to end", async () => {
    const st = await evaluate(`(() => { const el = document.querySelector('[data-job]');
      return { origin: window.__loaded, status: el && el.getAttribute('data-status'),
               progress: el && el.getAttribute('data-progress'), bar: (document.querySelector('progress') || {}).value }; })()`);
    if (st.origin === undefined) reloaded = true;
    if (!reloaded && st.status === "running" && st.progress) seen.add(`${st.progress}|${st.bar}`);
    return st.status === "succeeded" || st.status === "failed" || st.status === "cancelled" || reloaded;
  }, 8 * 60 * 1000, 150);
  check("the job page's progress changes while the job runs (no reload)", seen.size >= 3, `${seen.size} distinct: ${[...seen].slice(0, 10).join(", ")}`);

  // The jobs list, once the job is over (and the page reloaded itself).
  const done = await until("the experiment's job to finish", async () => {
    const j = await api("GET", `/v1/jobs/${job}`); return ["succeeded", "failed", "cancelled"].includes(j.status) && j;
  }, 5 * 60 * 1000, 500);
  check("the experiment succeeded", done.status === "succeeded", JSON.stringify(done.error));
  await until("the study to finish", async () => {
    const s = await api("GET", `/v1/studies/${study.study.id}`); return ["succeeded", "failed", "cancelled"].includes(s.status);
  }, 5 * 60 * 1000, 500);

  await open("/");
  check("the jobs page lists both jobs", (await evaluate("document.querySelectorAll('#jobs tr[data-job]').length")) === 2);
  await screenshot("jobs");
  await open(`/ui/jobs/${job}`);
  await screenshot("job");

  // Each page renders its plot.
  const e = await api("GET", `/v1/experiments/${exp}`);
  const models = await api("GET", `/v1/models?dataset_id=${e.dataset_id}`);
  const policies = await api("GET", `/v1/policies?model_id=${models.items[0].id}`);
  const pages = [
    ["experiment", `/ui/experiments/${exp}`, 3],
    ["dataset", `/ui/datasets/${e.dataset_id}`, 2],
    ["model", `/ui/models/${models.items[0].id}`, 2],
    ["policy", `/ui/policies/${policies.items[0].id}`, 2],
  ];
  for (const [name, path, least] of pages) {
    await open(path);
    const n = await evaluate(CHARTS);
    check(`the ${name} page renders its plots`, n >= least, `${n} charts drawn`);
    await screenshot(name);
  }
  await open(`/ui/studies/${study.study.id}`);
  const imgs = await until("the study figures to load", () => evaluate(
    "(() => { const i = Array.from(document.querySelectorAll('figure img')); return i.length > 0 && i.every(x => x.complete) && i.filter(x => x.naturalWidth > 0).length; })()"), 20000);
  check("the study page renders its figures", imgs >= 2, `${imgs} images`);
  await screenshot("study");

  // The learning curve appears while an experiment runs.
  const acc2 = await api("POST", "/v1/experiments", { system: "pendulum", method: "standard", iterations: 5, seed: 2,
    horizon: 40, centres: 20, policy_budget: { line_searches: 40, evaluations: 120 }, train_budget: { line_searches: 80 } });
  await open(`/ui/experiments/${acc2.experiment.id}`);
  await evaluate("window.__loaded = 1");
  const curve = await until("the learning curve to grow (or the page to reload)", () => evaluate(
    "(() => { const f = document.querySelector('#curve figcaption'); const n = f ? parseInt(f.textContent) : 0; const reloaded = window.__loaded !== 1; return (reloaded || n >= 1) && { n, reloaded, dots: document.querySelectorAll('#curve circle').length }; })()"), 5 * 60 * 1000, 250)
    .catch(() => ({ n: 0, reloaded: false, dots: 0 }));
  check("the learning curve appears while the experiment runs (no reload)", curve.n >= 1 && !curve.reloaded && curve.dots >= 2, JSON.stringify(curve));
  await api("POST", `/v1/jobs/${acc2.job.id}/cancel`).catch(() => {});
  check("no script errors", consoleErrors.length === 0, consoleErrors.join("; "));
} catch (err) {
  failed++;
  console.log(`FAIL ${err.stack || err}`);
}
ws.close();
console.log(`${passed} passed, ${failed} failed`);
cleanup();
process.exit(failed ? 1 : 0);
