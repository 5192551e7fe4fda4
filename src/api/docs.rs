//! A self-contained API docs page: it renders `/openapi.json` with a few lines of inline script and loads
//! nothing from elsewhere (the server may run without internet access).

pub const PAGE: &str = r#"<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>geoattn API</title>
<style>
 body { font: 15px/1.5 system-ui, sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem; color: #222; }
 h2 { margin-top: 2rem; } code, pre { font-family: ui-monospace, monospace; background: #f4f4f4; }
 pre { padding: .6rem; overflow-x: auto; } .op { border-left: 4px solid #4a7; padding-left: 1rem; margin: 1.5rem 0; }
 .method { font-weight: bold; text-transform: uppercase; margin-right: .5rem; }
 table { border-collapse: collapse; } td, th { border: 1px solid #ddd; padding: .2rem .5rem; text-align: left; }
</style>
</head>
<body>
<h1 id="title">geoattn API</h1>
<p id="description"></p>
<p>The raw document: <a href="/openapi.json">/openapi.json</a>.</p>
<div id="ops">Loading…</div>
<h2>Schemas</h2>
<div id="schemas"></div>
<script>
const esc = s => String(s ?? "").replace(/[&<>]/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;"}[c]));
fetch("/openapi.json").then(r => r.json()).then(doc => {
  document.getElementById("title").textContent = doc.info.title + " " + (doc.info.version || "");
  document.getElementById("description").textContent = doc.info.description || "";
  let html = "";
  for (const [path, item] of Object.entries(doc.paths)) {
    for (const [method, op] of Object.entries(item)) {
      html += `<div class="op"><h3><span class="method">${esc(method)}</span><code>${esc(path)}</code></h3>`;
      html += `<p>${esc(op.summary)}</p><p>${esc(op.description)}</p>`;
      if (op.parameters) {
        html += "<table><tr><th>query</th><th>description</th></tr>";
        for (const p of op.parameters) html += `<tr><td><code>${esc(p.name)}</code></td><td>${esc(p.description)}</td></tr>`;
        html += "</table>";
      }
      html += "<table><tr><th>status</th><th>meaning</th></tr>";
      for (const [code, r] of Object.entries(op.responses)) html += `<tr><td>${esc(code)}</td><td>${esc(r.description)}</td></tr>`;
      html += "</table></div>";
    }
  }
  document.getElementById("ops").innerHTML = html;
  document.getElementById("schemas").innerHTML =
    Object.entries((doc.components || {}).schemas || {}).map(([n, s]) => `<h3>${esc(n)}</h3><pre>${esc(JSON.stringify(s, null, 2))}</pre>`).join("");
}).catch(e => { document.getElementById("ops").textContent = "Could not load /openapi.json: " + e; });
</script>
</body>
</html>
"#;
