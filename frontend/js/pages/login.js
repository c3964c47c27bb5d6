// Login page (/login), and the top bar's "who am I / log out".
import { api } from "../api.js";

// Only a path on this site: never send someone elsewhere after logging in.
function safeNext() {
  const next = new URLSearchParams(location.search).get("next") || "/";
  return next.startsWith("/") && !next.startsWith("//") ? next : "/";
}

export async function render(root) {
  root.innerHTML = `<h1>Log in</h1>
    <form class="card login" novalidate>
      <p><label for="login-user">User name</label><br>
        <input id="login-user" name="username" autocomplete="username" required></p>
      <p><label for="login-password">Password</label><br>
        <input id="login-password" name="password" type="password" autocomplete="current-password" required></p>
      <p><button class="primary" type="submit">Log in</button></p>
      <p class="error" role="alert" aria-live="assertive"></p>
      <p class="muted">Scripts use an API token instead: <code>tlfd token create --user NAME</code>,
        then <code>Authorization: Bearer &lt;token&gt;</code>.</p>
    </form>`;
  const form = root.querySelector("form");
  const error = root.querySelector(".error");
  root.querySelector("#login-user").focus();
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    error.textContent = "";
    const body = { username: form.username.value.trim(), password: form.password.value };
    if (!body.username || !body.password) {
      error.textContent = "Enter your user name and password.";
      return;
    }
    try {
      await api("/api/v1/auth/login", { method: "POST", body });
      location.assign(safeNext());
    } catch (e) {
      error.textContent = e.status === 401 ? "Wrong user name or password." : `Could not log in: ${e.message}`;
      form.password.select();
    }
  });
}

// Fills the top bar with the logged-in user and a working "Log out" link.
export async function mountUserBar() {
  const who = document.getElementById("user");
  const logout = document.getElementById("logout");
  if (!who || !logout || location.pathname === "/login") return;
  let me;
  try {
    me = await api("/api/v1/auth/me");
  } catch {
    return; // not logged in: the page's own calls send the browser to /login
  }
  who.textContent = `${me.username} (${me.role})`;
  logout.hidden = false;
  logout.addEventListener("click", async (ev) => {
    ev.preventDefault();
    try {
      await api("/api/v1/auth/logout", { method: "POST" });
    } finally {
      location.assign("/login");
    }
  });
}
