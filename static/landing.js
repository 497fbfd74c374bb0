// Shows the current exercise and fixture states on the landing page (polls the API).
async function refresh() {
  try {
    const state = await (await fetch("/api/state")).json();
    document.getElementById("exercise").textContent = state.exercise;
    document.getElementById("time").textContent = state.time.toFixed(1) + " s";
    const list = document.getElementById("fixtures");
    list.replaceChildren(...state.fixtures.map((f) => {
      const item = document.createElement("li");
      item.className = f.state;
      item.textContent = `${f.id} (${f.type}): ${f.state}`;
      return item;
    }));
    if (state.fixtures.length === 0) list.textContent = "none";
  } catch (error) {
    document.getElementById("exercise").textContent = "server not reachable";
  }
}
refresh();
setInterval(refresh, 1000);
