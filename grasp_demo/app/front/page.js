"use strict";
// The front page: views (an example set or the visitor's files) -> POST the API -> the answer.
// Server data is written with textContent only. Each request carries a number: an answer that
// comes back after newer views were chosen is dropped, so it never shows beside other views.
(() => {
  const S = JSON.parse(document.getElementById("settings").textContent);
  const $ = (id) => document.getElementById(id);
  const el = (tag, text, attrs = {}) => {
    const e = document.createElement(tag);
    if (text !== undefined) e.textContent = text;
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    return e;
  };
  let views = [];  // [{name, blob}], in ring order
  let example = null;  // the example set the views came from, if any
  let shown = [];  // object URLs of the thumbnails, freed when the views change
  let latest = 0;  // number of the newest request: older answers are dropped
  let pending = 0;  // predictions on their way

  function showError(msg) {
    $("error").textContent = msg;
    $("error").hidden = !msg;
    if (msg) $("error").scrollIntoView({ block: "nearest" });  // on a phone it may be above
  }

  function clearAnswer(hint) {
    $("result").hidden = true;
    $("empty").hidden = false;
    $("empty").textContent = hint;
  }

  function setViews(list, name) {
    shown.forEach((u) => URL.revokeObjectURL(u));
    shown = [];
    views = list;
    example = name;
    const thumbs = $("thumbs");
    thumbs.replaceChildren(...list.map((v, i) => {
      const url = URL.createObjectURL(v.blob);
      shown.push(url);
      const li = el("li", undefined, { title: v.name });
      const img = el("img", undefined, { src: url, alt: `view ${i + 1}: ${v.name}` });
      // a file the browser cannot show (TIFF, or no image at all): the server decides
      img.addEventListener("error", () => img.replaceWith(el("span", "no preview",
        { class: "no-preview" })));
      li.append(img, document.createTextNode(`${i + 1}. ${v.name}`));
      return li;
    }));
    for (const b of document.querySelectorAll("#examples button")) {
      b.setAttribute("aria-pressed", String(b.dataset.name === name));
    }
    $("predict").disabled = list.length === 0;
    $("explain").href = name ? `${S.workbench}?example=${encodeURIComponent(name)}`
      : S.workbench;
  }

  const NO_ANSWER = "The server did not answer: is the app still running? Try again.";

  // The views and ``fields`` as one multipart POST to the API: its response and JSON body.
  async function send(url, fields = {}) {
    const form = new FormData();
    for (const v of views) form.append("views", v.blob, v.name);
    for (const [k, value] of Object.entries(fields)) form.append(k, value);
    const resp = await fetch(url, { method: "POST", body: form });
    let body = null;
    try { body = await resp.json(); } catch (e) { body = null; }
    return { resp, body };
  }

  // The visitor's own views go to the workbench through the API's handoff (kept there for a
  // few minutes); an example's link names the example.
  async function explain(e) {
    if (example !== null || views.length === 0) return;  // the link itself
    e.preventDefault();
    try {
      const { resp, body } = await send(S.handoff);
      if (!resp.ok) { showError(errorText(resp, body)); return; }
      location.href = `${S.workbench}?views=${encodeURIComponent(body.id)}`;
    } catch (err) {
      showError(NO_ANSWER);
    }
  }

  function checkFiles(files) {
    if (files.length === 0) return "Choose at least one image.";
    if (files.length > S.maxViews) {
      return `${files.length} files chosen: choose 1 to ${S.maxViews} views of one object.`;
    }
    const big = files.find((f) => f.size > S.maxBytes);
    if (big) {
      return `${big.name} is ${(big.size / 2 ** 20).toFixed(1)} MB: each view may be at most `
        + `${S.maxBytes / 2 ** 20} MB. Scale it down and choose it again.`;
    }
    return "";
  }

  function chooseFiles(fileList) {
    const files = Array.from(fileList);
    const problem = checkFiles(files);
    if (problem) { showError(problem); return; }
    showError("");
    latest += 1;  // an answer still on its way was for other views
    setViews(files.map((f) => ({ name: f.name, blob: f })), null);
    clearAnswer("New views: press Predict for their answer.");
  }

  function errorText(resp, body) {
    const d = body && body.detail;
    if (typeof d === "string" && d) return d;
    if (Array.isArray(d) && d.length) return d.map((e) => e.msg || String(e)).join("; ");
    if (resp.status === 413) return "The upload is too large: send fewer or smaller views.";
    return `The server answered ${resp.status} ${resp.statusText}. Try again in a moment, `
      + "or use the workbench.";
  }

  function render(a) {
    // one decimal, never rounded to a certainty the model did not state
    const pct = (p) => (p >= 0.9995 ? "> 99.9 %" : p < 0.0005 ? "< 0.1 %"
      : `${(100 * p).toFixed(1)} %`);
    const head = $("headline");
    head.replaceChildren(el("strong", a.strategy || "no strategy"),
      document.createTextNode(`, p ${/^[<>]/.test(pct(a.prob)) ? "" : "= "}${pct(a.prob)}`));
    $("steps").replaceChildren(...a.sequence.map((t) => {
      const li = el("li");
      li.append(el("code", t), el("span", ` ${S.meanings[t] || ""}`));
      return li;
    }));
    const warn = [];
    if (a.low_confidence) warn.push("Low confidence: check this answer in the workbench.");
    if (a.unusual) {
      warn.push("These views look unlike the world the model learned from: "
        + "its answer may be wrong.");
    }
    $("warnings").textContent = warn.join(" ");
    $("alternatives").tBodies[0].replaceChildren(...a.alternatives.map((alt) => {
      const tr = el("tr");
      tr.append(el("td", alt.sequence.join(" ")), el("td", alt.strategy || "none"),
        el("td", pct(alt.prob)));
      return tr;
    }));
    const version = a.model_version == null ? "the shipped model" : `model version ${a.model_version}`;
    $("meta").textContent = `${version}, ${a.ms.toFixed(0)} ms on the server`;
    $("empty").hidden = true;
    $("result").hidden = false;
    // on a phone the answer is below the views: bring it up
    if ($("answer").getBoundingClientRect().top > window.innerHeight - 120) {
      $("answer").scrollIntoView({ behavior: "smooth", block: "start" });
    }
  }

  async function predict() {
    if (views.length === 0) return;
    const mine = ++latest;
    const btn = $("predict");
    pending += 1;
    btn.setAttribute("aria-busy", "true");
    btn.textContent = "Predicting…";
    showError("");
    const beam = Number($("beam").value);
    const fields = { beam: String(beam), n_best: String(Math.min(3, beam + 1)) };
    try {
      let { resp, body } = await send(S.api, fields);
      const wait = Number(resp.headers.get("Retry-After"));
      if (resp.status === 503 && wait > 0 && wait <= 5 && mine === latest) {
        // a busy server says when to come back: once, before telling the visitor
        await new Promise((ok) => { setTimeout(ok, 1000 * wait); });
        if (mine !== latest) return;
        ({ resp, body } = await send(S.api, fields));
      }
      if (mine !== latest) return;
      if (!resp.ok) { showError(errorText(resp, body)); return; }
      render(body);
    } catch (e) {
      if (mine === latest) showError(NO_ANSWER);
    } finally {
      pending -= 1;
      if (pending === 0) {
        btn.removeAttribute("aria-busy");
        btn.textContent = "Predict";
      }
    }
  }

  async function loadExample(name) {
    const mine = ++latest;
    showError("");
    try {
      const blobs = await Promise.all(S.examples[name].map(async (url) => {
        const resp = await fetch(url);
        if (!resp.ok) throw new Error(`${url}: ${resp.status}`);
        return { name: url.split("/").pop(), blob: await resp.blob() };
      }));
      if (mine !== latest) return;
      setViews(blobs, name);
      await predict();
    } catch (e) {
      if (mine === latest) showError(`The example ${name} could not be loaded: try again.`);
    }
  }

  const box = $("examples");
  for (const [name, urls] of Object.entries(S.examples)) {
    const b = el("button", undefined, { type: "button", "data-name": name,
      "aria-pressed": "false", id: `example-${name}` });
    b.append(el("img", undefined, { src: urls[0], alt: "", width: "64", height: "64" }),
      el("span", name));
    b.addEventListener("click", () => loadExample(name));
    box.append(b);
  }
  $("predict").addEventListener("click", predict);
  $("explain").addEventListener("click", explain);
  $("beam").addEventListener("change", () => { if (views.length) predict(); });
  $("files").addEventListener("change", (e) => {
    chooseFiles(e.target.files);
    e.target.value = "";  // choosing the same files again is a change too
  });
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    chooseFiles(e.dataTransfer.files);
  });
  document.addEventListener("keydown", (e) => {
    if (e.altKey && e.key.toLowerCase() === "p") { e.preventDefault(); predict(); }
  });
  const asked = new URLSearchParams(location.search).get("example");
  if (asked !== null) {
    if (asked in S.examples) loadExample(asked);
    else showError(`There is no example set "${asked}"; pick one of `
      + `${Object.keys(S.examples).join(", ")}.`);
  }
})();
