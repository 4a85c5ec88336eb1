// mocapbench web page: token, control lease, API calls, the Stop button. No build step, no
// dependencies. The token is put into the page by the daemon only for a browser on the station
// itself; elsewhere the operator pastes it once per tab (sessionStorage).
"use strict";

const MB = (() => {
  const API = "/api/v1";
  const TOKEN_KEY = "mocapbench.token";
  const LEASE_KEY = "mocapbench.lease";
  const CLIENT_KEY = "mocapbench.client";
  let lease = sessionStorage.getItem(LEASE_KEY);
  let renewTimer = null;
  let activeSession = null;
  let activeState = null;
  const listeners = [];

  function token() {
    const meta = document.querySelector('meta[name="mocapbench-token"]');
    return sessionStorage.getItem(TOKEN_KEY) || (meta ? meta.content : null);
  }

  function clientName() {
    let name = sessionStorage.getItem(CLIENT_KEY);
    if (!name) {
      name = "web-" + Math.random().toString(36).slice(2, 10);
      sessionStorage.setItem(CLIENT_KEY, name);
    }
    return name;
  }

  function announce(text) {
    const el = document.getElementById("announce");
    if (el) { el.textContent = ""; window.setTimeout(() => { el.textContent = text; }, 30); }
  }

  function askToken(message) {
    const panel = document.getElementById("token-panel");
    if (!panel) return;
    panel.hidden = false;
    if (message) announce(message);
  }

  class ApiError extends Error {
    constructor(status, detail) { super(detail); this.status = status; this.detail = detail; }
  }

  async function call(method, path, body, withLease) {
    const headers = { "Accept": "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (method !== "GET") {
      const t = token();
      if (!t) { askToken("An API token is needed to control the session."); throw new ApiError(401, "no API token: paste it above"); }
      headers["Authorization"] = "Bearer " + t;
    }
    if (withLease && lease) headers["X-Control-Lease"] = lease;
    const response = await fetch(API + path, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: "no-store",
    });
    let data = null;
    const text = await response.text();
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = { detail: text }; }
    if (!response.ok) {
      const detail = data && data.detail !== undefined ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)) : response.statusText;
      if (response.status === 401 || response.status === 403) {
        sessionStorage.removeItem(TOKEN_KEY);
        askToken("The API token was refused: " + detail);
      }
      throw new ApiError(response.status, detail);
    }
    return data;
  }

  function setLease(value) {
    lease = value;
    if (value) sessionStorage.setItem(LEASE_KEY, value); else sessionStorage.removeItem(LEASE_KEY);
  }

  function scheduleRenew(seconds) {
    window.clearTimeout(renewTimer);
    const every = Math.max(1, Math.min(5, (seconds || 10) / 3)) * 1000;
    renewTimer = window.setTimeout(renew, every);
  }

  async function renew() {
    if (!lease) return;
    try {
      const answer = await call("POST", "/control/renew", {}, true);
      scheduleRenew(answer && answer.expires_s);
    } catch (e) {
      if (e.status === 401 || e.status === 403) return;
      setLease(null);  // expired or taken: the next action asks again
    }
  }

  // The control lease: one controlling client at a time; kept across a reload of this tab.
  async function ensureLease() {
    if (lease) {
      try {
        const answer = await call("POST", "/control/renew", {}, true);
        scheduleRenew(answer && answer.expires_s);
        return lease;
      } catch (e) {
        if (e.status === 401 || e.status === 403) throw e;
        setLease(null);
      }
    }
    const answer = await call("POST", "/control", { client: clientName() }, false);
    setLease(answer.lease);
    scheduleRenew(answer.expires_s);
    return lease;
  }

  async function act(path, body) {
    await ensureLease();
    try {
      return await call("POST", path, body === undefined ? {} : body, true);
    } catch (e) {
      if (e.status === 409 || e.status === 423 || e.status === 428) {
        // the lease may have lapsed between renewals: take it again once
        setLease(null);
        await ensureLease();
        return await call("POST", path, body === undefined ? {} : body, true);
      }
      throw e;
    }
  }

  const TERMINAL = new Set(["done", "aborted"]);

  function setActive(id, state) {
    activeSession = id;
    activeState = state;
    const stop = document.getElementById("stop");
    if (stop) {
      const live = id !== null && id !== undefined && !TERMINAL.has(state);
      stop.disabled = !live;
      stop.setAttribute("aria-label", live ? "Stop session " + id + " now: the belt stops" : "Stop (no session running)");
    }
  }

  async function stop() {
    if (activeSession === null || activeSession === undefined || TERMINAL.has(activeState)) return;
    const button = document.getElementById("stop");
    if (button) button.classList.add("pressed");
    announce("Stopping: the belt stops now.");
    try {
      // the token suffices (no lease): any authorised client may stop the belt
      await call("POST", "/sessions/" + activeSession + "/abort", { reason: "operator: Stop on the web page" }, true);
    } catch (e) {
      announce("Stop failed: " + e.detail + ". Use the treadmill's emergency stop.");
      window.alert("Stop failed: " + e.detail + "\nUse the treadmill's emergency stop.");
    } finally {
      if (button) button.classList.remove("pressed");
    }
  }

  function isInteractive(el) {
    if (!el || el === document.body) return false;
    const tag = el.tagName;
    return ["INPUT", "TEXTAREA", "SELECT", "BUTTON", "A", "SUMMARY", "OPTION"].includes(tag) || el.isContentEditable;
  }

  async function pollHealth() {
    try {
      const health = await call("GET", "/health");
      const conn = document.getElementById("conn");
      if (conn && !conn.dataset.ws) conn.textContent = "daemon " + health.version;
      if (health.session === null || health.session === undefined) {
        setActive(null, null);
      } else if (health.session !== activeSession || activeState === null) {
        const detail = await call("GET", "/sessions/" + health.session);
        setActive(detail.id, detail.state);
      }
      listeners.forEach((fn) => fn(health));
    } catch (e) {
      const conn = document.getElementById("conn");
      if (conn) conn.textContent = "daemon not reachable";
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    const form = document.getElementById("token-form");
    if (form) {
      form.addEventListener("submit", (ev) => {
        ev.preventDefault();
        const value = document.getElementById("token-input").value.trim();
        if (value) {
          sessionStorage.setItem(TOKEN_KEY, value);
          document.getElementById("token-panel").hidden = true;
          announce("Token saved for this tab.");
        }
      });
    }
    const button = document.getElementById("stop");
    if (button) button.addEventListener("click", stop);
    document.addEventListener("keydown", (ev) => {
      if (ev.key === "Escape" || ((ev.key === " " || ev.code === "Space") && !isInteractive(ev.target))) {
        if (activeSession !== null && !TERMINAL.has(activeState)) {
          ev.preventDefault();
          stop();
        }
      }
    });
    if (!token() && document.body.dataset.page === "session.html") askToken();
    // Leaving the page with no session running hands control back at once (a reload during
    // a session keeps the lease: it is in sessionStorage, and the page takes it up again).
    window.addEventListener("pagehide", () => {
      if (!lease || (activeSession !== null && activeSession !== undefined && !TERMINAL.has(activeState))) return;
      const t = token();
      if (t) fetch(API + "/control", { method: "DELETE", keepalive: true, headers: { "Authorization": "Bearer " + t, "X-Control-Lease": lease } });
      setLease(null);
    });
    if (lease) renew();
    pollHealth();
    window.setInterval(pollHealth, 2000);
  });

  return { API, call, act, ensureLease, token, announce, setActive, onHealth: (fn) => listeners.push(fn), ApiError, TERMINAL, stop };
})();
