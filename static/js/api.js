// Talking to the Tensor-Coord REST API: the API key, JSON requests, readable error messages, server-sent events.
"use strict";

const KEY_STORAGE = "tensorcoord.apiKey";

function apiKey() {
  return localStorage.getItem(KEY_STORAGE) || "";
}

function authHeaders() {
  const key = apiKey();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

// FastAPI answers {"detail": "..."} or {"detail": [{"loc": [...], "msg": "..."}]}; name the field either way.
function describeError(status, body) {
  if (status === 401) return "This service needs an API key: enter it in the API key field at the top.";
  const detail = body && (body.detail !== undefined ? body.detail : body.error || body.message);
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((d) => {
      const loc = (d.loc || []).filter((p) => p !== "body").join(".");
      return loc ? `${loc}: ${d.msg}` : d.msg;
    }).join("; ");
  }
  if (detail && typeof detail === "object") {
    if (detail.field) return `${detail.field}: ${detail.message || JSON.stringify(detail)}`;
    return detail.message || JSON.stringify(detail);
  }
  return `request failed with HTTP ${status}`;
}

async function api(path, { method = "GET", body, headers = {} } = {}) {
  const options = { method, headers: { Accept: "application/json", ...authHeaders(), ...headers } };
  if (body instanceof FormData) {
    options.body = body; // multipart: the browser sets its Content-Type with the boundary
  } else if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = typeof body === "string" ? body : JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, options);
  } catch (err) {
    throw new ApiError(0, `cannot reach the service (${err.message})`);
  }
  const text = await response.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (err) { data = { detail: text }; }
  if (!response.ok) throw new ApiError(response.status, describeError(response.status, data));
  return data;
}

// Server-sent events over fetch (EventSource cannot send the Authorization header).
// Calls onEvent({event, data, id}) per event; resolves when the stream ends; abort with the returned controller.
// `options.lastEventId` resumes after that event (sent as Last-Event-ID, as EventSource does on a reconnect);
// the returned `lastEventId()` is the id of the last event received, to pass to the next connection.
function streamEvents(path, onEvent, options = {}) {
  const controller = new AbortController();
  let lastEventId = options.lastEventId || null;
  const headers = { Accept: "text/event-stream", ...authHeaders() };
  if (lastEventId) headers["Last-Event-ID"] = lastEventId;
  const done = (async () => {
    const response = await fetch(path, { headers, signal: controller.signal });
    if (!response.ok || !response.body) throw new ApiError(response.status, `events: HTTP ${response.status}`);
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "";
    for (;;) {
      const { value, done: finished } = await reader.read();
      if (finished) break;
      buffer += decoder.decode(value, { stream: true }).replace(/\r\n/g, "\n");
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        const message = { event: "message", data: "", id: null };
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) message.event = line.slice(6).trim();
          else if (line.startsWith("data:")) message.data += line.slice(5).trim();
          else if (line.startsWith("id:")) message.id = line.slice(3).trim();
        }
        if (message.id) lastEventId = message.id;
        if (message.data || message.event !== "message") {
          try { message.data = message.data ? JSON.parse(message.data) : null; } catch (err) { /* keep text */ }
          onEvent(message);
        }
      }
    }
  })();
  return { controller, done, lastEventId: () => lastEventId };
}

function setupKeyField() {
  const input = document.getElementById("api-key");
  if (!input) return;
  input.value = apiKey();
  input.addEventListener("change", () => {
    if (input.value) localStorage.setItem(KEY_STORAGE, input.value.trim());
    else localStorage.removeItem(KEY_STORAGE);
  });
}

// Small DOM helpers shared by the pages.
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (name === "class") node.className = value;
    else if (name === "text") node.textContent = value;
    else node.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

function fmt(value, digits = 3) {
  if (value === null || value === undefined || Number.isNaN(value)) return "—";
  if (typeof value === "number" && !Number.isInteger(value)) return value.toFixed(digits);
  return String(value);
}

function fixed(value, digits = 3) {
  return typeof value === "number" ? value.toFixed(digits) : fmt(value);
}

document.addEventListener("DOMContentLoaded", setupKeyField);
