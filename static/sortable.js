// Sortable tables, no dependencies: click (or Enter on) a header of a `table.sortable` to sort
// its body's rows by that column; click again to reverse. A header's `data-sort` says how:
// "number" (numerically), "text" (case-insensitive, locale order) or "none" (not sortable).
// A cell's `data-sort` is its key (its text when absent); an empty or non-numeric key in a
// number column has no value and always sorts last. Equal keys keep their order (stable).
(() => {
  "use strict";

  function cellKey(cell, type) {
    if (!cell) return null;
    const raw = (cell.dataset.sort !== undefined ? cell.dataset.sort : cell.textContent).trim();
    if (raw === "") return null;
    if (type === "number") {
      const value = Number(raw);
      return Number.isFinite(value) ? value : null;
    }
    return raw.toLocaleLowerCase();
  }

  function sortBy(table, header, ascending) {
    const headers = Array.from(header.parentNode.cells);
    const column = headers.indexOf(header);
    const type = header.dataset.sort === "number" ? "number" : "text";
    if (ascending === undefined) ascending = header.getAttribute("aria-sort") !== "ascending";
    const body = table.tBodies[0];
    if (!body) return;
    const keyed = Array.from(body.rows, (row, index) => ({
      row,
      index,
      key: cellKey(row.cells[column], type),
    }));
    keyed.sort((a, b) => {
      if (a.key === null || b.key === null) {
        if (a.key === b.key) return a.index - b.index;
        return a.key === null ? 1 : -1;
      }
      let order = type === "number" ? a.key - b.key : a.key.localeCompare(b.key);
      if (!ascending) order = -order;
      return order || a.index - b.index;
    });
    for (const h of headers) h.removeAttribute("aria-sort");
    header.setAttribute("aria-sort", ascending ? "ascending" : "descending");
    for (const { row } of keyed) body.appendChild(row);
  }

  function install(table) {
    if (!table.tHead || table.dataset.sortable === "installed") return;
    table.dataset.sortable = "installed";
    for (const header of table.tHead.rows[0].cells) {
      if (header.dataset.sort === "none") continue;
      header.tabIndex = 0;
      header.style.cursor = "pointer";
      header.title = "sort by this column";
      header.addEventListener("click", () => sortBy(table, header));
      header.addEventListener("keydown", (event) => {
        if (event.key === "Enter" || event.key === " ") {
          event.preventDefault();
          sortBy(table, header);
        }
      });
    }
  }

  function installAll() {
    document.querySelectorAll("table.sortable").forEach(install);
  }

  if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", installAll);
  } else {
    installAll();
  }
  window.scanguideSortable = { install, sortBy };
})();
