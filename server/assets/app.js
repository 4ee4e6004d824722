// bloodscan pages: live progress from the API, local times, and one submission per form.
"use strict";

const FINAL = new Set(["succeeded", "failed", "cancelled", "timed_out"]);
const LABEL = { timed_out: "timed out" };

// Times arrive as UTC text; show them in the reader's own time zone.
for (const t of document.querySelectorAll("time[data-ms]")) {
  const d = new Date(Number(t.dataset.ms));
  if (!Number.isNaN(d.getTime())) {
    t.setAttribute("datetime", d.toISOString());
    t.textContent = d.toLocaleString();
  }
}

// A double click or a second tap sends a form once (the server also dedupes by key).
for (const form of document.querySelectorAll("form[data-once]")) {
  form.addEventListener("submit", () => {
    for (const b of form.querySelectorAll("button[type=submit]")) {
      // After this event, so the button's own value is still sent.
      setTimeout(() => { b.disabled = true; b.setAttribute("aria-busy", "true"); }, 0);
    }
  });
}

// A select that filters a list submits its form when it changes (no inline handler: the
// Content-Security-Policy allows this script only).
for (const select of document.querySelectorAll("select[data-autosubmit]")) {
  select.addEventListener("change", () => select.form && select.form.submit());
}

// Seconds as the server writes them (layout::duration): `1 h 20 min`, `4 min 10 s`, `12.3 s`.
function duration(s) {
  const whole = Math.round(s);
  if (whole >= 3600) return Math.floor(whole / 3600) + " h " + Math.floor((whole % 3600) / 60) + " min";
  if (whole >= 60) return Math.floor(whole / 60) + " min " + (whole % 60) + " s";
  return s.toFixed(1) + " s";
}

function update(el, job) {
  const state = el.querySelector("[data-role=state]");
  if (state) {
    state.textContent = LABEL[job.state] || job.state;
    state.className = "badge state-" + job.state;
  }
  const bar = el.querySelector("[data-role=progress]");
  if (bar) { bar.max = Math.max(job.sites_total, 1); bar.value = job.sites_done; }
  const count = el.querySelector("[data-role=count]");
  if (count) count.textContent = job.sites_done + " / " + job.sites_total;
  // Time left at the pace of the sites stored so far (the page knows their modelled time each).
  const eta = el.querySelector("[data-role=eta][data-s-per-site]");
  if (eta) {
    const left_s = Math.max(job.sites_total - job.sites_done, 0) * Number(eta.dataset.sPerSite);
    eta.textContent = FINAL.has(job.state) ? "—" : "about " + duration(left_s);
  }
  const micro = el.querySelector("[data-role=microscope]");
  if (micro) micro.textContent = job.microscope || "—";
  if (FINAL.has(job.state)) {
    for (const f of el.querySelectorAll("[data-role=cancel]")) f.remove();
  }
  el.dataset.state = job.state;
}

// Rows and panels marked with data-job-id follow their job every 2 s while any is unfinished.
const live = document.querySelector("[data-live]");
if (live) {
  const url = live.dataset.live;
  const loadedAt = Date.now();
  const started = {};
  for (const el of document.querySelectorAll("[data-job-id]")) {
    started[el.dataset.jobId] = { state: el.dataset.state, done: el.dataset.done };
  }
  async function refresh() {
    let again = true;
    try {
      const r = await fetch(url, { credentials: "same-origin", headers: { Accept: "application/json" } });
      if (r.status === 401) {
        location.href = "/login?next=" + encodeURIComponent(location.pathname);
        return;
      }
      if (r.ok) {
        const data = await r.json();
        const jobs = Array.isArray(data) ? data : [data];
        again = false;
        for (const job of jobs) {
          for (const el of document.querySelectorAll(`[data-job-id="${job.id}"]`)) update(el, job);
          if (!FINAL.has(job.state)) again = true;
          // A review page redraws its mosaic and table when the job ends or has new sites.
          const was = started[job.id];
          if (live.dataset.reload !== undefined && was &&
              (was.state !== job.state || (String(job.sites_done) !== was.done && Date.now() - loadedAt > 10000))) {
            location.reload();
            return;
          }
        }
      }
    } catch (e) {
      // Offline for a moment: try again on the next tick.
    }
    if (again) setTimeout(refresh, 2000);
  }
  setTimeout(refresh, 1000);
}

// The whole-slide view: the Deep Zoom pyramid in OpenSeadragon (loaded after this script, so
// started once the page has loaded), with each field outlined by focus outcome and linked to
// its stack.
window.addEventListener("load", async () => {
  const el = document.getElementById("slide");
  if (!el || typeof OpenSeadragon === "undefined") return;
  const status = el.querySelector("[data-role=slide-status]");
  let info;
  try {
    const r = await fetch(el.dataset.fields, { credentials: "same-origin" });
    if (!r.ok) throw new Error((await r.json()).message || r.statusText);
    info = await r.json();
  } catch (e) {
    if (status) status.textContent = "The slide could not be made: " + e.message;
    return;
  }
  if (status) status.remove();
  const viewer = OpenSeadragon({
    element: el,
    tileSources: el.dataset.dzi,
    showNavigationControl: false,
    showNavigator: true,
    maxZoomPixelRatio: 4,
    // Tiles as plain same-origin images (the session cookie goes with them): fetched by XHR,
    // OpenSeadragon would show them through blob: URLs, which the Content-Security-Policy refuses.
  });
  viewer.addHandler("open", () => {
    for (const f of info.fields) {
      const a = document.createElement("a");
      a.className = "field " + f.class;
      a.href = el.dataset.sites + f.site_index;
      a.title = "Site " + f.site_index + ": " + f.outcome;
      a.dataset.site = f.site_index;
      viewer.addOverlay({
        element: a,
        location: viewer.viewport.imageToViewportRectangle(f.x_px, f.y_px, f.width_px, f.height_px),
      });
      // OpenSeadragon takes the pointer over its canvas; a click still opens the stack.
      new OpenSeadragon.MouseTracker({
        element: a,
        clickHandler: (e) => { if (e.quick) window.location.href = a.href; },
      });
    }
    el.dataset.ready = "true";
  });
});
