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

// The submission form's estimate, kept current as the grid changes: sites, time at the fleet's
// pace and area from the last scan's field of view (each shown only when the server knew it).
const estimate = document.getElementById("estimate");
if (estimate) {
  const value = (name) => Number((document.querySelector("[name=" + name + "]") || {}).value);
  const recompute = () => {
    const cols = value("columns"), rows = value("rows"), overlap = value("overlap_pct") / 100;
    if (!(cols > 0 && rows > 0)) return;
    const sites = cols * rows;
    estimate.querySelector("[data-role=estimate-sites]").textContent = sites + " sites";
    const t = estimate.querySelector("[data-role=estimate-time]");
    if (t && estimate.dataset.sPerSite) t.textContent = duration(sites * Number(estimate.dataset.sPerSite));
    const a = estimate.querySelector("[data-role=estimate-area]");
    if (a && estimate.dataset.fieldUm && overlap >= 0 && overlap < 0.95) {
      const [w, h] = estimate.dataset.fieldUm.split(" ").map(Number);
      const span = (n, f) => f * (1 + (n - 1) * (1 - overlap)) / 1000;
      a.textContent = span(cols, w).toFixed(2) + " × " + span(rows, h).toFixed(2) + " mm";
    }
  };
  for (const name of ["columns", "rows", "overlap_pct"]) {
    const input = document.querySelector("[name=" + name + "]");
    if (input) input.addEventListener("input", recompute);
  }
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
    // The overview sits beside the image (below it on a narrow screen), never over it.
    navigatorId: "slide-overview",
    maxZoomPixelRatio: 4,
    // Tiles as plain same-origin images (the session cookie goes with them): fetched by XHR,
    // OpenSeadragon would show them through blob: URLs, which the Content-Security-Policy refuses.
  });
  const fields = [];
  const name = document.querySelector("[data-role=field-name]");
  let current = -1;
  const show = (k) => {
    if (!fields.length) return;
    current = (k + fields.length) % fields.length;
    const { a, f } = fields[current];
    viewer.viewport.fitBounds(viewer.viewport.imageToViewportRectangle(
      f.x_px - f.width_px * 0.1, f.y_px - f.height_px * 0.1, f.width_px * 1.2, f.height_px * 1.2));
    for (const o of fields) o.a.classList.toggle("current", o.a === a);
    if (name) name.textContent = a.title;
  };
  viewer.addHandler("open", () => {
    const sorted = [...info.fields].sort((p, q) => p.site_index - q.site_index);
    for (const f of sorted) {
      const a = document.createElement("a");
      a.className = "field " + f.class;
      a.href = f.job ? "/jobs/" + f.job + "/sites/" + f.site_index : el.dataset.sites + f.site_index;
      a.title = "Site " + f.site_index + ": " + f.outcome + (f.job ? " (rescan)" : "");
      a.dataset.site = f.site_index;
      const label = document.createElement("span");
      label.className = "site-number";
      label.textContent = f.site_index;
      a.appendChild(label);
      viewer.addOverlay({
        element: a,
        location: viewer.viewport.imageToViewportRectangle(f.x_px, f.y_px, f.width_px, f.height_px),
      });
      // OpenSeadragon takes the pointer over its canvas; a click still opens the stack.
      new OpenSeadragon.MouseTracker({
        element: a,
        clickHandler: (e) => { if (e.quick) window.location.href = a.href; },
      });
      fields.push({ a, f });
    }
    el.dataset.ready = "true";
  });
  // The scale bar: a round length in µm drawn 60–150 screen pixels long at the current zoom.
  const bar = el.querySelector("[data-role=scale-bar]");
  const um = Number(info.pixel_size_um) || 0;
  const scale = () => {
    if (!bar || !um || !viewer.world.getItemCount()) return;
    const screenPerImage = viewer.viewport.viewportToImageZoom(viewer.viewport.getZoom(true));
    const umPerScreen = um / screenPerImage;
    let length = 1e-3;
    for (const step of [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]) {
      length = step;
      if (step / umPerScreen >= 60) break;
    }
    bar.hidden = false;
    bar.style.width = (length / umPerScreen).toFixed(1) + "px";
    bar.querySelector("span").textContent = length >= 1000 ? (length / 1000) + " mm" : length + " µm";
    bar.dataset.um = length;
  };
  viewer.addHandler("animation", scale);
  viewer.addHandler("open", scale);
  viewer.addHandler("resize", scale);
  for (const b of document.querySelectorAll("[data-zoom]")) {
    b.addEventListener("click", () => {
      if (b.dataset.zoom === "in") viewer.viewport.zoomBy(1.5);
      else if (b.dataset.zoom === "out") viewer.viewport.zoomBy(1 / 1.5);
      else viewer.viewport.goHome();
      viewer.viewport.applyConstraints();
    });
  }
  for (const t of document.querySelectorAll("[data-toggle]")) {
    t.addEventListener("change", () => el.classList.toggle("hide-" + t.dataset.toggle, !t.checked));
  }
  // Keys: arrows move from field to field, + and − zoom, 0 shows the whole slide, Enter opens
  // the field shown.
  el.addEventListener("keydown", (e) => {
    if (e.key === "ArrowRight") show(current + 1);
    else if (e.key === "ArrowLeft") show(current - 1);
    else if (e.key === "+" || e.key === "=") viewer.viewport.zoomBy(1.5);
    else if (e.key === "-") viewer.viewport.zoomBy(1 / 1.5);
    else if (e.key === "0") viewer.viewport.goHome();
    else if (e.key === "Enter" && current >= 0) window.location.href = fields[current].a.href;
    else return;
    e.preventDefault();
  });
});

// A site page: the arrow keys go to the previous and next site (not while typing).
document.addEventListener("keydown", (e) => {
  if (e.target.closest && e.target.closest("input, textarea, select, .slide")) return;
  if (e.altKey || e.ctrlKey || e.metaKey) return;
  const rel = e.key === "ArrowLeft" ? "prev" : e.key === "ArrowRight" ? "next" : null;
  const link = rel && document.querySelector("a[rel=" + rel + "]");
  if (link) { e.preventDefault(); window.location.href = link.href; }
});
