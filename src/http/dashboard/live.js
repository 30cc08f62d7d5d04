// pilcod dashboard: live updates (everything else works without script).
// Follows every unfinished job on the page over /v1/jobs/{id}/events,
// refreshes [data-refresh] fragments as their job progresses, ticks
// elapsed times, and on the jobs list polls /v1/jobs?updated_since=… for
// new jobs. Text is set with textContent; fragments are the server's own
// escaped HTML.
(function () {
  "use strict";
  var TERMINAL = { succeeded: 1, failed: 1, cancelled: 1 };

  function fmt(ms) {
    var s = Math.max(0, ms / 1000);
    if (s < 60) return s.toFixed(1) + " s";
    if (s < 3600) return Math.floor(s / 60) + " min " + ("0" + Math.floor(s % 60)).slice(-2) + " s";
    return Math.floor(s / 3600) + " h " + ("0" + Math.floor((s % 3600) / 60)).slice(-2) + " min";
  }

  function sig(v) {
    if (v === 0 || !isFinite(v)) return String(v);
    var a = Math.abs(v);
    if (a < 1e-3 || a >= 1e6) return v.toExponential(3);
    return v.toFixed(Math.max(0, 3 - Math.floor(Math.log10(a))));
  }

  function each(root, field, f) {
    var nodes = root.querySelectorAll('[data-field="' + field + '"]');
    for (var i = 0; i < nodes.length; i++) f(nodes[i]);
  }

  var refreshers = {};
  function refresh(job, force) {
    var els = document.querySelectorAll('[data-refresh-job="' + job + '"]');
    for (var i = 0; i < els.length; i++) {
      (function (el) {
        var now = Date.now();
        var last = +(el.getAttribute("data-refreshed") || 0);
        if (!force && now - last < 2000) {
          if (!refreshers[job]) refreshers[job] = setTimeout(function () { refreshers[job] = 0; refresh(job, true); }, 2000);
          return;
        }
        el.setAttribute("data-refreshed", String(now));
        fetch(el.getAttribute("data-refresh"), { credentials: "same-origin" })
          .then(function (r) { return r.ok ? r.text() : null; })
          .then(function (html) { if (html !== null) el.innerHTML = html; })
          .catch(function () {});
      })(els[i]);
    }
  }

  function showProgress(el, p) {
    if (!p) return;
    each(el, "bar", function (bar) {
      if (p.of) { bar.max = p.of; bar.value = Math.min(p.step, p.of); bar.textContent = p.step + " / " + p.of; }
    });
    each(el, "stage", function (n) {
      var t = p.stage + " " + p.step + (p.of != null ? " / " + p.of : "");
      if (p.value != null) t += " (" + sig(p.value) + ")";
      n.textContent = t;
    });
    el.setAttribute("data-progress", p.stage + ":" + p.step);
  }

  function showStatus(el, job) {
    el.setAttribute("data-status", job.status);
    each(el, "status", function (n) {
      n.textContent = job.status;
      n.className = "status status-" + job.status;
    });
    if (job.started_at) {
      each(el, "elapsed", function (n) {
        n.setAttribute("data-started", job.started_at);
        if (job.finished_at) {
          n.setAttribute("data-finished", job.finished_at);
          n.textContent = fmt(Date.parse(job.finished_at) - Date.parse(job.started_at));
        }
      });
    }
    if (TERMINAL[job.status]) each(el, "cancel", function (n) { n.style.display = "none"; });
    showProgress(el, job.progress);
  }

  var watched = {};
  function watch(id) {
    if (watched[id] || !window.EventSource) return;
    var els = document.querySelectorAll('[data-job="' + id + '"]');
    watched[id] = new EventSource("/v1/jobs/" + id + "/events");
    var es = watched[id];
    function all(f) { for (var i = 0; i < els.length; i++) f(els[i]); }
    es.addEventListener("status", function (e) { var j = JSON.parse(e.data); all(function (el) { showStatus(el, j); }); });
    es.addEventListener("progress", function (e) {
      var p = JSON.parse(e.data);
      all(function (el) { showProgress(el, p); });
      refresh(id, false);
    });
    es.addEventListener("end", function (e) {
      es.close();
      var j = JSON.parse(e.data);
      all(function (el) { showStatus(el, j); });
      refresh(id, true);
      var reload = false;
      all(function (el) { if (el.hasAttribute("data-reload-on-end")) reload = true; });
      // The list and the pages that show a job's product render it anew.
      if (reload || document.getElementById("jobs")) setTimeout(function () { location.reload(); }, 1500);
    });
    es.addEventListener("deleted", function () { es.close(); });
  }

  var jobs = document.querySelectorAll("[data-job]");
  for (var i = 0; i < jobs.length; i++) {
    if (!TERMINAL[jobs[i].getAttribute("data-status")]) watch(jobs[i].getAttribute("data-job"));
  }

  setInterval(function () {
    var nodes = document.querySelectorAll("[data-started]");
    for (var i = 0; i < nodes.length; i++) {
      if (!nodes[i].hasAttribute("data-finished")) nodes[i].textContent = fmt(Date.now() - Date.parse(nodes[i].getAttribute("data-started")));
    }
  }, 1000);

  // New jobs on the list: poll what changed since the newest update shown.
  var table = document.getElementById("jobs");
  if (table && window.fetch) {
    var since = table.getAttribute("data-poll-since") || "1970-01-01T00:00:00Z";
    setInterval(function () {
      fetch("/v1/jobs?limit=20&top_level=true&updated_since=" + encodeURIComponent(since), { credentials: "same-origin" })
        .then(function (r) { return r.ok ? r.json() : null; })
        .then(function (list) {
          if (!list) return;
          for (var i = 0; i < list.items.length; i++) {
            if (!document.querySelector('[data-job="' + list.items[i].id + '"]')) { location.reload(); return; }
          }
        })
        .catch(function () {});
    }, 3000);
  }
})();
