// The pages talk to the same REST API as every other client, authenticated by the session cookie;
// every state-changing request carries the page's CSRF token in X-CSRF-Token.

export function csrfToken() {
  const meta = document.querySelector('meta[name="csrf-token"]');
  return meta ? meta.content : "";
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(detailText(detail) || `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
  }
}

// FastAPI errors are {"detail": str} or {"detail": [{loc, msg}, ...]}: make either readable.
export function detailText(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((d) => (d && d.msg ? `${(d.loc || []).slice(1).join(".")}: ${d.msg}` : String(d)))
      .join("; ");
  }
  if (typeof detail === "object" && detail.detail !== undefined) return detailText(detail.detail);
  return JSON.stringify(detail);
}

// One JSON request. Returns {status, data, serverTime}; data is null for 204; serverTime is the
// server's clock when it answered (its Date header, ms since the epoch; NaN without one), so a
// page can reckon time left without trusting this computer's clock. Throws ApiError for 4xx/5xx
// unless the status is listed in `expect`.
export async function api(method, path, body, { expect = [] } = {}) {
  const headers = { Accept: "application/json" };
  const init = { method, headers, credentials: "same-origin", cache: "no-store" };
  if (method !== "GET" && method !== "HEAD") headers["X-CSRF-Token"] = csrfToken();
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const response = await fetch(`/api/v1${path}`, init);
  let data = null;
  if (response.status !== 204) {
    const type = response.headers.get("content-type") || "";
    data = type.includes("json") ? await response.json() : await response.text();
  }
  if (response.status === 401 && document.querySelector("[data-marketplace]")) {
    // A marketplace's worker has no password to sign in with: the marketplace's link signs in.
    throw new ApiError(401, "your session here ended: open the task again from the marketplace");
  }
  if (response.status === 401) {
    // The session ended (signed out elsewhere, or expired): go to the sign-in page, then back here.
    window.location.assign(
      `/login?notice=session-ended&next=${encodeURIComponent(location.pathname + location.search)}`,
    );
    throw new ApiError(401, data && data.detail ? data.detail : "signed out");
  }
  if (!response.ok && !expect.includes(response.status)) {
    throw new ApiError(response.status, data && data.detail !== undefined ? data.detail : data);
  }
  return { status: response.status, data, serverTime: Date.parse(response.headers.get("date") || "") };
}

export function setMessage(element, text, kind = "") {
  element.textContent = text;
  element.className = `message${kind ? " " + kind : ""}`;
}

export function formatTime(iso) {
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? String(iso) : d.toLocaleTimeString();
}
