// The trainee desk: name -> trainee, plan step + guided -> an attempt in the trainee's own
// simulation (its 3-D view in the frame), finish -> the score and a link to the report.
// State changes carry this tab's X-Scanguide-Session (the server's CSRF check) and JSON bodies.
const session = "desk-" + Math.random().toString(36).slice(2);
const $ = (id) => document.getElementById(id);
let trainee = null;
let running = null;
let poll = null;

async function call(method, path, body) {
  const options = { method, headers: { "X-Scanguide-Session": session } };
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  const data = await response.json().catch(() => ({}));
  if (!response.ok) {
    const detail = typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail);
    throw new Error(`${response.status}: ${detail}`);
  }
  return data;
}

function report(error) { $("error").textContent = error ? String(error.message || error) : ""; }

async function enter(name) {
  const known = await call("GET", "/api/trainees");
  trainee = known.find((t) => t.name.toLowerCase() === name.toLowerCase())
    || await call("POST", "/api/trainees", { name });
  history.replaceState(null, "", `/training?trainee=${trainee.id}`);
  $("name-form").hidden = true;
  $("me").hidden = false;
  $("me-name").textContent = trainee.name;
  $("me-progress").href = `/trainees/${trainee.id}`;
  $("start").hidden = false;
  await listAttempts();
  const live = (await call("GET", "/api/live")).find((a) => a.trainee_id === trainee.id);
  if (live) show({ id: live.attempt_id, guided: live.guided, view_url: live.view_url });
}

async function loadPlan() {
  const plan = await call("GET", "/api/plan");
  $("step").replaceChildren(...plan.steps.map((s, i) => {
    const option = document.createElement("option");
    option.value = s.name;
    option.dataset.exercise = s.exercise;
    option.textContent = `${i + 1}. ${s.name} (${s.exercise}, pass ${s.pass_mark}): ${s.description}`;
    return option;
  }));
}

function show(attempt) {
  running = attempt;
  $("start").hidden = true;
  $("running").hidden = false;
  $("attempt-id").textContent = attempt.id;
  $("attempt-mode").textContent = attempt.guided ? "(guided)" : "(unguided)";
  $("running-score").textContent = "—";
  $("view-link").href = attempt.view_url || "#";
  showFrame(true);
  poll = setInterval(async () => {
    try {
      const live = (await call("GET", "/api/live")).find((a) => a.attempt_id === attempt.id);
      // (a poll still in flight when the attempt finished finds it gone, or shown no more)
      if (live && live.running_score !== null && running === attempt) {
        $("running-score").textContent = live.running_score.toFixed(0) + " / 100";
      }
    } catch (error) { report(error); }
  }, 2000);
}

// The attempt's 3-D view in the frame, or (opened in a tab of its own) not drawn twice.
function showFrame(here) {
  $("view").hidden = !here;
  $("view").src = here && running && running.view_url ? running.view_url : "about:blank";
  $("view-away").hidden = here;
}

let relist = null; // the next look at attempts whose image terms are pending

async function listAttempts() {
  const mine = await call("GET", `/api/trainees/${trainee.id}/attempts`);
  $("done").hidden = mine.length === 0;
  $("attempts").replaceChildren(...mine.map((a) => {
    const item = document.createElement("li");
    const link = document.createElement("a");
    link.href = `/attempts/${a.id}`;
    link.className = "report-link";
    link.dataset.attempt = a.id;
    const total = a.score ? `${a.score.total.toFixed(1)} / 100` : a.outcome;
    const mode = a.guided ? "guided" : "unguided";
    const step = a.parameters.step ? `, step ${a.parameters.step}` : "";
    link.textContent = `attempt ${a.id}: ${a.exercise}, ${mode}${step}: ${total}`;
    if (a.score && a.score.pending) {
      // A STRATUS attempt's image terms: reconstructed in the server's worker, then rescored.
      link.title = "image terms pending: the synthetic aperture is being reconstructed";
      link.dataset.pending = "image";
    }
    item.append(link);
    return item;
  }));
  clearTimeout(relist);
  if (mine.some((a) => a.score && a.score.pending)) relist = setTimeout(listAttempts, 3000);
}

$("name-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  report(null);
  try { await enter($("name").value.trim()); } catch (error) { report(error); }
});

$("attempt-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  report(null);
  const option = $("step").selectedOptions[0];
  $("start-attempt").disabled = true;
  try {
    show(await call("POST", "/api/attempts", {
      trainee_id: trainee.id,
      exercise: option.dataset.exercise,
      guided: $("guided").checked,
      step: option.value,
    }));
  } catch (error) { report(error); } finally { $("start-attempt").disabled = false; }
});

$("finish").addEventListener("click", async () => {
  report(null);
  $("finish").disabled = true;
  try {
    await call("POST", `/api/attempts/${running.id}/finish`);
    clearInterval(poll);
    $("running").hidden = true;
    running = null;
    showFrame(true);
    $("start").hidden = false;
    await listAttempts();
  } catch (error) { report(error); } finally { $("finish").disabled = false; }
});

$("view-link").addEventListener("click", () => { if (running && running.view_url) showFrame(false); });
$("view-here").addEventListener("click", () => showFrame(true));

(async () => {
  try {
    await loadPlan();
    const id = new URLSearchParams(location.search).get("trainee")
      || (location.pathname.match(/^\/training\/(\d+)$/) || [])[1];
    if (id) {
      const known = await call("GET", "/api/trainees");
      const me = known.find((t) => String(t.id) === String(id));
      if (me) await enter(me.name); else report(`unknown trainee id ${id}`);
    }
  } catch (error) { report(error); }
})();
